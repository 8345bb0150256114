#!/usr/bin/env python3
"""Writes the landmark references of facetrack's real clips (see tools/make-references).

For each video given, two files in --out:

  NAME.mediapipe.csv  MediaPipe face mesh (legacy `mp.solutions.face_mesh`, static-image
                      mode: a face detection and a mesh on every frame, no tracking
                      between frames), its 468 points mapped to the 68 iBUG points
  NAME.dlib.csv       dlib's HOG frontal face detector (1 upsampling) and its 68-point
                      shape predictor (the .dat of Debian's libdlib-data)

Layout (read by `facetrack eval landmarks`, src/eval/landmarks.rs):

  # facetrack landmark reference; image WIDTHxHEIGHT; ...   (comment lines first)
  frame,x0,y0,x1,y1,...,x67,y67
  0,312.41,180.02,...
  1,,,...,                      (no face found: 136 empty fields)

Points are iBUG 68 (0-based order, 0..=16 jaw, 36 and 45 the outer eye corners), in image
pixels with the convention of facetrack (src/model/camera.rs): pixel (i, j) has its centre at
(i, j). MediaPipe's normalised coordinates span the image edge to edge (0 = left edge of
pixel 0, 1 = right edge of the last pixel), so x = X * width - 0.5; dlib's points are pixel
indices already (integers: dlib's `point` is integral, so they are quantised to 1 px).

Frames are decoded with OpenCV's VideoCapture (FFmpeg), as facetrack decodes them
(src/video/), numbered from 0 in decoding order; with one face per clip, the largest
detection is kept. Coordinates are rounded to 0.01 px.
"""

import argparse
import hashlib
import json
import os
import sys
import time
from importlib.metadata import version

# MediaPipe face mesh (468 points) -> iBUG 68, after Peizhi Yan's published table
# (github.com/PeizhiYan/Mediapipe_2_Dlib_Landmarks, mediapipe2dlib/mp2dlib.py, MIT): each
# iBUG point is one mesh vertex or the mean of two.
MP_TO_IBUG = [
    # jaw line 0..=16
    (127,), (234,), (93,), (132, 58), (58, 172), (136,), (150,), (176,), (152,),
    (400,), (379,), (365,), (397, 288), (361,), (323,), (454,), (356,),
    # brows 17..=26
    (70,), (63,), (105,), (66,), (107,), (336,), (296,), (334,), (293,), (300,),
    # nose 27..=35
    (168, 6), (197, 195), (5,), (4,), (75,), (97,), (2,), (326,), (305,),
    # eyes 36..=47
    (33,), (160,), (158,), (133,), (153,), (144,),
    (362,), (385,), (387,), (263,), (373,), (380,),
    # outer lip 48..=59
    (61,), (39,), (37,), (0,), (267,), (269,), (291,), (321,), (314,), (17,), (84,), (91,),
    # inner lip 60..=67
    (78,), (82,), (13,), (312,), (308,), (317,), (14,), (87,),
]
assert len(MP_TO_IBUG) == 68

DLIB_MODEL = "/usr/share/dlib/shape_predictor_68_face_landmarks.dat"
N = 68


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def header():
    cols = ["frame"]
    for i in range(N):
        cols += [f"x{i}", f"y{i}"]
    return ",".join(cols)


def row(frame, pts):
    if pts is None:
        return str(frame) + "," * (2 * N)
    return str(frame) + "".join(f",{x:.2f},{y:.2f}" for x, y in pts)


class MediaPipe:
    name = "mediapipe"

    def __init__(self):
        import mediapipe as mp

        self.mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=True,
            max_num_faces=1,
            refine_landmarks=False,
            min_detection_confidence=0.5,
        )
        self.version = version("mediapipe")

    def points(self, bgr, rgb):
        h, w = rgb.shape[:2]
        res = self.mesh.process(rgb)
        if not res.multi_face_landmarks:
            return None
        lm = res.multi_face_landmarks[0].landmark
        out = []
        for ids in MP_TO_IBUG:
            x = sum(lm[k].x for k in ids) / len(ids) * w - 0.5
            y = sum(lm[k].y for k in ids) / len(ids) * h - 0.5
            out.append((x, y))
        return out


