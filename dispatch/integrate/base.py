"""What every integrator of the closed loop shares: its result, its limits, its failures."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg  # noqa: F401  (loads SciPy's BLAS before the thread controller looks)
from threadpoolctl import ThreadpoolController

from dispatch.options import get as option

__all__ = [
    "Diverged",
    "Integration",
    "Progress",
    "Stop",
    "blas_threads",
    "block_magnitudes",
    "compiled_kernels",
]

#: ``stop(t, X)``: index of the first row of ``X`` (states at times ``t``) at which
#: the run may stop (converged), or None.
Stop = Callable[[np.ndarray, np.ndarray], "int | None"]
#: ``progress(t_s)``: called after each output sample.
Progress = Callable[[float], None]


class Diverged(Exception):
    """The trajectory left every bounded region (or switches without end)."""


@dataclass
class Integration:
    """A trajectory of the closed loop at the output times, and the solver's counts.

    Attributes
    ----------
    time_s : numpy.ndarray, shape (k,)
        Output times reached (fewer than asked if the run stopped early or diverged).
    states : numpy.ndarray, shape (k, n)
        Closed-loop states at ``time_s``.
    stats : dict
        ``method`` and the method's own counts; ``diverged``: why it stopped, if it did.
    """

    time_s: np.ndarray
    states: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


_BLAS_LOCK = threading.Lock()
_BLAS: dict[str, Any] = {"controller": None, "limiter": None, "depth": 0}


@contextmanager
def blas_threads(limit: int | None = None) -> Iterator[None]:
    """Hold BLAS at ``limit`` threads (default :data:`~dispatch.options.INTEGRATOR_BLAS_THREADS`).

    Process-wide (BLAS has one thread pool per library) and re-entrant: runs in
    several threads share one limit, set by the first to enter and restored by
    the last to leave. ``None`` leaves the thread pools alone.

    Parameters
    ----------
    limit : int, optional
        Threads per BLAS pool while the context is held; default the option.

    Examples
    --------
    >>> with blas_threads(1):
    ...     pass
    """
    limit = option("integrator_blas_threads") if limit is None else limit
    if limit is None:
        yield
        return
    with _BLAS_LOCK:
        if _BLAS["depth"] == 0:
            if _BLAS["controller"] is None:
                _BLAS["controller"] = ThreadpoolController()
            _BLAS["limiter"] = _BLAS["controller"].limit(limits=limit, user_api="blas")
        _BLAS["depth"] += 1
    try:
        yield
    finally:
        with _BLAS_LOCK:
            _BLAS["depth"] -= 1
            if _BLAS["depth"] == 0 and _BLAS["limiter"] is not None:
                _BLAS["limiter"].restore_original_limits()
                _BLAS["limiter"] = None


def compiled_kernels() -> Any:
    """The compiled kernels (:mod:`dispatch.integrate.compiled`), or None.

    None without numba (the ``fast`` extra) or with
    :data:`~dispatch.options.COMPILED_KERNELS` off; the integrators then
    evaluate the same equations with numpy.

    Examples
    --------
    >>> kernels = compiled_kernels()
    >>> kernels is None or hasattr(kernels, "exact_block")
    True
    """
    if not option("compiled_kernels"):
        return None
    try:
        from dispatch.integrate import compiled  # noqa: PLC0415 (numba: heavy and optional)
    except ImportError:
        return None
    return compiled


def block_magnitudes(x0: np.ndarray, x_ref: np.ndarray | None, blocks: np.ndarray) -> np.ndarray:
    """Each block's typical magnitude: its largest ``|x0|`` or ``|x_ref|``, at least 1.

    The scale of the per-block absolute tolerances: states that pass through zero
    are held to their block's size.

    Parameters
    ----------
    x0 : numpy.ndarray, shape (size,)
        The initial state.
    x_ref : numpy.ndarray or None
        Typical magnitudes of the states (an equilibrium state), if known.
    blocks : numpy.ndarray of int, shape (size,)
        Each state's block (:attr:`dispatch.control.rule.StateLayout.blocks`).

    Returns
    -------
    numpy.ndarray, shape (blocks.max() + 1,)

    Examples
    --------
    >>> block_magnitudes(np.array([0.5, -3.0, 2.0]), None, np.array([0, 0, 1]))
    array([3., 2.])
    """
    typ = np.abs(x0) if x_ref is None else np.maximum(np.abs(x0), np.abs(x_ref))
    top = np.zeros(int(blocks.max()) + 1)
    np.maximum.at(top, blocks, typ)
    return np.maximum(top, 1.0)
