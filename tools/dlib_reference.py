#!/usr/bin/env python3
"""dlib's own 68 landmarks on sample images and video frames, for facetrack's known-answer
tests of its Rust shape predictor (src/landmarks) and for measurements (docs/landmarks.md).

Not run by CI or the tests: it needs dlib's Python wheel and Debian's OpenCV bindings (the
same libopencv and FFmpeg that facetrack decodes with, so the frames are the same pixels;
every row records the SHA-256 of the BGR pixels it used, which the test checks):

    apt-get install python3-opencv libdlib-data
    python3 -m venv --system-site-packages /tmp/dlibvenv
    /tmp/dlibvenv/bin/pip install dlib-bin==20.0.1
    /tmp/dlibvenv/bin/python tools/dlib_reference.py --out tests/data/dlib_landmarks.csv

With no --input it writes the fixture set (the stills and frames listed in FIXTURE); with
--input CLIP [--frames a,b,c | --every N] it writes the rows of those frames of CLIP.

Each row: source (relative to --samples), frame (-1 for a still), sha256 of the
height x width x 3 BGR bytes, kind (`hog`: the largest box of dlib's HOG face detector
with one upsampling, as dlib's examples run it; `hog+DX+DYxS`: that box shifted and scaled,
to test other boxes), the box left, top, right, bottom (dlib's rectangle), then dlib's 68
points x0,y0,...,x67,y67 (dlib rounds them to integer pixels). A frame without a HOG face
gives a row with kind `none` and no box or points.
"""
import argparse
import csv
import hashlib
import os
import sys
import time

import cv2
import dlib

DAT = os.environ.get("FACETRACK_LANDMARKS",
                     "/usr/share/dlib/shape_predictor_68_face_landmarks.dat")

# (source, frame, extra boxes as (dx, dy, scale) applied to the HOG box)
FIXTURE = [
    ("takeo.ppm", -1, [(7, -5, 1.0), (0, 0, 1.25), (-4, 9, 0.85)]),
    ("einstein.jpg", -1, []),
    ("breakingbad.jpg", -1, []),
    ("single_face.mp4", 0, [(3, 4, 1.1)]),
    ("single_face.mp4", 50, []),
    ("face_noface.mov", 0, []),
    ("noface_face.mov", 96, []),
    ("Megamind.avi", 1, []),
    ("Megamind.avi", 98, []),
    ("Megamind.avi", 154, []),
    ("Megamind.avi", 200, []),
]


def read(samples, source, frame):
    path = os.path.join(samples, source)
    if frame < 0:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            sys.exit(f"{path}: cannot read")
        return img
    cap = cv2.VideoCapture(path)
    for i in range(frame + 1):
        ok, img = cap.read()
        if not ok:
            sys.exit(f"{path}: no frame {i}")
    return img


def box_variant(r, dx, dy, s):
    cx = (r.left() + r.right()) / 2 + dx
    cy = (r.top() + r.bottom()) / 2 + dy
    hw = (r.right() - r.left()) / 2 * s
    hh = (r.bottom() - r.top()) / 2 * s
    return dlib.rectangle(round(cx - hw), round(cy - hh), round(cx + hw), round(cy + hh))


def rows_for(det, sp, samples, source, frame, extras, timing):
    bgr = read(samples, source, frame)
    sha = hashlib.sha256(bgr.tobytes()).hexdigest()
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    t0 = time.perf_counter()
    faces = det(rgb, 1)
    timing["hog"].append(time.perf_counter() - t0)
    if len(faces) == 0:
        return [[source, frame, sha, "none"]]
    hog = max(faces, key=lambda r: r.area())
    out = []
    for kind, r in [("hog", hog)] + [(f"hog{dx:+d}{dy:+d}x{s}", box_variant(hog, dx, dy, s))
                                      for dx, dy, s in extras]:
        t0 = time.perf_counter()
        shape = sp(rgb, r)
        timing["sp"].append(time.perf_counter() - t0)
        pts = [v for i in range(shape.num_parts) for v in (shape.part(i).x, shape.part(i).y)]
        out.append([source, frame, sha, kind, r.left(), r.top(), r.right(), r.bottom()] + pts)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", default="samples")
    ap.add_argument("--out", required=True)
    ap.add_argument("--input", help="a clip under --samples (default: the fixture set)")
    ap.add_argument("--frames", help="comma-separated frame numbers of --input")
    ap.add_argument("--every", type=int, help="every N-th frame of --input")
    a = ap.parse_args()
    det = dlib.get_frontal_face_detector()
    sp = dlib.shape_predictor(DAT)
    if a.input:
        if a.frames:
            frames = [int(f) for f in a.frames.split(",")]
        else:
            cap = cv2.VideoCapture(os.path.join(a.samples, a.input))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            frames = list(range(0, n, a.every or 1))
        jobs = [(a.input, f, []) for f in frames]
    else:
        jobs = FIXTURE
    timing = {"hog": [], "sp": []}
    with open(a.out, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["source", "frame", "sha256", "kind", "left", "top", "right", "bottom"]
                   + [f"{c}{i}" for i in range(68) for c in "xy"])
        for source, frame, extras in jobs:
            for row in rows_for(det, sp, a.samples, source, frame, extras, timing):
                w.writerow(row)
    for k, v in timing.items():
        if v:
            v = sorted(v)
            print(f"{k}: {len(v)} calls, median {1000 * v[len(v) // 2]:.2f} ms", file=sys.stderr)


if __name__ == "__main__":
    main()
