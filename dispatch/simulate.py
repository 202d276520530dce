"""Simulating the physical plants under the wrapped strategy-updating rule.

For affine games (quadratic costs, affine aggregator: both shipped games) the
closed loop is piecewise affine, ``dx/dt = M_S x + b_S``, where ``S`` is the
pattern of clipped projections. :class:`PiecewiseAffineStepper` advances it
exactly with the matrix exponential between switches and locates each switch
of a projection by root finding on the exact flow; this is both the most
accurate and the fastest method at the sizes of a single dispatch study.

Large affine systems (hundreds of units and more) meet a new active set every
time a unit reaches a limit, and dense exponentials cost O(n³) each; they are
integrated explicitly (``method="explicit"``): Bogacki–Shampine 3(2) on the
exact chain coordinates of the wrapped plants, with the Laplacian applied to
whole blocks (:class:`_ChainSystem`). Its step is bounded by the estimator's
fast modes (|λ| ≈ (1 + deg)/ε), not by the size, so the cost per unit stays
flat from 10³ to 10⁴ units; implicit methods would need a sparse LU that fills
in on well-connected random graphs. Non-affine games use
``scipy.integrate.solve_ivp`` (``"BDF"`` by default, given the sparse Jacobian).
"""

from __future__ import annotations

import math
import threading
import time as _time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy import integrate, optimize

from dispatch.control.rule import Channels, ClosedLoop, Gains
from dispatch.control.stability import StabilityReport
from dispatch.errors import DispatchError, GainError
from dispatch.result import SimulationResult
from dispatch.scenario import Scenario, load_scenario

__all__ = ["PiecewiseAffineStepper", "build_closed_loop", "resolve_gains", "simulate"]

METHODS = ("auto", "exact", "explicit", "Radau", "BDF", "LSODA", "RK45", "RK23", "DOP853")
# Dense exact stepping costs O(n³) per distinct active set, and larger systems meet
# more of them (every unit that reaches a limit adds one); beyond this size (about 30
# dispatch units, measured: 35 units 0.95 s exact, 0.76 s explicit) the explicit
# integration of the chain coordinates is cheaper.
EXACT_MAX_STATES = 256
# Default relative tolerance of the explicit path: against DOP853 at rtol 1e-10 its
# outputs agree to ~2e-7 of their scale, the estimator's integral states w to ~2e-5
# (tests/test_performance_accuracy.py checks 1e-4).
EXPLICIT_RTOL = 1e-5


def channels_for(scenario: Scenario, order: int | None = None, plant: str = "physical") -> Channels:
    """The wrapped plants of a scenario, one channel per strategy coordinate.

    ``plant="physical"``: each unit's turbine-governor model (with the
    load-reference motor if the scenario says so) under exact linearization;
    ``plant="chain"``: bare integrator chains of ``order`` from the same initial
    ``ξ`` (the paper's agents), for checking that the wrapping is exact.
    """
    if scenario.kind == "formation":
        f = scenario.formation
        assert f is not None
        r = 2 if order is None else order
        xi0 = np.zeros((f.y0.size, r))
        xi0[:, 0] = f.y0.ravel()
        return Channels.integrator_chains(r, xi0)
    table = scenario.generators
    assert table is not None
    agents = scenario.agents()
    channels = Channels.from_agents(agents, table["d"].to_numpy(float))
    if plant == "chain":
        xi0 = agents.xi(agents.x0, table["d"].to_numpy(float))
        return Channels.integrator_chains(agents.order, xi0)
    if plant != "physical":
        raise DispatchError(f"unknown plant {plant!r}; use physical or chain", field="plant")
    return channels


def natural_order(scenario: Scenario) -> int:
    """The order r of the scenario's agents (plant relative degree + motor)."""
    if scenario.kind == "formation":
        return int((scenario.controller or {}).get("order", 2))
    return channels_for(scenario).order


def resolve_gains(
    scenario: Scenario, gains: Gains | dict[str, Any] | None = None
) -> tuple[Gains, str]:
    """The gains to use and where they came from (``"scenario"``, ``"given"``, ``"automatic"``)."""
    if isinstance(gains, Gains):
        return gains, "given"
    if isinstance(gains, dict):
        return Gains.from_dict(gains, scenario.n_players), "given"
    if scenario.controller is not None:
        return Gains.from_dict(scenario.controller, scenario.n_players), "scenario"
    from dispatch.control.stability import choose_gains

    return choose_gains(scenario).gains, "automatic"


def build_closed_loop(
    scenario: Scenario | None = None, gains: Gains | None = None, plant: str = "physical"
) -> ClosedLoop:
    """The closed loop (plants, wrapping, rule) of a scenario.

    Examples
    --------
    >>> import dispatch
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> loop.gains.order, loop.layout.n_channels
    (3, 6)
    """
    scenario = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    if gains is None:
        gains, _ = resolve_gains(scenario)
    channels = channels_for(scenario, gains.order, plant)
    if channels.order != gains.order:
        raise GainError(
            f"the units' models have order r = {channels.order} (relative degree plus "
            f"load-reference motor) but the controller asks for order {gains.order}",
            field="controller.order",
        )
    return ClosedLoop(scenario.game(), channels, scenario.digraph().laplacian, gains)


class _Diverged(Exception):
    """The trajectory left every bounded region (or switches without end)."""


# A state this many times larger than the initial one has left the equilibrium for good.
BLOW_UP = 1e8

# -- exact stepping ---------------------------------------------------------------------
# Check intervals are at most THETA / ρ long, ρ ≥ the spectral radius of M_S: every
# mode of the flow turns by at most THETA radians between two nodes.
THETA = 1.0
MAX_NODES = 16  # check intervals per step; longer sample spacings take several steps
REFINE = 4  # a suspect interval is split into this many for a closer look
MAX_DEPTH = 4  # ... this many times (the error term shrinks by REFINE**4 each time)
FOURTH_SAFETY = 4.0  # margin on the sampled bound of |d⁴ξ_1/dt⁴| inside an interval
_STACK_BYTES = 256 * 2**20  # cached propagators kept at most, per closed loop
_PROPAGATORS: dict[bytes, tuple[dict, OrderedDict, list[int]]] = {}
_PROPAGATORS_MAX = 8  # closed loops whose propagators are kept
_CACHE_LOCK = threading.Lock()  # runs in threads (Dask, the HTTP service) share the cache


def _loop_key(split: Any, max_step_s: float) -> bytes:
    """A digest of the assembled closed loop: equal digests, equal propagators."""
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    for M in (split.A0, split.G, split.C1):
        for part in (M.data, M.indices, M.indptr, np.asarray(M.shape)):
            h.update(np.ascontiguousarray(part).tobytes())
    for v in (split.c0, split.lo, split.hi, np.array([max_step_s])):
        h.update(np.ascontiguousarray(v, dtype=float).tobytes())
    return h.digest()


_PADE13 = (
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
    40840800.0, 960960.0, 16380.0, 182.0, 1.0,
)  # fmt: skip
_THETA13 = 5.371920351148152


