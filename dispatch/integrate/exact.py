"""Exact stepping of piecewise-affine closed loops with located projection switches.

Many steps of one active set cost two matrix products (:meth:`PiecewiseAffineStepper._block`);
a step whose checks fail is taken again on the Taylor series of the flow, where
the switch is located (:meth:`PiecewiseAffineStepper._walk`).

Why one module: the fast path and the careful path are two evaluations of the
same check (the Hermite lower bound between nodes spaced by the spectral
bound); the careful path takes over exactly where the fast path's check fails,
so both must read the same active sets, node spacing and watched bounds.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from dispatch.control.rule import ClosedLoop
from dispatch.integrate.base import Diverged, Integration, Progress, Stop, blas_threads
from dispatch.options import BLOW_UP

# Check intervals are at most THETA / ρ long, ρ ≥ the spectral radius of M_S: every
# mode of the flow turns by at most THETA radians between two nodes.
THETA = 1.0
MAX_NODES = 16  # check intervals per step; longer sample spacings take several steps
REFINE = 4  # a suspect interval is split into this many for a closer look
MAX_DEPTH = 4  # ... this many times (the error term shrinks by REFINE**4 each time)
FOURTH_SAFETY = 4.0  # margin on the sampled bound of |d⁴ξ_1/dt⁴| inside an interval
_STACK_BYTES = 256 * 2**20  # cached propagators kept at most, per closed loop
_POWERS_BYTES = 2**20  # powers of one step's propagator kept at most
_PROPAGATORS: dict[bytes, tuple[dict, OrderedDict, list[int]]] = {}
_PROPAGATORS_MAX = 8  # closed loops whose propagators are kept
_CACHE_LOCK = threading.Lock()  # runs in threads (Dask, the HTTP service) share the cache


def _loop_key(split: Any, max_step_s: float) -> bytes:
    """A digest of the assembled closed loop: equal digests, equal propagators."""
    h = hashlib.blake2b(digest_size=20)
    for M in (split.A0, split.G, split.C1):
        for part in (M.data, M.indices, M.indptr, np.asarray(M.shape)):
            h.update(np.ascontiguousarray(part).tobytes())
    for v in (split.c0, split.lo, split.hi, np.array([max_step_s])):
        h.update(np.ascontiguousarray(v, dtype=float).tobytes())
    return h.digest()


def _expm(A: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``e^A`` of a balanced matrix ``A = D⁻¹·M·D``, returned for ``M`` (``scale`` = D).

    Balancing first keeps the augmented matrices (whose last column makes ‖A‖
    large without making the exponential hard) well scaled for ``expm``.
    """
    R = scipy.linalg.expm(A)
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


@dataclass(eq=False)
class _Regime:
    """One active set: its augmented matrix, check rows and watched bounds."""

    key: bytes
    act: np.ndarray
    aug: np.ndarray  # [[M_S, b_S], [0, 0]]
    rows: np.ndarray  # (3C, n+1): ξ_1, dξ_1/dt and d⁴ξ_1/dt⁴ of the augmented state
    r0_balanced: np.ndarray  # ξ_1 rows acting on balanced coordinates
    balanced: np.ndarray  # D⁻¹·aug·D
    unit: np.ndarray  # D⁻¹·aug·D / ρ: the Taylor terms of the flow stay of the state's size
    scale: np.ndarray  # D
    rho: float  # an upper bound of the spectral radius of M_S
    sign: np.ndarray  # (2, C): the watched functions are sign·(ξ_1 − bound) ≥ 0
    bound: np.ndarray  # (2, C)
    tol: np.ndarray  # (2, C)


@dataclass(eq=False)
class _Stack:
    """Propagators of one active set over a step of ``length`` with ``m`` check intervals.

    ``nodes`` stacks the check rows at the m interior nodes of a step
    (``rows·E^i``, i = 1 … m), so that the checks of many steps are one matrix
    product; ``powers[j]`` is the step's propagator to the power j + 1, so that
    the states after many steps are one product too (grown on demand).
    """

    length: float
    m: int
    delta: float
    E: np.ndarray  # (n+1, n+1): one check interval
    nodes: np.ndarray  # (m·3C, n+1)
    powers: np.ndarray  # (k, n+1, n+1)

    @property
    def nbytes(self) -> int:
        return self.E.nbytes + self.nodes.nbytes + self.powers.nbytes


