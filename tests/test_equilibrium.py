"""Tests of dispatch.market.equilibrium: reference values, exact cases, KKT, independent solvers.

The reference dispatch is checked four ways: against the reference values of
``data/README.md`` (``references`` in ``conftest.py``),
against cases solved by hand here, against its own KKT conditions recomputed
from the output (not through ``kkt_residual``), and against two solvers that
share no code with ``dispatch``:

* ``dual_reference``: the 1-D dual. With σ* = Σd fixed, unit i's best output
  is ``clip((p0 − a·Σd − β_i − μ)/(2ξ_i + a), p_min_i, p_max_i)`` and μ* is a
  root of the continuous non-increasing function ``Σ_i y_i(μ) − Σd``, found
  here by ``scipy.optimize.brentq`` on a bracket where it changes sign: no sort,
  no breakpoints, no active set. Works for any N (used up to N = 10^4).
* ``qp_reference``: the primal QP ``min Σ c_i(y_i) + (a/2)y_i² − (p0 − aΣd)y_i``
  over the boxes with ``Σy = Σd``, with the balance eliminated exactly through
  one unit and the rest solved by bounded least squares
  (``scipy.optimize.lsq_linear(method="bvls")``); a point is used only once a
  bound from its own KKT violations (``distance_bound``) puts it within 1e-9 MW
  of the optimum. An earlier version kept the balance as a penalty row of
  weight 1e5 and trusted BVLS: on a unit whose box is 1e-30 MW wide it then
  returned a point 1 MW off the balance (the first ``@example`` below:
  Σd = Σp_min, so ``y = p_min`` is the only feasible point). General NLP
  solvers (SLSQP, trust-constr) reach only 1e-4 to 1e-5 MW on these tables, so
  they cannot check 1e-6.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import optimize

import dispatch
from dispatch.errors import DispatchError, InfeasibleError
from dispatch.market.cournot import CournotPrice, Market, QuadraticCost
from dispatch.market.equilibrium import (
    EquilibriumResult,
    equilibrium_of_game,
    kkt_residual,
    solve_dispatch,
    solve_dispatch_batch,
    solve_vi,
)

# --------------------------------------------------------------------------- #
# helpers


def make_table(beta, xi, p_min, p_max, d, alpha=None, names=None) -> pd.DataFrame:
    """A generator table with the given market columns and plausible dynamics."""
    beta = np.asarray(beta, dtype=float)
    n = beta.size
    return pd.DataFrame(
        {
            "name": list(names) if names is not None else [f"U{i + 1}" for i in range(n)],
            "T_m": 0.3,
            "T_e": 0.1,
            "K_m": 1.0,
            "K_e": 1.0,
            "D": 4.0,
            "H": 4.0,
            "R": 0.05,
            "alpha": np.zeros(n) if alpha is None else np.asarray(alpha, float),
            "beta": beta,
            "xi": np.broadcast_to(np.asarray(xi, float), (n,)),
            "P0": np.asarray(p_min, float),
            "d": np.broadcast_to(np.asarray(d, float), (n,)),
            "p_min": np.broadcast_to(np.asarray(p_min, float), (n,)),
            "p_max": np.broadcast_to(np.asarray(p_max, float), (n,)),
        }
    )


def columns(table: pd.DataFrame) -> tuple[np.ndarray, ...]:
    return tuple(table[c].to_numpy(float) for c in ("beta", "xi", "p_min", "p_max", "d"))


def assert_kkt(table: pd.DataFrame, p0: float, a: float, y, mu: float) -> None:
    """KKT of the variational GNE recomputed from the output, by the paper's Sec. V.B costs.

    Unit i's stationarity residual g_i = β_i + 2ξ_i·y_i − (p0 − a·Σd) + a·y_i + μ
    must vanish inside its box, be ≥ 0 on its lower limit and ≤ 0 on its upper;
    Σy = Σd; every y_i in its box.
    """
    beta, xi, lo, hi, d = columns(table)
    y = np.asarray(y, dtype=float)
    total = float(d.sum())
    g = beta + 2 * xi * y - (p0 - a * total) + a * y + mu
    # g is a sum of terms of these sizes: rounding leaves ~1e-15 of the largest.
    scale = max(
        1.0, abs(p0 - a * total), np.max(np.abs(beta)), np.max((2 * xi + a) * np.abs(y)), abs(mu)
    )
    tol = 1e-11 * scale
    assert np.all(y >= lo), "a unit below its lower limit"
    assert np.all(y <= hi), "a unit above its upper limit"
    # An N-term sum of values up to max|y| rounds to ~N·eps relative.
    assert abs(y.sum() - total) <= 1e-12 * max(1.0, np.abs(d).sum())
    free = lo < hi
    interior = (y > lo) & (y < hi)
    assert np.all(np.abs(g[interior]) <= tol), np.max(np.abs(g[interior]))
    assert np.all(g[free & (y == lo)] >= -tol)
    assert np.all(g[free & (y == hi)] <= tol)


def dual_reference(table: pd.DataFrame, p0: float, a: float) -> tuple[np.ndarray, float]:
    """Independent solve of the 1-D dual with brentq (see the module docstring)."""
    beta, xi, lo, hi, d = columns(table)
    total = float(d.sum())
    c = p0 - a * total - beta
    s = 2 * xi + a
    assert np.all(s > 0), "the dual reference needs strictly convex units"

    def excess(mu: float) -> float:
        return float(np.sum(np.clip((c - mu) / s, lo, hi)) - total)

    # Below every unit's upper breakpoint all sit on p_max (excess ≥ 0); above every
    # lower breakpoint all sit on p_min (excess ≤ 0).
    left = float(np.min(c - s * hi)) - 1.0
    right = float(np.max(c - s * lo)) + 1.0
    mu = optimize.brentq(excess, left, right, xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=500)
    return np.clip((c - mu) / s, lo, hi), float(mu)


def distance_bound(
    table: pd.DataFrame, p0: float, a: float, y, pinned: np.ndarray | None = None
) -> tuple[float, float]:
    """``(bound, μ)``: a bound on ``‖y − y*‖∞`` for a feasible ``y`` from its KKT violations.

    With ``F`` the QP's objective (Hessian ``diag(s) ⪰ s_min·I``) and
    ``g = ∇F(y) + μ·1`` for any μ (``Σ(y − y*) = 0`` makes μ free):
    ``½·s_min‖y − y*‖² ≤ F(y) − F(y*) ≤ gᵀ(y − y*) ≤ Σ_i v_i·|y_i − y*_i|``, where
    ``v_i`` is the part of ``g_i`` of the wrong sign (``|g_i|`` inside the box,
    ``max(−g_i, 0)`` on the lower limit, ``max(g_i, 0)`` on the upper). Units
    narrower than 1e-6 MW enter with ``|y_i − y*_i| ≤ width``: ``E = Σ v_i·w_i``;
    the others through ``V = ‖v‖₂``; so ``‖y − y*‖ ≤ (V + √(V² + 2·s_min·E))/s_min``.
    The least such bound over the μ that make some ``g_i`` vanish is taken,
    with its μ (the multiplier, when the bound is at rounding level).

    ``pinned`` units are held at their value in ``y``: the bound is then the
    one to the optimum ``y*_t`` of the problem with them fixed, plus the sum of
    their widths, since ``‖y*_t − y*‖∞`` is at most that (fixing them changes
    the others' total by no more, and the others all move the same way with μ).
    """
    beta, xi, lo, hi, d = columns(table)
    y = np.asarray(y, dtype=float)
    total = float(d.sum())
    base = beta + 2 * xi * y - (p0 - a * total) + a * y  # g without μ
    g = base[None, :] - base[:, None]  # row j: μ = −base_j, unit j stationary
    at_lo, at_hi = y <= lo, y >= hi
    v = np.where(at_lo, np.maximum(-g, 0.0), np.where(at_hi, np.maximum(g, 0.0), np.abs(g)))
    width = hi - lo
    pinned = np.zeros(y.size, dtype=bool) if pinned is None else pinned
    v[:, (at_lo & at_hi) | pinned] = 0.0  # fixed units
    s_min = float(np.min(2 * xi + a))
    small = width <= 1e-6
    E = np.sum(v[:, small] * width[small], axis=1)
    V = np.linalg.norm(v[:, ~small], axis=1)
    bounds = (V + np.sqrt(V * V + 2 * s_min * E)) / s_min
    best = int(np.argmin(bounds))
    return float(bounds[best]) + float(np.sum(width[pinned])), float(-base[best])


NARROW_BOX_MW = 1e-12
CERTIFIED_MW = 1e-9  # the QP reference's distance to the optimum, at most


def qp_reference(table: pd.DataFrame, p0: float, a: float) -> tuple[np.ndarray, float]:
    """Independent primal QP solve by bounded least squares (see the module docstring): ``(y, μ)``.

    The balance is eliminated exactly through one free unit k,
    ``y_k = R − Σ_(j≠k) y_j``, which leaves a bounded least-squares problem in
    the others (``scipy.optimize.lsq_linear(method="bvls")``, an active-set
    method) whose optimum is that of the QP with k's box dropped. If ``y_k``
    lands in its box, the point is feasible and optimal for a relaxation,
    hence the QP's optimum (k is stationary: μ = c_k − s_k·y_k). Some k
    always qualifies (a unit inside its box, or the one whose bound multiplier
    vanishes at an end of the interval of valid μ); they are tried widest box
    first. BVLS stops on a small relative change of its cost, which a unit
    whose box is tiny, or whose multiplier is zero, hardly moves, so ``y_k``
    may miss its box by about such a box: it is put on the box and the others
    give or take the difference pro rata to their room. A candidate is
    accepted only once :func:`distance_bound` certifies it within
    ``CERTIFIED_MW`` of the optimum, whatever BVLS reported.
    """
    beta, xi, lo, hi, d = columns(table)
    total = float(d.sum())
    c = p0 - a * total - beta
    s = 2 * xi + a
    size = max(1.0, float(np.max(np.abs(hi))), abs(total))
    # A box narrower than BVLS's own tolerances (seen at 1e-180 MW) is pinned for
    # it, at the lower end or as far up as the balance needs; the certificate
    # counts what that can cost (at most the widths, ≤ 5e-11 MW here).
    narrow = (hi - lo) <= NARROW_BOX_MW
    y = lo.copy()
    width = float(np.sum((hi - lo)[narrow]))
    if width > 0:
        need = total - float(hi[~narrow].sum()) - float(lo[narrow].sum())
        y[narrow] += min(max(need / width, 0.0), 1.0) * (hi - lo)[narrow]
    free = np.flatnonzero(~narrow)  # lsq_linear needs lb < ub: the rest are known
    if free.size == 0:
        return y, math.nan  # μ is not determined
    rest = total - float(y[narrow].sum())
    slack = 1e-13 * size  # the rounding of y_k's sum
    for k in free[np.argsort(-(hi - lo)[free], kind="stable")]:
        others = free[free != k]
        x = np.empty(0)
        if others.size:
            r = np.sqrt(s[others])
            rk = np.sqrt(s[k])
            # Σ_j ½(√s_j·y_j − c_j/√s_j)² + ½(√s_k·Σ_j y_j − (√s_k·R − c_k/√s_k))²
            A = np.vstack([np.diag(r), np.full((1, others.size), rk)])
            rhs = np.concatenate([c[others] / r, [rk * rest - c[k] / rk]])
            res = optimize.lsq_linear(
                A, rhs, bounds=(lo[others], hi[others]), method="bvls", tol=1e-14,
                max_iter=50 * others.size,
            )  # fmt: skip
            # BVLS leaves a unit on a bound a few ulps off it: put it there.
            x = np.where(res.active_mask < 0, lo[others], res.x)
            x = np.where(res.active_mask > 0, hi[others], x)
        yk = rest - float(x.sum())
        on_box = min(max(yk, lo[k]), hi[k])
        if min(on_box - lo[k], hi[k] - on_box) <= slack:  # on a limit but for rounding
            on_box = lo[k] if on_box - lo[k] <= hi[k] - on_box else hi[k]
        excess = yk - on_box  # what the others must give (< 0) or take (> 0) to keep the balance
        if abs(excess) > slack:
            room = (x - lo[others]) if excess < 0 else (hi[others] - x)
            if not float(room.sum()) >= abs(excess) - slack:  # (False on NaN too)
                continue
            x = x + excess * room / float(room.sum())  # pro rata: a unit on its limit stays
            x = np.clip(x, lo[others], hi[others])
        candidate = y.copy()
        candidate[others] = x
        candidate[k] = on_box
        bound, mu = distance_bound(table, p0, a, candidate, pinned=narrow)
        if bound <= CERTIFIED_MW:
            return candidate, mu
    raise AssertionError(f"the QP reference certified no point within {CERTIFIED_MW} MW")


def random_table(rng: np.random.Generator, n: int, fixed_fraction: float = 0.0) -> pd.DataFrame:
    """A random table whose costs spread widely, so that many units sit on a limit."""
    p_min = rng.uniform(0, 50, n)
    width = rng.uniform(0, 40, n)
    width[rng.random(n) < fixed_fraction] = 0.0
    frac = rng.uniform(0.1, 0.9)
    return make_table(
        beta=rng.uniform(0, 60, n),
        xi=rng.uniform(0.02, 1.0, n),
        p_min=p_min,
        p_max=p_min + width,
        d=p_min + frac * width,
        alpha=rng.uniform(0, 10, n),
    )


def solve(table: pd.DataFrame, p0: float, a: float, **kw) -> EquilibriumResult:
    return dispatch.equilibrium(table, p0=p0, a=a, **kw)


# --------------------------------------------------------------------------- #
# (1) the reference values (data/README.md; p0 = 80, a = 0.1)


@pytest.mark.parametrize("name", ["seed", "seed-text-demand"])
def test_reference_values(name: str, references) -> None:
    ref = references[name]
    result = dispatch.equilibrium(name)
    np.testing.assert_allclose(result.dispatch.to_numpy(), ref.y_mw, rtol=0, atol=ref.tol)
    assert result.multiplier == pytest.approx(ref.mu, abs=ref.tol)
    assert list(result.dispatch.index) == ["G1", "G2", "G3", "G4", "G5", "G6"]
    scenario = dispatch.load_scenario(name)
    assert scenario.generators.loc["G5", "d"] == ref.d5_mw
    total = scenario.generators["d"].sum()
    assert result.price == pytest.approx(80.0 - 0.1 * total, abs=1e-12)
    assert result.price == pytest.approx(ref.price, abs=1e-12)
    assert {k: v for k, v in result.at_limit.items() if v} == ref.at_limit
    assert result.kkt_residual < 1e-12
    assert result.converged and result.method == "exact-dispatch"
    assert_kkt(scenario.generators, 80.0, 0.1, result.dispatch.to_numpy(), result.multiplier)


def test_seed_has_g6_on_its_upper_limit_only() -> None:
    result = dispatch.equilibrium()
    assert result.at_limit.to_dict() == {
        "G1": "",
        "G2": "",
        "G3": "",
        "G4": "",
        "G5": "",
        "G6": "upper",
    }
    assert result.dispatch["G6"] == 37.0  # exactly p_max, not near it


def test_text_demand_is_interior() -> None:
    result = dispatch.equilibrium("seed-text-demand")
    assert (result.at_limit == "").all()
    table = dispatch.load_scenario("seed-text-demand").generators
    assert np.all(result.dispatch > table["p_min"]) and np.all(result.dispatch < table["p_max"])


def test_default_scenario_is_the_seed() -> None:
    pd.testing.assert_series_equal(
        dispatch.equilibrium().dispatch, dispatch.equilibrium("seed").dispatch
    )


def test_p0_moves_only_multiplier_and_price() -> None:
    base = dispatch.equilibrium()
    shifted = dispatch.equilibrium(p0=95.0)
    np.testing.assert_allclose(shifted.dispatch, base.dispatch, rtol=0, atol=1e-12)
    assert shifted.multiplier - base.multiplier == pytest.approx(15.0, abs=1e-9)
    assert shifted.price - base.price == pytest.approx(15.0, abs=1e-9)


# --------------------------------------------------------------------------- #
# (2) cases solved by hand


def test_identical_units_share_evenly() -> None:
    n, beta, xi, total, p0, a = 4, 10.0, 0.5, 120.0, 80.0, 0.1
    table = make_table([beta] * n, xi, 0.0, 100.0, total / n)
    result = solve(table, p0, a)
    share = total / n  # 30 MW each
    # β + 2ξ·y − (p0 − aΣd) + a·y + μ = 0  ⇒  μ = 80 − 12 − 10 − 1.1·30 = 25
    mu = p0 - a * total - beta - (2 * xi + a) * share
    assert mu == pytest.approx(25.0)
    np.testing.assert_allclose(result.dispatch.to_numpy(), share, rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(mu, abs=1e-12)
    assert result.price == pytest.approx(68.0, abs=1e-12)
    # profit = 68·30 − (0 + 10·30 + 0.5·30²) = 1290 $/h each
    np.testing.assert_allclose(result.profit.to_numpy(), 1290.0, rtol=1e-13)


def test_a_unit_pinned_at_its_upper_limit() -> None:
    # A is cheap but capped at 10 MW; B covers the rest.
    table = make_table([0.0, 50.0], 1.0, 0.0, [10.0, 100.0], 20.0, names=["A", "B"])
    result = solve(table, 80.0, 0.1)
    # Without A's cap y_A − y_B = 50/2.1 and y_A + y_B = 40 give y_A ≈ 31.9 > 10.
    # So y_A = 10, y_B = 30, and B's stationarity 50 + 60 − 76 + 3 + μ = 0: μ = −37.
    np.testing.assert_allclose(result.dispatch.to_numpy(), [10.0, 30.0], rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(-37.0, abs=1e-12)
    assert result.at_limit.to_dict() == {"A": "upper", "B": ""}
    # A's stationarity residual 0 + 20 − 76 + 1 − 37 = −92 ≤ 0: it would produce more.
    assert_kkt(table, 80.0, 0.1, result.dispatch.to_numpy(), result.multiplier)


def test_a_unit_pinned_at_its_lower_limit() -> None:
    table = make_table([0.0, 50.0], 1.0, [0.0, 15.0], 100.0, 20.0, names=["A", "B"])
    result = solve(table, 80.0, 0.1)
    # Interior y_B would be (40 − 50/2.1)/2 ≈ 8.1 < 15: B sits on 15, A takes 25.
    # A: 0 + 50 − 76 + 2.5 + μ = 0 ⇒ μ = 23.5.
    np.testing.assert_allclose(result.dispatch.to_numpy(), [25.0, 15.0], rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(23.5, abs=1e-12)
    assert result.at_limit.to_dict() == {"A": "", "B": "lower"}


def test_price_taking_market_is_the_least_cost_merit_order() -> None:
    # a = 0: every interior unit runs at the same marginal cost λ = p0 − μ.
    scenario = dispatch.load_scenario(a=0.0)
    table = scenario.generators
    result = dispatch.equilibrium(scenario)
    y = result.dispatch.to_numpy()
    marginal = table["beta"].to_numpy() + 2 * table["xi"].to_numpy() * y
    lam = 80.0 - result.multiplier
    interior = (result.at_limit == "").to_numpy()
    assert interior.sum() >= 2
    np.testing.assert_allclose(marginal[interior], lam, rtol=0, atol=1e-10)
    assert np.all(marginal[(result.at_limit == "upper").to_numpy()] <= lam + 1e-10)
    assert np.all(marginal[(result.at_limit == "lower").to_numpy()] >= lam - 1e-10)
    assert result.price == 80.0
    least = result.least_cost
    assert least.system_marginal_price == pytest.approx(lam, abs=1e-10)
    np.testing.assert_allclose(least.dispatch.to_numpy(), y, rtol=0, atol=1e-10)
    cost = table["alpha"] + table["beta"] * y + table["xi"] * y**2
    assert least.total_cost_per_h == pytest.approx(cost.sum(), rel=1e-13)


def test_price_taking_two_units_by_hand() -> None:
    # 10 + 2·y1 = 20 + y2 and y1 + y2 = 30: y1 = 40/3, y2 = 50/3, λ = 110/3.
    table = make_table([10.0, 20.0], [1.0, 0.5], 0.0, 100.0, 15.0)
    result = solve(table, 80.0, 0.0)
    np.testing.assert_allclose(result.dispatch.to_numpy(), [40 / 3, 50 / 3], rtol=0, atol=1e-12)
    assert result.least_cost.system_marginal_price == pytest.approx(110 / 3, abs=1e-12)
    assert result.multiplier == pytest.approx(80 - 110 / 3, abs=1e-12)


def test_least_cost_is_independent_of_the_cournot_slope() -> None:
    base = dispatch.equilibrium()
    other = dispatch.equilibrium(a=0.4, p0=20.0)
    pd.testing.assert_series_equal(base.least_cost.dispatch, other.least_cost.dispatch)


def test_step_units_merit_order() -> None:
    # xi = 0 and a = 0: linear costs, each unit all-or-nothing around its price.
    table = make_table([10.0, 20.0, 30.0], 0.0, 0.0, 50.0, 70.0 / 3)
    result = solve(table, 80.0, 0.0)
    np.testing.assert_allclose(result.dispatch.to_numpy(), [50.0, 20.0, 0.0], rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(80.0 - 20.0, abs=1e-12)  # the marginal unit's β
    assert result.at_limit.tolist() == ["upper", "", "lower"]
    assert_kkt(table, 80.0, 0.0, result.dispatch.to_numpy(), result.multiplier)


def test_tied_step_units_share_pro_rata() -> None:
    table = make_table([10.0, 20.0, 20.0, 30.0], 0.0, 0.0, [50.0, 20.0, 60.0, 50.0], 25.0)
    result = solve(table, 80.0, 0.0)
    y = result.dispatch.to_numpy()
    # 50 MW left for the two units priced at 20, shared in proportion to their ranges 20 : 60
    np.testing.assert_allclose(y, [50.0, 12.5, 37.5, 0.0], rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(60.0, abs=1e-12)
    assert_kkt(table, 80.0, 0.0, y, result.multiplier)


def test_step_units_mixed_with_a_smooth_unit() -> None:
    # S1: β = 10 on [5, 20]; S2, S3: β = 30 on [0, 10]; Q: marginal cost = y on [0, 50].
    # For 10 < λ < 30 the total is 20 + λ ∈ (30, 50); at λ = 30 it spans [50, 70]:
    # Σd = 60 puts λ* at 30 exactly, Q at 30 MW and 10 MW on S2 + S3.
    table = make_table(
        [10.0, 30.0, 30.0, 0.0],
        [0.0, 0.0, 0.0, 0.5],
        [5.0, 0.0, 0.0, 0.0],
        [20.0, 10.0, 10.0, 50.0],
        15.0,
    )
    result = solve(table, 80.0, 0.0)
    y = result.dispatch.to_numpy()
    assert y.sum() == pytest.approx(60.0, abs=1e-12)
    np.testing.assert_allclose(y, [20.0, 5.0, 5.0, 30.0], rtol=0, atol=1e-12)
    assert result.multiplier == pytest.approx(50.0, abs=1e-12)  # λ = p0 − μ = 30
    assert_kkt(table, 80.0, 0.0, y, result.multiplier)
    assert result.kkt_residual < 1e-12


@pytest.mark.parametrize("where", ["lower", "upper"])
def test_demand_exactly_at_the_total_limit(where: str) -> None:
    table = dispatch.load_scenario().generators.copy()
    limit = "p_min" if where == "lower" else "p_max"
    table["d"] = table[limit]  # Σd = Σ p_min = 160 or Σ p_max = 222
    result = solve(table, 80.0, 0.1)
    np.testing.assert_array_equal(result.dispatch.to_numpy(), table[limit].to_numpy())
    assert (result.at_limit == where).all()
    assert_kkt(table, 80.0, 0.1, result.dispatch.to_numpy(), result.multiplier)
    vi = solve(table, 80.0, 0.1, method="vi")
    np.testing.assert_allclose(vi.dispatch.to_numpy(), table[limit].to_numpy(), rtol=0, atol=1e-9)


def test_a_fixed_unit_keeps_its_output() -> None:
    table = dispatch.load_scenario().generators.copy()
    table.loc["G3", ["p_min", "p_max"]] = 27.0
    result = solve(table, 80.0, 0.1)
    assert result.dispatch["G3"] == 27.0
    assert_kkt(table, 80.0, 0.1, result.dispatch.to_numpy(), result.multiplier)


def test_one_unit_takes_all_the_demand() -> None:
    table = make_table([12.0], 1.0, 0.0, 50.0, 30.0)
    result = solve(table, 80.0, 0.1)
    assert result.dispatch.iloc[0] == pytest.approx(30.0, abs=1e-12)
    # 12 + 60 − (80 − 3) + 3 + μ = 0
    assert result.multiplier == pytest.approx(2.0, abs=1e-12)


# --------------------------------------------------------------------------- #
# (3) + (4) KKT from the output, and agreement with the independent solvers


unit = st.tuples(
    st.floats(0.0, 40.0),  # β
    st.floats(0.02, 2.0),  # ξ
    st.floats(0.0, 60.0),  # p_min
    st.one_of(st.just(0.0), st.floats(0.0, 40.0)),  # p_max − p_min, sometimes fixed
)


# A unit 1e-30 MW wide with the demand at Σp_min (y = p_min is the only feasible point)
# and at Σp_max: the penalised BVLS reference once returned a point 1 MW off the balance.
TINY_BOX = [(0.0, 1.0, 0.0, 1.0), (0.0, 1.0, 4.0, 1.0), (3.0, 1.0, 0.0, 1e-30)]


@settings(max_examples=60, deadline=None)
@example(units=TINY_BOX, fraction=0.0, p0=0.0, a=0.0)
@example(units=TINY_BOX, fraction=1.0, p0=0.0, a=0.0)
@given(
    units=st.lists(unit, min_size=2, max_size=50),
    fraction=st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0)),
    p0=st.floats(-50.0, 200.0),
    a=st.one_of(st.just(0.0), st.floats(0.0, 0.5)),
)
def test_exact_solver_agrees_with_independent_solvers(units, fraction, p0, a) -> None:
    beta, xi, p_min, width = (np.array(v) for v in zip(*units, strict=True))
    table = make_table(beta, xi, p_min, p_min + width, p_min + fraction * width)
    result = solve(table, p0, a)
    y = result.dispatch.to_numpy()
    assert_kkt(table, p0, a, y, result.multiplier)
    y_dual, mu_dual = dual_reference(table, p0, a)
    # Both are exact up to rounding: the spec asks for 1e-6 MW.
    assert np.max(np.abs(y - y_dual)) <= 1e-6
    # μ* is unique only when some unit is inside its box; a margin far above the
    # rounding of y (a unit on a limit may come out a few ulps inside) makes sure.
    interior = (y > table["p_min"].to_numpy() + 1e-6) & (y < table["p_max"].to_numpy() - 1e-6)
    if interior.any():
        assert result.multiplier == pytest.approx(mu_dual, abs=1e-6)
    y_qp, mu_qp = qp_reference(table, p0, a)
    assert np.max(np.abs(y - y_qp)) <= 1e-6
    if interior.any():
        assert result.multiplier == pytest.approx(mu_qp, abs=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    units=st.lists(
        st.tuples(
            st.sampled_from([10.0, 20.0, 30.0, 40.0]),  # few prices: many ties
            st.one_of(st.just(0.0), st.floats(0.05, 1.0)),  # step units and smooth ones
            st.integers(0, 20),
            st.integers(0, 20),
        ),
        min_size=1,
        max_size=40,  # above 16 units: the selection path of solve_dispatch
    ),
    fraction=st.floats(0.0, 1.0),
    integral=st.booleans(),
)
def test_step_units_give_a_kkt_point(units, fraction, integral) -> None:
    """a = 0 and some ξ = 0: y*(μ) jumps; the demand may fall inside a jump."""
    beta, xi, p_min, width = (np.array(v, dtype=float) for v in zip(*units, strict=True))
    total = p_min.sum() + fraction * width.sum()
    if integral:  # an integral total often lands exactly on a jump's end
        total = float(np.clip(np.round(total), p_min.sum(), p_min.sum() + width.sum()))
    d = np.full(beta.size, total / beta.size)
    market = Market(
        tuple(f"U{i}" for i in range(beta.size)),
        QuadraticCost(np.zeros_like(beta), beta, xi),
        CournotPrice(80.0, 0.0),
    )
    y, mu = solve_dispatch(market, p_min, p_min + width, d)
    assert_kkt(make_table(beta, xi, p_min, p_min + width, d), 80.0, 0.0, y, mu)


LARGE_CASES = [(1_000, 11), (1_000, 12), (10_000, 21), (10_000, 22)]


@pytest.mark.parametrize(("n", "seed"), LARGE_CASES)
def test_large_tables_against_the_dual_reference(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    table = random_table(rng, n, fixed_fraction=0.02)
    p0, a = 120.0, float(rng.uniform(0.5, 5.0)) / n  # keeps p0 − a·Σd moderate
    result = solve(table, p0, a)
    y = result.dispatch.to_numpy()
    assert (result.at_limit != "").mean() > 0.3  # many limits active, as intended
    assert_kkt(table, p0, a, y, result.multiplier)
    y_dual, mu_dual = dual_reference(table, p0, a)
    assert np.max(np.abs(y - y_dual)) <= 1e-6
    assert result.multiplier == pytest.approx(mu_dual, abs=1e-6)


def tied_table(rng: np.random.Generator, n: int, step_units: bool = False) -> pd.DataFrame:
    """A random table where half the units repeat a few (β, ξ, p_min, p_max): many equal breakpoints.

    2 % of the units are fixed (p_min = p_max). With ``step_units`` a quarter have ξ = 0.
    """
    table = random_table(rng, n, fixed_fraction=0.02)
    tied = rng.random(n) < 0.5
    k = int(tied.sum())
    table.loc[tied, "beta"] = rng.choice([10.0, 20.0, 30.0, 40.0], k)
    table.loc[tied, "xi"] = rng.choice([0.1, 0.5], k)
    p_min = rng.choice([0.0, 10.0, 20.0], k)
    table.loc[tied, "p_min"] = p_min
    table.loc[tied, "p_max"] = p_min + rng.choice([0.0, 5.0, 10.0], k)
    if step_units:
        table.loc[rng.random(n) < 0.25, "xi"] = 0.0
    lo, hi = table["p_min"].to_numpy(), table["p_max"].to_numpy()
    table["d"] = lo + rng.uniform(0.2, 0.8) * (hi - lo)
    return table


@pytest.mark.parametrize("seed", [31, 32])
def test_1e5_units_with_ties_and_fixed_units_against_the_dual_reference(seed: int) -> None:
    # 10^5 units take the O(N) path (sample, gallop, selection) of solve_dispatch.
    rng = np.random.default_rng(seed)
    n = 100_000
    table = tied_table(rng, n)
    assert (table["p_min"] == table["p_max"]).mean() > 0.1
    p0, a = 120.0, float(rng.uniform(0.5, 5.0)) / n
    result = solve(table, p0, a)
    y = result.dispatch.to_numpy()
    assert_kkt(table, p0, a, y, result.multiplier)
    y_dual, mu_dual = dual_reference(table, p0, a)
    assert np.max(np.abs(y - y_dual)) <= 1e-6
    assert result.multiplier == pytest.approx(mu_dual, abs=1e-6)
    assert result.kkt_residual < 1e-9


def test_1e5_step_and_tied_units_give_a_kkt_point() -> None:
    """a = 0 and ξ = 0 on a quarter of the units: S(μ) jumps, at prices shared by thousands."""
    rng = np.random.default_rng(41)
    table = tied_table(rng, 100_000, step_units=True)
    beta, xi, lo, hi, d = columns(table)
    market = Market(
        tuple(f"U{i}" for i in range(beta.size)),
        QuadraticCost(np.zeros_like(beta), beta, xi),
        CournotPrice(80.0, 0.0),
    )
    y, mu = solve_dispatch(market, lo, hi, d)
    assert_kkt(table, 80.0, 0.0, y, mu)


def test_batch_solver_agrees_with_one_solve_per_variant() -> None:
    rng = np.random.default_rng(7)
    base = tied_table(rng, 40, step_units=False)
    beta, xi, lo, hi, _ = columns(base)
    B = 200
    scale = rng.uniform(0.8, 1.2, (2, B, beta.size))
    betas, xis = beta * scale[0], xi * scale[1]
    xis[:20, :5] = 0.0  # some variants with step units
    demand = lo + rng.uniform(0.0, 1.0, (B, 1)) * (hi - lo)  # from Σp_min to Σp_max
    p0 = rng.uniform(40.0, 150.0, B)
    a = np.where(np.arange(B) < 20, 0.0, rng.uniform(0.0, 0.3, B))
    y, mu = solve_dispatch_batch(betas, xis, lo, hi, demand, p0, a)
    assert y.shape == (B, beta.size) and mu.shape == (B,)
    for b in range(B):
        table = make_table(betas[b], xis[b], lo, hi, demand[b])
        assert_kkt(table, p0[b], a[b], y[b], mu[b])
        market = Market(
            tuple(table["name"]), QuadraticCost(np.zeros(beta.size), betas[b], xis[b]),
            CournotPrice(p0[b], a[b]),
        )  # fmt: skip
        y_one, _ = solve_dispatch(market, lo, hi, demand[b])
        np.testing.assert_allclose(y[b], y_one, rtol=0, atol=1e-9)
        if np.all(2 * xis[b] + a[b] > 0):
            y_dual, _ = dual_reference(table, p0[b], a[b])
            assert np.max(np.abs(y[b] - y_dual)) <= 1e-6


def test_batch_solver_on_wide_variants_and_an_infeasible_one() -> None:
    rng = np.random.default_rng(8)
    table = random_table(rng, 600, fixed_fraction=0.05)  # wider than the sorting path takes
    beta, xi, lo, hi, d = columns(table)
    demand = np.stack([d, lo + 0.3 * (hi - lo)])
    y, mu = solve_dispatch_batch(beta, xi, lo, hi, demand, 120.0, 0.01)
    for b in range(2):
        t = make_table(beta, xi, lo, hi, demand[b])
        y_dual, mu_dual = dual_reference(t, 120.0, 0.01)
        assert np.max(np.abs(y[b] - y_dual)) <= 1e-6
        assert mu[b] == pytest.approx(mu_dual, abs=1e-6)
    demand[1, 0] += float(np.sum(hi - demand[1])) + 1.0  # Σd beyond Σp_max
    with pytest.raises(InfeasibleError, match=r"variant 1: .*Σ p_max") as exc:
        solve_dispatch_batch(beta, xi, lo, hi, demand, 120.0, 0.01)
    assert exc.value.field == "d"


@pytest.mark.parametrize("seed", range(8))
def test_moderate_tables_against_the_primal_qp(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    table = random_table(rng, int(rng.integers(5, 60)), fixed_fraction=0.1)
    p0, a = float(rng.uniform(40, 150)), float(rng.uniform(0.0, 0.3))
    y = solve(table, p0, a).dispatch.to_numpy()
    assert np.max(np.abs(y - qp_reference(table, p0, a)[0])) <= 1e-6


# --------------------------------------------------------------------------- #
# (5) the general VI solver


@pytest.mark.parametrize("name", ["seed", "seed-text-demand"])
def test_vi_solver_agrees_on_the_seed(name: str) -> None:
    exact = dispatch.equilibrium(name)
    vi = dispatch.equilibrium(name, method="vi")
    assert vi.method == "semismooth-newton" and vi.converged
    # Newton stops at ‖Φ‖∞ ≤ 1e-11; ω ≈ 1.1 turns that into ~1e-11 MW.
    np.testing.assert_allclose(vi.dispatch.to_numpy(), exact.dispatch.to_numpy(), rtol=0, atol=1e-9)
    assert vi.multiplier == pytest.approx(exact.multiplier, abs=1e-9)
    assert vi.at_limit.equals(exact.at_limit)
    assert vi.kkt_residual < 1e-10


@pytest.mark.parametrize("seed", range(40))
def test_vi_solver_agrees_on_random_tables(seed: int) -> None:
    # Prices far from marginal cost put every projection on a limit at the start,
    # where the natural map is flat in μ: the solver must still get there.
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 30))
    table = random_table(rng, n, fixed_fraction=0.05)
    p0, a = float(rng.uniform(-50, 150)), float(rng.uniform(0.01, 0.5))
    exact = solve(table, p0, a)
    vi = solve(table, p0, a, method="vi")
    # ω ≥ 2·min ξ ≥ 0.04 turns the stopping tolerance 1e-11 into ≲ 1e-9 MW.
    np.testing.assert_allclose(vi.dispatch.to_numpy(), exact.dispatch.to_numpy(), rtol=0, atol=1e-8)
    y = exact.dispatch.to_numpy()
    if np.any((y > table["p_min"].to_numpy() + 1e-6) & (y < table["p_max"].to_numpy() - 1e-6)):
        assert vi.multiplier == pytest.approx(exact.multiplier, abs=1e-8)


def test_vi_solver_from_a_far_start() -> None:
    game = dispatch.load_scenario().game()
    y, _mu, _iterations, converged, message = solve_vi(game, y0=game.box.lower)
    assert converged, message
    exact = dispatch.equilibrium()
    np.testing.assert_allclose(y.ravel(), exact.dispatch.to_numpy(), rtol=0, atol=1e-9)


def test_formation_equilibrium_is_landmark_plus_offset() -> None:
    scenario = dispatch.load_scenario("formation")
    result = dispatch.equilibrium(scenario)
    spec = scenario.formation
    expected = spec.landmarks + spec.offsets
    # An affine VI solved by Newton to ‖Φ‖∞ ≤ 1e-11.
    np.testing.assert_allclose(result.dispatch.to_numpy(), expected, rtol=0, atol=1e-9)
    assert list(result.dispatch.columns) == ["y1", "y2"]
    assert result.price is None
    assert result.kkt_residual < 1e-9
    body = result.to_dict()
    assert body["dispatch"]["A1"] == pytest.approx([6.0, 2.0], abs=1e-9)
    assert len(body["multiplier"]) == scenario.game().n_rows


def test_kkt_residual_detects_a_wrong_point() -> None:
    game = dispatch.load_scenario().game()
    exact = dispatch.equilibrium()
    assert kkt_residual(game, exact.y, [exact.multiplier]) < 1e-12
    assert kkt_residual(game, exact.y, [exact.multiplier + 1.0]) > 0.5
    moved = exact.y.copy()
    moved[0] += 0.5
    assert kkt_residual(game, moved, [exact.multiplier]) >= 0.5


def test_method_choices() -> None:
    game = dispatch.load_scenario().game()
    assert equilibrium_of_game(game, method="exact").method == "exact-dispatch"
    with pytest.raises(DispatchError) as exc:
        equilibrium_of_game(game, method="newton")
    assert exc.value.field == "method"
    with pytest.raises(DispatchError):
        dispatch.equilibrium("formation", method="exact")


# --------------------------------------------------------------------------- #
# (6) errors and the result object


@pytest.mark.parametrize("method", ["auto", "vi"])
def test_infeasible_demand_names_the_three_totals(method: str) -> None:
    with pytest.raises(InfeasibleError) as exc:
        dispatch.equilibrium(demand_mw={"G1": 100.0}, method=method)  # Σd = 271 > 222
    message = str(exc.value)
    assert "Σ p_min = 160 MW" in message
    assert "Σ d = 271 MW" in message
    assert "Σ p_max = 222 MW" in message
    with pytest.raises(InfeasibleError, match=r"Σ d = 80 MW"):  # 22 + 33 + 25 < 160
        dispatch.equilibrium(demand_mw={"G1": 0.0, "G2": 0.0, "G3": 0.0, "G4": 22.0})


def test_to_dict_is_json_with_dispatch_multiplier_price(references) -> None:
    ref = references["seed"]
    result = dispatch.equilibrium()
    body = json.loads(json.dumps(result.to_dict()))
    assert set(body) >= {"dispatch", "multiplier", "price", "kkt_residual", "converged"}
    assert list(body["dispatch"]) == ["G1", "G2", "G3", "G4", "G5", "G6"]
    assert body["dispatch"]["G6"] == 37.0
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, atol=ref.tol)
    assert body["multiplier"] == pytest.approx(ref.mu, abs=ref.tol)
    assert body["price"] == pytest.approx(ref.price, abs=1e-12)
    assert body["at_limit"] == ref.at_limit
    assert body["converged"] is True
    assert body["least_cost"]["dispatch"]["G2"] == 50.0


def test_result_fields_and_summary() -> None:
    result = dispatch.equilibrium()
    assert isinstance(result, EquilibriumResult)
    assert result.dispatch.name == "p_mw"
    assert result.aggregate == pytest.approx([201.0])
    summary = result.summary()
    assert list(summary.index) == list(result.dispatch.index)
    assert {"p_mw", "at_limit", "profit_per_h", "least_cost_p_mw"} <= set(summary.columns)
    assert summary.loc["G6", "at_limit"] == "upper"
    np.testing.assert_allclose(
        result.profit.to_numpy(),
        result.accounts["revenue_per_h"].to_numpy() - result.accounts["cost_per_h"].to_numpy(),
    )


def test_message_totals_are_parseable() -> None:
    """The three totals appear once each, in the order p_min, d, p_max."""
    with pytest.raises(InfeasibleError) as exc:
        dispatch.equilibrium(demand_mw={"G2": 10.0, "G3": 0.0, "G4": 0.0})
    found = re.findall(r"Σ (p_min|d|p_max) = ([0-9.]+) MW", str(exc.value))
    assert found == [("p_min", "160"), ("d", "98"), ("p_max", "222")]  # 30 + 10 + 33 + 25
