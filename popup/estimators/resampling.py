"""Particle weights and resampling, written once (after the ``particles`` package's resampling module).

Weights are kept as log-weights; :func:`normalised_weights` exponentiates with
the maximum subtracted, so no weight overflows and the largest is exactly 1
before normalising.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def normalised_weights(log_w: NDArray) -> NDArray[np.float64]:
    """Weights summing to one from log-weights ``(N,)``."""
    w = np.exp(log_w - np.max(log_w))
    return w / w.sum()


def systematic_resample(log_w: NDArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling indices from log-weights (CDF in float64, end guarded)."""
    w = np.exp(log_w - np.max(log_w))
    cdf = np.cumsum(w)
    cdf /= cdf[-1]
    n = len(w)
    u = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(cdf, u, side="right"), n - 1)


def effective_sample_size(log_w: NDArray) -> float:
    w = np.exp(log_w - np.max(log_w))
    return float(w.sum() ** 2 / (w**2).sum())
