"""The consensus integrator's own gain β_z (``integral_gain``) and gains chosen for a period.

References that share no code with the path under test: the rule's equations written
out here from the Laplacian (``z' = β_z·α·Lμ``), the default rule (β_z = 1), the
explicit integrator in chain coordinates, and the sampled runs themselves for the
certificate's largest stable period at β_z < 1 (simulated 10 % below and above it).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import dispatch
from dispatch.control.gains import frozen_limit_abscissa
from dispatch.control.normalize import criterion_scales
from dispatch.control.rule import Gains
from dispatch.control.sampled import largest_stable_period, sampled_spectral_radius
from dispatch.errors import GainError, ScenarioError
from dispatch.integrate.sampled import gains_for_period, integrate_sampled
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.simulate import build_closed_loop, resolve_gains
from tests.test_communication import distance_to_rest, growth_either_side


def _x_star(loop: Any) -> np.ndarray:
    eq = equilibrium_of_game(loop.game)
    return loop.equilibrium_state(eq.y, np.atleast_1d(eq.multiplier))


def test_the_default_integral_gain_is_the_rule_as_printed() -> None:
    assert Gains().integral_gain == 1.0
    assert Gains.from_dict({"integral_gain": 0.25}).integral_gain == 0.25
    with pytest.raises(GainError, match=r"controller\.integral_gain"):
        Gains.from_dict({"integral_gain": 0.0})
    s = dispatch.load_scenario("seed")
    a = dispatch.simulate(s, horizon_s=20, samples=201)
    b = dispatch.simulate(s, horizon_s=20, samples=201,
                          gains={**resolve_gains(s)[0].to_dict(), "integral_gain": 1.0})  # fmt: skip
    assert np.array_equal(a.states, b.states)


@pytest.mark.parametrize("beta", [1.0, 0.2])
def test_z_follows_the_laplacian_times_beta_alpha(beta: float) -> None:
    s = dispatch.load_scenario("case14")
    gains = resolve_gains(s)[0].with_changes(integral_gain=beta)
    loop = build_closed_loop(s, gains)
    lay = loop.layout
    rng = np.random.default_rng(1)
    x = rng.standard_normal(lay.size)
    mu = x[lay.mu].reshape(lay.n_players, lay.n_rows)
    want = beta * gains.consensus_gain * (loop.L @ mu)
    assert np.allclose(loop.rhs(0.0, x)[lay.z], want.ravel(), rtol=1e-12, atol=1e-12)
    assert np.allclose(loop.affine_split.rhs(x)[lay.z], want.ravel(), rtol=1e-12, atol=1e-12)
    # the two right-hand sides agree everywhere, not only on z
    assert np.allclose(loop.affine_split.rhs(x), loop.rhs(0.0, x), rtol=1e-9, atol=1e-9)


def test_the_rest_point_does_not_depend_on_the_integral_gain() -> None:
    s = dispatch.load_scenario("case39")
    base = resolve_gains(s)[0]
    rests = []
    for beta in (1.0, 0.1):
        loop = build_closed_loop(s, base.with_changes(integral_gain=beta))
        x = _x_star(loop)
        scale = 1.0 + float(np.max(np.abs(x)))
        assert float(np.max(np.abs(loop.affine_split.rhs(x)))) < 1e-9 * scale
        rests.append(x)
    assert np.array_equal(rests[0], rests[1])


def test_the_explicit_integrator_reads_the_integral_gain() -> None:
    s = dispatch.load_scenario("seed")
    gains = {**resolve_gains(s)[0].to_dict(), "integral_gain": 0.3}
    exact = dispatch.simulate(s, horizon_s=10, samples=11, gains=gains, method="exact")
    explicit = dispatch.simulate(s, horizon_s=10, samples=11, gains=gains, method="explicit")
    default = dispatch.simulate(s, horizon_s=10, samples=11, method="exact")
    scale = float(np.max(np.abs(exact.states)))
    assert np.max(np.abs(explicit.states - exact.states)) < 1e-4 * scale
    assert np.max(np.abs(default.states - exact.states)) > 1e-2 * scale  # β_z mattered


def test_the_frozen_limit_roots_follow_beta() -> None:
    lam = np.array([0.5, 2.0])
    for beta in (1.0, 0.05):
        g = Gains(consensus_gain=0.4, integral_gain=beta, k=(3.0, 3.0))
        roots = np.concatenate([np.roots([1.0, 0.4 * v, beta * 0.4 * v]) for v in lam])
        chain = np.roots([1.0, 3.0, 3.0, 1.0])
        assert frozen_limit_abscissa(lam, g) == pytest.approx(
            max(roots.real.max(), chain.real.max()), abs=1e-9
        )


def test_a_small_integral_gain_lengthens_the_largest_stable_period_as_simulated() -> None:
    """case39 with slow estimator and consensus (the regime of second-long messages):
    β_z = 0.3 lifts the largest stable period, and runs 10 % below and above it decay
    and grow."""
    s = dispatch.load_scenario("case39")
    base = resolve_gains(s)[0]
    slow = base.with_changes(epsilon=base.epsilon * 1000, consensus_gain=base.consensus_gain * 0.03,
                             multiplier_step=base.multiplier_step * 0.3)  # fmt: skip
    loop1 = build_closed_loop(s, slow)
    loop = build_closed_loop(s, slow.with_changes(integral_gain=0.3))
    x_star = _x_star(loop)
    longest = largest_stable_period(loop, x_star)
    assert longest > 1.3 * largest_stable_period(loop1, _x_star(loop1))
    growth = growth_either_side(loop, x_star, longest)
    assert growth[0.9] < 0.3, growth
    assert growth[1.1] > 3.0, growth


class _Periodic:
    mode = "periodic"

    def __init__(self, period_s: float):
        self.period_s = period_s


def test_gains_for_a_period_beat_every_grid_candidate_and_are_stable_there() -> None:
    s = dispatch.load_scenario("case39")
    base = resolve_gains(s)[0]
    gains, record = gains_for_period(lambda g: build_closed_loop(s, g), base, _Periodic(4.0))
    assert gains is not None and record["rate_per_s"] > 0
    loop = build_closed_loop(s, gains)
    x_star = _x_star(loop)
    rho = sampled_spectral_radius(loop, x_star, 4.0)
    assert rho < 1.0
    assert record["rate_per_s"] == pytest.approx(-np.log(rho) / 4.0, rel=1e-9)
    # the refinement moved the consensus integrator's gain off the printed rule's 1
    assert gains.integral_gain < 1.0


def test_a_checked_trigger_fires_on_its_grid_only_and_never_more_than_periodic() -> None:
    s = dispatch.load_scenario("seed")
    check = 0.02  # below the seed's largest stable period (0.0446 s)
    periodic = dispatch.simulate(s, horizon_s=10, samples=101, start="table",
                                 communication={"mode": "periodic", "period_s": check})  # fmt: skip
    event = dispatch.simulate(s, horizon_s=10, samples=101, start="table",
                              communication={"mode": "event", "check_s": check,
                                             "threshold": 1e-2, "decay_per_s": 0.1})  # fmt: skip
    rec = event.communication
    times = np.array(rec["instants"]["time_s"])
    assert times.size > event.loop.layout.n_players  # the trigger fired
    assert np.allclose(times / check, np.round(times / check), atol=1e-9)  # on the grid
    assert rec["min_interval_s"] >= check * (1 - 1e-9)
    # some checks found every error below its threshold
    assert 0 < rec["messages"] < periodic.communication["messages"]
    units = np.array(rec["instants"]["unit"])
    assert set(np.unique(units)) == set(range(event.loop.layout.n_players))


def test_check_s_belongs_to_event_communication() -> None:
    with pytest.raises(ScenarioError, match=r"communication\.check_s"):
        dispatch.load_scenario("seed", communication={"mode": "periodic", "period_s": 1,
                                                      "check_s": 0.1})  # fmt: skip
    with pytest.raises(ScenarioError, match=r"communication\.check_s"):
        dispatch.load_scenario("seed", communication={"mode": "event", "check_s": 0})


def test_shared_copies_give_the_per_receiver_run() -> None:
    """A fixed delay holds one copy per state; the same delay given as a range [d, d]
    keeps one copy per receiver and state: the two runs are one."""
    loop = build_closed_loop(dispatch.load_scenario("case14"))
    t = np.linspace(0.0, 3.0, 31)
    runs = [
        integrate_sampled(loop, loop.initial_state(), t,
                          scheme={"mode": "periodic", "period_s": 0.01, "delay_s": delay})
        for delay in (0.004, [0.004, 0.004])
    ]  # fmt: skip
    scale = float(np.max(np.abs(runs[1].states)))
    assert np.max(np.abs(runs[0].states - runs[1].states)) < 1e-10 * scale
    a, b = (r.stats["communication"] for r in runs)
    assert (a["messages"], a["broadcasts"]) == (b["messages"], b["broadcasts"])


def test_a_case_with_line_rows_is_certified_at_its_rest_state() -> None:
    # At a short period the sampled rate is the continuous loop's decay rate (the report's
    # spectrum of the unsampled loop); linearized at the balance multiplier given to every
    # row, where every channel clips, the rate was 0 at every period.
    s = dispatch.load_scenario("pglib_opf_case5_pjm")
    report = dispatch.stability_report(s, communication={"mode": "periodic", "period_s": 1e-3})
    cert = report.communication
    assert cert["stable"] and cert["largest_stable_period_s"] > 1e-3
    assert cert["rate_per_s"] == pytest.approx(-report.spectral_abscissa, rel=1e-2)


def test_gains_for_a_period_with_line_rows_decay_at_their_predicted_rate() -> None:
    s = dispatch.load_scenario("pglib_opf_case5_pjm")
    period = 4.0
    gains, record = gains_for_period(lambda g: build_closed_loop(s, g), resolve_gains(s)[0],
                                     _Periodic(period))  # fmt: skip
    assert gains is not None and record["rate_per_s"] > 0.0
    loop = build_closed_loop(s, gains)
    eq = equilibrium_of_game(loop.game)
    x_star = loop.equilibrium_state(eq.y, eq.rule_multipliers)
    assert np.max(np.abs(loop.rhs(0.0, x_star))) < 1e-8  # a rest state
    x0 = x_star.copy()
    rng = np.random.default_rng(0)
    x0[loop.layout.plant] += (
        1e-3 * criterion_scales(loop.game)[0] * rng.standard_normal(loop.layout.plant.stop)
    )
    t = np.linspace(0.0, 800.0, 201)  # every 4 s: at each instant
    run = integrate_sampled(loop, x0, t, scheme={"mode": "periodic", "period_s": period})
    d = distance_to_rest(loop, run.states, x_star)
    # the peak of the last six instants before 400 s and before 800 s
    rate = -np.log(d[195:201].max() / d[95:101].max()) / 400.0
    assert rate == pytest.approx(record["rate_per_s"], rel=0.1), (rate, record["rate_per_s"])