class Dlib:
    name = "dlib"

    def __init__(self, model):
        import dlib

        if not os.path.isfile(model):
            sys.exit(
                f"references.py: {model}: no dlib 68-point model; install the Debian package "
                "libdlib-data (apt-get install libdlib-data) or give --dlib-model"
            )
        self.detector = dlib.get_frontal_face_detector()
        self.predictor = dlib.shape_predictor(model)
        self.version = version("dlib-bin")

    def points(self, bgr, rgb):
        rects = self.detector(rgb, 1)
        if len(rects) == 0:
            return None
        r = max(rects, key=lambda r: r.width() * r.height())
        s = self.predictor(rgb, r)
        return [(float(s.part(i).x), float(s.part(i).y)) for i in range(N)]


def run(video, out_dir, refs):
    import cv2

    cap = cv2.VideoCapture(video)
    if not cap.isOpened():
        sys.exit(f"references.py: {video}: OpenCV cannot open this video")
    name = os.path.basename(video)
    files = {r.name: open(os.path.join(out_dir, f"{name}.{r.name}.csv.partial"), "w") for r in refs}
    seconds = {r.name: 0.0 for r in refs}
    found = {r.name: 0 for r in refs}
    frame = 0
    size = None
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        h, w = bgr.shape[:2]
        if size is None:
            size = (w, h)
            for r in refs:
                files[r.name].write(
                    f"# facetrack landmark reference; image {w}x{h}; {r.name} {r.version}; "
                    f"{name} sha256 {sha256(video)}\n" + header() + "\n"
                )
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        for r in refs:
            t = time.perf_counter()
            pts = r.points(bgr, rgb)
            seconds[r.name] += time.perf_counter() - t
            found[r.name] += pts is not None
            files[r.name].write(row(frame, pts) + "\n")
        frame += 1
    for r in refs:
        files[r.name].close()
        part = os.path.join(out_dir, f"{name}.{r.name}.csv.partial")
        os.replace(part, part[: -len(".partial")])
    return {
        "clip": name,
        "sha256": sha256(video),
        "frames": frame,
        "size": list(size) if size else None,
        "faces_found": found,
        "seconds_per_frame": {k: v / max(frame, 1) for k, v in seconds.items()},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("videos", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--dlib-model", default=DLIB_MODEL)
    a = ap.parse_args()
    import cv2

    os.makedirs(a.out, exist_ok=True)
    refs = [MediaPipe(), Dlib(a.dlib_model)]
    clips = []
    for v in a.videos:
        c = run(v, a.out, refs)
        print(
            f"references.py: {c['clip']}: {c['frames']} frames, faces "
            + ", ".join(f"{k} {n}" for k, n in c["faces_found"].items()),
            flush=True,
        )
        clips.append(c)
    prov = {
        "what": "landmark references of the public clips, written by tools/make-references",
        "command": "tools/make-references",
        "layout": "frame,x0,y0,...,x67,y67: iBUG 68 points, 0-based pixel centres, empty = no face",
        "mediapipe": {
            "package": f"mediapipe=={refs[0].version}",
            "solution": "mp.solutions.face_mesh, static_image_mode=True, max_num_faces=1, "
            "refine_landmarks=False, min_detection_confidence=0.5",
            "mapping": "468 -> 68 after github.com/PeizhiYan/Mediapipe_2_Dlib_Landmarks (MIT)",
            "subpixel": "x = X * width - 0.5 (normalised edge-to-edge -> pixel centres)",
        },
        "dlib": {
            "package": f"dlib-bin=={refs[1].version}",
            "detector": "get_frontal_face_detector(), 1 upsampling, largest face",
            "model": a.dlib_model,
            "model_sha256": sha256(a.dlib_model),
            "subpixel": "integer pixel indices (dlib's point), no shift",
        },
        "decoder": f"opencv-python (cv2) {cv2.__version__} VideoCapture, frames from 0",
        "python": sys.version.split()[0],
        "clips": clips,
    }
    with open(os.path.join(a.out, "provenance.json"), "w") as f:
        json.dump(prov, f, indent=2)
        f.write("\n")


if __name__ == "__main__":
    main()
