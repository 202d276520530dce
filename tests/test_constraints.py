"""Tests of dispatch.market.constraints: boxes, coupled rows and the demand-feasibility check."""

from __future__ import annotations

import re

import numpy as np
import pytest

import dispatch
from dispatch.errors import DispatchError, InfeasibleError
from dispatch.market.constraints import Box, CoupledRows, check_demand_feasible, demand_balance

# --------------------------------------------------------------------------- #
# boxes


def test_box_projection_clips_each_coordinate() -> None:
    box = Box([20.0, 45.0, 25.0], [30.0, 50.0, 35.0])
    assert box.shape == (3, 1)
    out = box.project(np.array([35.0, 40.0, 27.5]))
    assert out.shape == (3, 1)
    np.testing.assert_array_equal(out.ravel(), [30.0, 45.0, 27.5])
    # A projection is idempotent and leaves points of the box alone.
    np.testing.assert_array_equal(box.project(out), out)


def test_box_in_the_plane() -> None:
    box = Box(np.full((2, 2), -10.0), np.full((2, 2), 10.0))
    out = box.project(np.array([[12.0, -3.0], [-11.0, 10.0]]))
    np.testing.assert_array_equal(out, [[10.0, -3.0], [-10.0, 10.0]])
    np.testing.assert_array_equal(box.active(out), [[1, 0], [-1, 1]])


def test_box_contains_with_tolerance() -> None:
    box = Box([0.0, 0.0], [1.0, 1.0])
    assert box.contains(np.array([0.0, 1.0]))
    assert not box.contains(np.array([0.0, 1.0 + 1e-9]))
    assert box.contains(np.array([0.0, 1.0 + 1e-9]), tol=1e-8)
    assert not box.contains(np.array([-1e-9, 0.5]))


def test_box_active_set() -> None:
    box = Box([20.0, 45.0, 25.0, 10.0], [30.0, 50.0, 35.0, 10.0])
    y = np.array([20.0, 50.0, 30.0, 10.0])
    # lower, upper, inside, and a degenerate interval (reads as upper)
    np.testing.assert_array_equal(box.active(y).ravel(), [-1, 1, 0, 1])
    # the tolerance is relative to max(1, |y|)
    near = np.array([20.0 + 1e-12, 50.0 - 1e-12, 30.0, 10.0])
    np.testing.assert_array_equal(box.active(near).ravel(), [-1, 1, 0, 1])
    np.testing.assert_array_equal(box.active(near, tol=0.0).ravel(), [0, 0, 0, 1])


def test_box_rejects_inverted_or_mismatched_bounds() -> None:
    with pytest.raises(DispatchError) as exc:
        Box([1.0, 2.0], [0.5, 3.0])
    assert exc.value.field == "box"
    with pytest.raises(DispatchError):
        Box(np.zeros((2, 2)), np.ones((2, 3)))


# --------------------------------------------------------------------------- #
# coupled rows


def test_demand_balance_shapes_and_residual() -> None:
    rows = demand_balance([30.0, 45.0, 28.0])
    assert rows.A.shape == (3, 1, 1)
    assert rows.d.shape == (3, 1)
    assert rows.n_rows == 1
    np.testing.assert_array_equal(rows.matrix, [[1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(rows.rhs, [103.0])
    np.testing.assert_array_equal(rows.residual(np.array([40.0, 35.0, 30.0])), [2.0])
    np.testing.assert_array_equal(rows.residual(np.array([[40.0], [35.0], [28.0]])), [0.0])
    np.testing.assert_array_equal(rows.transpose_times(np.array([-4.5])).ravel(), [-4.5] * 3)


def test_general_coupled_rows() -> None:
    rng = np.random.default_rng(3)
    N, l, n = 4, 2, 3
    A = rng.normal(size=(N, l, n))
    d = rng.normal(size=(N, l))
    rows = CoupledRows(A, d)
    assert rows.n_rows == l
    # The stacked matrix [A_1, …, A_N] of shape (l, N·n), agent blocks side by side.
    big = rows.matrix
    assert big.shape == (l, N * n)
    for i in range(N):
        np.testing.assert_array_equal(big[:, i * n : (i + 1) * n], A[i])
    y = rng.normal(size=(N, n))
    np.testing.assert_allclose(rows.residual(y), big @ y.ravel() - d.sum(axis=0), atol=1e-13)
    mu = rng.normal(size=l)
    np.testing.assert_allclose(rows.transpose_times(mu), (big.T @ mu).reshape(N, n), atol=1e-13)
    # one multiplier per agent: A_iᵀ μ_i
    mus = rng.normal(size=(N, l))
    np.testing.assert_allclose(
        rows.transpose_times(mus), np.stack([A[i].T @ mus[i] for i in range(N)]), atol=1e-13
    )


@pytest.mark.parametrize(
    ("A", "d"),
    [
        (np.ones((3, 1)), np.ones((3, 1))),
        (np.ones((3, 1, 1)), np.ones(3)),
        (np.ones((3, 1, 1)), np.ones((2, 1))),
    ],
    ids=["A-2d", "d-1d", "N-differs"],
)
def test_coupled_rows_reject_bad_shapes(A: np.ndarray, d: np.ndarray) -> None:
    with pytest.raises(DispatchError) as exc:
        CoupledRows(A, d)
    assert exc.value.field == "constraints"


# --------------------------------------------------------------------------- #
# feasibility of the demand balance


def totals_in(message: str) -> dict[str, float]:
    found = dict(re.findall(r"Σ (p_min|d|p_max) = (-?[0-9.e+]+) MW", message))
    return {k: float(v) for k, v in found.items()}


@pytest.mark.parametrize("demand", [[60.0, 45.0], [10.0, 40.0]], ids=["above", "below"])
def test_infeasible_demand_gives_the_three_totals(demand: list[float]) -> None:
    with pytest.raises(InfeasibleError) as exc:
        check_demand_feasible([20.0, 45.0], [30.0, 50.0], demand)
    assert isinstance(exc.value, dispatch.DispatchError)
    assert exc.value.field == "d"
    assert totals_in(str(exc.value)) == {"p_min": 65.0, "d": sum(demand), "p_max": 80.0}


@pytest.mark.parametrize("demand", [[20.0, 45.0], [30.0, 50.0], [35.0, 37.5]])
def test_demand_at_or_inside_the_limits_is_feasible(demand: list[float]) -> None:
    assert check_demand_feasible([20.0, 45.0], [30.0, 50.0], demand) is None


def test_feasibility_slack_is_only_rounding() -> None:
    # 0.1 + 0.2 != 0.3 in binary; a demand equal to Σ p_max up to rounding is feasible …
    check_demand_feasible([0.0, 0.0], [0.1, 0.2], [0.3, 0.0])
    # … and a demand above it by a visible amount is not.
    with pytest.raises(InfeasibleError):
        check_demand_feasible([0.0, 0.0], [0.1, 0.2], [0.3 + 1e-9, 0.0])
