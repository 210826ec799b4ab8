"""The study's statistics: the realised crowd figures against the paper's, and pooling of per-frame errors."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.stats import ranksums

from ..annotations import (
    Submission,
)
from ..filtering import filter_outliers
from ..geometry import (
    EDGES,
    project_cuboid,
)
from ..tracks import Tracks
from .crowd import CrowdSimulation

PAPER_STATISTICS = {"sets_dropped_pct": 7.0, "entries_self_filtered_pct": 7.0, "lines_dropped_pct": 13.0,
                    "height_error_after_px": 9.8, "height_error_reduction_pct": 20.0}
"""The crowd figures the paper reports (Results of filtering; Figure 7)."""


class CrowdStatistics(NamedTuple):
    """Realised crowd figures, defined as the paper counts them.

    Sets dropped by step 1 out of all sets; self-filtered entries out of the
    entries of the sets that survived step 1; lines dropped by step 2 out of
    the lines that reached it; height-line errors [px] of every height line
    drawn (including those drawn after "I cannot draw") and of the lines left
    after both filters and self-filtering.
    """

    sets: int
    sets_dropped: int
    entries: int
    entries_self_filtered: int
    lines: int
    lines_dropped: int
    height_error_before: NDArray[np.float64]
    height_error_after: NDArray[np.float64]

    def figures(self) -> dict[str, float]:
        before, after = float(np.mean(self.height_error_before)), float(np.mean(self.height_error_after))
        return {"sets_dropped_pct": 100.0 * self.sets_dropped / self.sets,
                "entries_self_filtered_pct": 100.0 * self.entries_self_filtered / self.entries,
                "lines_dropped_pct": 100.0 * self.lines_dropped / self.lines,
                "height_error_after_px": after, "height_error_reduction_pct": 100.0 * (1.0 - after / before)}


def height_line_errors(submissions: tuple[Submission, ...] | list[Submission], truth: Tracks) -> NDArray[np.float64]:
    """Error [px] of every height line: the mean distance of its two endpoints to the nearest of
    the target's four projected true height edges (either orientation), as the paper measured
    height lines against the projected true height."""
    cam = truth.camera
    by_target = truth.by_target()
    out = []
    for s in submissions:
        track = by_target[s.target]
        i = int(np.flatnonzero(track.frames == s.frame)[0])
        x, y, z, yaw = track.states[i, :4]
        edges = project_cuboid(x, y, z, yaw, track.dimensions, cam.f, cam.cx, cam.cy)[EDGES[2]]
        for ln in s.lines:
            if ln.entry == 2:
                d = np.linalg.norm(edges - ln.points, axis=-1).mean(-1)
                d_rev = np.linalg.norm(edges - ln.points[::-1], axis=-1).mean(-1)
                out.append(min(d.min(), d_rev.min()))
    return np.array(out)


def crowd_statistics(simulations: list[tuple[CrowdSimulation, Tracks]]) -> CrowdStatistics:
    """Run the outlier filter on each simulated clip and pool the paper's crowd figures."""
    totals = np.zeros(6, dtype=np.int64)
    before, after = [], []
    for sim, truth in simulations:
        clean, report = filter_outliers(sim.annotations)
        kept = {(d.frame, d.target, d.worker) for d in report.dropped_sets}
        survivors = [s for s in sim.annotations.submissions if (s.frame, s.target, s.worker) not in kept]
        totals += [report.sets_total, len(report.dropped_sets), 3 * len(survivors),
                   sum(len({sk.entry for sk in s.skips}) for s in survivors),
                   report.lines_total - report.lines_in_dropped_sets, len(report.dropped_lines)]
        before.append(height_line_errors(sim.annotations.submissions + sim.withheld, truth))
        after.append(height_line_errors(clean.submissions, truth))
    sets, dropped, entries, skipped, lines, lines_dropped = (int(v) for v in totals)
    return CrowdStatistics(sets, dropped, entries, skipped, lines, lines_dropped, np.concatenate(before),
                           np.concatenate(after))


def statistics_table(stats: CrowdStatistics) -> str:
    """Markdown table of the realised crowd figures beside the paper's."""
    names = {"sets_dropped_pct": "sets dropped by step 1 [%]",
             "entries_self_filtered_pct": "entries self-filtered [%]",
             "lines_dropped_pct": "lines dropped by step 2 [%]",
             "height_error_after_px": "mean height-line error after filtering [px]",
             "height_error_reduction_pct": "height-line error reduction by filtering [%]"}
    rows = [f"| {names[k]} | {v:.1f} | {PAPER_STATISTICS[k]:.1f} |" for k, v in stats.figures().items()]
    return "\n".join(["| figure | simulated | paper |", "|---|---:|---:|", *rows])


class Run(NamedTuple):
    """One condition on one clip: per-frame errors (NaN where no estimate)."""

    sequence: str
    condition: str
    self_filter: float | None
    frames: NDArray[np.int64]
    distance: NDArray[np.float64]  # true distance to the camera [m]
    position: NDArray[np.float64]  # [m]
    orientation: NDArray[np.float64]  # modulo pi [rad]
    angular_diff: NDArray[np.float64]  # the paper's formula [rad]
    f_error: float  # [px]
    seconds: float
    heading: NDArray[np.float64] | None = None  # full-circle heading error [rad], in [0, pi]: front and back apart
    std_ratio: NDArray[np.float64] | None = None  # (K, 3) |error| / reported std of x, z, yaw (mod pi); NaN: no std
    f_std_ratio: float = float("nan")  # |f error| / f's reported std (NaN: no std, or f given)

    @property
    def coverage(self) -> float:
        return float(np.mean(np.isfinite(self.position)))