_FACTORIAL = np.array([float(math.factorial(k)) for k in range(171)])
_GRID = np.arange(33.0)


def _polish_root(rev: list[float], x0: float, x1: float, f0: float, f1: float, xtol: float) -> float:
    """The zero of the polynomial ``rev`` (highest power first) in ``[x0, x1]``, ``f0 > 0 > f1``.

    Newton's method from the secant point, on Horner's scheme for the value
    and the slope, each iterate kept inside the shrinking bracket.
    """
    x = x0 + (x1 - x0) * f0 / (f0 - f1)
    for _ in range(100):
        value, slope = 0.0, 0.0
        for c_k in rev:
            slope = slope * x + value
            value = value * x + c_k
        if value > 0.0:
            x0 = x
        elif value < 0.0:
            x1 = x
        else:
            return x
        step = value / slope if slope != 0.0 else math.inf
        new = x - step
        if not x0 < new < x1:
            new = 0.5 * (x0 + x1)
        if abs(new - x) <= xtol or x1 - x0 <= xtol:
            return new
        x = new
    return x



class PiecewiseAffineStepper:
    """Exact stepping of ``dx/dt = M_S x + b_S`` with located projection switches.

    Between switches the flow is ``x(t+h) = e^{M h} x + ∫_0^h e^{M s} ds · b``,
    one exponential of the augmented matrix ``[[M, b], [0, 0]]`` (exact also
    for the singular ``M`` of the conserved sums). The propagator of a check
    interval is computed once per active set and step length; its powers give
    the states after many steps, and the rows that give ``ξ_1`` and its first
    and fourth time derivatives at every interior node of those steps, in two
    matrix products, so the cost per output sample is a few hundred flops and
    no Python.

    A step is accepted when no watched function ``ξ_1 − bound`` (free channels:
    both bounds; clipped channels: the one they sit beyond) can have crossed
    zero: not at a node, and not in between, by a lower bound of the function on
    each interval between nodes (the cubic Hermite interpolant of values and
    slopes in Bernstein form, minus the interpolation error term with the
    sampled fourth derivative times :data:`FOURTH_SAFETY`). The nodes are at
    most ``THETA/ρ`` apart (ρ ≥ the spectral radius of ``M_S``), so no mode
    turns by more than a radian between two of them. A step that fails is
    taken again on the Taylor series of the exact flow: an interval that fails
    the bound without a sign change is split (:data:`REFINE`,
    :data:`MAX_DEPTH`); a sign change is located by Brent's method on the
    series, and the step restarts there under the new active set.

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
        ch = loop.channels
        self._plant = lay.plant
        self._nch = lay.n_channels
        # ν = dξ_r/dt, from the flow with every channel free: on a bound, where it is
        # asked for, every active set gives the same value.
        n, C, nx = self._n, self._nch, lay.n_states
        free_aug = np.zeros((n + 1, n + 1))
        free_aug[:n, :n] = self._A0 + self._G @ self._C1
        free_aug[:n, n] = self._c0
        plant_rows = free_aug[: C * nx].reshape(C, nx, n + 1)
        # Rows giving (ξ_2 … ξ_r, ν) of each channel from the augmented state.
        r = ch.order
        self._derivs = np.zeros((C, r, n + 1))
        for c in range(C):
            self._derivs[c, : r - 1, c * nx : (c + 1) * nx] = ch.T[c, 1:, :]
        self._derivs[:, : r - 1, n] = (ch.t_d * ch.dist[:, None])[:, 1:]
        self._derivs[:, r - 1, :] = np.einsum("ck,ckj->cj", ch.T[:, -1, :], plant_rows)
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
        # Powers of a step's propagator kept per stack: at most _POWERS_BYTES of them.
        self._kmax = 1
        while 2 * self._kmax * (n + 1) ** 2 * 8 <= _POWERS_BYTES and self._kmax < 64:
            self._kmax *= 2
        self._nudge = 1e-12
        self.n_switches = 0
        self.n_expm = 0
        self.n_refined = 0
        self.n_reused = 0
        self._seen: set[bytes] = set()  # active sets this stepper met
        self._used: set[tuple[bytes, float, int]] = set()  # propagators it used
        self._mine: dict[tuple[bytes, float], _Stack] = {}  # ... by active set and length

    # -- active sets ------------------------------------------------------------------
    def xi1(self, x: np.ndarray) -> np.ndarray:
        return self._C1 @ x

    def active(self, x: np.ndarray) -> np.ndarray:
        """The active set the flow enters from ``x``.

        Strictly outside the box a channel is clipped. Exactly on a bound (as at
        a switch, or when a unit starts at its limit) the side is the one the
        flow moves to: the sign of the first non-zero derivative ``ξ_2 … ξ_r``,
        then ``ν = ξ_r'``, which the clipped output fixes at that instant.
        """
        xi1 = self._C1 @ x
        lo, hi = self._lo, self._hi
        act = (xi1 > hi).view(np.int8) - (xi1 < lo).view(np.int8)
        scale = np.abs(xi1)
        np.maximum(scale, 1.0, out=scale)
        scale *= 1e-13
        on_lo = np.abs(xi1 - lo) <= scale
        on_hi = np.abs(xi1 - hi) <= scale
        if not (on_lo.any() or on_hi.any()):
            return act
        edge = np.flatnonzero(on_lo | on_hi)
        rows = self._derivs[edge]
        derivs = rows[:, :, :-1] @ x + rows[:, :, -1]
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
        rho = max(_spectral_bound(balanced[:n, :n]), 1e-12)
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
            unit=balanced / rho,
            scale=scale,
            rho=rho,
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

    def _stack(self, reg: _Regime, length: float) -> _Stack:
        mine = self._mine.get((reg.key, length))
        if mine is not None:  # met by this stepper before: no lock, no bookkeeping
            return mine
        st = self._shared_stack(reg, length)
        self._mine[(reg.key, length)] = st
        return st

    def _shared_stack(self, reg: _Regime, length: float) -> _Stack:
        m = self._nodes_for(reg, length)
        key = (reg.key, float(length), m)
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
        blocks = []
        rows = reg.rows
        for _ in range(m):
            rows = rows @ E
            blocks.append(rows)
        step = np.linalg.matrix_power(E, m)
        st = _Stack(length=float(length), m=m, delta=delta, E=E, nodes=np.vstack(blocks),
                    powers=step[None].copy())  # fmt: skip
        with _CACHE_LOCK:
            if key not in self._stacks:
                self._stack_size[0] += st.nbytes
            self._stacks[key] = st
            self._evict()
        return st

    def _evict(self) -> None:
        while self._stack_size[0] > _STACK_BYTES and len(self._stacks) > 1:
            _, old = self._stacks.popitem(last=False)
            self._stack_size[0] -= old.nbytes

    def _powers(self, st: _Stack, need: int) -> np.ndarray:
        """``st.powers`` with at least ``min(need, kmax)`` powers (doubled as needed)."""
        P = st.powers
        want = min(need, self._kmax)
        if P.shape[0] >= want:
            return P
        n1 = P.shape[1]
        while P.shape[0] < want:
            k = P.shape[0]
            more = (P.reshape(k * n1, n1) @ P[k - 1]).reshape(k, n1, n1)  # E^(j+1)·E^k
            P = np.concatenate([P, more])
        with _CACHE_LOCK:
            grown = P.nbytes - st.powers.nbytes
            st.powers = P
            if any(s is st for s in self._stacks.values()):
                self._stack_size[0] += grown
                self._evict()
        return P

    def _block(
        self, reg: _Regime, st: _Stack, xa: np.ndarray, nsteps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States after 1 … ``nsteps`` steps from ``xa`` and the check values at every node.

        Returns ``Z`` (nsteps, n+1), ``R`` (m, 3, C, nsteps): the check rows at
        interior node i of each step, and ``v0`` (3, C) at ``xa``. (Nodes last: the
        reductions over them then run along contiguous memory.)
        """
        n1 = xa.size
        P = self._powers(st, nsteps)
        k = P.shape[0]
        if nsteps <= k:
            Z = (P[:nsteps].reshape(nsteps * n1, n1) @ xa).reshape(nsteps, n1)
        else:
            q = -(-nsteps // k)
            S = np.empty((q, n1))
            S[0] = xa
            last = P[k - 1]
            for i in range(1, q):
                np.dot(last, S[i - 1], out=S[i])
            # (k·n1, q): all powers times all block starts in one product
            Z = (P.reshape(k * n1, n1) @ S.T).reshape(k, n1, q).transpose(2, 0, 1)
            Z = Z.reshape(q * k, n1)[:nsteps]
        starts = np.empty((n1, nsteps))
        starts[:, 0] = xa
        starts[:, 1:] = Z[:-1].T
        C = self._nch
        R = (st.nodes @ starts).reshape(st.m, 3, C, nsteps)
        return Z, R, (reg.rows @ xa).reshape(3, C)

    # -- checks -----------------------------------------------------------------------
    # Check values come as V (3, C, nodes): ξ_1, dξ_1/dt and d⁴ξ_1/dt⁴ of every channel
    # at consecutive nodes δ apart; flags as (2, C, intervals), one row per watched bound.
    @staticmethod
    def _margin(
        reg: _Regime, low: np.ndarray, high: np.ndarray, d1: np.ndarray, d4: np.ndarray,
        delta: float,
    ) -> np.ndarray:  # fmt: skip
        """Channels whose watched functions may come near zero, from block-wide bounds.

        ``low``, ``high``: smallest and largest ``ξ_1`` over the nodes; ``d1``,
        ``d4``: largest ``|dξ_1/dt|`` and ``|d⁴ξ_1/dt⁴|``. The others stay clear
        of zero by these bounds and pass without the per-interval test.
        """
        pad = d1 * (delta / 3.0) + (FOURTH_SAFETY * delta**4 / 144.0) * d4
        margin = np.where(reg.sign > 0, (low - pad) - reg.bound, reg.bound - (high + pad))
        return np.flatnonzero(np.any(margin < -reg.tol, axis=0))

    @classmethod
    def _near(cls, reg: _Regime, V: np.ndarray, delta: float) -> np.ndarray:
        xi = V[0]
        return cls._margin(reg, xi.min(axis=1), xi.max(axis=1), np.abs(V[1]).max(axis=1),
                           np.abs(V[2]).max(axis=1), delta)  # fmt: skip

    @staticmethod
    def _interval_flags(
        reg: _Regime, V: np.ndarray, delta: float, near: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sign change and suspect flags (2, near, intervals) of the channels ``near``.

        ``V`` holds the check values of those channels only: (3, near, nodes).
        """
        sign = reg.sign[:, near, None]
        bound = reg.bound[:, near, None]
        tol = reg.tol[:, near, None]
        F = sign * (V[0] - bound)
        D = sign * V[1]
        d4 = np.abs(V[2])
        Fa, Fb, Da, Db = F[..., :-1], F[..., 1:], D[..., :-1], D[..., 1:]
        neg = Fb < -tol
        # Quartic Bernstein coefficients of Hermite(s) − K·s²(δ−s)²/24 on [0, δ]:
        # their minimum bounds the function from below on the interval.
        K = FOURTH_SAFETY * np.maximum(d4[:, :-1], d4[:, 1:])
        c1 = Fa + Da * (0.25 * delta)
        c3 = Fb - Db * (0.25 * delta)
        c2 = 0.5 * (Fa + Fb) + (Da - Db) * (delta / 6.0) - K * (delta**4 / 144.0)
        low = np.minimum(np.minimum(c1, c3), c2)
        return neg, (low < -tol) & ~neg

    def _first_bad(self, reg: _Regime, R: np.ndarray, v0: np.ndarray, delta: float) -> int:
        """Index of the first interval between the nodes of a block that fails the check, or −1."""
        xi = R[:, 0]
        low = np.minimum(xi.min(axis=(0, 2)), v0[0])
        high = np.maximum(xi.max(axis=(0, 2)), v0[0])
        d1 = np.maximum(np.abs(R[:, 1]).max(axis=(0, 2)), np.abs(v0[1]))
        d4 = np.maximum(np.abs(R[:, 2]).max(axis=(0, 2)), np.abs(v0[2]))
        near = self._margin(reg, low, high, d1, d4, delta)
        if near.size == 0:
            return -1
        m, _, _, nsteps = R.shape
        V = np.empty((3, near.size, nsteps * m + 1))
        V[:, :, 0] = v0[:, near]
        V[:, :, 1:] = R[:, :, near, :].transpose(1, 2, 3, 0).reshape(3, near.size, nsteps * m)
        neg, sus = self._interval_flags(reg, V, delta, near)
        bad = np.logical_or.reduce(neg | sus, axis=(0, 1))
        return int(np.argmax(bad)) if bad.any() else -1

    @classmethod
    def _flags(cls, reg: _Regime, V: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
        """Per interval between consecutive nodes of ``V`` (3, C, nodes): sign change, suspect.

        Returns two boolean arrays (2, C, intervals).
        """
        shape = (2, V.shape[1], V.shape[2] - 1)
        neg_all = np.zeros(shape, dtype=bool)
        sus_all = np.zeros(shape, dtype=bool)
        near = cls._near(reg, V, delta)
        if near.size:
            neg_all[:, near], sus_all[:, near] = cls._interval_flags(reg, V[:, near], delta, near)
        return neg_all, sus_all

    # -- one step, carefully: on the Taylor series of the exact flow ------------------------
    def _series(self, reg: _Regime, xa: np.ndarray, length: float) -> np.ndarray:
        """Terms ``(B/ρ)^k x`` of the flow from ``xa`` (balanced coordinates B, x).

        The flow is ``x(s) = Σ_k (ρs)^k/k! · terms[k]``; the terms stay of the
        state's size for ``ρ·length`` up to a few (checked by the caller), and
        are summed until the last one weighs less than 10⁻¹⁸ of the state.
        """
        z = reg.rho * length
        K, term = 1, z
        while term > 1e-18 or K < 4:
            K += 1
            term *= z / K
        xb = xa / reg.scale
        top = max(float(np.abs(xb).max()), 1e-300)
        terms = np.empty((K + 1, xa.size))
        terms[0] = xb
        for k in range(1, K + 1):
            np.dot(reg.unit, terms[k - 1], out=terms[k])
        B = reg.unit
        while True:  # the transient grew: more terms
            tail = float(np.abs(terms[K]).max()) * z**K / _FACTORIAL[K]
            if tail <= 1e-18 * top or K >= 160:
                return terms
            more = np.empty((K + 9, xa.size))
            more[: K + 1] = terms
            for k in range(K + 1, K + 9):
                np.dot(B, more[k - 1], out=more[k])
            terms, K = more, K + 8

    def _walk(self, reg: _Regime, xa: np.ndarray, length: float) -> tuple[float | None, np.ndarray]:
        """Advance ``xa`` by ``length`` (ρ·length ≤ 4): ``(None, end)`` or ``(t, x(t))`` past a switch.

        The flow over the step is one Taylor series, so ``ξ_1`` of every channel
        is a polynomial in time: nodes, refinement and the root of a crossing
        cost no further matrix exponential. The polynomials are in ``u = ρ·s``.
        """
        rho = reg.rho
        W = self._series(reg, xa, length)
        nk = W.shape[0]
        k = np.arange(nk, dtype=float)
        coef = (reg.r0_balanced @ W.T) / _FACTORIAL[:nk]  # (C, K+1): ξ_1 = Σ_k coef_k u^k
        d1 = coef[:, 1:] * (k[1:] * rho)
        d4 = coef[:, 4:] * ((k * (k - 1) * (k - 2) * (k - 3))[4:] * rho**4)

        def values(s: np.ndarray) -> np.ndarray:
            powers = (s * rho)[:, None] ** k[None, :]
            out = np.empty((3, coef.shape[0], s.size))
            out[0] = coef @ powers.T
            out[1] = d1 @ powers[:, : nk - 1].T
            out[2] = d4 @ powers[:, : nk - 4].T
            return out

        def scan(a: float, b: float, m: int, depth: int) -> float | None:
            s = a + (b - a) / m * np.arange(m + 1.0)
            s[-1] = b
            V = values(s)
            near = self._near(reg, V, (b - a) / m)
            if near.size == 0:
                return None
            neg, sus = self._interval_flags(reg, V[:, near], (b - a) / m, near)
            bad_neg = neg.any(axis=(0, 1))
            bad_sus = sus.any(axis=(0, 1))
            for j in np.flatnonzero(bad_neg | bad_sus):
                if bad_sus[j] and depth < MAX_DEPTH:
                    self.n_refined += 1
                    t = scan(float(s[j]), float(s[j + 1]), REFINE, depth + 1)
                    if t is not None:
                        return t
                if bad_neg[j]:
                    crossing = np.zeros((2, coef.shape[0]), dtype=bool)
                    crossing[:, near] = neg[:, :, j]
                    t = self._root(reg, coef, crossing, float(s[j]), float(s[j + 1]))
                    if t is not None:
                        return t
            return None

        tau = scan(0.0, length, self._nodes_for(reg, length), 0)
        t = length if tau is None else min(tau + self._nudge, length)
        out = (((t * rho) ** k / _FACTORIAL[:nk]) @ W) * reg.scale
        out[-1] = 1.0
        return (None if tau is None else t), out

    @staticmethod
    def _root(reg: _Regime, coef: np.ndarray, neg: np.ndarray, a: float, b: float) -> float | None:
        """The earliest zero in (a, b] (seconds) of the watched functions flagged in ``neg`` (2, C).

        ``coef`` are polynomials in ``u = ρ·s``. The polynomial is sampled on a
        grid first, so the earliest of several crossings is taken and a function
        that starts on its bound (``F(a) = 0``, moving to the side ``active``
        chose) is followed until it returns; the zero inside the grid interval
        where the sign changes is then polished by Newton's method, kept inside
        the bracket (bisection where a Newton step would leave it).
        """
        rho = reg.rho
        best, found = b * rho, False
        for f, c in zip(*np.nonzero(neg), strict=True):
            p = reg.sign[f, c] * coef[c]
            p[0] -= reg.sign[f, c] * reg.bound[f, c]
            rev = p[::-1].copy()
            kp = np.arange(p.size, dtype=float)
            tol = float(reg.tol[f, c])
            lo, hi = a * rho, best
            tau = None
            for _ in range(6):
                grid = lo + (hi - lo) / 32.0 * _GRID
                grid[-1] = hi
                v = (grid[:, None] ** kp[None, :]) @ p
                if v[0] < -tol:
                    tau = lo  # already beyond the bound: the switch is now
                    break
                below = np.flatnonzero(v < -tol)
                if below.size == 0:
                    break  # no crossing before the earliest one found so far
                j = int(below[0])
                if v[j - 1] > 0.0:
                    tau = _polish_root(rev.tolist(), float(grid[j - 1]), float(grid[j]),
                                       float(v[j - 1]), float(v[j]), 1e-14 * max(b * rho, 1.0))  # fmt: skip
                    break
                lo, hi = grid[j - 1], grid[j]  # starts on the bound and dips at once: look closer
            else:
                tau = lo
            if tau is not None and (tau < best or not found):
                best, found = tau, True
        return best / rho if found else None

    def _finish(self, xa: np.ndarray, h: float, reg: _Regime | None = None) -> np.ndarray:
        """``xa`` advanced by ``h`` through any number of switches (the careful path).

        ``reg``: the active set at ``xa`` where the caller knows it (inside a block).
        """
        t = 0.0
        for _ in range(10_000):
            rest = h - t
            if rest <= 1e-15 * max(h, 1.0):
                return xa
            if reg is None:
                reg = self._regime(self.active(xa[:-1]))
            piece = min(rest, 4.0 / reg.rho)
            tau, xa = self._walk(reg, xa, piece)
            if tau is None:
                t += piece
            else:
                self.n_switches += 1
                t += tau
                reg = None
        raise Diverged("the projections switch without end within one step")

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
        even = T > 1 and np.allclose(dts, dts[0], rtol=1e-9, atol=0.0)
        if even:
            # An even grid: one step length for all (linspace's spacings differ in the
            # last bits), so that every active set needs one propagator.
            dts[:] = (t_eval[-1] - t_eval[0]) / (T - 1)
        k = 0
        block = 8
        while k < T - 1:
            dt = float(dts[k])
            reg = self._regime(self.active(xa[:n]))
            sub = self._substeps(reg, dt)
            h = dt / sub
            self._nudge = 1e-12 * max(h, 1.0)
            st = self._stack(reg, h)
            if even:
                nsamp = min(block, T - 1 - k)
            else:
                same = np.abs(dts[k : k + block] - dt) <= 1e-9 * dt
                nsamp = int(np.argmin(same)) if not same.all() else int(same.size)
            nsteps = nsamp * sub
            Z, R, v0 = self._block(reg, st, xa, nsteps)
            bad = self._first_bad(reg, R, v0, st.delta)
            ok_steps = nsteps if bad < 0 else bad // st.m
            blown = None
            if ok_steps and not np.abs(Z[:ok_steps, :n]).max() < limit:
                big = ~np.all(np.abs(Z[:ok_steps, :n]) < limit, axis=1)
                blown = int(np.argmax(big))
            if blown is not None:
                ok_steps = blown
            ok = ok_steps // sub
            if ok:
                states[k + 1 : k + 1 + ok] = Z[sub - 1 : ok * sub : sub, :n]
                xa = Z[ok * sub - 1].copy()
                stopped = self._report(t_eval, states, k + 1, k + 1 + ok, stop, progress)
                if stopped is not None:
                    return stopped + 1, states, None
                k += ok
            if blown is not None and ok == blown // sub:
                if k < T - 1:
                    return (
                        k + 1,
                        states,
                        f"stopped at t = {t_eval[k]:.6g} s: the state exceeded {limit:.3g} in magnitude",
                    )
            if k >= T - 1:
                break
            if ok < nsamp:
                # A flagged (or diverging) step in the next sample: take it carefully.
                # Steps and check intervals before the flagged one passed: start there.
                try:
                    for q in range(sub):
                        step = ok * sub + q
                        if blown is None and step < ok_steps:
                            xa = Z[step].copy()
                            continue
                        if blown is None and step == ok_steps and bad % st.m:
                            for _ in range(bad % st.m):
                                xa = st.E @ xa
                            xa = self._finish(xa, h - (bad % st.m) * st.delta, reg)
                        else:
                            xa = self._finish(xa, h)
                        if not np.all(np.abs(xa[:n]) < limit):
                            raise Diverged(f"the state exceeded {limit:.3g} in magnitude")
                except Diverged as exc:
                    return k + 1, states, f"stopped at t = {t_eval[k]:.6g} s: {exc}"
                states[k + 1] = xa[:n]
                stopped = self._report(t_eval, states, k + 1, k + 2, stop, progress)
                if stopped is not None:
                    return stopped + 1, states, None
                k += 1
                block = 8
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


def integrate_exact(
    loop: ClosedLoop,
    x0: np.ndarray,
    t_eval: np.ndarray,
    *,
    max_step_s: float | None = 0.05,
    stop: Stop | None = None,
    progress: Progress | None = None,
    **_: Any,
) -> Integration:
    """Step an affine closed loop exactly (:class:`PiecewiseAffineStepper`).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x0 : numpy.ndarray
        Initial state.
    t_eval : numpy.ndarray
        Output times, increasing, from the initial time.
    max_step_s : float or None
        Longest interval between two switch checks inside a step.
    stop, progress : callable, optional
        See :mod:`dispatch.integrate.base`.
    **_
        Tolerances of the other methods (the exact method needs none).

    Returns
    -------
    Integration
    """
    stepper = PiecewiseAffineStepper(loop, max_step_s)
    limit = BLOW_UP * (1.0 + float(np.max(np.abs(x0))))
    with blas_threads():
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
    return Integration(t_eval[:n_done], states[:n_done], stats)
