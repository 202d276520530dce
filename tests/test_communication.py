"""Periodic and event-triggered communication: the section, the exact sampled run, the certificate.

References that share no code with the sampled path: the continuous run of the exact
stepper (the limit of a period going to zero), the continuous loop's spectrum (the
sampled map's rate as the period goes to zero), and the sampled runs themselves for
the certificate's largest stable period (simulated just below and just above it).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from fastapi.testclient import TestClient
from scipy.integrate import solve_ivp

import dispatch
from dispatch import options
from dispatch.control.normalize import criterion_scales
from dispatch.control.rule import Gains
from dispatch.control.sampled import (
    HeldLoop,
    _deflation,
    _sampled_linearization,
    delay_margin,
    largest_stable_period,
    sampled_spectral_radius,
)
from dispatch.control.stability import stability_report_for_loop
from dispatch.errors import DispatchError, ScenarioError
from dispatch.integrate import integrate
from dispatch.integrate.sampled import integrate_sampled
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.simulate import build_closed_loop


def _loop(case: str) -> tuple[Any, Any, np.ndarray]:
    s = dispatch.load_scenario(case)
    r = dispatch.simulate(s, horizon_s=1.0, samples=2)  # the run's own (automatic) gains
    loop, eq = r.loop, r.equilibrium
    return loop, eq, loop.equilibrium_state(eq.y, np.atleast_1d(eq.multiplier))


# ------------------------------------------------------------------------ the section
@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"mode": "periodic"}, "communication.period_s"),
        ({"mode": "periodic", "period_s": 0}, "communication.period_s"),
        ({"mode": "event", "loss": 1.0}, "communication.loss"),
        ({"mode": "event", "threshold": 0}, "communication.threshold"),
        ({"mode": "periodic", "period_s": 1, "delay_s": [2, 1]}, "communication.delay_s"),
        ({"mode": "periodic", "period_s": 1, "delay_s": -1}, "communication.delay_s"),
        ({"delay_s": 0.5}, "communication.delay_s"),
        ({"mode": "carrier-pigeon"}, "communication.mode"),
        ({"mode": "event", "period": 1}, "communication.period"),
    ],
)
def test_bad_sections_name_their_field(body: dict[str, Any], field: str) -> None:
    with pytest.raises(ScenarioError) as err:
        dispatch.load_scenario("seed", communication=body)
    assert err.value.field == field


def test_the_section_round_trips_through_a_body_and_the_plan() -> None:
    comm = {"mode": "periodic", "period_s": 0.5, "delay_s": [0.0, 0.1], "loss": 0.1, "seed": 3}
    s = dispatch.load_scenario("seed", communication=comm)
    again = dispatch.load_scenario(s.to_dict())
    assert again.communication == s.communication
    assert dispatch.plan_run(s, horizon_s=1).communication == s.communication
    assert "communication" not in dispatch.load_scenario("seed").to_dict()


def test_continuous_is_todays_run_bit_for_bit() -> None:
    a = dispatch.simulate("seed", horizon_s=20, samples=41)
    b = dispatch.simulate("seed", horizon_s=20, samples=41, communication={"mode": "continuous"})
    assert np.array_equal(a.states, b.states)
    assert a.communication is None and b.communication is None


def test_a_sampled_run_needs_the_exact_method() -> None:
    with pytest.raises(DispatchError) as err:
        dispatch.plan_run("seed", method="RK45",
                          communication={"mode": "periodic", "period_s": 0.01})  # fmt: skip
    assert err.value.field == "communication.mode"


def test_http_bad_communication_is_422_naming_the_field(
    make_client: Callable[..., TestClient],
) -> None:
    client = make_client()
    body = dispatch.load_scenario("seed").to_dict()
    body["simulation"] = {"horizon_s": 1, "samples": 3}
    body["communication"] = {"mode": "periodic", "period_s": -2}
    r = client.post("/v1/simulations", json=body)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"][-2:] == ["communication", "period_s"]


# ------------------------------------------------------------------- the sampled loop
def test_held_loop_is_the_loop_when_every_copy_is_current() -> None:
    loop, _, _ = _loop("case14")
    held = HeldLoop(loop)
    x = loop.initial_state() + 0.01 * np.arange(loop.layout.size) / loop.layout.size
    rhs = held.affine_split.rhs(held.augment(x))
    assert np.allclose(rhs[: loop.layout.size], loop.affine_split.rhs(x), rtol=1e-12, atol=1e-9)
    assert np.all(rhs[loop.layout.size :] == 0.0)
    # every copy is of a μ, η or w state, never of a plant's or z
    lay = loop.layout
    heard = np.zeros(lay.size, dtype=bool)
    heard[held.column] = True
    assert not heard[lay.plant].any() and not heard[lay.z].any()


def _line_case() -> tuple[Any, np.ndarray, np.ndarray]:
    """PJM's five-bus case with a binding line: its loop, rest state, and a push off rest
    (multipliers and estimates) after which the line's duals stay positive (binding)."""
    loop = build_closed_loop(dispatch.load_scenario("pglib_opf_case5_pjm", a=0.01))
    ref = loop.game.lines.reference
    x_star = loop.equilibrium_state(ref.y, ref.rule_multipliers)
    lay, rng = loop.layout, np.random.default_rng(3)
    x0 = x_star.copy()
    x0[lay.mu] += rng.standard_normal(lay.mu.stop - lay.mu.start)
    x0[lay.eta] += 20.0 * rng.standard_normal(lay.eta.stop - lay.eta.start)
    return loop, x_star, x0


