"""How fast the box follower runs, and how close it stays, on kitti-0001's real frames (31 at 10 fps, 1242x375).

    .venv/bin/python bench/bench_following.py

Prints per KITTI car track: milliseconds per full-rate frame, and IoU against KITTI's 2D boxes (min and mean
over the labelled frames) when followed from one box on the track's first frame.
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from popup.annotate.following import follow, iou, read_gray

ROOT = Path(__file__).parents[1]


def main() -> None:
    frames = read_gray([str(ROOT / "scenes" / "kitti-0001" / "frames" / f"{i:06d}.png") for i in range(31)])
    boxes: dict[int, dict[int, tuple[float, ...]]] = defaultdict(dict)
    for line in (ROOT / "tests" / "data" / "kitti_0001" / "label_02" / "0001.txt").read_text().splitlines():
        r = line.split()
        if r[2] in ("Car", "Van"):
            boxes[int(r[1])][int(r[0])] = tuple(float(v) for v in r[6:10])
    print("track  frames  ms/frame  IoU min  IoU mean")
    for tid, b in sorted(boxes.items()):
        if len(b) < 10:
            continue
        first = min(b)
        t0 = time.perf_counter()
        f = follow(frames, {first: b[first]})  # type: ignore[dict-item]
        ms = (time.perf_counter() - t0) * 1000 / (len(frames) - 1)
        ious = [iou(f.boxes[k], v) if f.boxes[k] else 0.0 for k, v in b.items()]  # type: ignore[arg-type]
        print(f"{tid:5d}  {first:2d}-{max(b):2d}  {ms:8.1f}  {min(ious):7.2f}  {np.mean(ious):8.2f}")


if __name__ == "__main__":
    main()
