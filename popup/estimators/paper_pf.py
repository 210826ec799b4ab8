"""The paper's particle filter (Algorithm 1), as written, with inter-frame referencing.

State per particle ``(x, y, z, theta, f)``; initial particles uniform within
the paper's bounds (:data:`popup.baseline.BOUNDS`); each step resamples,
moves every particle by zero-mean Gaussian noise, multiplies its weight by
the paper's ERR summed over the step's lines (:func:`popup.likelihood.paper_err`),
normalises, and the estimate is the particle of highest weight.

Choices where the paper is vague (written down here, tested where testable):

* Window: frame ``t``'s estimate uses the ``w`` sampled frames
  ``t - (w-1)//2 ... t + w//2`` (shifted to stay inside the clip).  The
  filter visits them farthest-from-``t`` first and ``t`` last, so the final
  particle cloud (and its argmax) describes frame ``t``.  Each visited frame is
  one step with all its lines.
* ``w = 1`` (single-frame mode): each annotation set of the frame is a step,
  with the move and resample after each set, as the paper says.  Like the
  baseline it is ``underdetermined`` when a whole entry is missing.
* After resampling the weights are reset to uniform (standard SIR), so
  ``w_t = w_{t-1} * z`` uses the uniform post-resampling weight.
* Move noise per step (1 sigma): :attr:`PaperPFConfig.noise`, the paper gives
  none; tuned on the tuning clips only.  Positions are clipped to the bounds
  and theta taken modulo pi.
* A known focal length (``camera.f`` in the annotations) is held fixed.
* The per-state std is the weighted standard deviation of the final cloud.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..geometry import Dimensions
from .engine import Kernels
from .likelihood import paper_err
from .observations import BOUNDS, FrameLines, check_config
from .resampling import normalised_weights, systematic_resample


class PaperPFConfig(NamedTuple):
    particles: int = 50_000
    window: int = 3
    sigma_px: float = 22.0
    noise: tuple[float, float, float, float, float] = (0.25, 0.05, 0.5, 0.025, 5.0)
    """Move noise per step: x, y, z [m], theta [rad], f [px].  Chosen on the tuning clips 0000-0010
    from (0.25, 0.5, 1, 2) x (0.5, 0.1, 1, 0.05, 10): 0.5x gave the lowest position error."""

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first field out of its range."""
        check_config(self, {"particles": 1, "window": 1}, positive=("sigma_px",))


class Estimate(NamedTuple):
    state: NDArray[np.float64]  # (5,)
    std: NDArray[np.float64]  # (5,)
    lines_used: int
    ok: bool


def window_frames(t: int, n: int, w: int) -> list[int]:
    """Sampled-frame positions in frame ``t``'s window, in visiting order (``t`` last)."""
    lo = max(0, min(t - (w - 1) // 2, n - w))
    frames = list(range(lo, min(lo + w, n)))
    return sorted(frames, key=lambda i: (-abs(i - t), i))


def _weighted_std(p: NDArray, w: NDArray) -> NDArray:
    mean = p @ w
    return np.sqrt(np.maximum(((p - mean[:, None]) ** 2) @ w, 0.0))


def estimate_frame(obs: list[FrameLines], t: int, dims: Dimensions, f: float | None, cx: float, cy: float,
                   config: PaperPFConfig, rng: np.random.Generator, kernels: Kernels) -> Estimate:
    """Run Algorithm 1 over frame ``t``'s window; ``f`` None means estimate it."""
    if config.window == 1:
        if not obs[t].present.all():
            return Estimate(np.full(5, np.nan), np.full(5, np.nan), len(obs[t].entries), False)
        steps = [obs[t].subset(obs[t].sets == s) for s in np.unique(obs[t].sets)]
    else:
        steps = [obs[i] for i in window_frames(t, len(obs), config.window)]
    steps = [s for s in steps if len(s.entries)]
    used = sum(len(s.entries) for s in steps)
    if not steps:
        return Estimate(np.full(5, np.nan), np.full(5, np.nan), 0, False)

    n = config.particles
    lo, hi = np.array(BOUNDS).T
    p = lo[:, None] + (hi - lo)[:, None] * rng.random((5, n))
    if f is not None:
        p[4] = f
    noise = np.array(config.noise)
    if f is not None:
        noise[4] = 0.0
    log_w = np.zeros(n)
    for step in steps:
        p = p[:, systematic_resample(log_w, rng)]
        p += noise[:, None] * rng.standard_normal((5, n))
        p[[0, 1, 2, 4]] = np.clip(p[[0, 1, 2, 4]], lo[[0, 1, 2, 4], None], hi[[0, 1, 2, 4], None])
        p[3] = np.mod(p[3], np.pi)
        r2, dlen = kernels.residuals(p[0], p[1], p[2], p[3], p[4], dims, cx, cy, step.points, step.entries)
        assert dlen is not None  # residuals computes lengths by default
        log_w = np.log(paper_err(r2, dlen, config.sigma_px) + 1e-300)
    w = normalised_weights(log_w)
    return Estimate(p[:, np.argmax(w)].copy(), _weighted_std(p, w), used, True)