@pytest.mark.parametrize("shared", [False, True])
def test_held_loop_with_line_rows_is_the_loop_when_every_copy_is_current(shared: bool) -> None:
    loop, x_star, x0 = _line_case()
    split = loop.affine_split
    assert split.H is not None  # the in-box channels read the line multipliers
    assert np.all(x_star[loop.dual_index] > 0.0)  # the line binds at rest
    held = HeldLoop(loop, shared=shared)
    n = loop.layout.size
    for x in (x_star, x0):
        rhs = held.affine_split.rhs(held.augment(x))
        np.testing.assert_allclose(rhs[:n], loop.rhs(0.0, x), rtol=1e-12, atol=1e-8)
    # a sampled run from rest stays there (held copies equal to their states)
    t = np.linspace(0.0, 2.0, 5)
    run = integrate_sampled(loop, x_star, t, scheme={"mode": "periodic", "period_s": 0.01})
    assert np.max(np.abs(run.states - x_star)) < 1e-8 * np.max(np.abs(x_star))


def test_period_to_zero_approaches_the_continuous_run_with_binding_lines() -> None:
    loop, _, x0 = _line_case()
    t = np.linspace(0.0, 2.0, 21)
    reference = integrate(loop, x0, t, "exact").states
    assert np.min(reference[:, loop.dual_index]) > 0.0  # the line binds all along
    errors = []
    for period in (0.002, 0.001, 0.0005):
        run = integrate_sampled(loop, x0, t, scheme={"mode": "periodic", "period_s": period})
        errors.append(float(np.max(np.abs(run.states - reference))))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 1.0) < 0.15), (errors, orders)


def test_a_held_run_with_line_rows_agrees_with_an_explicit_runge_kutta() -> None:
    # scipy's DOP853 on the held loop between instants, every copy refreshed at each one
    loop, _, x0 = _line_case()
    period, n = 0.02, loop.layout.size
    held = HeldLoop(loop, shared=True)
    x, reference = x0.copy(), [x0]
    for k in range(100):
        sol = solve_ivp(lambda _t, y: held.affine_split.rhs(y), (0.0, period),
                        held.augment(x), method="DOP853", rtol=1e-11, atol=1e-10)  # fmt: skip
        x = sol.y[:n, -1]
        if (k + 1) % 10 == 0:
            reference.append(x)
    t = np.linspace(0.0, 2.0, 11)
    run = integrate_sampled(loop, x0, t, scheme={"mode": "periodic", "period_s": period})
    scale = float(np.max(np.abs(run.states)))
    np.testing.assert_allclose(run.states, np.array(reference), rtol=0, atol=1e-8 * scale)


