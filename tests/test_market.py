"""Tests of dispatch.market.cournot: price, costs, gradient, pseudo-gradient, accounts, ω and θ."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dispatch
from dispatch.errors import DispatchError
from dispatch.market.cournot import (
    DEFAULT_A,
    DEFAULT_P0,
    ConvexCost,
    CournotPrice,
    Market,
    QuadraticCost,
    market_from_table,
    monotonicity_constants,
)


@pytest.fixture
def seed_market() -> Market:
    return market_from_table(dispatch.load_scenario().generators, p0=80.0, a=0.1)


def quadratic_market(xi, a: float, beta=None, p0: float = 80.0) -> Market:
    xi = np.asarray(xi, dtype=float)
    beta = np.zeros_like(xi) if beta is None else np.asarray(beta, dtype=float)
    names = tuple(f"U{i}" for i in range(xi.size))
    return Market(names, QuadraticCost(np.zeros_like(xi), beta, xi), CournotPrice(p0, a))


# --------------------------------------------------------------------------- #
# price


def test_defaults_are_the_documented_assumed_values() -> None:
    assert (DEFAULT_P0, DEFAULT_A) == (80.0, 0.1)
    assert CournotPrice() == CournotPrice(80.0, 0.1)


def test_price_is_linear_in_the_aggregate() -> None:
    price = CournotPrice(80.0, 0.1)
    assert price(201.0) == pytest.approx(59.9, abs=1e-12)
    assert isinstance(price(201.0), float)
    np.testing.assert_allclose(price(np.array([0.0, 100.0, 800.0])), [80.0, 70.0, 0.0])
    assert price.slope() == -0.1
    assert CournotPrice(50.0, 0.0)(1e6) == 50.0  # a = 0: a price taker's market


@pytest.mark.parametrize("a", [-0.1, -1e-300, math.nan, math.inf, -math.inf])
def test_price_rejects_bad_slope(a: float) -> None:
    with pytest.raises(DispatchError) as exc:
        CournotPrice(80.0, a)
    assert exc.value.field == "market.a"
    assert "market.a" in str(exc.value)


@pytest.mark.parametrize("p0", [math.nan, math.inf, -math.inf])
def test_price_rejects_non_finite_intercept(p0: float) -> None:
    with pytest.raises(DispatchError) as exc:
        CournotPrice(p0, 0.1)
    assert exc.value.field == "market.p0"


# --------------------------------------------------------------------------- #
# costs


def test_quadratic_cost_by_hand() -> None:
    cost = QuadraticCost([5.0, 8.0], [12.0, 10.0], [1.0, 0.5])
    y = np.array([10.0, 20.0])
    np.testing.assert_allclose(cost.value(y), [5 + 120 + 100, 8 + 200 + 200])
    np.testing.assert_allclose(cost.marginal(y), [12 + 20, 10 + 20])
    np.testing.assert_allclose(cost.curvature(y), [2.0, 1.0])


def test_convex_cost_without_curvature_has_no_jacobian() -> None:
    cost = ConvexCost(lambda y: y**4 / 4, lambda y: y**3)
    assert cost.curvature(np.array([1.0])) is None
    market = Market(("A",), cost, CournotPrice(10.0, 1.0))
    np.testing.assert_allclose(market.gradient(np.array([2.0]), np.array([2.0])), [8 - 8 + 2])
    with pytest.raises(DispatchError) as exc:
        market.pseudo_gradient_jacobian_parts(np.array([2.0]))
    assert exc.value.field == "cost"


# --------------------------------------------------------------------------- #
# gradient and pseudo-gradient (the costs and price of the paper's Sec. V.B)


def test_gradient_by_hand_for_each_unit(seed_market: Market) -> None:
    table = dispatch.load_scenario().generators
    y = np.array([25.0, 48.0, 30.0, 36.0, 23.0, 37.0])
    eta = np.array([200.0, 190.0, 210.0, 201.0, 150.0, 0.0])  # each unit's own estimate
    grad = seed_market.gradient(y, eta)
    for i, name in enumerate(table.index):
        beta, xi = table.loc[name, "beta"], table.loc[name, "xi"]
        # ∇_{y_i} J_i(y_i, η_i) = β_i + 2ξ_i·y_i − (p0 − a·η_i) + a·y_i
        by_hand = beta + 2 * xi * y[i] - (80.0 - 0.1 * eta[i]) + 0.1 * y[i]
        assert grad[i] == pytest.approx(by_hand, abs=1e-12)
    # G1 written out: 12 + 2·1·25 − (80 − 0.1·200) + 0.1·25 = 4.5
    assert grad[0] == pytest.approx(4.5, abs=1e-12)


def test_pseudo_gradient_is_the_gradient_at_the_true_aggregate(seed_market: Market) -> None:
    y = np.array([25.0, 48.0, 30.0, 36.0, 23.0, 37.0])
    np.testing.assert_allclose(
        seed_market.pseudo_gradient(y), seed_market.gradient(y, np.full(6, y.sum())), rtol=0
    )


def test_pseudo_gradient_is_the_partial_derivative_of_each_net_cost(seed_market: Market) -> None:
    """F_i = ∂J_i/∂y_i with J_i(y) = c_i(y_i) − p(Σy)·y_i, from J itself."""
    y = np.array([25.0, 48.0, 30.0, 36.0, 23.0, 37.0])

    def net_cost(i: int, yy: np.ndarray) -> float:
        return float(seed_market.cost.value(yy)[i] - seed_market.price(float(yy.sum())) * yy[i])

    h = 1e-3
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        # J_i is quadratic in y_i: the central difference is exact up to rounding of J ~ 1e3.
        fd = (net_cost(i, y + e) - net_cost(i, y - e)) / (2 * h)
        assert seed_market.pseudo_gradient(y)[i] == pytest.approx(fd, abs=1e-8)


def test_jacobian_parts_match_finite_differences(seed_market: Market) -> None:
    y = np.array([25.0, 48.0, 30.0, 36.0, 23.0, 37.0])
    diag, weight = seed_market.pseudo_gradient_jacobian_parts(y)
    jac = np.diag(diag) + weight * np.ones((6, 6))
    h = 1e-2
    fd = np.column_stack(
        [
            (seed_market.pseudo_gradient(y + h * e) - seed_market.pseudo_gradient(y - h * e))
            / (2 * h)
            for e in np.eye(6)
        ]
    )
    np.testing.assert_allclose(jac, fd, atol=1e-10)  # F is affine: exact up to rounding


# --------------------------------------------------------------------------- #
# revenue, cost, profit


def test_profit_is_revenue_minus_cost(seed_market: Market) -> None:
    table = dispatch.load_scenario().generators
    y = np.array([24.0, 50.0, 31.0, 36.0, 23.0, 37.0])
    price = 80.0 - 0.1 * y.sum()
    cost = table["alpha"] + table["beta"] * y + table["xi"] * y**2
    np.testing.assert_allclose(seed_market.revenue(y), price * y, rtol=1e-14)
    np.testing.assert_allclose(seed_market.profit(y), price * y - cost.to_numpy(), rtol=1e-13)
    accounts = seed_market.accounts(y)
    assert list(accounts.index) == list(table.index)
    np.testing.assert_allclose(
        accounts["profit_per_h"], accounts["revenue_per_h"] - accounts["cost_per_h"], rtol=1e-14
    )
    np.testing.assert_allclose(
        accounts["marginal_cost_per_mwh"], table["beta"] + 2 * table["xi"] * y, rtol=1e-14
    )


def test_market_from_table_keeps_names_and_coefficients() -> None:
    table = dispatch.load_scenario().generators
    market = market_from_table(table, p0=70.0, a=0.3)
    assert market.names == tuple(table.index)
    assert market.n_units == 6
    assert market.price == CournotPrice(70.0, 0.3)
    np.testing.assert_array_equal(market.cost.xi, table["xi"].to_numpy())


def test_market_from_table_names_are_text() -> None:
    table = dispatch.load_scenario().generators
    for index in (range(6), [1.5, 2, "G3", None, True, "G6"]):
        market = market_from_table(table.set_axis(pd.Index(index, dtype=object), axis=0))
        assert market.names == tuple(str(x) for x in index)
        assert {type(x) for x in market.names} == {str}


# --------------------------------------------------------------------------- #
# strong monotonicity ω and Lipschitz θ against a dense eigen-solver


def dense_extremes(xi: np.ndarray, a: float) -> tuple[float, float]:
    """Extreme eigenvalues of diag(2ξ + a) + a·11ᵀ by numpy.linalg.eigvalsh."""
    n = xi.size
    ev = np.linalg.eigvalsh(np.diag(2 * xi + a) + a * np.ones((n, n)))
    return float(ev[0]), float(ev[-1])


def assert_constants_match(xi: np.ndarray, a: float) -> None:
    omega, theta = monotonicity_constants(quadratic_market(xi, a))
    lo, hi = dense_extremes(xi, a)
    # Both are backward stable: agreement to a few ulps of the spectral norm.
    tol = 1e-12 * max(1.0, hi)
    assert omega == pytest.approx(lo, abs=tol)
    assert theta == pytest.approx(hi, abs=tol)


def test_monotonicity_two_units_by_hand() -> None:
    # diag(2, 2) + 11ᵀ has eigenvalues 2 and 4.
    assert monotonicity_constants(quadratic_market([0.5, 0.5], 1.0)) == (2.0, 4.0)


def test_monotonicity_seed(seed_market: Market) -> None:
    xi = dispatch.load_scenario().generators["xi"].to_numpy()
    omega, theta = monotonicity_constants(seed_market)
    lo, hi = dense_extremes(xi, 0.1)
    assert omega == pytest.approx(lo, abs=1e-12)
    assert theta == pytest.approx(hi, abs=1e-12)
    assert 0 < omega < theta


@pytest.mark.parametrize(
    ("xi", "a"),
    [
        (np.full(8, 0.7), 0.1),  # all equal: ω = 2ξ + a, θ = 2ξ + a + N·a
        (np.full(8, 0.7), 1e-9),  # all equal with a tiny slope: θ within ulps of 2ξ + a
        (np.array([0.5, 0.5, 0.5, 1.0, 1.0]), 0.2),  # repeated smallest and largest
        (np.array([0.0, 0.0, 2.0]), 0.3),  # xi = 0 (linear costs) twice
        (np.array([0.3, 0.9, 1.1, 2.0]), 0.0),  # a = 0: diagonal
        (np.array([0.3, 0.9, 1.1, 2.0]), 1e-20),  # a below rounding of the diagonal
        (np.array([0.3]), 0.4),  # one unit: 2ξ + 2a
        (np.array([0.01, 0.01 + 1e-15, 3.0]), 50.0),  # a nearly repeated entry, steep price
    ],
)
def test_monotonicity_edge_cases(xi: np.ndarray, a: float) -> None:
    assert_constants_match(xi, a)


def test_monotonicity_random_tables_with_repeats() -> None:
    rng = np.random.default_rng(20240601)
    for _ in range(200):
        n = int(rng.integers(1, 40))
        xi = (
            rng.choice([0.0, 0.25, 0.5, 0.5, 1.0, 1.0], n)
            if rng.random() < 0.5
            else rng.uniform(0, 3, n)
        )
        a = float(rng.choice([0.0, 1e-9, 0.1, 1.0, rng.uniform(0, 5)]))
        assert_constants_match(xi, a)


@settings(max_examples=60, deadline=None)
@given(
    xi=st.lists(
        st.one_of(st.sampled_from([0.0, 0.5, 1.0]), st.floats(0.0, 5.0)), min_size=1, max_size=30
    ),
    a=st.one_of(st.sampled_from([0.0, 1e-12, 0.1]), st.floats(0.0, 10.0)),
)
def test_monotonicity_property(xi: list[float], a: float) -> None:
    assert_constants_match(np.array(xi), a)
