"""How Popup draws: colours (BGR, OpenCV), fonts and the drawing primitives every picture shares."""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from ..geometry import EDGES, FRONT_FACE

# Colours are BGR (OpenCV).
TRACK_COLOURS = ((0, 230, 255), (255, 0, 255), (60, 60, 255), (255, 255, 0), (180, 105, 255), (0, 255, 150))
"""Track colours in target order: yellow, magenta, red, cyan, pink, spring green."""
TRUTH_COLOUR = (255, 255, 255)
ENTRY_COLOURS = ((255, 140, 0), (0, 200, 0), (0, 128, 255))
"""Annotation line colours by entry: length azure, width green, height orange."""
DROPPED_COLOUR = (150, 150, 150)
CANVAS_GREY = 64
"""Background grey level of a frame whose image is not at hand."""
FONT = cv2.FONT_HERSHEY_SIMPLEX
SHIFT = 4
"""Sub-pixel bits for OpenCV drawing (coordinates scaled by 2**SHIFT)."""
LABEL_SCALE = 0.45
LENS_SAMPLES = 16
"""Points per box edge drawn through a lens."""
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
"""Fast lossless PNGs: zlib level 1 with run-length matching (smaller and twice as fast as the default)."""


def fixed_point(p: NDArray) -> tuple[int, int]:
    """A point [px] in OpenCV's fixed-point drawing coordinates (:data:`SHIFT` fractional bits)."""
    return int(round(p[0] * (1 << SHIFT))), int(round(p[1] * (1 << SHIFT)))


def draw_box(img: NDArray, corners: NDArray, colour: tuple[int, int, int], thickness: int = 2,
             front: bool = True, lens: Callable[[NDArray], NDArray] | None = None) -> None:
    """A wireframe of projected corners ``(8, 2)``; the front face gets its two diagonals.

    ``lens`` maps ideal pinhole pixels ``(m, 2)`` to the source image's: each edge is then drawn as the
    curve it is through the lens (:data:`LENS_SAMPLES` points), not as a straight line.
    """
    segments = [(a, b, thickness) for a, b in EDGES.reshape(-1, 2)]
    if front:
        f = FRONT_FACE
        segments += [(a, b, max(thickness - 1, 1)) for a, b in ((f[0], f[2]), (f[1], f[3]))]
    for a, b, width in segments:
        if lens is None:
            cv2.line(img, fixed_point(corners[a]), fixed_point(corners[b]), colour, width, cv2.LINE_AA, SHIFT)
            continue
        s = np.linspace(0.0, 1.0, LENS_SAMPLES)[:, None]
        curve = lens(corners[a] + s * (corners[b] - corners[a]))
        cv2.polylines(img, [np.round(curve * (1 << SHIFT)).astype(np.int32)], False, colour, width, cv2.LINE_AA,
                      SHIFT)


def draw_dashed(img: NDArray, p: NDArray, q: NDArray, colour: tuple[int, int, int], dash: float = 6.0,
                gap: float = 4.0, thickness: int = 1) -> None:
    """A dashed segment from ``p`` to ``q`` [px]."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    length = float(np.hypot(*(q - p)))
    starts = np.arange(0.0, max(length, 1e-9), dash + gap)
    for s in starts:
        e = min(s + dash, length)
        cv2.line(img, fixed_point(p + (q - p) * s / max(length, 1e-9)),
                 fixed_point(p + (q - p) * e / max(length, 1e-9)),
                 colour, thickness, cv2.LINE_AA, SHIFT)


def draw_text(img: NDArray, text: str, org: tuple[int, int], colour: tuple[int, int, int],
              scale: float = LABEL_SCALE) -> None:
    """Text with a dark outline, readable on any background.

    The outline is the same text shifted by one pixel each way (OpenCV 5's
    font changes its advance with the stroke thickness, so a thick copy does
    not line up).
    """
    x, y = org
    for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1), (0, -1), (0, 1), (-1, 0), (1, 0)):
        cv2.putText(img, text, (x + dx, y + dy), FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, scale, colour, 1, cv2.LINE_AA)
