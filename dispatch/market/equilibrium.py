"""The reference equilibrium: the variational GNE of Lemma 2, computed centrally.

``y* = P_Ω(y* − F(y*) − Aᵀμ*)`` and ``A·y* = d``. For the Cournot dispatch game
the balance fixes ``σ* = Σd``, so each unit's best output is an explicit clipped
affine function of the common multiplier μ, and μ* is the root of a monotone
piecewise-linear scalar function, found exactly after one sort
(:func:`solve_dispatch`). Any other strongly monotone game goes to a semismooth
Newton method on the natural map of the KKT system (:func:`solve_vi`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from dispatch.errors import DispatchError, SolverError
from dispatch.market.constraints import check_demand_feasible
from dispatch.market.cournot import CournotPrice, Market, QuadraticCost
from dispatch.market.game import Game

__all__ = [
    "EquilibriumResult",
    "LeastCostDispatch",
    "kkt_residual",
    "solve_dispatch",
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
    profit: pd.Series | None = None
    accounts: pd.DataFrame | None = None
    least_cost: LeastCostDispatch | None = None
    y: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)), repr=False)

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
        if self.least_cost is not None:
            out["least_cost"] = {
                "dispatch": {k: float(v) for k, v in self.least_cost.dispatch.items()},
                "system_marginal_price": self.least_cost.system_marginal_price,
                "total_cost_per_h": self.least_cost.total_cost_per_h,
            }
        return out


def _clipped_linear_root(
    c: np.ndarray, s: np.ndarray, lo: np.ndarray, hi: np.ndarray, target: float
) -> tuple[float, np.ndarray]:
    """Solve ``Σ_i clip((c_i − μ)/s_i, lo_i, hi_i) = target`` for μ, exactly.

    ``s_i ≥ 0``; a unit with ``s_i = 0`` is a step: ``hi`` for μ < c_i, ``lo`` for
    μ > c_i, and anything in between at μ = c_i. The sum ``S(μ)`` is
    non-increasing and piecewise linear; after sorting its 2N breakpoints, a
    cumulative sum gives S at every breakpoint, the segment (or jump) holding
    the target is located by binary search, and μ* is then recomputed from
    that segment's exact active set, so the result is exact to rounding.
    """
    smooth = s > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(smooth, 1.0 / np.where(smooth, s, 1.0), 0.0)
    # Breakpoints: a smooth unit leaves its upper limit at c − s·hi and reaches
    # its lower limit at c − s·lo; a step unit jumps at c.
    pos = np.concatenate([np.where(smooth, c - s * hi, c), np.where(smooth, c - s * lo, np.inf)])
    dslope = np.concatenate([-inv, inv])
    jump = np.concatenate([np.where(smooth, 0.0, lo - hi), np.zeros_like(c)])
    keep = np.isfinite(pos)
    pos, dslope, jump = pos[keep], dslope[keep], jump[keep]
    order = np.argsort(pos, kind="stable")
    pos, dslope, jump = pos[order], dslope[order], jump[order]
    slope_after = np.cumsum(dslope)
    gaps = np.diff(pos)
    # value just before breakpoint k (left limit) and just after it
    before = float(np.sum(hi)) + np.concatenate(
        [[0.0], np.cumsum(jump[:-1] + slope_after[:-1] * gaps)]
    )
    after = before + jump
    # S is non-increasing: the first breakpoint whose right value is <= target.
    k = int(np.searchsorted(-after, -target, side="left"))
    k = min(k, pos.size - 1)
    if k == 0 or before[k] >= target or slope_after[k - 1] == 0:
        mu = float(pos[k])  # the target sits at breakpoint k (a kink or a jump)
    else:
        mu = float(pos[k - 1] + (target - after[k - 1]) / slope_after[k - 1])

    def outputs(m: float) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.clip(np.where(smooth, (c - m) * inv, np.where(c < m, lo, hi)), lo, hi)
        return y

    y = outputs(mu)
    interior = smooth & (y > lo) & (y < hi)
    # At a step unit's price the target sits inside its jump: μ* is that price
    # exactly and the tied units absorb the rest, so μ must not be moved.
    if interior.any() and not np.any(~smooth & (c == mu)):
        # Recompute μ from the active set: Σ_I (c_i − μ)/s_i + Σ_rest y_i = target.
        rest = float(np.sum(y[~interior]))
        mu = float((np.sum(c[interior] * inv[interior]) + rest - target) / np.sum(inv[interior]))
        y = outputs(mu)
    ties = ~smooth & (c == mu)
    if ties.any():
        # Step units priced exactly at μ* share what the others leave, pro rata to range.
        others = float(np.sum(y[~ties]))
        span = hi[ties] - lo[ties]
        need = target - others - float(np.sum(lo[ties]))
        share = need / float(np.sum(span)) if np.sum(span) > 0 else 0.0
        y[ties] = lo[ties] + np.clip(share, 0.0, 1.0) * span
    return mu, y


def solve_dispatch(
    market: Market, p_min_mw: np.ndarray, p_max_mw: np.ndarray, demand_mw: np.ndarray
) -> tuple[np.ndarray, float]:
    """Exact variational GNE of the quadratic Cournot dispatch game.

    With ``σ* = Σd`` fixed by the balance, unit i's stationarity
    ``β_i + 2ξ_i y + a·y − (p0 − a·Σd) + μ = 0`` gives
    ``y_i(μ) = clip((p0 − a·Σd − β_i − μ)/(2ξ_i + a), p_min_i, p_max_i)``, and μ*
    solves ``Σ_i y_i(μ) = Σd``. O(N log N).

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


