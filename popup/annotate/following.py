"""Following a requester's box through a video: median-flow tracking with a template check.

The requester draws a box around a target on one frame (an *anchor*);
:func:`follow` carries it to every other frame.  Each step from one full-rate
frame to the next is a median-flow update (Kalal et al., "Forward-backward
error", ICPR 2010): a grid of points in the box is tracked with pyramidal
Lucas-Kanade, forward and back; the points whose round trip returns within
:data:`FB_MAX_PX` of where they started vote, and the box moves by their
median shift and scales by the median ratio of their pairwise distances.
When too few points survive (a blur, an occluder) the box is found again by
normalised cross-correlation of the anchor's template, rescaled to the
current box size, in a window around the predicted place; after every
flow step the same template, matched at five scales near the flow's box,
pulls the box halfway back to what the requester drew (slow drift, mostly
of scale, is what chained flow gets wrong).

With several anchors the box between two of them is followed forward from
the earlier one and backward from the later one and blended, weighted by
the distance in frames to each anchor, so a requester's correction pulls the
neighbouring frames along.  A box with less than :data:`MIN_VISIBLE` of its
area inside the image has left the picture: following stops there, and the
frames beyond are ``None``.

OpenCV 5.1's headless wheel has no CSRT or KCF tracker (they live in
opencv-contrib), and its MIL tracker neither scales its box nor reports loss;
that is why the update is written here from LK flow and template matching.
Boxes are ``(x0, y0, x1, y1)`` in source-image pixels.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Box = tuple[float, float, float, float]
GrayImage = NDArray[np.uint8]

GRID = 12
"""Points per side of the tracked grid."""
FB_MAX_PX = 1.5
"""Largest forward-backward error [px] of a point that may vote."""
MIN_POINTS = 8
"""Fewer voting points than this: re-find the box by template matching."""
MIN_NCC = 0.45
"""Template matches scoring below this normalised correlation are not trusted (the box holds still)."""
MIN_VISIBLE = 0.25
"""Share of a box's area that must lie inside the image for the target to count as in the picture."""
MIN_SIDE_PX = 4.0
MAX_COAST = 5
"""Frames in a row a box may move on its last velocity alone before the target counts as lost."""
REFINE_SCALES = (0.94, 0.97, 1.0, 1.03, 1.06)
"""Box sizes (relative to the flow's) at which the anchor's template is matched after each flow step."""
REFINE_NCC = 0.5
REFINE_W = 0.5
"""Weight of a template match (score >= REFINE_NCC) against the flow's box: it stops slow drift."""


class Followed(NamedTuple):
    """A followed box per frame (``None`` where the target is out of the picture) and how it was found."""

    boxes: tuple[Box | None, ...]
    method: tuple[str, ...]
    """Per frame: ``anchor``, ``flow``, ``template``, ``coast`` (moved on its last velocity: nothing in the
    image could be trusted), ``out`` (left the picture) or ``lost`` (coasted too long)."""


