"""Integrators of the closed loop, behind one signature.

Every method is called as ``METHODS[name](loop, x0, t_eval, **options)`` and
returns an :class:`~dispatch.integrate.base.Integration`; options a method does
not use are ignored. :func:`integrate` picks one and calls it.

For affine games (quadratic costs, affine aggregator: both shipped games) the
closed loop is piecewise affine, ``dx/dt = M_S x + b_S``, where ``S`` is the
pattern of clipped projections. :class:`~dispatch.integrate.exact.PiecewiseAffineStepper` advances it
exactly with the matrix exponential between switches and locates each switch
of a projection by root finding on the exact flow; this is both the most
accurate and the fastest method at the sizes of a single dispatch study.

Large affine systems (hundreds of units and more) meet a new active set every
time a unit reaches a limit, and dense exponentials cost O(n³) each; they are
integrated explicitly (``method="explicit"``): Bogacki–Shampine 3(2) on the
exact chain coordinates of the wrapped plants, with the Laplacian applied to
whole blocks (:class:`~dispatch.integrate.explicit.ChainSystem`). Its step is bounded by the estimator's
fast modes (|λ| ≈ (1 + deg)/ε), not by the size, so the cost per unit stays
flat from 10³ to 10⁴ units; implicit methods would need a sparse LU that fills
in on well-connected random graphs. With numba installed (the ``fast`` extra)
the chain right-hand side and the arithmetic of a step run as compiled kernels
(:mod:`~dispatch.integrate.compiled`), where they reproduce the numpy
evaluation. Non-affine games use ``scipy.integrate.solve_ivp`` (``"BDF"`` by
default, given the sparse Jacobian).

The exact and explicit integrators hold BLAS at one thread while they run
(:func:`~dispatch.integrate.base.blas_threads`): their dense kernels are small,
and a second BLAS thread only waits for a core on a loaded machine.

============  ============================================================
``exact``     piecewise matrix exponentials, each projection switch located
              on the exact flow (affine loops; :mod:`~dispatch.integrate.exact`)
``explicit``  Bogacki–Shampine 3(2) in the chain coordinates of the wrapped
              plants (affine loops, the large-system path;
              :mod:`~dispatch.integrate.explicit`)
others        ``scipy.integrate.solve_ivp`` methods (:mod:`~dispatch.integrate.ode`)
============  ============================================================
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from dispatch.control.rule import ClosedLoop
from dispatch.errors import DispatchError
from dispatch.integrate.base import Integration
from dispatch.integrate.exact import integrate_exact
from dispatch.integrate.explicit import integrate_explicit
from dispatch.integrate.ode import integrate_ode
from dispatch.options import EXACT_MAX_STATES

__all__ = ["EXACT_MAX_STATES", "METHODS", "choose_method", "integrate"]

METHODS: dict[str, Callable[..., Integration]] = {
    "exact": integrate_exact,
    "explicit": integrate_explicit,
    **{m: partial(integrate_ode, method=m) for m in ("Radau", "BDF", "LSODA", "RK45", "RK23", "DOP853")},
}
#: Methods that need an affine closed loop.
AFFINE_ONLY = ("exact", "explicit")



def choose_method(loop: ClosedLoop) -> str:
    """``"exact"`` for small affine loops, ``"explicit"`` for large ones, else ``"BDF"``.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> choose_method(build_closed_loop(dispatch.load_scenario()))
    'exact'
    """
    if not loop.game.affine:
        return "BDF"
    return "exact" if loop.layout.size <= EXACT_MAX_STATES else "explicit"


def integrate(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, method: str = "auto", **options: Any
) -> Integration:
    """Integrate a closed loop from ``x0`` over the output times ``t_eval``.

    Parameters
    ----------
    loop : ClosedLoop
        The assembled closed loop.
    x0 : numpy.ndarray
        Initial state (:meth:`ClosedLoop.initial_state`).
    t_eval : numpy.ndarray
        Output times, increasing.
    method : str
        ``"auto"`` (:func:`choose_method`) or a key of :data:`METHODS`.
    **options
        ``rtol``, ``atol``, ``max_step_s``, ``x_ref``, ``stop``, ``progress``.

    Returns
    -------
    Integration

    Raises
    ------
    DispatchError
        An unknown method, or an affine-only method on a non-affine loop.

    Examples
    --------
    >>> import numpy as np, dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> run = integrate(loop, loop.initial_state(), np.linspace(0, 1, 3))
    >>> run.stats["method"], run.states.shape
    ('exact', (3, 48))
    """
    chosen = choose_method(loop) if method == "auto" else method
    if chosen not in METHODS:
        raise DispatchError(
            f"unknown method {method!r}; use auto or one of {', '.join(METHODS)}", field="method"
        )
    if chosen in AFFINE_ONLY and not loop.game.affine:
        raise DispatchError(f"the {chosen} method needs an affine game", field="method")
    return METHODS[chosen](loop, x0, t_eval, **options)
