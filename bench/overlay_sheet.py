"""A contact sheet of an overlay video (`skyline-gimbal evaluate LOG --video V.webm`):
N evenly spaced frames, three to a row, as one JPEG for the docs (the video itself is
megabytes, the sheet a hundred kilobytes).

    python bench/overlay_sheet.py VIDEO.webm SHEET.jpg [--n 6]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    import cv2

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("video")
    ap.add_argument("out")
    ap.add_argument("--n", type=int, default=6)
    a = ap.parse_args(argv)
    cap = cv2.VideoCapture(a.video)
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if n <= 0:
        print(f"{a.video}: no frames (not a video OpenCV reads)", file=sys.stderr)
        return 1
    want = set(np.linspace(0, n - 1, a.n + 1)[1:].round().astype(int).tolist())
    frames = []
    for i in range(n):
        ok, f = cap.read()
        if not ok:
            break
        if i in want:
            frames.append(f)
    if len(frames) < a.n:
        print(f"{a.video}: read {len(frames)} of the {a.n} frames", file=sys.stderr)
        return 1
    while len(frames) % 3:
        frames.append(np.zeros_like(frames[0]))
    rows = [np.hstack(frames[k : k + 3]) for k in range(0, len(frames), 3)]
    cv2.imwrite(a.out, np.vstack(rows), [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"{a.out}: {a.n} of {n} frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