def test_period_to_zero_approaches_the_continuous_run_at_first_order() -> None:
    loop = build_closed_loop(dispatch.load_scenario("seed"))
    t = np.linspace(0.0, 5.0, 51)
    x0 = loop.initial_state()
    reference = integrate(loop, x0, t, "exact").states
    # well inside the largest stable period (0.045 s): the asymptotic range
    periods = (0.01, 0.005, 0.0025, 0.00125)
    errors = []
    for period in periods:
        run = integrate_sampled(loop, x0, t, scheme={"mode": "periodic", "period_s": period})
        assert run.stats["communication"]["broadcasts"] == 6 * round(5.0 / period)
        errors.append(float(np.max(np.abs(run.states - reference))))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    # a zero-order hold errs by O(T): each halving of the period halves the error
    assert np.all(np.abs(orders - 1.0) < 0.1), (errors, orders)
    assert errors[-1] < 0.15 * errors[0]  # three halvings: an eighth


def test_a_lossy_run_is_reproducible_from_its_seed() -> None:
    # random delays put every arrival at its own instant (a propagator each): a short run
    comm = {"mode": "periodic", "period_s": 0.02, "loss": 0.3, "delay_s": [0.0, 0.01], "seed": 7}
    a = dispatch.simulate("seed", horizon_s=1, samples=11, communication=comm)
    b = dispatch.simulate("seed", horizon_s=1, samples=11, communication=comm)
    c = dispatch.simulate("seed", horizon_s=1, samples=11, communication={**comm, "seed": 8})
    assert np.array_equal(a.states, b.states)
    assert a.communication == b.communication
    assert a.communication["lost"] > 0
    assert a.communication["lost"] + a.communication["delivered"] == a.communication["messages"]
    assert a.communication["lost"] != c.communication["lost"]
    assert not np.array_equal(a.states, c.states)
    # the loss rate drawn is the one asked, within five standard deviations
    n = a.communication["messages"]
    assert abs(a.communication["lost"] / n - 0.3) < 5 * np.sqrt(0.3 * 0.7 / n)


@pytest.mark.parametrize(("case", "horizon_s"), [("seed", 10), ("case14", 10), ("case39", 4)])
def test_event_triggered_runs_keep_a_positive_minimum_interval(case: str, horizon_s: float) -> None:
    threshold = 1e-3  # case39 over 4 s: its ten units already broadcast about 6,900 times
    r = dispatch.simulate(case, horizon_s=horizon_s, samples=201, start="table",
                          communication={"mode": "event", "threshold": threshold})  # fmt: skip
    rec = r.communication
    assert rec["broadcasts"] > r.loop.layout.n_players  # the trigger fired
    held = HeldLoop(r.loop)
    cols = held.broadcast
    # After a broadcast a unit's error starts at 0 and must grow to at least the
    # constant threshold (in the criterion's units) before it fires again: no sooner
    # than threshold / its fastest rate. The rate is bounded from the samples'
    # right-hand side with a margin of 4 for the peaks between samples.
    rates = np.abs(np.stack([r.loop.affine_split.rhs(x) for x in r.states])[:, cols])
    fastest = 4.0 * float(np.max(rates / held.scales[cols]))
    bound = threshold / (np.sqrt(cols.size) * fastest)
    assert rec["min_interval_s"] >= bound > 0.0, (rec["min_interval_s"], bound)
    times = np.array(rec["instants"]["time_s"])
    assert np.all(np.diff(times) >= 0.0)


# ---------------------------------------------------------------------- the certificate
def test_the_sampled_rate_tends_to_the_continuous_spectral_abscissa() -> None:
    loop, _, x_star = _loop("seed")
    report = stability_report_for_loop(loop, equilibrium_of_game(loop.game))
    for period in (1e-3, 1e-4):
        rate = -np.log(sampled_spectral_radius(loop, x_star, period)) / period
        assert rate == pytest.approx(-report.spectral_abscissa, rel=1e-2)


def distance_to_rest(loop: Any, X: np.ndarray, x_star: np.ndarray) -> np.ndarray:
    """Distance to the equilibrium in the criterion's units (plants, μ, η)."""
    power, price = criterion_scales(loop.game)
    lay = loop.layout
    d = X - x_star
    return np.maximum.reduce([
        np.max(np.abs(d[:, lay.plant]), axis=1) / power,
        np.max(np.abs(d[:, lay.mu]), axis=1) / price,
        np.max(np.abs(d[:, lay.eta]), axis=1) / power,
    ])  # fmt: skip


