"""The paper's two post-hoc outlier filters over crowd annotations.

Step 1 (annotation sets).  For each frame and target, the median of the
workers' crop boxes is taken coordinate by coordinate.  Horizontally and
vertically, independently, a worker's box must overlap the median box by
*more* than 50%, the overlap measured as the 1-D intersection over union of
the two intervals; otherwise the worker's whole set (all three entries) is
dropped.  The step needs at least :data:`MIN_SETS` crops in the frame.

Step 2 (lines).  For each frame, target and entry, every remaining line's
length (relative to the median length, so scale-free) and its angle
(undirected, relative to the median direction, radians) are compared with
their medians; a line further than 1.5 x IQR from the median in either is
dropped.  The IQR is floored at :data:`IQR_FLOOR` so that near-perfect
annotations (IQR ~ 0) are not thinned by sub-pixel differences, and the step
needs at least :data:`MIN_LINES` lines of the entry.

:func:`filter_outliers` is the entry point; its :class:`FilterReport` says what
was dropped and why (``filtering.json``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .annotations import Annotations, Submission
from .geometry import ENTRIES

MIN_SETS = 3
MIN_LINES = 4
IQR_FACTOR = 1.5
OVERLAP_MIN = 0.5
IQR_FLOOR = {"length": 0.08, "angle": np.radians(5.0)}
"""Smallest IQR used: 8% of the median length, 5 degrees of angle (a 1-px wobble on a 20-px line)."""


class DroppedSet(NamedTuple):
    frame: int
    target: str
    worker: str
    overlap_x: float
    overlap_y: float


class DroppedLine(NamedTuple):
    frame: int
    target: str
    worker: str
    entry: str
    line: int  # index into the submission's lines
    reason: str  # "length" or "angle"
    value: float  # relative length deviation, or angle deviation [deg]
    limit: float


class FilterReport(NamedTuple):
    """What :func:`filter_outliers` dropped, with counts."""

    sets_total: int
    lines_total: int
    entries_total: int
    entries_skipped: int
    lines_in_dropped_sets: int
    dropped_sets: tuple[DroppedSet, ...]
    dropped_lines: tuple[DroppedLine, ...]

    def to_json(self) -> dict[str, Any]:
        def pct(a: int, b: int) -> float:
            return round(100.0 * a / b, 2) if b else 0.0

        return {
            "format": "popup.filtering/1",
            "rules": {
                "step1": f"drop a worker's set when its crop box overlaps the median box by <= {OVERLAP_MIN:.0%} "
                f"(1-D IoU, horizontally or vertically); needs >= {MIN_SETS} crops",
                "step2": f"drop a line whose relative length or angle is > {IQR_FACTOR} x IQR from the median; "
                f"IQR floors {IQR_FLOOR['length']:.0%} and {np.degrees(IQR_FLOOR['angle']):.0f} deg; "
                f"needs >= {MIN_LINES} lines per entry",
            },
            "counts": {
                "sets": self.sets_total,
                "sets_dropped": len(self.dropped_sets),
                "sets_dropped_pct": pct(len(self.dropped_sets), self.sets_total),
                "entries": self.entries_total,
                "entries_self_filtered": self.entries_skipped,
                "entries_self_filtered_pct": pct(self.entries_skipped, self.entries_total),
                "lines": self.lines_total,
                "lines_in_dropped_sets": self.lines_in_dropped_sets,
                "lines_dropped_step2": len(self.dropped_lines),
                "lines_dropped_step2_pct": pct(len(self.dropped_lines), self.lines_total),
            },
            "dropped_sets": [
                {"frame": d.frame, "target": d.target, "worker": d.worker, "reason": "crop box far from the median",
                 "overlap_x": round(d.overlap_x, 3), "overlap_y": round(d.overlap_y, 3)}
                for d in self.dropped_sets
            ],
            "dropped_lines": [
                {"frame": d.frame, "target": d.target, "worker": d.worker, "entry": d.entry, "line": d.line,
                 "reason": f"{d.reason} outside {IQR_FACTOR} x IQR of the median",
                 "deviation": round(d.value, 4), "limit": round(d.limit, 4)}
                for d in self.dropped_lines
            ],
        }


def _iou_1d(a0: np.ndarray, a1: np.ndarray, b0: float, b1: float) -> np.ndarray:
    inter = np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0.0, None)
    union = np.maximum(a1, b1) - np.minimum(a0, b0)
    # Zero union: both intervals are the same point (a crop squeezed to the image's edge), which overlap fully.
    return np.divide(inter, union, out=np.ones_like(inter, dtype=float), where=union > 0)


def _iqr_outliers(values: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Boolean mask of values further than 1.5 IQR from the median, deviations, limit."""
    med = np.median(values)
    q1, q3 = np.percentile(values, [25, 75])
    limit = IQR_FACTOR * max(q3 - q1, floor)
    dev = values - med
    return np.abs(dev) > limit, dev, limit


