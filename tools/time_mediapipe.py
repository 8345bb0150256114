#!/usr/bin/env python3
"""Times MediaPipe face mesh over a video, as a whole process would run it (for
tools/bench-vs-mediapipe): decode every frame with OpenCV, convert it to RGB and run the
legacy `mp.solutions.face_mesh` on it. Prints one JSON line: the clip, the frames, the
faces found, the model-load time and the per-frame loop time.

`--mode video` (default) is MediaPipe's tracking mode (`static_image_mode=False`: the
face detector runs only until a face is tracked), the fair counterpart of
`facetrack track`; `--mode static` detects on every frame, as the references were made
(tools/references.py).
"""

import argparse
import json
import sys
import time

t_start = time.perf_counter()


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("video")
    ap.add_argument("--mode", choices=["video", "static"], default="video")
    args = ap.parse_args()

    import cv2
    import mediapipe as mp

    t_import = time.perf_counter()
    mesh = mp.solutions.face_mesh.FaceMesh(
        static_image_mode=args.mode == "static",
        max_num_faces=1,
        refine_landmarks=False,
        min_detection_confidence=0.5,
    )
    t_model = time.perf_counter()
    cap = cv2.VideoCapture(args.video)
    if not cap.isOpened():
        sys.exit(f"time_mediapipe.py: {args.video}: OpenCV cannot open it")
    frames = faces = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        res = mesh.process(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        frames += 1
        faces += bool(res.multi_face_landmarks)
    t_end = time.perf_counter()
    if frames == 0:
        sys.exit(f"time_mediapipe.py: {args.video}: no frames decoded")
    print(
        json.dumps(
            {
                "video": args.video,
                "mode": args.mode,
                "frames": frames,
                "faces": faces,
                "import_s": t_import - t_start,
                "model_s": t_model - t_import,
                "loop_s": t_end - t_model,
            }
        )
    )


if __name__ == "__main__":
    main()
