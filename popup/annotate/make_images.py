"""Draw the instruction pictures in ``static/img/`` from a KITTI tracking sequence.

    python -m popup.annotate.make_images /path/to/kitti_tracking

Uses sequence 0001, frame 0: the car ahead (track 1) for the good and bad
examples, with lines on its projected ground-truth box edges, and the car
behind it (track 2) as the "heavily occluded" example.  KITTI (Geiger, Lenz,
Urtasun; KIT / TTI-C) is CC BY-NC-SA 3.0; the pictures carry that licence.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from ..geometry import Dimensions, entry_edges, project_cuboid
from ..kitti import read_kitti_calib, read_labels, sequence_paths

OUT = Path(__file__).parent / "static" / "img"
COLORS = {0: (48, 59, 255), 1: (89, 199, 52), 2: (255, 132, 10)}  # BGR: length red, width green, height blue


def main(root: str) -> None:
    paths = sequence_paths(root, "0001")
    labels = read_labels(paths.labels)
    calib = read_kitti_calib(paths.calib)
    cam = calib.camera
    image = cv2.imread(str(paths.images / "000000.png"))
    if image is None:
        raise SystemExit(f"cannot read {paths.images / '000000.png'}")
    row = np.flatnonzero((labels.frame == 0) & (labels.track_id == 1))[0]
    loc = labels.location[row] + calib.t_cam2
    dims = Dimensions(*labels.dimensions[row])
    corners = project_cuboid(loc[0], loc[1], loc[2], labels.rotation_y[row], dims, cam.f, cam.cx, cam.cy)
    x0, y0, x1, y1 = labels.bbox[row]
    pad = 30
    region = (int(x0) - pad, int(y0) - pad, int(x1) + pad, int(y1) + pad)
    zoom = 2

    def crop(img: np.ndarray, reg: tuple[int, int, int, int]) -> np.ndarray:
        a, b, c, d = reg
        return cv2.resize(img[b:d, a:c], None, fx=zoom, fy=zoom, interpolation=cv2.INTER_CUBIC)

    def px(p: np.ndarray, reg: tuple[int, int, int, int]) -> tuple[int, int]:
        return round(float(p[0] - reg[0]) * zoom), round(float(p[1] - reg[1]) * zoom)

    def lines(pairs: list[tuple[int, np.ndarray]]) -> np.ndarray:
        img = crop(image, region)
        for entry, seg in pairs:
            a, b = px(seg[0], region), px(seg[1], region)
            cv2.line(img, a, b, COLORS[entry], 4, cv2.LINE_AA)
            for q in (a, b):
                cv2.circle(img, q, 7, (255, 255, 255), -1, cv2.LINE_AA)
                cv2.circle(img, q, 7, COLORS[entry], 2, cv2.LINE_AA)
        return img

    OUT.mkdir(parents=True, exist_ok=True)
    box = crop(image, region)
    cv2.rectangle(box, px(np.array([x0, y0]), region), px(np.array([x1, y1]), region), (10, 214, 255), 3)
    cv2.imwrite(str(OUT / "crop-good.jpg"), box, [cv2.IMWRITE_JPEG_QUALITY, 88])
    length, width, height = (entry_edges(corners, e) for e in range(3))
    # Visible edges of a car seen from behind: bottom-right length edge, back bottom width edge, a back corner.
    good = [(0, length[0]), (0, length[2]), (1, width[1]), (1, width[3]), (2, height[2]), (2, height[3])]
    cv2.imwrite(str(OUT / "lines-good.jpg"), lines(good), [cv2.IMWRITE_JPEG_QUALITY, 88])
    bx0, by0, bx1, by1 = labels.bbox[row]
    diag = [(0, np.array([[bx0, by1], [bx1, by0]])), (1, np.array([[bx0, by0], [bx1, by1]])),
            (2, np.array([[(bx0 + bx1) / 2, by1], [(bx0 + bx1) / 2 + 25, by0]]))]
    cv2.imwrite(str(OUT / "lines-bad-diagonal.jpg"), lines(diag), [cv2.IMWRITE_JPEG_QUALITY, 88])
    swapped = [(1, length[0]), (0, width[1]), (2, height[2])]
    cv2.imwrite(str(OUT / "lines-bad-swapped.jpg"), lines(swapped), [cv2.IMWRITE_JPEG_QUALITY, 88])
    occ = np.flatnonzero((labels.frame == 0) & (labels.track_id == 2))[0]
    ox0, oy0, ox1, oy1 = labels.bbox[occ]
    reg2 = (int(min(ox0, x0)) - pad, int(min(oy0, y0)) - pad, int(max(ox1, x1)) + pad, int(max(oy1, y1)) + pad)
    img = crop(image, reg2)
    cv2.rectangle(img, px(np.array([ox0, oy0]), reg2), px(np.array([ox1, oy1]), reg2), (10, 214, 255), 3)
    cv2.imwrite(str(OUT / "occluded.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    for p in sorted(OUT.glob("*.jpg")):
        print(p)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/kitti_tracking")
