"""Writes a long clip from a short one, played forwards and backwards (0..n-1, n-2..1,
0.., ...) until it has FRAMES frames: a continuous real face for as long as wanted, for
timing whole processes on a longer clip (tools/bench-vs-mediapipe). Run in the venv of
tools/make-references (it has OpenCV). The frames are re-encoded with MPEG-4 (mp4v), so
both programs timed decode the same file.

usage: python pingpong_clip.py SRC DST.mp4 FRAMES
"""

import sys

import cv2


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, dst, want = sys.argv[1], sys.argv[2], int(sys.argv[3])
    cap = cv2.VideoCapture(src)
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    if len(frames) < 2:
        sys.exit(f"pingpong_clip: {src}: fewer than 2 frames decoded")
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(dst, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not out.isOpened():
        sys.exit(f"pingpong_clip: cannot open {dst} for writing")
    for k in range(want):
        out.write(frames[order[k % len(order)]])
    out.release()
    print(f"{dst}: {want} frames {w}x{h} at {fps:g} fps from {src} ({len(frames)} frames)")


if __name__ == "__main__":
    main()