def _expm(A: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """``e^A`` of a small dense matrix: balancing, Padé [13/13], scaling and squaring.

    The scaling follows Al-Mohy and Higham (2009), ``α = max(‖A⁴‖^¼, ‖A⁶‖^⅙)``
    instead of ``‖A‖``, which matters for the augmented matrices here (their
    last column makes ‖A‖ large without making the exponential hard). The
    same method as ``scipy.linalg.expm``, written with plain products and one
    solve so that it runs on the calling thread alone. ``scale``: the
    balancing ``D`` if ``A`` is already balanced (``D⁻¹·A·D`` given).
    """
    n = A.shape[0]
    if scale is None:
        B, (scale, _) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    else:
        B = A
    eye = np.eye(n)
    B2 = B @ B
    B4 = B2 @ B2
    B6 = B4 @ B2
    alpha = max(
        float(np.max(np.sum(np.abs(B4), axis=0))) ** 0.25,
        float(np.max(np.sum(np.abs(B6), axis=0))) ** (1.0 / 6.0),
    )
    s = 0 if alpha <= _THETA13 else math.ceil(math.log2(alpha / _THETA13))
    if s:
        B, B2, B4, B6 = B * 2.0**-s, B2 * 4.0**-s, B4 * 16.0**-s, B6 * 64.0**-s
    b = _PADE13
    U = B @ (
        B6 @ (b[13] * B6 + b[11] * B4 + b[9] * B2) + b[7] * B6 + b[5] * B4 + b[3] * B2 + b[1] * eye
    )
    V = B6 @ (b[12] * B6 + b[10] * B4 + b[8] * B2) + b[6] * B6 + b[4] * B4 + b[2] * B2 + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        R = R @ R
    R *= scale[:, None]
    R /= scale[None, :]
    return R


def _spectral_bound(B: np.ndarray) -> float:
    """``min_k ‖B^k‖₁^(1/k)`` over k = 1, 2, 4, 8, 16: an upper bound of the spectral radius.

    Four squarings of the (balanced) matrix instead of an eigenvalue problem;
    the powers are renormalised as they go, their norms kept as logarithms.
    """
    best, log_c, k, P = math.inf, 0.0, 1, B
    for i in range(5):
        norm = float(np.max(np.sum(np.abs(P), axis=0)))
        if norm == 0.0:
            return 0.0
        log_norm = math.log(norm) + log_c  # log ‖B^k‖
        best = min(best, math.exp(log_norm / k))
        if i == 4:
            break
        P = P * (1.0 / norm)
        P = P @ P  # B^(2k) / ‖B^k‖²
        log_c, k = 2.0 * log_norm, 2 * k
    return best


def _matrix_power(E: np.ndarray, m: int) -> np.ndarray:
    result = None
    base = E
    while m:
        if m & 1:
            result = base if result is None else result @ base
        m >>= 1
        if m:
            base = base @ base
    assert result is not None
    return result


@dataclass(eq=False)
class _Regime:
    """One active set: its augmented matrix, check rows and watched bounds."""

    key: bytes
    act: np.ndarray
    aug: np.ndarray  # [[M_S, b_S], [0, 0]]
    rows: np.ndarray  # (3C, n+1): ξ_1, dξ_1/dt and d⁴ξ_1/dt⁴ of the augmented state
    r0_balanced: np.ndarray  # ξ_1 rows acting on balanced coordinates
    balanced: np.ndarray  # D⁻¹·aug·D
    scale: np.ndarray  # D
    rho: float  # an upper bound of the spectral radius of M_S
    sign: np.ndarray  # (2, C): the watched functions are sign·(ξ_1 − bound) ≥ 0
    bound: np.ndarray  # (2, C)
    tol: np.ndarray  # (2, C)


@dataclass(eq=False)
class _Stack:
    """Propagator over ``length`` stacked with the check rows at its m interior nodes."""

    length: float
    m: int
    delta: float
    P: np.ndarray  # (n+1 + 3·C·m, n+1)
    E: np.ndarray  # (n+1, n+1): one check interval


class PiecewiseAffineStepper:
    """Exact stepping of ``dx/dt = M_S x + b_S`` with located projection switches.

    Between switches the flow is ``x(t+h) = e^{M h} x + ∫_0^h e^{M s} ds · b``,
    one exponential of the augmented matrix ``[[M, b], [0, 0]]`` (exact also
    for the singular ``M`` of the conserved sums). The propagator of a step is
    computed once per active set and step length and stacked with the rows that
    give ``ξ_1`` and its first and fourth time derivatives at ``m`` interior
    nodes, so one matrix-vector product advances the state *and* samples every
    projection's argument inside the step.

    A step is accepted when no watched function ``ξ_1 − bound`` (free channels:
    both bounds; clipped channels: the one they sit beyond) can have crossed
    zero: not at a node, and not in between, by a lower bound of the function on
    each interval between nodes (the cubic Hermite interpolant of values and
    slopes in Bernstein form, minus the interpolation error term with the
    sampled fourth derivative times :data:`FOURTH_SAFETY`). The nodes are at
    most ``THETA/ρ`` apart (ρ ≥ the spectral radius of ``M_S``), so no mode
    turns by more than a radian between two of them. An interval
    that fails the bound without a sign change is split (:data:`REFINE`,
    :data:`MAX_DEPTH`); a sign change is located by Brent's method on the
    Taylor series of the exact flow, and the step restarts there under the new
    active set. Many steps of one active set are advanced before their nodes
    are checked together, so the per-step cost is one small matrix product.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    max_step_s : float or None
        Longest interval between two checks (default 0.05 s); None: no limit
        beyond the spectral one.
    """

    def __init__(self, loop: ClosedLoop, max_step_s: float | None = 0.05):
        self.loop = loop
        self.max_step_s = math.inf if not max_step_s else float(max_step_s)
        split = loop.affine_split
        self._A0 = split.A0.toarray()
        self._G = split.G.toarray()
        self._C1 = split.C1.toarray()
        self._c0 = split.c0
        self._lo = split.lo
        self._hi = split.hi
        self._n = self._A0.shape[0]
        lay = loop.layout
        self._C = loop.channels.C
        self._plant = lay.plant
        self._nch = lay.n_channels
        # Active sets and propagators are shared by every stepper of the same closed
        # loop (same assembled system and check spacing), within and across runs.
        key = _loop_key(split, self.max_step_s)
        with _CACHE_LOCK:
            shared = _PROPAGATORS.pop(key, None)
            if shared is None:
                shared = ({}, OrderedDict(), [0])
            _PROPAGATORS[key] = shared
            while len(_PROPAGATORS) > _PROPAGATORS_MAX:
                _PROPAGATORS.pop(next(iter(_PROPAGATORS)))
        self._systems: dict[bytes, _Regime] = shared[0]
        self._stacks: OrderedDict[tuple[bytes, float, int], _Stack] = shared[1]
        self._stack_size = shared[2]  # bytes held, in a list shared with the cache
        self._nudge = 1e-12
        self.n_switches = 0
        self.n_expm = 0
        self.n_refined = 0
        self.n_reused = 0
        self._seen: set[bytes] = set()  # active sets this stepper met
        self._used: set[tuple[bytes, float, int]] = set()  # propagators it used

    # -- active sets ------------------------------------------------------------------
    def xi1(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("ck,ck->c", self._C, x[self._plant].reshape(self._nch, -1))

    def active(self, x: np.ndarray) -> np.ndarray:
        """The active set the flow enters from ``x``.

        Strictly outside the box a channel is clipped. Exactly on a bound (as at
        a switch, or when a unit starts at its limit) the side is the one the
        flow moves to: the sign of the first non-zero derivative ``ξ_2 … ξ_r``,
        then ``ν = ξ_r'``, which the clipped output fixes at that instant.
        """
        xi1 = self.xi1(x)
        act = np.where(xi1 < self._lo, -1, np.where(xi1 > self._hi, 1, 0)).astype(np.int8)
        scale = 1e-13 * np.maximum(1.0, np.abs(xi1))
        on_lo = np.abs(xi1 - self._lo) <= scale
        on_hi = np.abs(xi1 - self._hi) <= scale
        edge = np.flatnonzero(on_lo | on_hi)
        if edge.size:
            loop = self.loop
            plant = x[self._plant].reshape(self._nch, -1)
            xi = loop.xi(plant)[edge]
            dplant = loop.rhs(0.0, x)[self._plant].reshape(self._nch, -1)[edge]
            nu = np.einsum("ck,ck->c", loop.channels.T[edge, -1, :], dplant)
            derivs = np.column_stack([xi[:, 1:], nu])
            tiny = 1e-12 * np.maximum(1.0, np.abs(derivs))
            first = np.argmax(np.abs(derivs) > tiny, axis=1)
            direction = np.sign(derivs[np.arange(edge.size), first])
            up = on_hi[edge] & (direction > 0)
            down = on_lo[edge] & (direction < 0)
            act[edge] = np.where(up, 1, np.where(down, -1, 0))
        return act

    def _regime(self, act: np.ndarray) -> _Regime:
        key = act.tobytes()
        reg = self._systems.get(key)
        self._seen.add(key)
        if reg is not None:
            return reg
        n, C = self._n, self._nch
        free = act == 0
        bound = np.where(act < 0, self._lo, np.where(act > 0, self._hi, 0.0))
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n] = self._A0 + (self._G * free) @ self._C1
        aug[:n, n] = self._c0 + self._G @ bound
        r0 = np.zeros((C, n + 1))
        r0[:, :n] = self._C1
        r1 = r0 @ aug
        r4 = r1 @ aug @ aug @ aug
        balanced, (scale, _) = scipy.linalg.matrix_balance(aug, permute=False, separate=True)
        rho = _spectral_bound(balanced[:n, :n])
        # Free channels watch both bounds; a clipped one the bound it sits beyond.
        sign = np.empty((2, C))
        bnd = np.empty((2, C))
        sign[0] = np.where(act < 0, -1.0, 1.0)
        bnd[0] = np.where(act > 0, self._hi, self._lo)
        sign[1] = np.where(act == 0, -1.0, sign[0])
        bnd[1] = np.where(act == 0, self._hi, bnd[0])
        reg = _Regime(
            key=key,
            act=act.copy(),
            aug=aug,
            rows=np.ascontiguousarray(np.vstack([r0, r1, r4])),
            r0_balanced=r0 * scale[None, :],
            balanced=balanced,
            scale=scale,
            rho=max(rho, 1e-12),
            sign=sign,
            bound=bnd,
            tol=1e-12 * np.maximum(1.0, np.abs(bnd)),
        )
        self._systems[key] = reg
        return reg

    # -- propagators ------------------------------------------------------------------
    def _nodes_for(self, reg: _Regime, length: float) -> int:
        m = max(length * reg.rho / THETA, length / self.max_step_s)
        return max(1, math.ceil(m - 1e-9))

    def _substeps(self, reg: _Regime, dt: float) -> int:
        return max(1, math.ceil(self._nodes_for(reg, dt) / MAX_NODES - 1e-9))

    def _stack(
        self, reg: _Regime, length: float, m: int | None = None, cache: bool = True
    ) -> _Stack:
        if m is None:
            m = self._nodes_for(reg, length)
        key = (reg.key, float(length), m)
        if cache:
            with _CACHE_LOCK:
                st = self._stacks.get(key)
                if st is not None:
                    self._stacks.move_to_end(key)
            if st is not None:
                if key not in self._used:
                    self._used.add(key)
                    self.n_reused += 1
                return st
            self._used.add(key)
        delta = length / m
        E = _expm(reg.balanced * delta, reg.scale)
        E[-1] = 0.0
        E[-1, -1] = 1.0  # the augmented coordinate stays exactly 1
        self.n_expm += 1
        blocks = [_matrix_power(E, m)]
        rows = reg.rows
        for _ in range(m):
            rows = rows @ E
            blocks.append(rows)
        st = _Stack(length=float(length), m=m, delta=delta, P=np.vstack(blocks), E=E)
        if cache:
            with _CACHE_LOCK:
                if key not in self._stacks:
                    self._stack_size[0] += st.P.nbytes + st.E.nbytes
                self._stacks[key] = st
                while self._stack_size[0] > _STACK_BYTES and len(self._stacks) > 1:
                    _, old = self._stacks.popitem(last=False)
                    self._stack_size[0] -= old.P.nbytes + old.E.nbytes
        return st

    # -- checks -----------------------------------------------------------------------
    @staticmethod
    def _flags(reg: _Regime, V: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
        """Per interval between consecutive nodes of ``V`` (nodes, 3, C): sign change, suspect.

        Returns two boolean arrays (intervals, 2, C). Channels whose watched
        functions stay clear of zero over all of ``V`` by the same bounds taken
        over the whole block (smallest value, largest slope, largest fourth
        derivative) are passed without the per-interval test.
        """
        xi, dxi, d4 = V[:, 0], np.abs(V[:, 1]), np.abs(V[:, 2])
        shape = (V.shape[0] - 1, 2, V.shape[2])
        sign, bound, tol = reg.sign, reg.bound, reg.tol
        margin = np.where(sign > 0, xi.min(axis=0) - bound, bound - xi.max(axis=0))
        margin -= dxi.max(axis=0) * (delta / 3.0) + FOURTH_SAFETY * d4.max(axis=0) * (
            delta**4 / 144.0
        )
        near = np.flatnonzero(np.any(margin < -tol, axis=0))
        neg_all = np.zeros(shape, dtype=bool)
        sus_all = np.zeros(shape, dtype=bool)
        if near.size == 0:
            return neg_all, sus_all
        V = V[:, :, near]
        sign, bound, tol = sign[:, near], bound[:, near], tol[:, near]
        xi, dxi, d4 = V[:, 0, None, :], V[:, 1, None, :], np.abs(V[:, 2, None, :])
        F = sign * (xi - bound)
        D = sign * dxi
        Fa, Fb, Da, Db = F[:-1], F[1:], D[:-1], D[1:]
        neg = Fb < -tol
        # Quartic Bernstein coefficients of Hermite(s) − K·s²(δ−s)²/24 on [0, δ]:
        # their minimum bounds the function from below on the interval.
        K = FOURTH_SAFETY * np.maximum(d4[:-1], d4[1:])
        c1 = Fa + Da * (0.25 * delta)
        c3 = Fb - Db * (0.25 * delta)
        c2 = 0.5 * (Fa + Fb) + (Da - Db) * (delta / 6.0) - K * (delta**4 / 144.0)
        low = np.minimum(np.minimum(c1, c3), c2)
        neg_all[:, :, near] = neg
        sus_all[:, :, near] = (low < -tol) & ~neg
        return neg_all, sus_all

    def _node_values(
        self, reg: _Regime, xa: np.ndarray, tail: np.ndarray, m_total: int
    ) -> np.ndarray:
        first = (reg.rows @ xa).reshape(1, 3, -1)
        return np.concatenate([first, tail.reshape(m_total, 3, -1)])

    # -- one step, carefully: on the Taylor series of the exact flow ------------------------
    def _series(self, reg: _Regime, xa: np.ndarray, length: float) -> np.ndarray:
        """Taylor coefficients ``aug^k x / k!`` of the flow from ``xa``, balanced coordinates.

        In balanced coordinates the terms stay of the state's size for
        ``ρ·length`` up to a few (checked by the caller); the series is summed
        until two consecutive terms fall below 10⁻¹⁸ of it.
        """
        z = reg.rho * length
        # Terms needed if ‖B^k‖ grew like ρ^k (k with z^k/k! < 1e-18), then checked.
        K, term = 1, z
        while term > 1e-18 or K < 4:
            K += 1
            term *= z / K
        terms = np.empty((K + 1, xa.size))
        terms[0] = xa / reg.scale
        top = max(float(np.abs(terms[0]).max()), 1e-300)
        B = reg.balanced
        done = 0
        while True:
            for k in range(done + 1, K + 1):
                np.dot(B, terms[k - 1], out=terms[k])
                terms[k] *= 1.0 / k
            done = K
            tail = float(np.abs(terms[K]).max()) * length**K
            if tail <= 1e-18 * top or K >= 400:
                return terms
            more = np.empty((K + 9, xa.size))  # the transient grew: more terms
            more[: K + 1] = terms
            terms, K = more, K + 8

    def _walk(self, reg: _Regime, xa: np.ndarray, length: float) -> tuple[float | None, np.ndarray]:
        """Advance ``xa`` by ``length`` (ρ·length ≤ 4): ``(None, end)`` or ``(t, x(t))`` past a switch.

        The flow over the step is one Taylor series, so ``ξ_1`` of every channel
        is a polynomial in time: nodes, refinement and the root of a crossing
        cost no further matrix exponential.
        """
        W = self._series(reg, xa, length)
        coef = reg.r0_balanced @ W.T  # (C, K+1): ξ_1(s) = Σ_k coef_k s^k
        k = np.arange(coef.shape[1], dtype=float)
        d1 = coef[:, 1:] * k[1:]
        d4 = (
            coef[:, 4:] * (k * (k - 1) * (k - 2) * (k - 3))[4:]
            if coef.shape[1] > 4
            else coef[:, :1] * 0
        )

        def values(s: np.ndarray) -> np.ndarray:
            powers = s[:, None] ** np.arange(coef.shape[1])[None, :]
            out = np.empty((s.size, 3, coef.shape[0]))
            out[:, 0] = powers @ coef.T
            out[:, 1] = powers[:, : d1.shape[1]] @ d1.T
            out[:, 2] = powers[:, : d4.shape[1]] @ d4.T
            return out

        def scan(a: float, b: float, m: int, depth: int) -> float | None:
            s = np.linspace(a, b, m + 1)
            neg, sus = self._flags(reg, values(s), (b - a) / m)
            bad_neg = neg.reshape(m, -1).any(axis=1)
            bad_sus = sus.reshape(m, -1).any(axis=1)
            for j in np.flatnonzero(bad_neg | bad_sus):
                if bad_sus[j] and depth < MAX_DEPTH:
                    self.n_refined += 1
                    t = scan(float(s[j]), float(s[j + 1]), REFINE, depth + 1)
                    if t is not None:
                        return t
                if bad_neg[j]:
                    t = self._root(reg, coef, neg[j], float(s[j]), float(s[j + 1]))
                    if t is not None:
                        return t
            return None

        tau = scan(0.0, length, self._nodes_for(reg, length), 0)
        t = length if tau is None else min(tau + self._nudge, length)
        out = (t ** np.arange(W.shape[0]) @ W) * reg.scale
        out[-1] = 1.0
        return (None if tau is None else t), out

    @staticmethod
    def _root(reg: _Regime, coef: np.ndarray, neg: np.ndarray, a: float, b: float) -> float | None:
        """The earliest zero in (a, b] of the watched functions flagged in ``neg`` (2, C).

        The polynomial is sampled on a grid first, so the earliest of several
        crossings is taken and a function that starts on its bound (``F(a) = 0``,
        moving to the side ``active`` chose) is followed until it returns.
        """
        best, found = b, False
        for f, c in zip(*np.nonzero(neg), strict=True):
            p = reg.sign[f, c] * coef[c]
            p[0] -= reg.sign[f, c] * reg.bound[f, c]
            rev = p[::-1].copy()
            rev_list = rev.tolist()

            def poly(x: Any, rev: np.ndarray = rev, rev_list: list[float] = rev_list) -> Any:
                if isinstance(x, float):  # Horner on floats, for the root finder
                    acc = 0.0
                    for c_k in rev_list:
                        acc = acc * x + c_k
                    return acc
                return np.polyval(rev, x)

            tol = float(reg.tol[f, c])
            lo, hi = a, best
            tau = None
            for _ in range(6):
                grid = np.linspace(lo, hi, 33)
                v = poly(grid)
                if v[0] < -tol:
                    tau = lo  # already beyond the bound: the switch is now
                    break
                below = np.flatnonzero(v < -tol)
                if below.size == 0:
                    break  # no crossing before the earliest one found so far
                j = int(below[0])
                if v[j - 1] > 0.0:
                    tau = optimize.brentq(
                        poly, grid[j - 1], grid[j], xtol=1e-14 * max(b, 1.0), rtol=1e-15
                    )
                    break
                lo, hi = grid[j - 1], grid[j]  # starts on the bound and dips at once: look closer
            else:
                tau = lo
            if tau is not None and (tau < best or not found):
                best, found = tau, True
        return best if found else None

    def _finish(self, xa: np.ndarray, h: float) -> np.ndarray:
        """``xa`` advanced by ``h`` through any number of switches (the careful path)."""
        t = 0.0
        for _ in range(10_000):
            rest = h - t
            if rest <= 1e-15 * max(h, 1.0):
                return xa
            reg = self._regime(self.active(xa[:-1]))
            piece = min(rest, 4.0 / reg.rho)
            tau, xa = self._walk(reg, xa, piece)
            if tau is None:
                t += piece
            else:
                self.n_switches += 1
                t += tau
        raise _Diverged("the projections switch without end within one step")

    def advance(self, x: np.ndarray, h: float) -> np.ndarray:
        """The state after ``h`` seconds from ``x``, switches included."""
        xa = np.append(np.asarray(x, dtype=float), 1.0)
        reg = self._regime(self.active(xa[:-1]))
        pieces = self._substeps(reg, h)
        self._nudge = 1e-12 * max(h / pieces, 1.0)
        for _ in range(pieces):
            xa = self._finish(xa, h / pieces)
        return xa[:-1]

    # -- whole runs ---------------------------------------------------------------------
    def run(
        self, x0: np.ndarray, t_eval: np.ndarray, limit: float,
        stop: Callable[[np.ndarray, np.ndarray], int | None] | None = None,
        progress: Callable[[float], None] | None = None,
    ) -> tuple[int, np.ndarray, str | None]:  # fmt: skip
        """States at ``t_eval`` from ``x0``: ``(samples done, states, divergence message)``."""
        n = self._n
        n1 = n + 1
        T = t_eval.size
        states = np.empty((T, n))
        states[0] = x0
        xa = np.empty(n1)
        xa[:n] = x0
        xa[n] = 1.0
        dts = np.diff(t_eval)
        if T > 1 and np.allclose(dts, dts[0], rtol=1e-9, atol=0.0):
            # An even grid: one step length for all (linspace's spacings differ in the
            # last bits), so that every active set needs one propagator.
            dts[:] = (t_eval[-1] - t_eval[0]) / (T - 1)
        k = 0
        block = 32
        while k < T - 1:
            dt = float(dts[k])
            reg = self._regime(self.active(xa[:n]))
            sub = self._substeps(reg, dt)
            h = dt / sub
            self._nudge = 1e-12 * max(h, 1.0)
            st = self._stack(reg, h)
            same = np.abs(dts[k : k + block] - dt) <= 1e-9 * dt
            nsamp = int(np.argmin(same)) if not same.all() else int(same.size)
            nsteps = nsamp * sub
            Z = np.empty((nsteps, st.P.shape[0]))
            prev = xa
            for j in range(nsteps):
                np.dot(st.P, prev, out=Z[j])
                prev = Z[j, :n1]
            V = self._node_values(reg, xa, Z[:, n1:], nsteps * st.m)
            neg, sus = self._flags(reg, V, st.delta)
            bad = (neg | sus).reshape(nsteps * st.m, -1).any(axis=1)
            ok_steps = int(np.argmax(bad)) // st.m if bad.any() else nsteps
            big = ~np.all(np.abs(Z[:ok_steps, :n]) < limit, axis=1)
            blown = int(np.argmax(big)) if big.any() else None
            if blown is not None:
                ok_steps = blown
            ok = ok_steps // sub
            if ok:
                states[k + 1 : k + 1 + ok] = Z[sub - 1 : ok * sub : sub, :n]
                xa = Z[ok * sub - 1, :n1].copy()
                stopped = self._report(t_eval, states, k + 1, k + 1 + ok, stop, progress)
                if stopped is not None:
                    return stopped + 1, states, None
                k += ok
            if blown is not None and ok == blown // sub:
                if k < T - 1:
                    return (
                        k + 1,
                        states,
                        (
                            f"stopped at t = {t_eval[k]:.6g} s: the state exceeded {limit:.3g} in magnitude"
                        ),
                    )
            if k >= T - 1:
                break
            if ok < nsamp:
                # A flagged (or diverging) step in the next sample: take it carefully.
                try:
                    for _ in range(sub):
                        xa = self._finish(xa, h)
                        if not np.all(np.abs(xa[:n]) < limit):
                            raise _Diverged(f"the state exceeded {limit:.3g} in magnitude")
                except _Diverged as exc:
                    return k + 1, states, f"stopped at t = {t_eval[k]:.6g} s: {exc}"
                states[k + 1] = xa[:n]
                stopped = self._report(t_eval, states, k + 1, k + 2, stop, progress)
                if stopped is not None:
                    return stopped + 1, states, None
                k += 1
                block = 32
            else:
                block = min(2 * block, 1024)
        return T, states, None

    @staticmethod
    def _report(
        t_eval: np.ndarray, states: np.ndarray, start: int, stop_at: int,
        stop: Callable[[np.ndarray, np.ndarray], int | None] | None,
        progress: Callable[[float], None] | None,
    ) -> int | None:  # fmt: skip
        """Progress calls for samples ``start … stop_at−1``; the first converged one, if any."""
        hit = None
        if stop is not None:
            first = stop(t_eval[start:stop_at], states[start:stop_at])
            if first is not None:
                hit = start + first
        if progress is not None:
            for i in range(start, stop_at if hit is None else hit + 1):
                progress(float(t_eval[i]))
        return hit


def _integrate_exact(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, max_step_s: float | None,
    stop: Callable[[np.ndarray, np.ndarray], int | None] | None,
    progress: Callable[[float], None] | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:  # fmt: skip
    stepper = PiecewiseAffineStepper(loop, max_step_s)
    limit = BLOW_UP * (1.0 + float(np.max(np.abs(x0))))
    n_done, states, diverged = stepper.run(x0, t_eval, limit, stop, progress)
    stats: dict[str, Any] = {
        "method": "exact",
        "switches": stepper.n_switches,
        "matrix_exponentials": stepper.n_expm + stepper.n_reused,
        "reused_propagators": stepper.n_reused,
        "active_sets": len(stepper._seen),
        "refined_intervals": stepper.n_refined,
    }
    if diverged is not None:
        stats["diverged"] = diverged
    return t_eval[:n_done], states[:n_done], stats


# -- explicit integration of large systems ----------------------------------------------------
class _ChainSystem:
    """The closed loop of a scalar affine game in chain coordinates, for a batch of variants.

    For games with n = l = m = 1 (the dispatch game), each channel's plant state
    is mapped exactly to ``s = (ξ_1 … ξ_r, ζ)``: the chain coordinates
    ``ξ = T x + t_d·d`` of the wrapping and the zero-dynamics coordinates
    ``ζ = Z x`` (Z spans the complement of T's rows). Under the linearizing
    feedback the chain is exact, ``ξ_k' = ξ_(k+1)``, ``ξ_r' = ν``, and
    ``ζ' = F s + h ν + c``. With the Laplacian applied to whole (B, N) blocks the
    right-hand side costs three sparse products and a few vector operations,
    several times less than the assembled sparse system. ``B`` variants that
    share the plants' dynamics, the limits, the graph and the gains (demand and
    cost coefficients may differ) are integrated as one system.

    Coefficient arrays have shape (N,) or (B, N).
    """

    def __init__(
        self, loop: ClosedLoop, demand: np.ndarray | None = None, g0: np.ndarray | None = None,
        gy: np.ndarray | None = None, ge: np.ndarray | None = None, row: np.ndarray | None = None,
        row_d: np.ndarray | None = None, phi: np.ndarray | None = None,
        phi0: np.ndarray | None = None,
    ):  # fmt: skip
        game, ch, gains = loop.game, loop.channels, loop.gains
        N = game.n_players
        y0 = np.zeros((N, 1))
        e0 = np.zeros((N, 1))
        self.N, self.r, self.nx = N, ch.order, ch.n_states
        self.nz = self.nx - self.r
        dist = ch.dist if demand is None else np.asarray(demand, dtype=float)
        self.B = 1 if dist.ndim == 1 else dist.shape[0]
        dist = np.broadcast_to(dist, (self.B, N))

        def coef(value: np.ndarray | None, default: np.ndarray) -> np.ndarray:
            return np.asarray(default if value is None else value, dtype=float)

        self.g0 = coef(g0, game.grad(y0, e0)[:, 0])
        self.gy1 = 1.0 - coef(gy, game.grad_y(y0, e0)[:, 0, 0])
        self.ge = coef(ge, game.grad_eta(y0, e0)[:, 0, 0])
        self.row = coef(row, game.rows.A[:, 0, 0])
        self.row_d = coef(row_d, game.rows.d[:, 0])
        self.phi = N * coef(phi, game.phi_y(y0)[:, 0, 0])
        self.phi0 = N * coef(phi0, game.phi(y0)[:, 0])
        self.lo, self.hi = loop._lo, loop._hi
        self.K = gains.K
        self.consensus_gain = gains.consensus_gain
        self.inv_eps = 1.0 / gains.epsilon
        # Chain and zero-dynamics coordinates, per channel: ζ are plant states themselves
        # (those a pivoted QR of T leaves out, ω for the turbine-governor family), so
        # that their dynamics stay sparse; an orthogonal complement of T's rows if that
        # basis is ill-conditioned for some unit.
        T = ch.T
        Z = np.zeros((N, self.nz, self.nx))
        if self.nz:
            piv = scipy.linalg.qr(T[0], pivoting=True, mode="r")[1]
            for j, state in enumerate(sorted(piv[self.r :])):
                Z[:, j, state] = 1.0
        S = np.concatenate([T, Z], axis=1)
        if self.nz and not np.all(np.linalg.cond(S) < 1e8):
            Z = np.linalg.svd(T)[2][:, self.r :, :]  # rows orthogonal to T's
            S = np.concatenate([T, Z], axis=1)
        self.S = S
        self.Sinv = np.linalg.inv(S)
        fb = ch.B / ch.g[:, None]  # (N, nx)
        Acl = ch.A - np.einsum("ci,cj->cij", fb, ch.f_x)
        self.Fz = np.einsum("czi,cij,cjk->czk", Z, Acl, self.Sinv)  # (N, nz, nx)
        self.hz = np.einsum("czi,ci->cz", Z, fb)
        ez = np.einsum("czi,ci->cz", Z, ch.E - fb * ch.f_d[:, None])
        # c_z = Z(E − B f_d/g)·d − F_z·s_d with s_d = [t_d·d; 0]
        self.cz_coef = ez - np.einsum("czk,ck->cz", self.Fz[:, :, : self.r], ch.t_d)
        self.t_d = ch.t_d
        self.dist = dist
        self.cz = self.cz_coef[None, :, :] * dist[:, :, None]  # (B, N, nz)
        self.cz = np.ascontiguousarray(np.moveaxis(self.cz, 2, 0))  # (nz, B, N)
        self.hz_t = np.ascontiguousarray(self.hz.T)  # (nz, N)
        self.Fz_t = np.ascontiguousarray(np.moveaxis(self.Fz, 0, 2))  # (nz, nx, N)
        # Terms of the zero dynamics that vanish (up to rounding of the transform).
        big = np.max(np.abs(self.Fz_t), axis=(1, 2), keepdims=True) if self.nz else 0.0
        self._fz_terms = [
            [
                k
                for k in range(self.nx)
                if np.max(np.abs(self.Fz_t[j, k])) > 1e-13 * float(big[j, 0, 0])
            ]
            for j in range(self.nz)
        ]
        for j in range(self.nz):
            for k in range(self.nx):
                if k not in self._fz_terms[j]:
                    self.Fz_t[j, k] = 0.0
        L = loop.L
        coupling = loop.LT if gains.estimator == "transpose" else loop.L
        if N <= 64:
            self._L = L.toarray().T.copy()
            self._Lc = coupling.toarray().T.copy()
            self._dense = True
        else:
            self._L = sp.csr_array(L)
            self._Lc = sp.csr_array(coupling)
            self._dense = False
        self.nb = self.nx + 4
        self.size = self.nb * self.B * N
        self._tmp = np.empty((self.B, N))

    def _lap(self, M: Any, X: np.ndarray) -> np.ndarray:
        if self._dense:
            return X @ M
        if self.B == 1:
            return (M @ X[0])[None, :]
        return (M @ X.T).T

    def from_loop_state(self, x: np.ndarray) -> np.ndarray:
        """Loop-layout states (…, size_loop) of every variant → flat chain state (B·…)."""
        x = np.broadcast_to(x, (self.B, x.shape[-1]))
        N, nx = self.N, self.nx
        plant = x[:, : N * nx].reshape(self.B, N, nx)
        s = np.einsum("cij,bcj->bci", self.S, plant)
        s[:, :, : self.r] += self.t_d[None] * self.dist[:, :, None]
        rest = x[:, N * nx :].reshape(self.B, 4, N)
        out = np.empty((self.nb, self.B, N))
        out[: self.nx] = np.moveaxis(s, 2, 0)
        out[self.nx :] = np.moveaxis(rest, 1, 0)
        return out.ravel()

    def to_loop_state(self, X: np.ndarray) -> np.ndarray:
        """Flat chain state → loop-layout states, shape (B, size_loop)."""
        X = X.reshape(self.nb, self.B, self.N)
        s = np.moveaxis(X[: self.nx], 0, 2).copy()  # (B, N, nx)
        s[:, :, : self.r] -= self.t_d[None] * self.dist[:, :, None]
        plant = np.einsum("cij,bcj->bci", self.Sinv, s)
        rest = np.moveaxis(X[self.nx :], 0, 1)  # (B, 4, N)
        return np.concatenate([plant.reshape(self.B, -1), rest.reshape(self.B, -1)], axis=1)

    def outputs(self, X: np.ndarray) -> np.ndarray:
        """``y`` of every variant, (B, N)."""
        return np.clip(X.reshape(self.nb, self.B, self.N)[0], self.lo, self.hi)

    def block(self, X: np.ndarray, name: str) -> np.ndarray:
        X = X.reshape(self.nb, self.B, self.N)
        return X[self.nx + ("mu", "z", "eta", "w").index(name)]

    def rhs(self, X: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``dX/dt`` (flat), written into ``out`` if given (no large allocation per call)."""
        r, nx = self.r, self.nx
        X = X.reshape(self.nb, self.B, self.N)
        flat = np.empty(X.size) if out is None else out
        out = flat.reshape(self.nb, self.B, self.N)
        tmp = self._tmp
        xi1 = X[0]
        mu, z, eta, w = X[nx], X[nx + 1], X[nx + 2], X[nx + 3]
        y = np.maximum(xi1, self.lo)
        np.minimum(y, self.hi, out=y)
        # ν = −K·ξ + y − (g0 + gy·y + ge·η) − A_i μ
        nu = out[r - 1]
        np.multiply(self.gy1, y, out=nu)
        nu -= self.g0
        for k in range(r):
            np.multiply(X[k], self.K[k], out=tmp)
            nu -= tmp
        np.multiply(self.ge, eta, out=tmp)
        nu -= tmp
        np.multiply(self.row, mu, out=tmp)
        nu -= tmp
        if r > 1:
            out[: r - 1] = X[1:r]
        for j in range(self.nz):
            dz = out[r + j]
            np.multiply(self.hz_t[j], nu, out=dz)
            dz += self.cz[j]
            for k in self._fz_terms[j]:
                np.multiply(self.Fz_t[j, k], X[k], out=tmp)
                dz += tmp
        Lmu = self._lap(self._L, mu)
        np.add(eta, w, out=tmp)
        Lew = self._lap(self._L, tmp)
        dmu = out[nx]
        np.multiply(self.row, y, out=dmu)
        dmu -= self.row_d
        dmu -= z
        np.multiply(Lmu, self.consensus_gain, out=out[nx + 1])
        dmu -= out[nx + 1]
        deta = out[nx + 2]
        np.multiply(self.phi, y, out=deta)
        deta += self.phi0
        deta -= eta
        deta -= Lew
        deta *= self.inv_eps
        np.multiply(self._lap(self._Lc, eta), self.inv_eps, out=out[nx + 3])
        return flat


_CHUNK = 16384  # vector operations of a step run chunk by chunk, in cache


def _bs3(
    fun: Callable[[np.ndarray, np.ndarray], np.ndarray], x0: np.ndarray, t_eval: np.ndarray,
    rtol: float, atol: np.ndarray, observe: Callable[[int, np.ndarray], bool],
    max_steps: int = 10_000_000, groups: tuple[int, int] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Bogacki–Shampine 3(2) with FSAL, PI step control and cubic Hermite output.

    ``fun(x, out)`` writes ``dx/dt`` into ``out``. A step is accepted when the
    RMS over the components of ``err_i / (atol_i + rtol·|x_i|)`` is at most 1
    (``|x_i|`` refreshed every few steps). ``observe(i, x)`` receives the state
    at ``t_eval[i]`` and returns True to stop. All work arrays are allocated
    once; for large systems the vector arithmetic of a step costs as much as
    the three evaluations of ``fun``, so it is kept to 15 passes over the state
    (in cache-sized chunks). ``groups = (B, m)``: the state is ``(blocks, B, m)``,
    B independent systems, and the error test takes the largest of their RMS
    norms (each system as accurate as on its own).
    """
    n = x0.size
    x = np.array(x0, dtype=float)
    x_new, tmp, xs, dx = (np.empty(n) for _ in range(4))
    k1, k2, k3, k4 = (np.empty(n) for _ in range(4))
    chunks = [slice(i, min(i + _CHUNK, n)) for i in range(0, n, _CHUNK)]
    e_buf = np.empty(min(n, _CHUNK))
    e_all = np.empty(n) if groups is not None else None
    inv_scale = np.empty(n)
    t, t_end, T = float(t_eval[0]), float(t_eval[-1]), t_eval.size
    fun(x, k1)
    nfev, steps, rejected = 1, 0, 0
    if observe(0, x):
        return {"nfev": nfev, "steps": steps, "rejected": rejected, "stopped_at": 0}

    def refresh_scale() -> None:
        np.abs(x, out=inv_scale)
        np.multiply(inv_scale, rtol, out=inv_scale)
        np.add(inv_scale, atol, out=inv_scale)
        np.reciprocal(inv_scale, out=inv_scale)

    refresh_scale()
    d0 = float(np.sqrt(np.mean((x * inv_scale) ** 2)))
    d1 = float(np.sqrt(np.mean((k1 * inv_scale) ** 2)))
    h = 0.01 * d0 / d1 if d0 > 1e-5 and d1 > 1e-5 else 1e-6
    h = min(h, t_end - t)
    err_old = 1e-4
    i = 1
    while i < T:
        if steps + rejected >= max_steps:
            raise DispatchError(
                "the explicit integrator exceeded its step budget", field="simulation"
            )
        last = t + h >= t_end - 1e-12 * max(1.0, abs(t_end))
        if last:
            h = t_end - t
        for c in chunks:
            np.multiply(k1[c], 0.5 * h, out=tmp[c])
            tmp[c] += x[c]
        fun(tmp, k2)
        for c in chunks:
            np.multiply(k2[c], 0.75 * h, out=tmp[c])
            tmp[c] += x[c]
        fun(tmp, k3)
        for c in chunks:  # dx = h (2/9 k1 + 1/3 k2 + 4/9 k3), x_new = x + dx
            d, w = dx[c], e_buf[: c.stop - c.start]
            np.multiply(k1[c], 2.0 / 9.0 * h, out=d)
            np.multiply(k2[c], h / 3.0, out=w)
            d += w
            np.multiply(k3[c], 4.0 / 9.0 * h, out=w)
            d += w
            np.add(x[c], d, out=x_new[c])
        fun(x_new, k4)
        nfev += 3
        # err = h(5/72 k1 − 1/12 k2 − 1/9 k3 + 1/8 k4) = [h/2 (k1 + k4) − dx] / 4
        acc = 0.0
        for c in chunks:
            e = e_buf[: c.stop - c.start]
            np.add(k1[c], k4[c], out=e)
            e *= 0.5 * h
            e -= dx[c]
            e *= inv_scale[c]
            if e_all is None:
                acc += float(np.dot(e, e))
            else:
                np.multiply(e, e, out=e_all[c])
        if e_all is None or groups is None:
            en = 0.25 * math.sqrt(acc / n)
        else:
            per = e_all.reshape(-1, groups[0], groups[1]).sum(axis=(0, 2))
            en = 0.25 * math.sqrt(float(np.max(per)) * groups[0] / n)
        if not math.isfinite(en):
            en = math.inf
        if en <= 1.0:
            steps += 1
            t_new = t_end if last else t + h
            while i < T and (t_eval[i] <= t_new or last):
                th = (t_eval[i] - t) / h if h > 0 else 1.0
                th2, th3 = th * th, th * th * th
                np.multiply(x, 2 * th3 - 3 * th2 + 1, out=xs)
                np.multiply(k1, (th3 - 2 * th2 + th) * h, out=tmp)
                xs += tmp
                np.multiply(x_new, 3 * th2 - 2 * th3, out=tmp)
                xs += tmp
                np.multiply(k4, (th3 - th2) * h, out=tmp)
                xs += tmp
                if observe(i, xs):
                    return {"nfev": nfev, "steps": steps, "rejected": rejected, "stopped_at": i}
                i += 1
            t = t_new
            x, x_new = x_new, x
            k1, k4 = k4, k1
            if steps % 8 == 0:
                refresh_scale()
            fac = 5.0 if en == 0.0 else 0.9 * en ** (-0.7 / 3.0) * err_old ** (0.4 / 3.0)
            h *= min(5.0, max(0.2, fac))
            err_old = max(en, 1e-4)
        else:
            rejected += 1
            h *= max(0.2, 0.9 * en ** (-1.0 / 3.0)) if math.isfinite(en) else 0.2
            if h <= 1e-14 * max(1.0, abs(t)):
                raise _Diverged(f"the step size vanished at t = {t:.6g} s")
    return {"nfev": nfev, "steps": steps, "rejected": rejected}


def _block_atol(
    x0: np.ndarray, x_ref: np.ndarray | None, rtol: float, blocks: np.ndarray
) -> np.ndarray:
    """Absolute tolerance per state: ``rtol·10⁻³`` of its block's largest typical value (≥ 1).

    States that pass through zero (the chain's derivatives, the estimator's
    integral w) are held to this floor. The last block (w, the integral of the
    estimator's error, whose own error accumulates) gets 10⁻⁴: with 10⁻³ its
    error reached ~8e-5 of its scale against a tight solve.
    """
    typ = np.abs(x0) if x_ref is None else np.maximum(np.abs(x0), np.abs(x_ref))
    last = int(blocks.max())
    top = np.zeros(last + 1)
    np.maximum.at(top, blocks, typ)
    factor = np.full(last + 1, 1e-3)
    factor[last] = 1e-4
    return rtol * (factor * np.maximum(top, 1.0))[blocks]


def _integrate_explicit(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, rtol: float, atol: float | None,
    x_ref: np.ndarray | None, stop: Callable[[np.ndarray, np.ndarray], int | None] | None,
    progress: Callable[[float], None] | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:  # fmt: skip
    """Bogacki–Shampine 3(2) on the chain coordinates (scalar games) or the split system."""
    game = loop.game
    chain = None
    if game.n_strategy == 1 and game.n_rows == 1 and game.n_aggregate == 1:
        chain = _ChainSystem(loop)
        # The chain form rests on the exactness of the wrapping; check it here.
        rng = np.random.default_rng(0)
        for x in (x0, x0 + rng.standard_normal(x0.size)):
            ref = loop.affine_split.rhs(x)
            X = chain.from_loop_state(x)
            got = chain.to_loop_state(X + chain.rhs(X))[0] - chain.to_loop_state(X)[0]
            if not np.allclose(
                got, ref, rtol=1e-6, atol=1e-6 * max(1.0, float(np.max(np.abs(ref))))
            ):
                chain = None
                break
    if chain is not None:
        fun: Callable[[np.ndarray, np.ndarray], np.ndarray] = chain.rhs
        y0 = chain.from_loop_state(x0)
        yref = None if x_ref is None else chain.from_loop_state(x_ref)

        def to_state(y: np.ndarray) -> np.ndarray:
            return chain.to_loop_state(y)[0]

        form = "chain"
        blocks = np.repeat(np.arange(chain.nb), chain.B * chain.N)
    else:
        split = loop.affine_split
        y0, yref = x0, x_ref

        def fun(x: np.ndarray, out: np.ndarray) -> np.ndarray:
            out[:] = split.rhs(x)
            return out

        def to_state(y: np.ndarray) -> np.ndarray:
            return y

        form = "split"
        lay = loop.layout
        blocks = np.concatenate(
            [np.tile(np.arange(lay.n_states), lay.n_channels)]
            + [
                np.full(s.stop - s.start, lay.n_states + j)
                for j, s in enumerate((lay.mu, lay.z, lay.eta, lay.w))
            ]
        )
    atol_v = _block_atol(y0, yref, rtol, blocks) if atol is None else np.full(y0.size, float(atol))
    states = np.empty((t_eval.size, x0.size))
    limit = BLOW_UP * (1.0 + float(np.max(np.abs(x0))))
    info: dict[str, Any] = {"done": 0}

    def observe(i: int, y: np.ndarray) -> bool:
        x = to_state(y)
        states[i] = x
        info["done"] = i + 1
        if not np.all(np.abs(x) < limit):
            info["diverged"] = (
                f"stopped at t = {t_eval[i]:.6g} s: the state exceeded {limit:.3g} in magnitude"
            )
            return True
        if i and progress is not None:
            progress(float(t_eval[i]))
        return bool(
            i and stop is not None and stop(t_eval[i : i + 1], states[i : i + 1]) is not None
        )

    try:
        run = _bs3(fun, y0, t_eval, rtol, atol_v, observe)
    except _Diverged as exc:
        run = {"nfev": -1}
        info["diverged"] = str(exc)
    n = info["done"]
    stats: dict[str, Any] = {"method": "explicit", "scheme": "Bogacki-Shampine 3(2)", "form": form,
                             "rtol": rtol, **{k: v for k, v in run.items() if k != "stopped_at"}}  # fmt: skip
    if "diverged" in info:
        stats["diverged"] = info["diverged"]
    return t_eval[:n], states[:n], stats


def _integrate_ode(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, method: str, rtol: float, atol: float,
    stop: Callable[[np.ndarray, np.ndarray], int | None] | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:  # fmt: skip
    kwargs: dict[str, Any] = {}
    if loop.game.affine:
        split = loop.affine_split

        def fun(t: float, x: np.ndarray) -> np.ndarray:
            return split.rhs(x)

        if method in {"Radau", "BDF", "LSODA"}:
            cache: dict[bytes, sp.csc_matrix] = {}

            def jac(t: float, x: np.ndarray) -> sp.csc_matrix:
                act = loop.active_set(x)
                key = act.tobytes()
                if key not in cache:
                    cache[key] = sp.csc_matrix(loop.affine_system(act)[0])
                return cache[key]

            kwargs["jac"] = jac if method != "LSODA" else (lambda t, x: jac(t, x).toarray())
    else:
        fun = loop.rhs
    events = None
    if stop is not None:

        def converged_event(t: float, x: np.ndarray) -> float:
            return -1.0 if stop(np.array([t]), x[None, :]) is not None else 1.0

        converged_event.terminal = True  # type: ignore[attr-defined]
        events = converged_event
    sol = integrate.solve_ivp(
        fun, (float(t_eval[0]), float(t_eval[-1])), x0, method=method, t_eval=t_eval,
        rtol=rtol, atol=atol, events=events, **kwargs,
    )  # fmt: skip
    if sol.status < 0:
        raise DispatchError(f"the ODE solver failed: {sol.message}", field="simulation.method")
    stats = {"method": method, "nfev": int(sol.nfev), "njev": int(sol.njev), "nlu": int(sol.nlu)}
    return sol.t, sol.y.T, stats


def _choose_method(loop: ClosedLoop) -> str:
    """``"exact"`` for small affine loops, ``"explicit"`` for large ones, else ``"BDF"``."""
    if not loop.game.affine:
        return "BDF"
    return "exact" if loop.layout.size <= EXACT_MAX_STATES else "explicit"


def simulate(
    scenario: Any = None,
    *,
    horizon_s: float | None = None,
    samples: int | None = None,
    estimator: str | None = None,
    gains: Gains | dict[str, Any] | None = None,
    method: str = "auto",
    rtol: float | None = None,
    atol: float | None = None,
    max_step_s: float | None = 0.05,
    stop_early: bool = False,
    tolerance: float = 1e-4,
    plant: str = "physical",
    progress: Callable[[float, float], None] | None = None,
    **overrides: Any,
) -> SimulationResult:
    """Simulate the units under the distributed strategy-updating rule.

    Parameters
    ----------
    scenario : Scenario, str, path, DataFrame or None
        Anything :func:`dispatch.load_scenario` accepts (None: the seed case).
    horizon_s : float, optional
        Simulated time; default: the scenario's, else the stability report's
        :meth:`~dispatch.control.stability.StabilityReport.suggested_horizon_s`.
    samples : int, optional
        Output samples, evenly spaced from 0 to the horizon (default 1001).
    estimator : {"transpose", "paper"}, optional
        Overrides the controller's aggregate estimator.
    gains : Gains or dict, optional
        Overrides the scenario's controller; without either, gains are chosen
        automatically (:func:`dispatch.control.stability.choose_gains`).
    method : {"auto", "exact", "explicit", "Radau", "BDF", "LSODA", "RK45", "RK23", "DOP853"}
        ``"exact"``: piecewise matrix exponentials with located switches
        (affine games); ``"explicit"``: Bogacki–Shampine 3(2) on the exact
        chain coordinates of the wrapped plants (affine games; the large-system
        path); the others are ``scipy.integrate.solve_ivp`` methods. ``"auto"``
        takes ``"exact"`` for affine games of up to ``EXACT_MAX_STATES`` states,
        ``"explicit"`` for larger affine games and ``"BDF"`` otherwise.
    rtol, atol : float, optional
        Tolerances of the integrators (the exact method needs none). Defaults:
        1e-8 and 1e-10 for the ``solve_ivp`` methods; for ``"explicit"``
        ``rtol = 1e-5`` and per state ``atol = 10⁻³·rtol`` (w: 10⁻⁴·rtol) of the
        largest typical value (initial or equilibrium) of its block.
    max_step_s : float or None
        Exact method: the longest interval between two switch checks inside a
        step (None: only the spectral bound applies).
    stop_early : bool
        Stop once converged (see ``tolerance``).
    tolerance : float
        Convergence criterion: ``max|y(T) − y*|``, ``max|μ_i(T) − μ*|`` and
        ``|Σy − Σd|`` all at most this (MW, $/MWh, MW).
    plant : {"physical", "chain"}
        Simulate the physical plants (default) or bare integrator chains.
    progress : callable, optional
        Called as ``progress(t_s, horizon_s)`` after each output sample.
    **overrides
        Scenario overrides (``p0=``, ``a=``, …).

    Returns
    -------
    SimulationResult
        Its stability report is computed on first access (the run does not wait
        for it), unless the horizon is taken from it.

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.simulate(horizon_s=60, samples=61)
    >>> r.converged
    True
    """
    if method not in METHODS:
        raise DispatchError(
            f"unknown method {method!r}; use one of {', '.join(METHODS)}", field="method"
        )
    if not isinstance(scenario, Scenario) or overrides:
        scenario = load_scenario(scenario, **overrides)
    from dispatch.control.stability import stability_report_for_loop
    from dispatch.market.equilibrium import equilibrium_of_game

    choice_report: StabilityReport | None = None
    if gains is None and scenario.controller is None:
        from dispatch.control.stability import choose_gains

        choice = choose_gains(scenario)
        gains_used, source, choice_report = choice.gains, "automatic", choice.report
    else:
        gains_used, source = resolve_gains(scenario, gains)
    if estimator is not None and estimator != gains_used.estimator:
        gains_used = Gains(
            gains_used.order, gains_used.k, gains_used.consensus_gain, gains_used.epsilon, estimator
        )
        choice_report = None
    loop = build_closed_loop(scenario, gains_used, plant)
    reference = equilibrium_of_game(loop.game)
    if choice_report is not None and plant == "physical":
        report: StabilityReport = choice_report
    else:
        report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    if horizon is None:
        horizon = report.suggested_horizon_s(tolerance=tolerance)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    for name, value in (("horizon_s", horizon), ("samples", n_samples)):
        if not np.isfinite(value) or value <= 0 or (name == "samples" and value < 2):
            raise DispatchError(f"{value!r} is not a valid {name}", field=f"simulation.{name}")
    t_eval = np.linspace(0.0, float(horizon), int(n_samples))
    x0 = loop.initial_state()
    y_star = reference.y.ravel()
    mu_star = np.atleast_1d(reference.multiplier)
    lay = loop.layout
    C1 = loop.channels.C
    lo, hi = loop._lo, loop._hi
    rows = loop.game.rows
    N, n, l = lay.n_players, loop.game.n_strategy, lay.n_rows

    def first_converged(t: np.ndarray, X: np.ndarray) -> int | None:
        """Index of the first state of X (k, size) within 0.1·tolerance of the reference."""
        plant_x = X[:, lay.plant].reshape(X.shape[0], lay.n_channels, lay.n_states)
        y = np.clip(np.einsum("ck,tck->tc", C1, plant_x), lo, hi)
        mu = X[:, lay.mu].reshape(X.shape[0], N, l)
        balance = np.einsum("iln,tin->tl", rows.A, y.reshape(-1, N, n)) - rows.rhs
        ok = (
            (np.max(np.abs(y - y_star), axis=1) <= 0.1 * tolerance)
            & (np.max(np.abs(mu - mu_star), axis=(1, 2)) <= 0.1 * tolerance)
            & (np.max(np.abs(balance), axis=1) <= 0.1 * tolerance)
        )
        return int(np.argmax(ok)) if ok.any() else None

    chosen = _choose_method(loop) if method == "auto" else method
    if chosen in {"exact", "explicit"} and not loop.game.affine:
        raise DispatchError(f"the {chosen} method needs an affine game", field="method")
    started = _time.perf_counter()
    report_progress = None if progress is None else (lambda t: progress(t, float(horizon)))
    stop = first_converged if stop_early else None
    if chosen == "exact":
        t, states, stats = _integrate_exact(loop, x0, t_eval, max_step_s, stop, report_progress)
    elif chosen == "explicit":
        # Typical sizes of the rule's states at the equilibrium (for the tolerances).
        x_ref = x0.copy()
        x_ref[lay.mu] = np.abs(np.broadcast_to(mu_star, (N, l))).ravel()
        x_ref[lay.z] = np.abs(np.einsum("iln,in->il", rows.A, reference.y) - rows.d).ravel()
        sigma = np.abs(loop.game.sigma(reference.y))
        x_ref[lay.eta] = np.broadcast_to(sigma, (N, lay.n_aggregate)).ravel()
        x_ref[lay.w] = x_ref[lay.eta]
        t, states, stats = _integrate_explicit(
            loop, x0, t_eval, EXPLICIT_RTOL if rtol is None else rtol, atol, x_ref, stop,
            report_progress,
        )  # fmt: skip
    else:
        t, states, stats = _integrate_ode(
            loop, x0, t_eval, chosen, 1e-8 if rtol is None else rtol,
            1e-10 if atol is None else atol, stop,
        )  # fmt: skip
        if report_progress is not None:
            for tk in t[1:]:
                report_progress(float(tk))
    stats["wall_time_s"] = _time.perf_counter() - started
    stats["states"] = loop.layout.size
    return SimulationResult(
        scenario=scenario,
        loop=loop,
        time_s=t,
        states=states,
        equilibrium=reference,
        gains=gains_used,
        gains_source=source,
        stability=report,
        solver=stats,
        tolerance=tolerance,
    )


_REPORT_FIELDS = tuple(f.name for f in fields(StabilityReport))


class DeferredStabilityReport(StabilityReport):
    """A :class:`~dispatch.control.stability.StabilityReport` computed on first use.

    For small systems the report (a dense SVD and eigenvalue problem) costs
    more than the run itself, for large ones far more; a simulation result
    carries it deferred and the first attribute read computes it.
    """

    def __init__(self, compute: Callable[[], StabilityReport]):  # not the dataclass __init__
        object.__setattr__(self, "_compute", compute)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "_compute":
            raise AttributeError(name)
        compute = self.__dict__.pop("_compute", None)
        if compute is None:
            raise AttributeError(name)
        report = compute()
        for key in _REPORT_FIELDS:
            object.__setattr__(self, key, getattr(report, key))
        return getattr(self, name)

    @property
    def computed(self) -> bool:
        """Whether the report has been computed yet."""
        return "_compute" not in self.__dict__

    def __reduce__(self) -> tuple[Any, ...]:
        return (StabilityReport, tuple(getattr(self, key) for key in _REPORT_FIELDS))

    def __repr__(self) -> str:
        if not self.computed:
            return "StabilityReport(<computed on first use>)"
        return StabilityReport.__repr__(self)