def clip_box(box: Box, width: int, height: int) -> Box | None:
    """``box`` cut to the image, or None when too little of it is inside (:data:`MIN_VISIBLE`)."""
    x0, y0, x1, y1 = box
    area = max(x1 - x0, 0.0) * max(y1 - y0, 0.0)
    c = (max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height)))
    inside = max(c[2] - c[0], 0.0) * max(c[3] - c[1], 0.0)
    if area <= 0 or inside < MIN_VISIBLE * area or min(c[2] - c[0], c[3] - c[1]) < MIN_SIDE_PX:
        return None
    return c


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two boxes."""
    iw = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0)
    ih = max(min(a[3], b[3]) - max(a[1], b[1]), 0.0)
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _flow_step(prev: GrayImage, nxt: GrayImage, box: Box) -> Box | None:
    """Median-flow update of ``box`` from ``prev`` to ``nxt`` (None when too few points agree)."""
    import cv2

    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    gx, gy = np.meshgrid(np.linspace(x0 + 0.1 * w, x1 - 0.1 * w, GRID), np.linspace(y0 + 0.1 * h, y1 - 0.1 * h, GRID))
    p0 = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)[:, None, :]
    win = int(np.clip(min(w, h) / 3, 9, 31)) | 1
    lk = {"winSize": (win, win), "maxLevel": 3,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, nxt, p0, None, **lk)  # type: ignore[call-overload]
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(nxt, prev, p1, None, **lk)  # type: ignore[call-overload]
    fb = np.linalg.norm((pb - p0)[:, 0], axis=1)
    good = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (fb < FB_MAX_PX)
    if good.sum() >= MIN_POINTS:
        good &= fb <= np.median(fb[good])  # Kalal's rule: the better half votes
    if good.sum() < MIN_POINTS:
        return None
    a, b = p0[good, 0].astype(np.float64), p1[good, 0].astype(np.float64)
    shift = np.median(b - a, axis=0)
    i, j = np.triu_indices(len(a), k=1)
    d0 = np.linalg.norm(a[i] - a[j], axis=1)
    d1 = np.linalg.norm(b[i] - b[j], axis=1)
    keep = d0 > 1.0
    scale = float(np.clip(np.median(d1[keep] / d0[keep]), 0.8, 1.25)) if keep.any() else 1.0
    cx, cy = (x0 + x1) / 2 + shift[0], (y0 + y1) / 2 + shift[1]
    return (cx - w * scale / 2, cy - h * scale / 2, cx + w * scale / 2, cy + h * scale / 2)


def _template_step(template: GrayImage, image: GrayImage, box: Box) -> tuple[Box, float]:
    """Best normalised-correlation match of ``template`` at ``box``'s size near ``box``, and its score."""
    import cv2

    x0, y0, x1, y1 = box
    w, h = max(round(x1 - x0), 2), max(round(y1 - y0), 2)
    tpl = cv2.resize(template, (w, h), interpolation=cv2.INTER_AREA)
    H, W = image.shape
    mx, my = max(w, 16), max(h, 16)
    sx0, sy0 = max(int(x0) - mx, 0), max(int(y0) - my, 0)
    sx1, sy1 = min(int(x1) + mx, W), min(int(y1) + my, H)
    window = image[sy0:sy1, sx0:sx1]
    if window.shape[0] < h or window.shape[1] < w:
        return box, 0.0
    res = cv2.matchTemplate(window, tpl, cv2.TM_CCOEFF_NORMED)
    _, score, _, (bx, by) = cv2.minMaxLoc(res)
    return (float(sx0 + bx), float(sy0 + by), float(sx0 + bx + w), float(sy0 + by + h)), float(score)