def test_a_loop_unstable_at_the_shortest_period_has_a_largest_stable_period_of_zero() -> None:
    # A consensus gain so fast that 1 ms of hold already destabilises it: the answer is the
    # documented 0, found without bisecting towards a zero period.
    loop = build_closed_loop(dispatch.load_scenario(), Gains(consensus_gain=1e4))
    eq = equilibrium_of_game(loop.game)
    x_star = loop.equilibrium_state(eq.y, eq.rule_multipliers)
    assert sampled_spectral_radius(loop, x_star, 1e-3) > 1.0
    assert largest_stable_period(loop, x_star) == 0.0


def growth_either_side(loop: Any, x_star: np.ndarray, longest: float) -> dict[float, float]:
    """How a small push of the plants grows over a run at 0.9× and 1.1× ``longest``.

    The conserved sums are untouched; each run is long enough for the predicted
    radius to tell, and the growth is the last samples' distance to rest over an
    early window's.
    """
    x0 = x_star.copy()
    rng = np.random.default_rng(0)
    x0[loop.layout.plant] += (
        1e-3 * criterion_scales(loop.game)[0] * rng.standard_normal(loop.layout.plant.stop)
    )
    growth = {}
    for factor in (0.9, 1.1):
        period = factor * longest
        rho = sampled_spectral_radius(loop, x_star, period)
        n_periods = int(np.ceil(np.log(1e3) / abs(np.log(rho))))  # long enough to tell
        horizon = max(n_periods, 50) * period
        t = np.linspace(0.0, horizon, 201)
        run = integrate_sampled(loop, x0, t, scheme={"mode": "periodic", "period_s": period})
        d = distance_to_rest(loop, run.states, x_star)
        growth[factor] = d[-20:].max() / d[80:100].max()
    return growth


@pytest.mark.parametrize("case", ["seed", "case39"])
def test_the_largest_stable_period_matches_simulation_within_ten_percent(case: str) -> None:
    loop, _, x_star = _loop(case)
    longest = largest_stable_period(loop, x_star)
    assert 0.0 < longest < 10.0
    growth = growth_either_side(loop, x_star, longest)
    assert growth[0.9] < 0.3, growth
    assert growth[1.1] > 3.0, growth


def test_the_delay_margin_matches_simulation() -> None:
    loop, _, x_star = _loop("seed")
    period = 0.01
    margin = delay_margin(loop, x_star, period)
    assert 0.0 < margin < 1.0
    x0 = x_star.copy()
    x0[loop.layout.plant] += 0.05 * np.sin(np.arange(loop.layout.plant.stop))
    growth = {}
    for factor in (0.8, 1.2):
        delay = factor * margin
        rho = sampled_spectral_radius(loop, x_star, period, delay)
        horizon = max(int(np.ceil(np.log(1e3) / abs(np.log(rho)))), 50) * period
        t = np.linspace(0.0, horizon, 201)
        run = integrate_sampled(
            loop, x0, t, scheme={"mode": "periodic", "period_s": period, "delay_s": delay}
        )
        d = distance_to_rest(loop, run.states, x_star)
        growth[factor] = d[-20:].max() / d[80:100].max()
    assert growth[0.8] < 0.3, growth
    assert growth[1.2] > 3.0, growth


