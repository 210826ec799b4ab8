"""The likelihood engine: the numpy reference kernels, or the numba ones of :mod:`popup.estimators.fast`."""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from .likelihood import line_residuals, robust_frame_loglik

ENGINES = ("auto", "numpy", "numba")


class Kernels(NamedTuple):
    """The hot-path functions of one engine: :func:`line_residuals` and :func:`robust_frame_loglik`."""

    residuals: Callable[..., tuple[NDArray[np.float64], NDArray[np.float64] | None]]
    robust: Callable[..., NDArray[np.float64]]


def kernels(engine: str = "auto") -> Kernels:
    """The numpy reference, the numba kernels (``fast`` extra), or numba when installed (auto)."""
    if engine not in ENGINES:
        raise InputError(None, "--engine", f"expected one of {', '.join(ENGINES)}, found '{engine}'")
    if engine == "numpy":
        return Kernels(line_residuals, robust_frame_loglik)
    try:
        from .fast import line_residuals_numba, robust_frame_loglik_numba
    except ImportError:
        if engine == "numba":
            raise InputError(None, "--engine", "numba is not installed (pip install 'popup[fast]')") from None
        return Kernels(line_residuals, robust_frame_loglik)
    return Kernels(line_residuals_numba, robust_frame_loglik_numba)