def _refine(template: GrayImage, image: GrayImage, box: Box) -> tuple[Box, float]:
    """The anchor's template matched at five scales around ``box`` in a window of a quarter box around it."""
    import cv2

    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    H, W = image.shape
    best: tuple[Box, float] = (box, -1.0)
    for s in REFINE_SCALES:
        tw, th = max(round(w * s), 4), max(round(h * s), 4)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        mx, my = 0.25 * w + 2, 0.25 * h + 2
        sx0, sy0 = int(max(cx - tw / 2 - mx, 0)), int(max(cy - th / 2 - my, 0))
        sx1, sy1 = int(min(cx + tw / 2 + mx, W)), int(min(cy + th / 2 + my, H))
        window = image[sy0:sy1, sx0:sx1]
        if window.shape[0] <= th or window.shape[1] <= tw:
            continue
        shrink = s * w < template.shape[1]
        tpl = cv2.resize(template, (tw, th), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        res = cv2.matchTemplate(window, tpl, cv2.TM_CCOEFF_NORMED)
        _, score, _, (bx, by) = cv2.minMaxLoc(res)
        if score > best[1]:
            best = ((float(sx0 + bx), float(sy0 + by), float(sx0 + bx + tw), float(sy0 + by + th)), float(score))
    return best


def _one_way(frames: Sequence[GrayImage], start: int, box: Box, stop: int) -> list[tuple[Box | None, str]]:
    """Follow ``box`` from frame ``start`` towards ``stop`` (either direction), exclusive of ``start``.

    Where neither flow nor the template can be trusted the box coasts on its
    last velocity; after :data:`MAX_COAST` such frames in a row the target is
    lost and the remaining frames are None.
    """
    H, W = frames[start].shape
    x0, y0, x1, y1 = (round(v) for v in box)
    template = frames[start][max(y0, 0):y1, max(x0, 0):x1].copy()
    out: list[tuple[Box | None, str]] = []
    step = 1 if stop > start else -1
    cur: Box = box
    velocity = np.zeros(4)
    coasting = 0
    for k in range(start + step, stop + step, step):
        nxt = _flow_step(frames[k - step], frames[k], cur)
        how = "flow"
        if nxt is None:
            found, score = _template_step(template, frames[k], cur)
            if score >= MIN_NCC:
                nxt, how = found, "template"
            else:
                nxt, how = tuple(np.add(cur, velocity)), "coast"
        else:
            found, score = _refine(template, frames[k], nxt)
            if score >= REFINE_NCC:
                nxt = tuple(REFINE_W * u + (1 - REFINE_W) * v for u, v in zip(found, nxt))  # type: ignore[assignment]
        coasting = coasting + 1 if how == "coast" else 0
        if clip_box(nxt, W, H) is None or coasting > MAX_COAST:
            out += [(None, "out" if coasting <= MAX_COAST else "lost")] * (abs(stop - k) + 1)
            break
        if how != "coast":
            velocity = np.subtract(nxt, cur)
        cur = nxt
        out.append((cur, how))
    return out


def follow(frames: Sequence[GrayImage], anchors: dict[int, Box]) -> Followed:
    """Boxes on every frame of ``frames`` (greyscale, consecutive, full rate) from ``anchors`` {frame: box}.

    Frames before the first anchor are followed backward from it, frames after
    the last forward from it, and frames between two anchors are a blend of
    both directions (weights by distance in frames).  Every box is cut to the
    image.
    """
    if not anchors:
        raise ValueError("follow needs at least one anchor box")
    n = len(frames)
    H, W = frames[0].shape
    keys = sorted(anchors)
    if keys[0] < 0 or keys[-1] >= n:
        raise ValueError(f"anchor frame outside 0..{n - 1}")
    boxes: list[Box | None] = [None] * n
    method = ["out"] * n
    for k in keys:
        boxes[k], method[k] = clip_box(anchors[k], W, H) or anchors[k], "anchor"
    for (bx, how), k in zip(_one_way(frames, keys[0], anchors[keys[0]], 0), range(keys[0] - 1, -1, -1)):
        boxes[k], method[k] = bx, how
    for (bx, how), k in zip(_one_way(frames, keys[-1], anchors[keys[-1]], n - 1), range(keys[-1] + 1, n)):
        boxes[k], method[k] = bx, how
    for a, b in itertools.pairwise(keys):
        if b - a < 2:
            continue
        fwd = _one_way(frames, a, anchors[a], b - 1)
        bwd = _one_way(frames, b, anchors[b], a + 1)[::-1]
        for i, k in enumerate(range(a + 1, b)):
            (fb, fh), (bb, bh) = fwd[i], bwd[i]
            t = (k - a) / (b - a)
            if fb is not None and bb is not None:
                box = tuple((1 - t) * u + t * v for u, v in zip(fb, bb))
                boxes[k], method[k] = clip_box(box, W, H), fh if t < 0.5 else bh  # type: ignore[arg-type]
            else:
                boxes[k], method[k] = (fb, fh) if fb is not None else (bb, bh)
    for k in range(n):
        if boxes[k] is not None:
            boxes[k] = clip_box(boxes[k], W, H)  # type: ignore[arg-type]
            if boxes[k] is None:
                method[k] = "out"
    return Followed(tuple(boxes), tuple(method))


def read_gray(paths: Sequence[str]) -> list[GrayImage]:
    """Greyscale images from files (a missing or unreadable one is a ValueError naming it)."""
    import cv2

    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"cannot read image {p}")
        out.append(np.asarray(img, np.uint8))
    return out