def iqr_keep(values: NDArray) -> NDArray[np.bool_]:
    """The paper's outlier drop: keep finite values within 1.5 x IQR of the quartiles."""
    finite = np.isfinite(values)
    if finite.sum() < 4:
        return finite
    q1, q3 = np.percentile(values[finite], [25, 75])
    lo, hi = q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1)
    return finite & (values >= lo) & (values <= hi)


def pooled(runs: list[Run], condition: str, sequences: tuple[str, ...], self_filter: float | None,
           field: str) -> NDArray[np.float64]:
    """All per-frame values of ``field`` for a condition over the given clips (NaN kept)."""
    parts = [getattr(r, field) for r in runs
             if r.condition == condition and r.sequence in sequences and r.self_filter == self_filter
             and getattr(r, field) is not None]
    return np.concatenate(parts) if parts else np.array([])


DISTANCE_BINS_M = (0.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, float("inf"))
"""Edges [m] of the true-distance bins over which :func:`distance_matched_median` matches two sets of states."""


def distance_matched_median(distance: NDArray, ref_values: NDArray, ref_distance: NDArray,
                            edges: tuple[float, ...] = DISTANCE_BINS_M) -> float:
    """The median of ``ref_values`` had the reference's states been at the distances [m] of ``distance``: its
    states reweighted so that their share in each bin of ``edges`` is that of ``distance`` (a weighted
    median).  A camera that sees the vehicles farther away is then compared with its reference at the same
    distances, not with the reference's nearer ones.  NaN when a bin holding some of ``distance`` has no
    reference state (non-finite values and distances are left out)."""
    d = np.asarray(distance, float)
    d = d[np.isfinite(d)]
    ok = np.isfinite(ref_values) & np.isfinite(ref_distance)
    v, rd = np.asarray(ref_values, float)[ok], np.asarray(ref_distance, float)[ok]
    if not len(d) or not len(v):
        return float("nan")
    bins = len(edges) - 1
    want = np.bincount(np.clip(np.digitize(d, edges) - 1, 0, bins - 1), minlength=bins) / len(d)
    ref_bin = np.clip(np.digitize(rd, edges) - 1, 0, bins - 1)
    have = np.bincount(ref_bin, minlength=bins) / len(rd)
    if np.any((want > 0) & (have == 0)):
        return float("nan")
    w = want[ref_bin] / have[ref_bin]  # every reference state's bin holds it, so have > 0 there
    order = np.argsort(v)
    cum = np.cumsum(w[order])
    return float(v[order][np.searchsorted(cum, 0.5 * cum[-1])])


CALIBRATED = ("x", "z", "yaw", "f")
SIGMAS = (1, 2, 3)
GAUSSIAN_COVERAGE = (0.6827, 0.9545, 0.9973)
"""The share of a Gaussian within 1, 2 and 3 standard deviations of its mean."""


def coverage(runs: list[Run], condition: str | tuple[str, ...], sequences: tuple[str, ...],
             self_filter: float | None) -> dict[str, dict[str, float]]:
    """How often the truth lies within 1, 2 and 3 reported std of the estimate: per quantity of
    :data:`CALIBRATED` (x, z, yaw mod pi: every estimated state; f: one value per clip), the count and
    the shares ``within_1`` .. ``within_3`` (a calibrated Gaussian: :data:`GAUSSIAN_COVERAGE`).  Empty
    when the condition reports no std.  Several conditions (a condition on several viewpoints) are pooled."""
    names = (condition,) if isinstance(condition, str) else condition
    chosen = [r for r in runs if r.condition in names and r.sequence in sequences and r.self_filter == self_filter]
    ratios = {k: np.concatenate([r.std_ratio[:, j] for r in chosen if r.std_ratio is not None] or [np.array([])])
              for j, k in enumerate(CALIBRATED[:3])}
    ratios["f"] = np.array([r.f_std_ratio for r in chosen])
    out = {}
    for k, v in ratios.items():
        v = v[~np.isnan(v)]  # no std; an infinite ratio (std 0, the truth missed) counts as outside
        if len(v):
            out[k] = {"n": int(len(v)), **{f"within_{s}": float(np.mean(v <= s)) for s in SIGMAS}}
    return out


def summarise(values: NDArray, drop: bool) -> dict[str, float]:
    v = values[iqr_keep(values)] if drop else values[np.isfinite(values)]
    if len(v) == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan")}
    return {"n": int(len(v)), "mean": float(np.mean(v)), "median": float(np.median(v))}


def compare(a: NDArray, b: NDArray, drop: bool) -> dict[str, float]:
    """Wilcoxon rank-sum p of ``a`` vs ``b`` and ``a``'s relative reduction of mean and median [%]."""
    a = a[iqr_keep(a)] if drop else a[np.isfinite(a)]
    b = b[iqr_keep(b)] if drop else b[np.isfinite(b)]
    if len(a) < 2 or len(b) < 2:
        return {"p": float("nan"), "mean_reduction_pct": float("nan"), "median_reduction_pct": float("nan")}
    return {"p": float(ranksums(a, b).pvalue),
            "mean_reduction_pct": float(100 * (1 - np.mean(a) / np.mean(b))),
            "median_reduction_pct": float(100 * (1 - np.median(a) / np.median(b)))}
