"""The implicit path (dispatch.integrate.implicit) against the exact stepper and the exponential."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import dispatch
from dispatch.errors import DispatchError, OptionError
from dispatch.integrate import choose_method, integrate, method_for, method_options
from dispatch.integrate.implicit import GAMMA, ORDER, rational_coefficients
from dispatch.options import get
from dispatch.options import set as set_options
from dispatch.simulate import build_closed_loop


def _rational(z: np.ndarray, weights: np.ndarray) -> np.ndarray:
    w = 1.0 / (1.0 - GAMMA * z)
    return sum(c * w ** (k + 1) for k, c in enumerate(weights))


def test_step_is_of_its_order_and_l_stable():
    step, companion = rational_coefficients()
    # the error shrinks as z^(ORDER+1): halving z divides it by 2^6
    errors = [abs(_rational(np.array(z), step) - np.exp(z)) for z in (0.1, 0.05, 0.025)]
    slopes = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(slopes - (ORDER + 1)) < 0.15)
    # the companion is one order higher: the difference is the step's own error
    z = np.array([0.05, -0.05, 0.05j])
    own = _rational(z, step) - np.exp(z)
    estimate = _rational(z, step) - _rational(z, companion)
    assert np.allclose(estimate, own, rtol=0.05)
    # |R| ≤ 1 on the imaginary axis (poles on the right: the whole left half-plane) and
    # R(−∞) = 0: stiff modes are damped as the flow damps them
    y = np.logspace(-3, 6, 2000)
    assert np.abs(_rational(1j * y, step)).max() <= 1.0 + 1e-12
    assert abs(_rational(np.array(-1e9), step)) < 1e-7


def test_one_step_against_the_matrix_exponential():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((12, 12)) - 4.0 * np.eye(12)
    x = rng.standard_normal(12)
    step, _ = rational_coefficients()

    def error(h: float, A: np.ndarray) -> float:
        W = np.linalg.inv(np.eye(12) - GAMMA * h * A)
        powers = [x]
        for _ in range(ORDER):
            powers.append(W @ powers[-1])
        got = sum(c * p for c, p in zip(step, powers[1:], strict=True))
        return float(np.abs(got - scipy.linalg.expm(h * A) @ x).max())

    # local error of order h^(ORDER+1) against SciPy's exponential
    assert error(0.02, A) < 1e-8 and 40.0 < error(0.02, A) / error(0.01, A) < 90.0
    # a stiff block (h·λ = −10⁵) is damped, as the exponential damps it
    stiff = A.copy()
    stiff[:4, :4] -= 5e6 * np.eye(4)
    assert error(0.02, stiff) < 1e-3 * np.abs(x).max()


@pytest.mark.parametrize("case", ["case57", "case14"])
def test_against_the_exact_stepper(case):
    loop = build_closed_loop(dispatch.load_scenario(case))
    x0 = loop.initial_state()  # the table's outputs: units cross their limits
    t = np.linspace(0.0, 20.0, 41)
    exact = integrate(loop, x0, t, method="exact")
    assert exact.stats["switches"] > 0
    run = integrate(loop, x0, t, method="implicit", rtol=1e-9)
    assert run.stats["switches"] >= 1 and run.states.shape == exact.states.shape
    scale = np.maximum(np.abs(exact.states).max(axis=0), 1.0)
    assert np.max(np.abs(run.states - exact.states) / scale) < 1e-6


def test_tighter_tolerance_is_closer():
    loop = build_closed_loop(dispatch.load_scenario("case14"))
    x0 = loop.initial_state()
    t = np.linspace(0.0, 10.0, 21)
    exact = integrate(loop, x0, t, method="exact").states
    errs = [np.abs(integrate(loop, x0, t, method="implicit", rtol=r).states - exact).max()
            for r in (1e-5, 1e-9)]  # fmt: skip
    assert errs[1] < 0.05 * errs[0]


def test_simulate_through_a_trip_matches_exact():
    s = dispatch.load_scenario("case39", line_limits="ignore")
    unit = s.generators.index[int(np.argmax(s.generators.p_max.to_numpy()))]
    events = [{"time_s": 5.0, "unit": str(unit), "p_min": 0.0, "p_max": 0.0}]
    runs = {m: dispatch.simulate(s, events=events, horizon_s=30.0, samples=61, method=m,
                                 **({"rtol": 1e-9} if m == "implicit" else {}))
            for m in ("exact", "implicit")}  # fmt: skip
    a, b = runs["exact"], runs["implicit"]
    assert b.solver["method"] == "implicit" and b.solver["segments"] == 2
    scale = float(s.generators.p_max.max())
    assert np.abs(a.final_dispatch - b.final_dispatch).max() < 1e-6 * scale
    pa = a.trajectories.pivot(index="time_s", columns="unit", values="P_mw").to_numpy()
    pb = b.trajectories.pivot(index="time_s", columns="unit", values="P_mw").to_numpy()
    assert np.abs(pa - pb).max() < 1e-6 * scale
    assert float(b.final_dispatch.iloc[list(s.names).index(str(unit))]) == pytest.approx(
        0, abs=1e-6
    )


def test_options_and_refusals():
    assert method_options("implicit", {"rtol": 1e-6, "max_step_s": 0.2}) == {
        "rtol": 1e-6, "max_step_s": 0.2}  # fmt: skip
    with pytest.raises(OptionError, match=r"max_stp_s.*implicit method"):
        method_options("implicit", {"max_stp_s": 0.1})
    with pytest.raises(OptionError, match="max_stp_s"):
        dispatch.simulate("case14", horizon_s=1, method="implicit", max_stp_s=0.1)
    # enforced line limits: projections that read each other, which it does not take
    loop = build_closed_loop(dispatch.load_scenario("case39"))
    with pytest.raises(DispatchError, match="implicit method takes loops") as info:
        integrate(loop, loop.initial_state(), np.linspace(0, 1, 3), method="implicit")
    assert info.value.field == "method"


def test_selection_rule():
    limit = get("implicit_min_rate_per_s")
    big = get("exact_max_states") + 1
    assert method_for(big, True, limit) == "implicit"
    assert method_for(big, True, 0.5 * limit) == "explicit"
    assert method_for(big - 1, True, 10 * limit) == "exact"
    assert method_for(big, False, 10 * limit) == "BDF"
    # the plan applies the rule with the estimate's bound on the spectral radius
    stiff = {"order": 3, "k": [3.0, 3.0], "consensus_gain": 300.0}
    assert dispatch.plan_run("case118", horizon_s=1, gains=stiff).method == "implicit"
    assert dispatch.plan_run("case118", horizon_s=1).method == "explicit"
    assert (
        dispatch.plan_run("case118", horizon_s=1, method="explicit", gains=stiff).method
        == "explicit"
    )
    # enforced line limits keep the explicit path
    assert (
        dispatch.plan_run("case118", horizon_s=1, gains=stiff, line_limits="enforce").method
        == "explicit"
    )
    # the assembled loop's own rule bounds the rate by the 1-norm of its linear part
    with set_options(exact_max_states=0):
        loop = build_closed_loop(dispatch.load_scenario("case14"))
        assert choose_method(loop) in ("implicit", "explicit")
        with set_options(implicit_min_rate_per_s=0.0):
            assert choose_method(loop) == "implicit"


def test_a_linear_cost_market_with_anchors_against_the_exact_stepper():
    """Units without curvature carry proximal anchors (the last block of the state): the
    implicit method's per-block tolerances cover them as every other method's do."""
    s = dispatch.load_scenario("pglib_opf_case5_pjm").replace(line_limits="ignore")
    loop = build_closed_loop(s)
    assert loop.layout.n_anchor > 0 and loop.affine_split.H is None
    x0 = loop.initial_state()
    t = np.linspace(0.0, 20.0, 41)
    exact = integrate(loop, x0, t, method="exact")
    run = integrate(loop, x0, t, method="implicit", rtol=1e-9)
    scale = np.maximum(np.abs(exact.states).max(axis=0), 1.0)
    assert np.max(np.abs(run.states - exact.states) / scale) < 1e-6