def filter_outliers(ann: Annotations) -> tuple[Annotations, FilterReport]:
    """Apply both filtering steps; returns the cleaned annotations and the report."""
    groups: dict[tuple[int, str], list[int]] = {}
    for i, s in enumerate(ann.submissions):
        groups.setdefault((s.frame, s.target), []).append(i)

    dropped_sets: list[DroppedSet] = []
    dropped_lines: list[DroppedLine] = []
    keep_set = np.ones(len(ann.submissions), dtype=bool)
    keep_line = [np.ones(len(s.lines), dtype=bool) for s in ann.submissions]

    for (frame, target), idx in groups.items():
        with_crop = [i for i in idx if ann.submissions[i].crop is not None]
        if len(with_crop) >= MIN_SETS:
            boxes = np.array([ann.submissions[i].crop for i in with_crop])
            med = np.median(boxes, axis=0)
            ox = _iou_1d(boxes[:, 0], boxes[:, 2], med[0], med[2])
            oy = _iou_1d(boxes[:, 1], boxes[:, 3], med[1], med[3])
            for j, i in enumerate(with_crop):
                if ox[j] <= OVERLAP_MIN or oy[j] <= OVERLAP_MIN:
                    keep_set[i] = False
                    dropped_sets.append(DroppedSet(frame, target, ann.submissions[i].worker, float(ox[j]),
                                                   float(oy[j])))

        for e, name in enumerate(ENTRIES):
            refs = [(i, k) for i in idx if keep_set[i]
                    for k, ln in enumerate(ann.submissions[i].lines) if ln.entry == e]
            if len(refs) < MIN_LINES:
                continue
            pts = np.array([ann.submissions[i].lines[k].points for i, k in refs])
            d = pts[:, 1] - pts[:, 0]
            length = np.hypot(d[:, 0], d[:, 1])
            rel_length = length / np.median(length) - 1.0
            # Undirected angles: compare on the doubled-angle circle around the axial mean.
            ang = np.arctan2(d[:, 1], d[:, 0])
            mean2 = np.angle(np.mean(np.exp(2j * ang)))
            rel_angle = 0.5 * np.angle(np.exp(1j * (2 * ang - mean2)))
            out_len, dev_len, lim_len = _iqr_outliers(rel_length, IQR_FLOOR["length"])
            out_ang, dev_ang, lim_ang = _iqr_outliers(rel_angle, IQR_FLOOR["angle"])
            for j, (i, k) in enumerate(refs):
                if out_len[j] or out_ang[j]:
                    keep_line[i][k] = False
                    worker = ann.submissions[i].worker
                    if out_len[j]:
                        dropped_lines.append(DroppedLine(frame, target, worker, name, k, "length",
                                                         float(dev_len[j]), float(lim_len)))
                    else:
                        dropped_lines.append(DroppedLine(frame, target, worker, name, k, "angle",
                                                         float(np.degrees(dev_ang[j])), float(np.degrees(lim_ang))))

    clean: list[Submission] = []
    for i, s in enumerate(ann.submissions):
        if keep_set[i]:
            clean.append(s._replace(lines=tuple(ln for ln, k in zip(s.lines, keep_line[i]) if k)))
    report = FilterReport(
        sets_total=len(ann.submissions),
        lines_total=sum(len(s.lines) for s in ann.submissions),
        entries_total=sum(len({ln.entry for ln in s.lines} | {sk.entry for sk in s.skips}) for s in ann.submissions),
        entries_skipped=sum(len({sk.entry for sk in s.skips}) for s in ann.submissions),
        lines_in_dropped_sets=sum(len(s.lines) for s, k in zip(ann.submissions, keep_set) if not k),
        dropped_sets=tuple(dropped_sets),
        dropped_lines=tuple(dropped_lines),
    )
    return ann._replace(submissions=tuple(clean)), report
