"""Figures of the KITTI study (PNG, matplotlib's Agg backend), in the style of the paper:
box plots with the median as a circle and the mean as a triangle, whiskers to
the most extreme points that are not 1.5 x IQR outliers."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .stats import CrowdStatistics  # noqa: E402


def _boxes(ax, data: list[np.ndarray], labels: list[str], ylabel: str) -> None:
    data = [d[np.isfinite(d)] for d in data]
    ax.boxplot(data, showfliers=False, medianprops={"visible": False}, whis=1.5)
    pos = np.arange(1, len(data) + 1)
    ax.plot(pos, [np.median(d) if len(d) else np.nan for d in data], "o", color="tab:blue", label="median")
    ax.plot(pos, [np.mean(d) if len(d) else np.nan for d in data], "^", color="tab:orange", label="mean")
    ax.set_xticks(pos, labels, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def draw_figures(out: Path, runs: list, conditions: tuple[str, ...], stats: CrowdStatistics,
                 missing_conditions: tuple[str, ...], levels: list) -> dict[str, str]:
    """Write the study's figures into ``out``; returns {caption: file name}."""
    from .stats import iqr_keep, pooled

    seqs = tuple(sorted({r.sequence for r in runs}))
    figures = {}

    def kept(c: str, field: str) -> np.ndarray:
        v = pooled(runs, c, seqs, None, field)
        return v[iqr_keep(v)]

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    _boxes(axes[0], [kept(c, "position") for c in conditions], list(conditions), "position error [m]")
    _boxes(axes[1], [np.degrees(kept(c, "orientation")) for c in conditions], list(conditions),
           "orientation error (mod pi) [deg]")
    axes[0].legend(fontsize=8)
    fig.suptitle("All clips, 1.5 x IQR outliers dropped (cf. the paper's Figure 10)")
    fig.tight_layout()
    fig.savefig(out / "errors_by_condition.png", dpi=110)
    plt.close(fig)
    figures["Position and orientation error per condition (Figure 10 style)"] = "errors_by_condition.png"

    fig, ax = plt.subplots(figsize=(4.5, 4))
    _boxes(ax, [stats.height_error_before, stats.height_error_after], ["no filtering", "outlier + self-filtering"],
           "height-line error [px]")
    ax.set_title("Simulated crowd (cf. the paper's Figure 7)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "height_line_error.png", dpi=110)
    plt.close(fig)
    figures["Height-line error before and after filtering (Figure 7 style)"] = "height_line_error.png"

    fig, ax = plt.subplots(figsize=(6.5, 4))
    headline: list[str] = [name for name in ("baseline", "paper-pf:w3", "pf") if name in conditions]
    for c in headline:
        d, e = pooled(runs, c, seqs, None, "distance"), pooled(runs, c, seqs, None, "position")
        ax.scatter(d, e, s=9, alpha=0.6, label=c)
    ax.set_xlabel("true distance to the camera [m]")
    ax.set_ylabel("position error [m]")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "error_vs_distance.png", dpi=110)
    plt.close(fig)
    figures["Position error against distance to the camera"] = "error_vs_distance.png"

    if missing_conditions:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        x = [0.0 if lvl is None else lvl for lvl in levels]
        order = np.argsort(x)
        for c in missing_conditions:
            cov = [np.mean(np.isfinite(pooled(runs, c, seqs, lvl, "position"))) for lvl in levels]
            med = [np.nanmedian(pooled(runs, c, seqs, lvl, "position")) for lvl in levels]
            axes[0].plot(np.array(x)[order] * 100, np.array(cov)[order] * 100, "o-", label=c)
            axes[1].plot(np.array(x)[order] * 100, np.array(med)[order], "o-", label=c)
        axes[0].set_ylabel("coverage [%]")
        axes[1].set_ylabel("median position error [m]")
        for ax in axes:
            ax.set_xlabel("entries self-filtered [%] (0 = the crowd's own rate)")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "missing_annotations.png", dpi=110)
        plt.close(fig)
        figures["Missing-annotation study: coverage and error against self-filtering"] = "missing_annotations.png"
    return figures