@pytest.mark.parametrize("case", ["seed", "case14", "case39"])
def test_the_period_map_applied_as_an_operator_agrees_with_the_formed_one(case: str) -> None:
    # The large loops' path (expm_multiply and ARPACK, never forming the map) against
    # the dense one (scipy.linalg.expm and every eigenvalue) on loops small enough for both.
    loop, _, x_star = _loop(case)
    with options.set(sampled_dense_max_states=0):
        assert not _sampled_linearization(loop, x_star).dense
    longest = largest_stable_period(loop, x_star)
    at = 0.5 * longest
    checks = [(at, 0.0), (at, 0.3 * at), (at, 1.7 * at), (1.1 * longest, 0.0)]
    dense = [sampled_spectral_radius(loop, x_star, T, tau) for T, tau in checks]
    with options.set(sampled_dense_max_states=0):
        operator = [sampled_spectral_radius(loop, x_star, T, tau) for T, tau in checks]
    assert operator == pytest.approx(dense, rel=1e-6)
    assert dense[-1] > 1.0 > dense[0]
    if case == "case39":  # its bisections on the operator cost a minute: the radii suffice
        return
    margin = delay_margin(loop, x_star, at)
    with options.set(sampled_dense_max_states=0):
        assert largest_stable_period(loop, x_star) == pytest.approx(longest, rel=1e-3)
        assert delay_margin(loop, x_star, at) == pytest.approx(margin, rel=1e-3)


# A separate process: the operator path's radius of case39 at a period, ARPACK's restarts
# seeded by argv[2] (case39 at half its largest stable period drew the top eigenvalue,
# 0.998039, in about two processes in three from unseeded restarts, and 0.99703 in the
# third; seeded, the former acceptance of Ritz pairs missed it by 1.1e-6 and 6.5e-6 at
# seeds 23 and 27).
_OPERATOR_RADIUS_RUN = """
import sys, numpy as np, dispatch
from dispatch import options
from dispatch.control import operator_radius
from dispatch.control.sampled import sampled_spectral_radius
operator_radius._ARPACK_SEED = int(sys.argv[2])
r = dispatch.simulate(dispatch.load_scenario("case39"), horizon_s=1.0, samples=2)
x = r.loop.equilibrium_state(r.equilibrium.y, np.atleast_1d(r.equilibrium.multiplier))
with options.set(sampled_dense_max_states=0):
    print(repr(sampled_spectral_radius(r.loop, x, float(sys.argv[1]))))
"""


def test_the_operator_radius_of_case39_is_the_formed_ones_in_every_process() -> None:
    loop, _, x_star = _loop("case39")
    at = 0.5 * largest_stable_period(loop, x_star)
    formed = sampled_spectral_radius(loop, x_star, at)
    root = str(Path(dispatch.__file__).resolve().parents[1])  # this checkout's package
    runs = []
    # Restart seeds 23 and 27 are two that the acceptance at ARPACK's own tolerance failed
    # on; the default start (seed 0, one BLAS thread) is the in-process comparison's.
    for hash_seed, blas, arpack in (("1", "2", "23"), ("2", "1", "27")):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "OPENBLAS_NUM_THREADS": blas,
               "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}  # fmt: skip
        runs.append(subprocess.Popen([sys.executable, "-c", _OPERATOR_RADIUS_RUN, repr(at), arpack],
                                     env=env, stdout=subprocess.PIPE, text=True))  # fmt: skip
    radii = []
    for run in runs:
        out, _ = run.communicate()
        assert run.returncode == 0
        radii.append(float(out.split()[-1]))
    assert radii == pytest.approx([formed] * 2, rel=1e-6), (formed, radii)


def test_the_conserved_sums_solved_for_sparsely_span_those_of_the_svd() -> None:
    loop, _, x_star = _loop("case39")  # with rotor angles: their reference set aside first
    M = sp.csr_array(loop.affine_system(loop.active_set(x_star))[0])
    expected = loop.layout.n_rows + loop.layout.n_aggregate
    by_svd = _deflation(M, loop.layout.network, expected, dense=True).W
    solved = _deflation(M, loop.layout.network, expected, dense=False).W
    assert solved.shape == by_svd.shape == (M.shape[0] - 1, expected)
    assert np.abs(solved @ solved.T - by_svd @ by_svd.T).max() < 1e-8


def test_the_stability_report_carries_the_certificate() -> None:
    report = dispatch.stability_report("seed", communication={"mode": "periodic", "period_s": 0.02})
    cert = report.to_dict()["communication"]
    assert cert["stable"] and cert["spectral_radius"] < 1.0
    assert cert["largest_stable_period_s"] > 0.02
    assert 0.0 < cert["delay_margin_s"]
    assert dispatch.stability_report("seed").communication is None