def _limits(game: Game, y: np.ndarray) -> pd.Series:
    act = game.box.active(y)
    labels = np.where(act == -1, "lower", np.where(act == 1, "upper", ""))
    # A unit is "on a limit" if any coordinate is.
    per_unit = [next((x for x in row if x), "") for row in labels]
    return pd.Series(per_unit, index=pd.Index(game.names, name="generator"), name="at_limit")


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
    market = game.market
    exact_ok = market is not None and isinstance(market.cost, QuadraticCost)
    if method == "exact" and not exact_ok:
        raise DispatchError("the exact solver needs a quadratic dispatch game", field="method")
    index = pd.Index(game.names, name="generator")
    if market is not None:
        check_demand_feasible(game.box.lower, game.box.upper, game.rows.d)
    if exact_ok and method != "vi":
        y, mu = solve_dispatch(market, game.box.lower[:, 0], game.box.upper[:, 0], game.rows.d[:, 0])
        y2, mu_arr = y[:, None], np.array([mu])
        iterations, converged, message, used = 1, True, "exact root of the balance", "exact-dispatch"
    else:
        y2, mu_arr, iterations, converged, message = solve_vi(game)
        used = "semismooth-newton"
        if not converged:
            raise SolverError(f"the equilibrium solver did not converge: {message}", field="method")
    residual = kkt_residual(game, y2, mu_arr)
    sigma = game.sigma(y2)
    if market is not None:
        y = y2[:, 0]
        dispatch = pd.Series(y, index=index, name="p_mw")
        accounts = market.accounts(y)
        least = _least_cost(game) if isinstance(market.cost, QuadraticCost) else None
        return EquilibriumResult(
            dispatch=dispatch,
            multiplier=float(mu_arr[0]),
            price=float(market.price(float(sigma[0]))),
            kkt_residual=residual,
            converged=converged,
            method=used,
            iterations=iterations,
            message=message,
            at_limit=_limits(game, y2),
            aggregate=sigma,
            profit=accounts["profit_per_h"],
            accounts=accounts,
            least_cost=least,
            y=y2,
        )
    columns = [f"y{k + 1}" for k in range(game.n_strategy)]
    return EquilibriumResult(
        dispatch=pd.DataFrame(y2, index=index, columns=columns),
        multiplier=mu_arr,
        price=None,
        kkt_residual=residual,
        converged=converged,
        method=used,
        iterations=iterations,
        message=message,
        at_limit=_limits(game, y2),
        aggregate=sigma,
        y=y2,
    )


def _least_cost(game: Game) -> LeastCostDispatch:
    """Least-cost dispatch: the same solver in a price-taking market (p0 = a = 0).

    With ``a = 0`` and ``p0 = 0`` unit i's condition reads ``c_i′(y) = −μ``, so the
    system marginal price is ``λ = −μ*``.
    """
    market = game.market
    assert market is not None
    taker = Market(market.names, market.cost, CournotPrice(0.0, 0.0))
    y, mu = solve_dispatch(taker, game.box.lower[:, 0], game.box.upper[:, 0], game.rows.d[:, 0])
    return LeastCostDispatch(
        dispatch=pd.Series(y, index=pd.Index(game.names, name="generator"), name="p_mw"),
        system_marginal_price=float(-mu),
        total_cost_per_h=float(np.sum(market.cost.value(y))),
    )
