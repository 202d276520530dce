"""L-stable rational stepping of large sparse piecewise-affine loops (one sparse LU per step length).

On an active set ``S`` the closed loop is linear, ``dx/dt = M_S x + b_S``, and
a step of length ``h`` is ``e^{hA}`` applied to ``[x; 1]`` with the augmented
``A = [[M_S, b_S], [0, 0]]``. This module approximates that exponential by a
restricted Padé approximation of order :data:`ORDER`, a rational function with
one real pole of multiplicity :data:`ORDER`:

    R(z) = Σ_(k=1..s) c_k w^k,    w = 1 / (1 − γ z),

with ``γ`` the root of the order condition that makes ``R`` L-stable
(``|R(z)| ≤ 1`` on the left half-plane, ``R(∞) = 0``). ``W = (I − γhA)⁻¹``
needs one sparse LU of ``I − γh M_S`` (:func:`scipy.sparse.linalg.splu`), and a
step is s solves with it. The stiff modes (the consensus' ``α·λ_max``, the
estimator's ``(1 + deg)/ε``) are damped as the exact flow damps them, so the
step is set by the accuracy of the slow modes, not by the fastest one as in the
explicit path. Two more solves give an approximation of the next order, whose
difference from the step estimates its local error. Steps are an output interval
(at most ``max_step_s``) halved a whole number of times, halved on a rejected
step and doubled after easy ones, so that each length's LU is reused.

Active sets: the projections' arguments ``s = C1 x + c1`` are watched at each
step's end; a sign change of ``s − bound`` (a free channel reaching a limit, a
clipped one leaving it) is located on the cubic Hermite interpolant of ``s``
(values and slopes of the step's flow at both ends) by Brent's method; the
step is retaken to that time exactly (an LU of its own length) and the next
starts there on the new set. The interpolant's small error in the time can leave
the argument a little on the old side of its bound; that much is tolerated (and
shrinks as the argument moves away), so the set does not switch back at once.
A switch changes ``M_S`` by one rank-one term per channel, so the LU of the set
where it was made serves later sets through the Woodbury identity (one solve
per channel that differs), and is renewed when more than :data:`WOODBURY_MAX`
differ. The right-hand side is continuous across a switch (a projection is
continuous), so an error ``δ`` in the switch time costs ``O(δ²)`` in the state.
A crossing that returns inside one step (between its ends) is not seen: steps
are at most ``max_step_s`` long for that reason.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from math import comb, factorial
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import optimize

from dispatch.control.rule import ClosedLoop
from dispatch.errors import DispatchError
from dispatch.integrate.base import Integration, Progress, Stop, blas_threads, block_magnitudes
from dispatch.options import get as option

__all__ = ["GAMMA", "ORDER", "integrate_implicit", "rational_coefficients"]

#: Order of the step (and the multiplicity of its pole).
ORDER = 5
#: The pole's γ: the root of the order-5 condition for which the approximation is L-stable
#: (the others of the quintic are not A-stable; :func:`rational_coefficients`).
GAMMA = 0.27805384113644827
#: Default relative tolerance of the local error (the explicit path's, EXPLICIT_RTOL).
DEFAULT_RTOL = 1e-5
#: Default longest step (s).
DEFAULT_MAX_STEP_S = 0.5
#: Channels that may differ from the factored set before the LU is renewed.
WOODBURY_MAX = 32
#: Step lengths whose factorizations are kept at once.
_FACTORS_KEPT = 3
_MAX_STEPS = 10_000_000
_MAX_SWITCHES_AT_ONCE = 10_000


def rational_coefficients(
    gamma: float = GAMMA, order: int = ORDER
) -> tuple[np.ndarray, np.ndarray]:
    """The weights of ``w, w², …`` in the step and in its error estimate's companion.

    The step's ``order`` weights match ``e^z`` through ``z^(order−1)`` (and, at
    :data:`GAMMA`, through ``z^order``); the companion's ``order + 2`` weights
    match it through ``z^(order+1)``, so that step − companion is the step's
    leading error. Both vanish at ``z → −∞`` (no ``w⁰`` term).

    Parameters
    ----------
    gamma : float
        ``w = 1/(1 − γz)``.
    order : int
        The step's number of solves.

    Returns
    -------
    step : numpy.ndarray, shape (order,)
    companion : numpy.ndarray, shape (order + 2,)

    Examples
    --------
    >>> step, companion = rational_coefficients()
    >>> z = -0.05 + 0.1j
    >>> w = 1 / (1 - GAMMA * z)
    >>> r = sum(c * w ** (k + 1) for k, c in enumerate(step))
    >>> bool(abs(r - np.exp(z)) < 1e-8), round(float(step.sum()), 12)
    (True, 1.0)
    """

    def taylor(rows: int, powers: int) -> np.ndarray:
        # coefficient of z^n in w^k = (1 − γz)^(−k): C(n + k − 1, n)·γ^n
        return np.array([[comb(n + k - 1, n) * gamma**n for k in range(1, powers + 1)]
                         for n in range(rows)])  # fmt: skip

    exp = np.array([1.0 / factorial(n) for n in range(order + 2)])
    step = np.linalg.solve(taylor(order, order), exp[:order])
    companion = np.linalg.solve(taylor(order + 2, order + 2), exp)
    return step, companion


_STEP, _COMPANION = rational_coefficients()


def _splu(A: sp.csc_matrix) -> Any:
    """A sparse LU of ``A``: diagonal pivots on the minimum-degree order of ``A + Aᵀ`` first.

    ``I − γh M_S`` has a heavy diagonal, and without row exchanges the ordering
    keeps its fill (GBnetwork: 0.59 million entries against COLAMD's 0.89, solves
    twice as fast). One solve checks it; a residual above 10⁻¹⁰ of the solution
    falls back to COLAMD with partial pivoting.
    """
    probe = np.random.default_rng(0).standard_normal(A.shape[0])
    try:
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})  # fmt: skip
        y = lu.solve(probe)
        if np.all(np.isfinite(y)) and np.abs(A @ y - probe).max() <= 1e-10 * np.abs(y).max():
            return lu
    except RuntimeError:  # an exactly zero pivot on the diagonal
        pass
    return spla.splu(A)


class _Factor:
    """``(I − γh M_S)⁻¹`` at one step length for the sets met: one LU and Woodbury terms.

    ``M_S = L + G·diag(free)·C1`` (no projection reads another): sets that differ
    from the factored one in channels ``D`` give ``I − γh M_S = F − γh G_D Σ C1_D``
    (Σ = ±1 per channel), solved with ``F``'s LU and a ``|D| × |D|`` system.
    """

    def __init__(self, parts: _Parts, free: np.ndarray, h: float, C1: Any):
        self.parts, self.h, self.gh = parts, h, GAMMA * h
        self.factorizations = 0
        self._factor(free, C1)

    def _factor(self, free: np.ndarray, C1: Any) -> None:
        p = self.parts
        M = p.linear + p.G @ sp.diags_array(free) @ C1
        A = sp.identity(M.shape[0], format="csc") - self.gh * sp.csc_matrix(M)
        self.lu = _splu(sp.csc_matrix(A))
        self.factorizations += 1
        self.base = free.copy()
        self.columns: dict[int, np.ndarray] = {}  # channel -> F⁻¹ G[:, c]
        self.differ = np.zeros(0, dtype=int)
        self.Z: np.ndarray | None = None

    def use(self, free: np.ndarray, C1: Any) -> None:
        """Solve for the set ``free`` (its arguments' rows ``C1``) from now on."""
        differ = np.flatnonzero(free != self.base)
        if differ.size > WOODBURY_MAX or (differ.size and self.parts.Gd is None):
            self._factor(free, C1)
            return
        if np.array_equal(differ, self.differ):
            return
        self.differ = differ
        if not differ.size:
            self.Z = None
            return
        for c in differ:
            if c not in self.columns:
                self.columns[int(c)] = self.lu.solve(self.parts.Gd[:, c])
        sigma = free[differ] - self.base[differ]  # +1: freed since, −1: clipped since
        self.Z = np.column_stack([self.columns[int(c)] for c in differ]) * (-self.gh * sigma)
        self.rows = self.parts.C1[differ]
        self.cap = scipy.linalg.lu_factor(np.eye(differ.size) + self.rows @ self.Z)

    def solve(self, y: np.ndarray) -> np.ndarray:
        u = self.lu.solve(y)
        if self.Z is not None:
            u -= self.Z @ scipy.linalg.lu_solve(self.cap, self.rows @ u)
        return u


class _Parts:
    """The affine split's pieces as the stepper reads them (sparse, once per loop)."""

    def __init__(self, loop: ClosedLoop):
        split = loop.affine_split
        self.split = split
        self.linear = sp.csr_array(split.linear)
        self.G = sp.csr_array(split.G)
        self.C1 = sp.csr_array(split.C1)
        self.c0, self.c1, self.lo, self.hi = split.c0, split.c1, split.lo, split.hi
        # With H the arguments on a set read the clipped others: no rank-one switches.
        self.Gd = None if split.H is not None else split.G.toarray()

    def system(self, act: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        """``(C1_S, c1_S, free, b_S)`` on the active set ``act``."""
        C1, c1, free, bound = self.split.frozen(act)
        b = self.c0 + self.G @ (bound + free * c1)
        return C1, c1, free, b

    def flow(
        self, x: np.ndarray, C1: Any, c1: np.ndarray, free: np.ndarray, b: np.ndarray
    ) -> np.ndarray:
        """``M_S x + b_S``."""
        return self.linear @ x + self.G @ (free * (C1 @ x)) + b


def _watched(act: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The distance of each argument to the bound it may cross next (≥ 0 while on ``act``)."""
    return np.where(act > 0, s - hi, np.where(act < 0, lo - s, np.minimum(s - lo, hi - s)))


def _hermite(a: np.ndarray, da: np.ndarray, b: np.ndarray, db: np.ndarray, h: float,
             theta: float) -> np.ndarray:  # fmt: skip
    """The cubic Hermite interpolant of values and slopes at fraction ``theta`` of ``h``."""
    t2, t3 = theta * theta, theta * theta * theta
    return ((2 * t3 - 3 * t2 + 1) * a + (t3 - 2 * t2 + theta) * h * da
            + (-2 * t3 + 3 * t2) * b + (t3 - t2) * h * db)  # fmt: skip


def _root(s0: float, ds0: float, s1: float, ds1: float, h: float, side: int, lo: float,
          hi: float, slack: float) -> float:  # fmt: skip
    """The fraction of the step at which one channel's watched function reaches zero."""

    def g(theta: float) -> float:
        sv = float(_hermite(s0, ds0, s1, ds1, h, theta))  # type: ignore[arg-type]
        if side > 0:
            return sv - hi + slack
        if side < 0:
            return lo - sv + slack
        return min(sv - lo, hi - sv) + slack

    return float(optimize.brentq(g, 0.0, 1.0, xtol=1e-13))


def _block_scale(loop: ClosedLoop, x0: np.ndarray, x_ref: np.ndarray | None) -> np.ndarray:
    """Each state's typical magnitude: its block's largest (at least 1), for the absolute tolerance."""
    blocks = loop.layout.blocks
    return block_magnitudes(x0, x_ref, blocks)[blocks]


def integrate_implicit(
    loop: ClosedLoop,
    x0: np.ndarray,
    t_eval: np.ndarray,
    *,
    rtol: float | None = None,
    atol: float | None = None,
    max_step_s: float | None = None,
    x_ref: np.ndarray | None = None,
    stop: Stop | None = None,
    progress: Progress | None = None,
    **_: Any,
) -> Integration:
    """Step an affine closed loop with the L-stable rational approximation (see the module notes).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x0 : numpy.ndarray
        Initial state.
    t_eval : numpy.ndarray
        Output times, increasing, from the initial time (interpolated between steps).
    rtol : float, optional
        Relative tolerance of the local error (default :data:`DEFAULT_RTOL`).
    atol : float, optional
        Absolute tolerance for every state; default ``rtol·10⁻³`` of each block's
        typical magnitude (at least 1), from ``x0`` and ``x_ref``.
    max_step_s : float, optional
        Longest step (default :data:`DEFAULT_MAX_STEP_S`); steps are this halved
        a whole number of times.
    x_ref : numpy.ndarray, optional
        Typical magnitudes of the states (for the default absolute tolerance).
    stop, progress : callable, optional
        See :mod:`dispatch.integrate.base` (the options of the other methods are
        accepted and not read).

    Returns
    -------
    Integration
        ``stats``: steps, rejected steps, switches, LU factorizations and solves.

    Raises
    ------
    DispatchError
        Projections that read each other (enforced line limits).

    Examples
    --------
    >>> import numpy as np, dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> run = integrate_implicit(loop, loop.initial_state(), np.linspace(0, 5, 6))
    >>> run.stats["method"], run.states.shape
    ('implicit', (6, 48))
    """
    if loop.affine_split.H is not None:
        raise DispatchError(
            "the implicit method takes loops whose projections do not read each other; "
            "enforced line limits make them (use the exact or explicit method)",
            field="method",
        )
    rtol = DEFAULT_RTOL if rtol is None else float(rtol)
    h_cap = DEFAULT_MAX_STEP_S if not max_step_s else float(max_step_s)
    parts = _Parts(loop)
    x = np.array(x0, dtype=float)
    if atol is None:
        atol_v = 1e-3 * rtol * _block_scale(loop, x, x_ref)
    else:
        atol_v = np.full(x.size, float(atol))
    limit = option("blow_up") * (1.0 + float(np.max(np.abs(x))))
    lo, hi = parts.lo, parts.hi
    # a switch is a crossing by more than 1e-12 of the bound's size (open bounds: of 1)
    size = np.maximum(*(np.where(np.abs(v) < 1e200, np.abs(v), 0.0) for v in (lo, hi)))
    tol_s = 1e-12 * np.maximum(1.0, size)
    T = t_eval.size
    states = np.empty((T, x.size))
    states[0] = x
    gaps = np.diff(np.asarray(t_eval, dtype=float))
    if T > 1 and np.allclose(gaps, gaps[0], rtol=1e-9, atol=0.0):
        gaps[:] = (t_eval[-1] - t_eval[0]) / (T - 1)  # one step length for an even grid
    factors: OrderedDict[float, _Factor] = OrderedDict()
    counts = {"steps": 0, "rejected": 0, "switches": 0, "solves": 0, "factorizations": 0}

    def factor(h: float, free: np.ndarray, keep: bool) -> _Factor:
        f = factors.get(h) if keep else None
        if f is None:
            f = _Factor(parts, free, h, C1)
            counts["factorizations"] += 1
            if keep:
                factors[h] = f
                if len(factors) > _FACTORS_KEPT:
                    factors.popitem(last=False)
        else:
            factors.move_to_end(h)
            made = f.factorizations
            f.use(free, C1)
            counts["factorizations"] += f.factorizations - made
        return f

    def step(x: np.ndarray, h: float, keep: bool) -> tuple[np.ndarray, float]:
        """The state after ``h`` on the current set, and the local error's norm."""
        fac = factor(h, free, keep)
        v, powers = x, []
        for _k in range(ORDER + 2):
            v = fac.solve(v + fac.gh * b)
            powers.append(v)
        counts["solves"] += ORDER + 2
        P = np.stack(powers)
        x_new = _STEP @ P[:ORDER]
        err = x_new - _COMPANION @ P
        scale = atol_v + rtol * np.maximum(np.abs(x), np.abs(x_new))
        return x_new, float(np.max(np.abs(err) / scale))

    act = loop.active_set(x)
    C1, c1, free, b = parts.system(act)
    slack = np.zeros(act.size)  # tolerated violation after a located switch
    level = 0  # ladder: steps of gap / 2**level inside each output interval
    easy = 0  # consecutive steps that would pass at twice the length
    at_once = 0
    diverged = None
    stopped = None
    k = 0
    with blas_threads():
        while k < T - 1 and diverged is None and stopped is None:
            t0, gap = float(t_eval[k]), float(gaps[k])
            t_next = t0 + gap
            base = min(gap, h_cap)
            pieces0 = max(1, math.ceil(gap / base - 1e-9))
            t = t0
            while True:
                if counts["steps"] + counts["rejected"] > _MAX_STEPS:
                    diverged = f"stopped at t = {t:.6g} s: more than {_MAX_STEPS} steps"
                    break
                h_lad = gap / (pieces0 * 2**level)
                j = math.floor((t - t0) / h_lad * (1 + 1e-12) + 1e-9)
                target = min(t0 + (j + 1) * h_lad, t_next)
                on_ladder = abs(t - (t0 + j * h_lad)) <= 1e-9 * h_lad
                h = h_lad if on_ladder and target < t_next else target - t
                if on_ladder and target >= t_next:
                    h = t_next - t
                keep = on_ladder and abs(h - h_lad) <= 1e-9 * h_lad
                if keep:
                    h = h_lad
                x_new, en = step(x, h, keep)
                if not math.isfinite(en) or en > 1.0:
                    counts["rejected"] += 1
                    grow = math.ceil(math.log2(en) / (ORDER + 1)) if math.isfinite(en) else 4
                    level += max(1, grow)
                    easy = 0
                    if gap / (pieces0 * 2**level) <= 1e-14 * max(1.0, abs(t)):
                        diverged = f"stopped at t = {t:.6g} s: the step size vanished"
                        break
                    continue
                counts["steps"] += 1
                s0, s1 = C1 @ x + c1, C1 @ x_new + c1
                g1 = _watched(act, s1, lo, hi) + slack
                crossed = np.flatnonzero(g1 < -tol_s)
                if crossed.size:
                    # locate on the interpolant of the arguments, then step there exactly
                    g0 = _watched(act, s0, lo, hi) + slack
                    ds0 = C1 @ parts.flow(x, C1, c1, free, b)
                    ds1 = C1 @ parts.flow(x_new, C1, c1, free, b)
                    roots = np.array([0.0 if g0[c] <= 0.0 else
                                      _root(s0[c], ds0[c], s1[c], ds1[c], h, act[c], lo[c], hi[c],
                                            slack[c]) for c in crossed])  # fmt: skip
                    first = float(roots.min())
                    toggled = crossed[roots <= first + 1e-9]
                    counts["switches"] += 1
                    at_once = at_once + 1 if first * h <= 1e-12 * max(1.0, abs(t)) else 0
                    if at_once > _MAX_SWITCHES_AT_ONCE:
                        diverged = f"stopped at t = {t:.6g} s: the projections switch without end"
                        break
                    if first * h > 1e-12 * max(1.0, abs(t)):
                        x, _ = step(x, first * h, False)
                        t += first * h
                    act = act.copy()
                    for c in toggled:
                        # the side the argument went to: past the bound it crossed, or back inside
                        act[c] = 0 if act[c] != 0 else (1 if s1[c] > hi[c] else -1)
                    C1, c1, free, b = parts.system(act)
                    s_new = C1 @ x + c1
                    slack[toggled] = np.maximum(
                        0.0, -_watched(act[toggled], s_new[toggled], lo[toggled], hi[toggled])
                    )
                    easy = 0
                    continue
                x, t = x_new, t + h
                # a tolerated violation shrinks as the argument moves back to its side
                slack = np.minimum(slack, np.maximum(0.0, -_watched(act, s1, lo, hi)))
                if not np.all(np.abs(x) < limit):
                    diverged = (f"stopped at t = {t:.6g} s: the state exceeded {limit:.3g} in "
                                "magnitude")  # fmt: skip
                    break
                easy = easy + 1 if en * 2.0 ** (ORDER + 1) < 0.5 else 0
                if target >= t_next:
                    break
                if easy >= 2 and level > 0 and keep and (j + 1) % 2 == 0:
                    level -= 1  # on a point of the coarser ladder
                    easy = 0
            if diverged is not None:
                break
            k += 1
            states[k] = x
            hit = stop(t_eval[k : k + 1], states[k : k + 1]) if stop is not None else None
            if progress is not None:
                progress(float(t_eval[k]))
            if hit is not None:
                stopped = k
            if easy >= 2 and level > 0:
                level -= 1  # an output time is on every ladder
                easy = 0
    n_done = k + 1
    stats: dict[str, Any] = {
        "method": "implicit",
        "scheme": f"L-stable rational approximation of order {ORDER} (gamma {GAMMA:.6g})",
        "rtol": rtol,
        **counts,
    }
    if diverged is not None:
        stats["diverged"] = diverged
    return Integration(t_eval[:n_done], states[:n_done], stats)
