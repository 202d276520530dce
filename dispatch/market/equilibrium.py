"""The reference equilibrium: the variational GNE of Lemma 2, computed centrally.

``y* = P_Ω(y* − F(y*) − Aᵀμ*)`` and ``A·y* = d``. For the Cournot dispatch game
the balance fixes ``σ* = Σd``, so each unit's best output is an explicit clipped
affine function of the common multiplier μ, and μ* is the root of a monotone
piecewise-linear scalar function, found exactly in O(N) (:func:`solve_dispatch`;
many variants at once: :func:`solve_dispatch_batch`). Any other strongly
monotone game goes to a semismooth Newton method on the natural map of the KKT
system (:func:`solve_vi`).

Why one module: the exact solver, its many-variant form, the general VI solver
and the result they all return share the KKT residual and the accounts; the
result's lazily computed parts (profit, least-cost dispatch) call the solvers
again, so splitting would make the result import its own producers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from dispatch.errors import DispatchError, InfeasibleError, SolverError
from dispatch.market.constraints import check_demand_feasible
from dispatch.market.cournot import CournotPrice, Market, QuadraticCost
from dispatch.market.game import Game

__all__ = [
    "EquilibriumResult",
    "LeastCostDispatch",
    "kkt_residual",
    "solve_dispatch",
    "solve_dispatch_batch",
    "solve_vi",
]


@dataclass(frozen=True)
class LeastCostDispatch:
    """The price-taking (a = 0) least-cost dispatch at the same demand.

    Attributes
    ----------
    dispatch : pandas.Series
        Output per unit in MW.
    system_marginal_price : float
        λ in $/MWh: the marginal cost of every unit that is not on a limit.
    total_cost_per_h : float
        ``Σ c_i(y_i)`` in $/h.
    """

    dispatch: pd.Series
    system_marginal_price: float
    total_cost_per_h: float


class _OnFirstUse:
    """A value of a result computed when it is first read."""

    __slots__ = ("compute",)

    def __init__(self, compute: Any):
        self.compute = compute


@dataclass(frozen=True)
class EquilibriumResult:
    """The reference equilibrium and how it was obtained (cf. ``scipy.optimize.RootResults``).

    Attributes
    ----------
    dispatch : pandas.Series or pandas.DataFrame
        ``y*``: MW per unit for dispatch (Series indexed by name); for an
        n-dimensional game a DataFrame with one column per coordinate.
    multiplier : float or numpy.ndarray
        μ*: a float for the dispatch game's single row ($/MWh), else shape (l,).
    price : float or None
        ``p(σ*)`` in $/MWh (dispatch games only).
    kkt_residual : float
        ``max(‖y − P_Ω(y − F(y) − Aᵀμ)‖∞, ‖Ay − d‖∞)``.
    converged : bool
    method : str
        ``"exact-dispatch"`` or ``"semismooth-newton"``.
    iterations : int
    message : str
    at_limit : pandas.Series
        ``"lower"``, ``"upper"`` or ``""`` per unit (dispatch games).
    profit : pandas.Series or None
        ``p(σ*)·y_i − c_i(y_i)`` in $/h.
    accounts : pandas.DataFrame or None
        Revenue, cost, profit and marginal cost per unit.
    least_cost : LeastCostDispatch or None
        The price-taking dispatch at the same demand, for comparison.
    aggregate : numpy.ndarray
        ``σ(y*)``.
    y : numpy.ndarray, shape (N, n)
        ``y*`` as an array (the rule's layout), whatever the form of ``dispatch``.
    lmp : pandas.Series or None
        Grid cases: the locational marginal price ($/MWh) per bus number, as
        PYPOWER's ``LAM_P`` (:mod:`dispatch.market.opf`); None without a grid.
    energy_price : float or None
        λ ($/MWh): the LMP's energy part (the slack bus's LMP).
    lmp_congestion : pandas.Series or None
        The LMP's congestion part ($/MWh): ``lmp = energy_price + lmp_congestion``.
    line_flows : pandas.DataFrame or None
        One row per branch in the case's order: ``from_bus``, ``to_bus``,
        ``flow_mw``, ``rating_mw``, ``loading``, ``monitored``, ``multiplier``.
    congestion_rent : float or None
        $/h.
    line_limits : str or None
        ``"enforce"`` or ``"ignore"``: whether the ratings were constraints.
    row_multipliers : numpy.ndarray or None
        The multipliers of every coupled row of the game the rule runs
        (:mod:`dispatch.market.linerows`: the balance's ``μ*``, then each monitored
        line direction's, ≥ 0); None when they are ``multiplier`` alone.

    Notes
    -----
    ``profit``, ``accounts`` and ``least_cost`` are computed on first use (a
    second solve, and a frame of five columns per unit, that a caller who
    wants only the dispatch need not wait for); pickling a result computes them.
    """

    dispatch: pd.Series | pd.DataFrame
    multiplier: float | np.ndarray
    price: float | None
    kkt_residual: float
    converged: bool
    method: str
    iterations: int
    message: str
    at_limit: pd.Series
    aggregate: np.ndarray
    y: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)), repr=False)
    lmp: pd.Series | None = field(default=None, repr=False)
    energy_price: float | None = None
    lmp_congestion: pd.Series | None = field(default=None, repr=False)
    line_flows: pd.DataFrame | None = field(default=None, repr=False)
    congestion_rent: float | None = None
    line_limits: str | None = None
    row_multipliers: np.ndarray | None = field(default=None, repr=False)
    # Values or _OnFirstUse thunks behind the properties of the same name.
    _profit: Any = field(default=None, repr=False)
    _accounts: Any = field(default=None, repr=False)
    _least_cost: Any = field(default=None, repr=False)

    def _resolved(self, name: str) -> Any:
        value = getattr(self, name)
        if isinstance(value, _OnFirstUse):
            value = value.compute()
            object.__setattr__(self, name, value)
        return value

    @property
    def rule_multipliers(self) -> np.ndarray:
        """The multipliers of the rule's coupled rows, shape (l,): ``row_multipliers`` or ``μ*``.

        Examples
        --------
        >>> import dispatch
        >>> dispatch.equilibrium().rule_multipliers.round(6).tolist()
        [-4.57593]
        """
        if self.row_multipliers is not None:
            return np.asarray(self.row_multipliers, dtype=float)
        return np.atleast_1d(np.asarray(self.multiplier, dtype=float))

    @property
    def profit(self) -> pd.Series | None:
        """``p(σ*)·y_i − c_i(y_i)`` in $/h per unit (dispatch games)."""
        return self._resolved("_profit")

    @property
    def accounts(self) -> pd.DataFrame | None:
        """Output, revenue, cost, profit and marginal cost per unit (dispatch games)."""
        return self._resolved("_accounts")

    @property
    def least_cost(self) -> LeastCostDispatch | None:
        """The price-taking dispatch at the same demand (quadratic dispatch games)."""
        return self._resolved("_least_cost")

    def __getstate__(self) -> dict[str, Any]:
        for name in ("_profit", "_accounts", "_least_cost"):
            self._resolved(name)
        return dict(self.__dict__)

    def summary(self) -> pd.DataFrame:
        """One row per unit: equilibrium and least-cost output, limits and accounts.

        Examples
        --------
        >>> import dispatch
        >>> table = dispatch.equilibrium().summary()
        >>> list(table.columns[:2]), str(table.loc["G6", "at_limit"])
        (['p_mw', 'at_limit'], 'upper')
        """
        if isinstance(self.dispatch, pd.DataFrame):
            frame = self.dispatch.copy()
            frame["at_limit"] = self.at_limit
            return frame
        frame = pd.DataFrame({"p_mw": self.dispatch, "at_limit": self.at_limit})
        if self.accounts is not None:
            frame = frame.join(self.accounts.drop(columns="p_mw"))
        if self.least_cost is not None:
            frame["least_cost_p_mw"] = self.least_cost.dispatch
        return frame

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of the command line: dispatch, multiplier, price and more.

        Examples
        --------
        >>> import dispatch
        >>> body = dispatch.equilibrium().to_dict()
        >>> body["at_limit"] == {"G6": "upper"}, round(body["price"], 6)
        (True, 59.9)
        """
        if isinstance(self.dispatch, pd.DataFrame):
            disp: dict[str, Any] = {k: list(map(float, v)) for k, v in self.dispatch.iterrows()}
        else:
            disp = {k: float(v) for k, v in self.dispatch.items()}
        mult = self.multiplier
        out: dict[str, Any] = {
            "dispatch": disp,
            "multiplier": float(mult) if np.ndim(mult) == 0 else [float(x) for x in mult],
            "price": None if self.price is None else float(self.price),
            "kkt_residual": float(self.kkt_residual),
            "converged": bool(self.converged),
            "method": self.method,
            "at_limit": {k: v for k, v in self.at_limit.items() if v},
        }
        if self.profit is not None:
            out["profit_per_h"] = {k: float(v) for k, v in self.profit.items()}
        if self.lmp is not None and self.line_flows is not None:
            flows = self.line_flows
            binding = flows.index[flows["multiplier"] != 0]
            out["line_limits"] = self.line_limits
            out["lmp"] = {str(k): float(v) for k, v in self.lmp.items()}
            out["energy_price"] = self.energy_price
            out["congestion_rent_per_h"] = self.congestion_rent
            out["binding_lines"] = [int(k) for k in binding]
            out["line_flows"] = [
                {"branch": int(k), "from_bus": int(r.from_bus), "to_bus": int(r.to_bus),
                 "flow_mw": float(r.flow_mw),
                 "rating_mw": float(r.rating_mw) if np.isfinite(r.rating_mw) else None,
                 "loading": float(r.loading), "multiplier": float(r.multiplier)}
                for k, r in zip(flows.index, flows.itertuples(), strict=True)
            ]  # fmt: skip
        if self.least_cost is not None:
            out["least_cost"] = {
                "dispatch": {k: float(v) for k, v in self.least_cost.dispatch.items()},
                "system_marginal_price": self.least_cost.system_marginal_price,
                "total_cost_per_h": self.least_cost.total_cost_per_h,
            }
        return out


# --------------------------------------------------------------------------- #
# The exact root of the balance
#
# S(μ) = Σ_i clip((c_i − μ)/s_i, lo_i, hi_i) is non-increasing and piecewise
# linear in μ, with a kink where a unit leaves its upper limit (μ = c − s·hi)
# or reaches its lower one (μ = c − s·lo); a unit with s = 0 (a linear cost in a
# price-taking market) is a step at μ = c. μ* solves S(μ*) = target. Two ways
# find the piece of S that holds the target: for one large problem, an O(N)
# narrowing of a bracket (bisection on a sample of the breakpoints, then median
# selection on the few units still undecided); for many small problems at once,
# one sort of every row's breakpoints. Either hands a μ on the right piece to
# the same finish, which recomputes μ from that piece's active set (the units
# inside their limits), so the result is exact to rounding whichever way found it.
# --------------------------------------------------------------------------- #

# Breakpoints left strictly inside the bracket when the last, explicit search takes over.
_FINAL_BREAKPOINTS = 32
# Units whose breakpoints the first bisection runs on (a strided sample of the table).
_SAMPLE_UNITS = 2048
# First distance (in the sample's breakpoints) between the estimate of μ* and the
# ends of the bracket; each side doubles it until S changes sides there.
_GALLOP_KNOTS = 48


@dataclass
class _Pieces:
    """The units still undecided on a bracket ``[a, b]`` of μ, and the sums of the rest.

    A decided unit has no breakpoint in ``[a, b]``: it stays on a limit there
    (summed in ``base``) or inside its limits (``lin_ci − μ·lin_inv``).
    ``c, inv, lo, hi, u, l`` are the smooth units (``u``, ``l``: where each
    leaves its upper and reaches its lower limit); ``step_*`` the step units.
    """

    c: np.ndarray
    inv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    u: np.ndarray
    l: np.ndarray
    step_c: np.ndarray
    step_lo: np.ndarray
    step_hi: np.ndarray
    base: float = 0.0
    lin_ci: float = 0.0
    lin_inv: float = 0.0

    def value(self, mu: float) -> tuple[float, float]:
        """``(S⁺(μ), S⁻(μ))``: the right and left limits of S (they differ at a step's price)."""
        total = self.base + self.lin_ci - mu * self.lin_inv
        total += float(np.sum(np.clip((self.c - mu) * self.inv, self.lo, self.hi)))
        if self.step_c.size == 0:
            return total, total
        above = self.step_c > mu
        tie = self.step_c == mu
        right = total + float(np.sum(np.where(above, self.step_hi, self.step_lo)))
        return right, right + float(np.sum(np.where(tie, self.step_hi - self.step_lo, 0.0)))

    def inner(self, a: float, b: float) -> np.ndarray:
        """The breakpoints strictly inside ``(a, b)``."""
        u, l, sc = self.u, self.l, self.step_c
        return np.concatenate(
            [u[(u > a) & (u < b)], l[(l > a) & (l < b)], sc[(sc > a) & (sc < b)]]
        )

    def decide(self, br: _Bracket) -> None:
        """Sum up the units with no breakpoint in ``[a, b]`` and keep the others.

        The units dropped are affine in μ on ``[a, b]``; with both ends finite,
        their sum is the line through ``S(a) − K(a)`` and ``S(b) − K(b)`` (K: the
        units kept), from the values of S the bracket already holds, so that no
        sum over the dropped units is needed. (The sums only steer the search:
        the finish recomputes μ from the active set.)
        """
        a, b = br.a, br.b
        u, l = self.u, self.l
        below = l < a  # on the lower limit all over [a, b]
        above = u > b  # on the upper limit
        inside = (u < a) & (l > b)  # inside its limits all over [a, b]
        keep = ~(below | above | inside)
        sc = self.step_c
        keep_steps = (sc >= a) & (sc <= b)
        if keep.all() and keep_steps.all():
            return
        affine = bool(np.isfinite(a) and np.isfinite(b))
        if not affine:
            self.base += float(np.sum(np.where(below, self.lo, 0.0)))
            self.base += float(np.sum(np.where(above, self.hi, 0.0)))
            self.lin_ci += float(np.sum(np.where(inside, self.c * self.inv, 0.0)))
            self.lin_inv += float(np.sum(np.where(inside, self.inv, 0.0)))
            self.base += float(np.sum(np.where(sc < a, self.step_lo, 0.0)))
            self.base += float(np.sum(np.where(sc > b, self.step_hi, 0.0)))
        idx = np.flatnonzero(keep)
        self.c, self.inv, self.lo, self.hi, self.u, self.l = (
            x[idx] for x in (self.c, self.inv, self.lo, self.hi, self.u, self.l)
        )
        if sc.size:
            self.step_c, self.step_lo, self.step_hi = (
                x[keep_steps] for x in (sc, self.step_lo, self.step_hi)
            )
        if affine:
            self.base = self.lin_ci = self.lin_inv = 0.0
            dropped_a = br.s_a - self.value(a)[0]
            dropped_b = br.s_b - self.value(b)[1]
            self.lin_inv = (dropped_a - dropped_b) / (b - a)
            self.base = dropped_a + a * self.lin_inv


@dataclass
class _Bracket:
    """``[a, b] ∋ μ*`` with ``s_a = S⁺(a) ≥ target ≥ s_b = S⁻(b)`` (±inf ends: no value)."""

    a: float = -np.inf
    b: float = np.inf
    s_a: float = np.nan
    s_b: float = np.nan


def _narrow(pieces: _Pieces, br: _Bracket, p: float, target: float) -> bool:
    """One bracket step at the pivot ``p``; True if ``p`` is a root (then ``a = b = p``)."""
    right, left = pieces.value(p)
    if right > target:
        br.a, br.s_a = p, right
    elif left < target:
        br.b, br.s_b = p, left
    else:
        br.a = br.b = p
        return True
    return False


def _slopes(s: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """``(smooth, 1/s)``: the mask of units with ``s > 0`` (None if all are) and ``1/s`` (0 on steps)."""
    smooth = s > 0
    if smooth.all():
        return None, 1.0 / s
    return smooth, np.where(smooth, 1.0 / np.where(smooth, s, 1.0), 0.0)


def _root_on_piece(
    c: np.ndarray,
    s: np.ndarray,
    inv: np.ndarray,
    smooth: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
    target: float,
) -> float:
    """A μ on the piece of S that holds ``target`` (or at the kink or jump that does); O(N).

    Keeps a bracket ``[a, b]`` with ``S⁻(a) ≥ target ≥ S⁺(b)``. On a large
    table the μ* of a strided sample first gives an estimate and a gallop
    over the sample's breakpoints (S evaluated on the whole table) a bracket
    around it; then the units with no breakpoint in the bracket are summed up
    once, and the median of the remaining breakpoints halves the bracket until
    few are left. S is linear between those, so one evaluation at each locates
    the piece and the μ on it. ``inv = 1/s`` (0 on steps) and ``smooth`` as
    :func:`_slopes` gives them.
    """
    if smooth is None:
        cs, ss, invs, los, his = c, s, inv, lo, hi
        step_c = step_lo = step_hi = np.empty(0)
    else:
        cs, ss, invs, los, his = (x[smooth] for x in (c, s, inv, lo, hi))
        step = ~smooth
        step_c, step_lo, step_hi = c[step], lo[step], hi[step]
    pieces = _Pieces(
        c=cs, inv=invs, lo=los, hi=his, u=cs - ss * his, l=cs - ss * los,
        step_c=step_c, step_lo=step_lo, step_hi=step_hi,
    )  # fmt: skip
    br = _Bracket()
    n = c.size
    if n > 4 * _SAMPLE_UNITS:
        # μ* of a strided sample of the table (its target scaled by K/N) estimates
        # μ*; galloping outwards from it over the sample's breakpoints, with S
        # evaluated on the whole table, brackets the true μ* in a few evaluations.
        pick = np.linspace(0, n - 1, _SAMPLE_UNITS).astype(np.intp)
        cp, sp, lp, hp = c[pick], s[pick], lo[pick], hi[pick]
        knots = np.unique(np.concatenate([cp - sp * hp, cp - sp * lp]))  # s = 0: both c
        share = np.array([target * _SAMPLE_UNITS / n])
        sample_smooth, sample_inv = _slopes(sp)
        estimate = _sorted_root_on_piece(
            cp[None], sp[None], sample_inv[None], None if sample_smooth is None else sample_smooth[None],
            lp[None], hp[None], share,
        )[0]  # fmt: skip
        centre = int(np.searchsorted(knots, estimate))
        left, right = -1, knots.size  # a = knots[left], b = knots[right] (±inf off the ends)
        for direction in (-1, 1):
            step = _GALLOP_KNOTS
            while True:
                i = centre + direction * step if direction > 0 else centre - step
                if not left < i < right:
                    break
                p = float(knots[i])
                if _narrow(pieces, br, p, target):
                    return p
                moved_left = br.a == p
                if moved_left:
                    left = i
                else:
                    right = i
                if moved_left == (direction < 0):
                    break  # found the side this gallop looks for
                step *= 2
    while True:
        pieces.decide(br)
        inner = pieces.inner(br.a, br.b)
        if inner.size <= _FINAL_BREAKPOINTS:
            break
        k = inner.size // 2
        if _narrow(pieces, br, float(np.partition(inner, k)[k]), target):
            return br.a
    a, b = br.a, br.b
    grid = np.unique(np.concatenate([inner, [x for x in (a, b) if np.isfinite(x)]]))
    if grid.size == 0:
        return 0.0  # no breakpoint at all: nothing to locate
    values = np.array([pieces.value(float(g)) for g in grid])  # (K, 2): S⁺, S⁻
    right, left = values[:, 0], values[:, 1]
    j = int(np.argmax(right <= target)) if np.any(right <= target) else grid.size - 1
    if left[j] >= target or j == 0:
        return float(grid[j])  # at the kink or inside the jump at grid[j]
    drop = right[j - 1] - left[j]
    frac = (right[j - 1] - target) / drop if drop > 0 else 0.0
    return float(grid[j - 1] + min(max(frac, 0.0), 1.0) * (grid[j] - grid[j - 1]))


def _sorted_root_on_piece(
    c: np.ndarray,
    s: np.ndarray,
    inv: np.ndarray,
    smooth: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
) -> np.ndarray:
    """:func:`_root_on_piece` for every row of (B, N) arrays at once, by sorting each row.

    After sorting a row's 2N breakpoints, a cumulative sum gives S on both
    sides of each; the first breakpoint whose right value is at most the target
    ends the piece (or is the jump) that holds it. O(B·N log N) in a few
    vectorised passes: the way for many small problems.
    """
    B, N = c.shape
    # A smooth unit leaves its upper limit at c − s·hi and reaches its lower one at
    # c − s·lo; a step unit jumps at c (its second breakpoint is a no-op there).
    pos = np.concatenate([c - s * hi, c - s * lo], axis=1)
    dslope = np.concatenate([-inv, inv], axis=1)
    step_jump = np.zeros_like(c) if smooth is None else np.where(smooth, 0.0, lo - hi)
    jump = np.concatenate([step_jump, np.zeros_like(c)], axis=1)
    order = np.argsort(pos, axis=1, kind="stable")
    rows = np.arange(B)
    # the gathers and reductions of take_along_axis, np.diff and np.sum, without their
    # Python wrappers (a few microseconds each: most of a small problem's solve)
    along = rows[:, None], order
    pos, dslope, jump = pos[along], dslope[along], jump[along]
    slope_after = dslope.cumsum(axis=1)
    gaps = pos[:, 1:] - pos[:, :-1]
    before = hi.sum(axis=1, keepdims=True) + np.concatenate(
        [np.zeros((B, 1)), (jump[:, :-1] + slope_after[:, :-1] * gaps).cumsum(axis=1)], axis=1
    )
    after = before + jump
    t = target[:, None]
    hit = after <= t
    k = np.where(hit.any(axis=1), hit.argmax(axis=1), 2 * N - 1)
    km = np.maximum(k - 1, 0)
    slope = slope_after[rows, km]
    at_point = (k == 0) | (before[rows, k] >= target) | (slope == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        on_piece = pos[rows, km] + (target - after[rows, km]) / slope
    return np.where(at_point, pos[rows, k], on_piece)


def _row_dot(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Σ_n w[b, n]·v[(b,) n]`` per row b of ``w`` (``v`` of shape (N,) or (B, N))."""
    if v.ndim == 1:
        return w @ v
    return np.einsum("bn,bn->b", w, v if v.shape == w.shape else np.broadcast_to(v, w.shape))


def _finish(
    mu: np.ndarray,
    c: np.ndarray,
    inv: np.ndarray,
    smooth: np.ndarray | None,
    lo: np.ndarray,
    hi: np.ndarray,
    target: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The exact ``(μ (B,), y (B, N))`` from a μ on the right piece of every row.

    μ is recomputed from the piece's active set ``I`` (the smooth units inside
    their limits): ``Σ_I (c_i − μ)/s_i + Σ_rest y_i = target``. At a step unit's
    price the target sits inside its jump: μ is that price exactly, and the
    step units priced there share what the others leave, pro rata to range.
    ``inv = 1/s`` (0 on steps) and ``smooth`` as :func:`_slopes` gives them.
    """
    any_step = smooth is not None

    def outputs(m: np.ndarray) -> np.ndarray:
        y = c - m[:, None]
        y *= inv
        if any_step:
            y = np.where(smooth, y, np.where(c < m[:, None], lo, hi))
        return np.clip(y, lo, hi, out=y)

    y = outputs(mu)
    interior = y > lo
    interior &= y < hi  # (a step unit sits on a limit)
    if any_step:
        priced = ~smooth & (c == mu[:, None])
        redo = interior.any(axis=1) & ~priced.any(axis=1)
    else:
        redo = interior.any(axis=1)
    if redo.any():
        # sums over the active set as products with its 0/1 weights: no masked temporaries
        w = interior.astype(float)
        rest = y.sum(axis=1) - _row_dot(w, y)
        num = _row_dot(w, c * inv) + rest - target
        den = _row_dot(w, inv)
        with np.errstate(divide="ignore", invalid="ignore"):
            mu = np.where(redo, num / den, mu)
        y = outputs(mu)
    if any_step:
        ties = ~smooth & (c == mu[:, None])
        if ties.any():
            others = np.sum(np.where(ties, 0.0, y), axis=1)
            span = np.where(ties, hi - lo, 0.0)
            room = np.sum(span, axis=1)
            need = target - others - np.sum(np.where(ties, lo, 0.0), axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                share = np.where(room > 0, need / room, 0.0)
            y = np.where(ties, lo + np.clip(share, 0.0, 1.0)[:, None] * span, y)
    return mu, y


def _clipped_linear_root(
    c: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray, target: float
) -> tuple[float, np.ndarray]:
    """Solve ``Σ_i clip((c_i − μ)/s_i, lo_i, hi_i) = target`` for μ, exactly: ``(μ, y)``.

    ``s_i ≥ 0``; a unit with ``s_i = 0`` is a step: ``hi`` for μ < c_i, ``lo`` for
    μ > c_i, and anything in between at μ = c_i. O(N) (see the section above).
    """
    c, s, lo, hi = (np.asarray(x, dtype=float) for x in (c, s, lo, hi))
    smooth, inv = _slopes(s)
    if c.size <= _FINAL_BREAKPOINTS // 2:  # a handful of units: one small sort is cheaper
        mask = None if smooth is None else smooth[None]
        mu0 = float(_sorted_root_on_piece(
            c[None], s[None], inv[None], mask, lo[None], hi[None], np.array([float(target)])
        )[0])  # fmt: skip
    else:
        mu0 = _root_on_piece(c, s, inv, smooth, lo, hi, float(target))
    mu, y = _finish(np.array([mu0]), c, inv, smooth, lo, hi, np.array([float(target)]))
    return float(mu[0]), y[0]


def solve_dispatch(
    market: Market, p_min_mw: np.ndarray, p_max_mw: np.ndarray, demand_mw: np.ndarray
) -> tuple[np.ndarray, float]:
    """Exact variational GNE of the quadratic Cournot dispatch game.

    With ``σ* = Σd`` fixed by the balance, unit i's stationarity
    ``β_i + 2ξ_i y + a·y − (p0 − a·Σd) + μ = 0`` gives
    ``y_i(μ) = clip((p0 − a·Σd − β_i − μ)/(2ξ_i + a), p_min_i, p_max_i)``, and μ*
    solves ``Σ_i y_i(μ) = Σd``. O(N): no sort of the breakpoints.

    Parameters
    ----------
    market : Market
        A market with quadratic costs (:class:`~dispatch.market.cournot.QuadraticCost`).
    p_min_mw, p_max_mw : array_like, shape (N,)
        Output limits in MW.
    demand_mw : array_like, shape (N,)
        Local demands in MW.

    Returns
    -------
    (y, mu) : numpy.ndarray of MW, float in $/MWh

    Raises
    ------
    InfeasibleError
        ``Σd`` outside ``[Σ p_min, Σ p_max]``.

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario()
    >>> t = s.generators
    >>> y, mu = solve_dispatch(s.market_model(), t.p_min, t.p_max, t.d)
    >>> round(mu, 6)
    -4.57593
    """
    lo = np.asarray(p_min_mw, dtype=float)
    hi = np.asarray(p_max_mw, dtype=float)
    d = np.asarray(demand_mw, dtype=float)
    check_demand_feasible(lo, hi, d)
    cost = market.cost
    if not isinstance(cost, QuadraticCost):
        raise DispatchError("the exact dispatch solver needs quadratic costs", field="cost")
    a, p0 = market.price.a, market.price.p0
    total = float(np.sum(d))
    c = p0 - a * total - cost.beta
    s = 2.0 * cost.xi + a
    mu, y = _clipped_linear_root(c, s, lo, hi, total)
    return y, mu


# Rows at most this wide go to the sorting path of solve_dispatch_batch.
_BATCH_SORT_MAX_UNITS = 512


def solve_dispatch_batch(
    beta: np.ndarray,
    xi: np.ndarray,
    p_min_mw: np.ndarray,
    p_max_mw: np.ndarray,
    demand_mw: np.ndarray,
    p0: float | np.ndarray,
    a: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve_dispatch` for many variants of one table at once.

    Parameters
    ----------
    beta, xi : array_like, shape (B, N) or (N,)
        Cost coefficients ($/MWh, $/MW²h) of every variant.
    p_min_mw, p_max_mw : array_like, shape (B, N) or (N,)
        Limits in MW.
    demand_mw : array_like, shape (B, N)
        Local demand of every variant (B variants of N units).
    p0, a : float or array_like of shape (B,)
        The Cournot price ``p(σ) = p0 − a·σ`` of every variant.

    Returns
    -------
    (y, mu) : numpy.ndarray of shape (B, N) in MW, numpy.ndarray of shape (B,) in $/MWh
        Each row exact as :func:`solve_dispatch` gives it. Variants of up to
        512 units are solved together by one sort of every row's breakpoints;
        wider ones one by one in O(N).

    Raises
    ------
    InfeasibleError
        A variant's ``Σd`` lies outside its ``[Σ p_min, Σ p_max]``; the message
        names the variant (its row).

    Examples
    --------
    >>> import dispatch
    >>> t = dispatch.load_scenario().generators
    >>> d = np.stack([t.d, 0.9 * t.d + 0.1 * t.p_max])
    >>> y, mu = solve_dispatch_batch(t.beta, t.xi, t.p_min, t.p_max, d, 80.0, 0.1)
    >>> y.shape, round(float(mu[0]), 6)
    ((2, 6), -4.57593)
    """
    d = np.atleast_2d(np.asarray(demand_mw, dtype=float))
    B, N = d.shape
    beta, xi, lo, hi = (
        np.broadcast_to(np.asarray(x, dtype=float), (B, N)) for x in (beta, xi, p_min_mw, p_max_mw)
    )
    p0, a = (np.broadcast_to(np.asarray(x, dtype=float), (B,)) for x in (p0, a))
    total = np.sum(d, axis=1)
    low, high = np.sum(lo, axis=1), np.sum(hi, axis=1)
    slack = 1e-12 * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
    bad = np.flatnonzero((total < low - slack) | (total > high + slack))
    if bad.size:
        b = int(bad[0])
        try:
            check_demand_feasible(lo[b], hi[b], d[b])
        except InfeasibleError as exc:
            raise InfeasibleError(f"variant {b}: {exc.reason}", field=exc.field) from None
    c = p0[:, None] - a[:, None] * total[:, None] - beta
    s = 2.0 * xi + a[:, None]
    if N <= _BATCH_SORT_MAX_UNITS:
        smooth, inv = _slopes(s)
        mu0 = _sorted_root_on_piece(c, s, inv, smooth, lo, hi, total)
        mu, y = _finish(mu0, c, inv, smooth, lo, hi, total)
        return y, mu
    y = np.empty((B, N))
    mu = np.empty(B)
    for b in range(B):
        mu[b], y[b] = _clipped_linear_root(c[b], s[b], lo[b], hi[b], float(total[b]))
    return y, mu


def kkt_residual(game: Game, y: np.ndarray, mu: np.ndarray) -> float:
    """``max(‖y − P_Ω(y − F(y) − Aᵀμ)‖∞, ‖Σ A_i y_i − Σ d_i‖∞)`` of a candidate.

    Parameters
    ----------
    game : Game
        The aggregative game.
    y : array_like, N·n values
        Candidate strategies (MW for dispatch).
    mu : array_like, shape (l,) or scalar
        Candidate multiplier ($/MWh for dispatch).

    Returns
    -------
    float
        The larger of the stationarity and balance residuals.

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.equilibrium(dispatch.load_scenario())
    >>> r.kkt_residual < 1e-9
    True
    """
    y = np.asarray(y, dtype=float).reshape(game.box.shape)
    mu = np.atleast_1d(np.asarray(mu, dtype=float))
    step = y - game.pseudo_gradient(y) - game.rows.transpose_times(mu)
    stationarity = np.max(np.abs(y - game.box.project(step)))
    balance = np.max(np.abs(game.rows.residual(y)))
    return float(max(stationarity, balance))


def solve_vi(
    game: Game,
    y0: np.ndarray | None = None,
    tol: float = 1e-11,
    max_iter: int = 100,
) -> tuple[np.ndarray, np.ndarray, int, bool, str]:
    """Semismooth Newton on the natural map of the variational GNE's KKT system.

    ``Φ(y, μ) = [y − P_Ω(y − F(y) − Aᵀμ); A y − d] = 0`` with the generalized
    Jacobian ``[[I − D(I − ∂F), D Aᵀ], [A, 0]]`` (D: coordinates whose projection
    is inactive), least-squares steps (so rank-deficient coupled rows give the
    minimum-norm multiplier) and an Armijo line search on ``½‖Φ‖²``.
    Converges locally quadratically for strongly monotone ``F``; for affine
    ``F`` in a handful of steps. Far from the solution ``Φ`` can be flat in μ
    (every projection active, the Jacobian singular); where the line search
    fails, a block of extragradient steps on the monotone operator
    ``(y, μ) ↦ (F(y) + Aᵀμ, d − Ay)`` over ``Ω × R^l`` (globally convergent)
    moves the iterate on before Newton resumes. μ starts at the least-squares
    fit of ``F(y0) + Aᵀμ = 0``.

    Parameters
    ----------
    game : Game
        A game with a strongly monotone pseudo-gradient.
    y0 : array_like, shape (N, n), optional
        Starting strategies, projected on the boxes (default: the boxes' centres).
    tol : float, default 1e-11
        Stop when ``‖Φ(y, μ)‖∞`` is at most this.
    max_iter : int, default 100
        Most Newton iterations.

    Returns
    -------
    y : numpy.ndarray, shape (N, n)
    mu : numpy.ndarray, shape (l,)
    iterations : int
    converged : bool
    message : str

    Examples
    --------
    >>> import dispatch
    >>> g = dispatch.load_scenario("formation").game()
    >>> y, mu, it, ok, msg = solve_vi(g)
    >>> ok
    True
    """
    N, n, l = game.n_players, game.n_strategy, game.n_rows
    A = game.rows.matrix
    d = game.rows.rhs
    lo, hi = game.box.lower.ravel(), game.box.upper.ravel()
    y = game.box.project(0.5 * (game.box.lower + game.box.upper) if y0 is None else y0).ravel()
    mu = np.linalg.lstsq(A.T, -game.pseudo_gradient(y).ravel(), rcond=None)[0]

    def residual(y: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = y - game.pseudo_gradient(y).ravel() - A.T @ mu
        return np.concatenate([y - np.clip(u, lo, hi), A @ y - d]), u

    def extragradient(y: np.ndarray, mu: np.ndarray, steps: int = 50) -> tuple:
        # Korpelevich's method, step 0.9/L with L the norm of the operator's Jacobian.
        jt = np.block([[game.pseudo_gradient_jacobian(y), A.T], [-A, np.zeros((l, l))]])
        gamma = 0.9 / max(float(np.linalg.norm(jt, 2)), 1e-300)
        for _ in range(steps):
            y_half = np.clip(y - gamma * (game.pseudo_gradient(y).ravel() + A.T @ mu), lo, hi)
            mu_half = mu - gamma * (d - A @ y)
            y = np.clip(y - gamma * (game.pseudo_gradient(y_half).ravel() + A.T @ mu_half), lo, hi)
            mu = mu - gamma * (d - A @ y_half)
        return y, mu

    phi, u = residual(y, mu)
    merit = 0.5 * float(phi @ phi)
    eye = np.eye(N * n)
    for it in range(1, max_iter + 1):
        if np.max(np.abs(phi)) <= tol:
            return y.reshape(N, n), mu, it - 1, True, "KKT residual below tolerance"
        free = ((u > lo) & (u < hi)).astype(float)
        jf = game.pseudo_gradient_jacobian(y)
        top = np.hstack([eye - free[:, None] * (eye - jf), free[:, None] * A.T])
        bottom = np.hstack([A, np.zeros((l, l))])
        jac = np.vstack([top, bottom])
        step = np.linalg.lstsq(jac, -phi, rcond=None)[0]
        t = 1.0
        while t > 1e-12:
            y_new, mu_new = y + t * step[: N * n], mu + t * step[N * n :]
            phi_new, u_new = residual(y_new, mu_new)
            merit_new = 0.5 * float(phi_new @ phi_new)
            if merit_new <= (1.0 - 1e-4 * t) * merit or merit_new < 1e-30:
                break
            t *= 0.5
        else:
            y_new, mu_new = extragradient(y, mu)
            phi_new, u_new = residual(y_new, mu_new)
            merit_new = 0.5 * float(phi_new @ phi_new)
        y, mu, phi, u, merit = y_new, mu_new, phi_new, u_new, merit_new
    ok = np.max(np.abs(phi)) <= tol
    return y.reshape(N, n), mu, max_iter, bool(ok), "iteration limit reached"


_LIMIT_LABELS = np.array(["lower", "", "upper"], dtype=object)


def _names_index(game: Game) -> pd.Index:
    """The players' names as one ``generator`` index, shared by every Series of a result."""
    names = game.names
    labels = np.fromiter(names, dtype=object, count=len(names))
    return pd.Index(labels, name="generator", copy=False)


def _limits(game: Game, y: np.ndarray, index: pd.Index) -> pd.Series:
    """``"lower"``, ``"upper"`` or ``""`` per unit: the first coordinate on a limit."""
    act = game.box.active(y)
    if act.shape[1] == 1:
        first = act[:, 0]
    else:
        first = act[np.arange(act.shape[0]), np.argmax(act != 0, axis=1)]
    return pd.Series(_LIMIT_LABELS[first + 1], index=index, name="at_limit")


def _accounts(market: Market, y: np.ndarray, index: pd.Index) -> pd.DataFrame:
    """:meth:`Market.accounts` on the result's index: output, revenue, cost, profit, marginal cost."""
    # Columns the frame keeps as they are (copy=False: no consolidation into one block,
    # whose fresh 5·N doubles cost more in page faults than they save).
    revenue, cost = market.revenue(y), market.cost.value(y)
    columns = {"p_mw": y.copy(), "revenue_per_h": revenue, "cost_per_h": cost,
               "profit_per_h": revenue - cost, "marginal_cost_per_mwh": market.cost.marginal(y)}  # fmt: skip
    return pd.DataFrame(columns, index=index, copy=False)


def _profit(market: Market, y: np.ndarray, index: pd.Index) -> pd.Series:
    """The ``profit_per_h`` column of :func:`_accounts` alone (the JSON answer wants only it)."""
    return pd.Series(market.profit(y), index=index, name="profit_per_h", copy=False)


def equilibrium_of_game(game: Game, method: str = "auto") -> EquilibriumResult:
    """:func:`equilibrium` for a :class:`~dispatch.market.game.Game` already built.

    Examples
    --------
    >>> import dispatch
    >>> g = dispatch.load_scenario().game()
    >>> equilibrium_of_game(g, method="vi").converged
    True
    """
    if method not in {"auto", "exact", "vi"}:
        raise DispatchError(f"unknown method {method!r}; use auto, exact or vi", field="method")
    if game.lines is not None:  # line rows: the grid QP's equilibrium (dispatch.market.linerows)
        return game.lines.equilibrium(game)
    market = game.market
    exact_ok = market is not None and isinstance(market.cost, QuadraticCost)
    if method == "exact" and not exact_ok:
        raise DispatchError("the exact solver needs a quadratic dispatch game", field="method")
    index = _names_index(game)
    if exact_ok and method != "vi":  # (solve_dispatch checks the demand)
        y, mu = solve_dispatch(market, game.box.lower[:, 0], game.box.upper[:, 0], game.rows.d[:, 0])
        y2, mu_arr = y[:, None], np.array([mu])
        iterations, converged, message, used = 1, True, "exact root of the balance", "exact-dispatch"
    else:
        if market is not None:
            check_demand_feasible(game.box.lower, game.box.upper, game.rows.d)
        y2, mu_arr, iterations, converged, message = solve_vi(game)
        used = "semismooth-newton"
        if not converged:
            raise SolverError(f"the equilibrium solver did not converge: {message}", field="method")
    # what every game's result holds, a dispatch game's adds its price and accounts
    common = dict(
        kkt_residual=kkt_residual(game, y2, mu_arr),
        converged=converged,
        method=used,
        iterations=iterations,
        message=message,
        at_limit=_limits(game, y2, index),
        aggregate=game.sigma(y2),
        y=y2,
    )
    if market is not None:
        y = y2[:, 0]
        dispatch = pd.Series(y, index=index, name="p_mw")
        accounts = _OnFirstUse(lambda: _accounts(market, y, index))
        least = (
            _OnFirstUse(lambda: _least_cost(game, index))
            if isinstance(market.cost, QuadraticCost)
            else None
        )
        return EquilibriumResult(
            dispatch=dispatch,
            multiplier=float(mu_arr[0]),
            price=float(market.price(float(common["aggregate"][0]))),
            **common,
            _profit=_OnFirstUse(lambda: _profit(market, y, index)),
            _accounts=accounts,
            _least_cost=least,
        )
    columns = [f"y{k + 1}" for k in range(game.n_strategy)]
    return EquilibriumResult(
        dispatch=pd.DataFrame(y2, index=index, columns=columns),
        multiplier=mu_arr,
        price=None,
        **common,
    )


def _least_cost(game: Game, index: pd.Index) -> LeastCostDispatch:
    """Least-cost dispatch: the same solver in a price-taking market (p0 = a = 0).

    With ``a = 0`` and ``p0 = 0`` unit i's condition reads ``c_i′(y) = −μ``, so the
    system marginal price is ``λ = −μ*``.
    """
    market = game.market
    assert market is not None
    taker = Market(market.names, market.cost, CournotPrice(0.0, 0.0))
    y, mu = solve_dispatch(taker, game.box.lower[:, 0], game.box.upper[:, 0], game.rows.d[:, 0])
    return LeastCostDispatch(
        dispatch=pd.Series(y, index=index, name="p_mw"),
        system_marginal_price=float(-mu),
        total_cost_per_h=float(np.sum(market.cost.value(y))),
    )
