"""An honest certificate: what a verdict rests on, numerical failures, why a run failed.

The failure classes are checked on hand-made signals whose class is known by
construction, then on tables built to diverge, oscillate or converge slowly,
simulated: a run that does not converge never leaves a confirmed "converges".
The ARPACK path is checked against ``scipy.linalg.eigvals`` of the dense
matrix, and its failures (forced) end in a fallback or a named error.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg as spla

import dispatch
import dispatch.control.stability as stability
from dispatch import options
from dispatch.cli import main as cli_main
from dispatch.control.rule import Gains
from dispatch.control.stability import BASIS_LOCAL, BASIS_SIMULATION, stability_report_for_loop
from dispatch.errors import DispatchError, StabilityError
from dispatch.failure import FAILURE_REASONS, diagnose_failure
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.result import jsonable
from dispatch.simulate import build_closed_loop

# --------------------------------------------------------------------------- #
# The failure classes on signals built to have them
# --------------------------------------------------------------------------- #

T = np.linspace(0.0, 100.0, 1001)


def _boxes(n: int):
    lower = np.zeros((T.size, n, 1))
    return lower, lower + 10.0


def test_all_lower_all_upper_is_an_oscillation():
    lower, upper = _boxes(3)
    square = np.where(np.sin(2 * np.pi * T / 5.0) >= 0, 10.0, 0.0)  # period 5 s
    y = np.repeat(square[:, None, None], 3, axis=1)
    error = np.full(T.size, 4.0)
    f = diagnose_failure(T, error, y, lower, upper, ["A", "B", "C"], 1e-4, y[:, :, 0])
    assert f.reason == "oscillating between active sets"
    assert f.details["pattern"] == "all at lower <-> all at upper"
    assert {u["unit"] for u in f.details["units"]} == {"A", "B", "C"}
    assert all(u["sides"] == ["lower", "upper"] for u in f.details["units"])
    # 25 s of tail, a switch every 2.5 s
    assert sum(f.details["switches_per_window"]) == pytest.approx(10, abs=1)
    assert "A (lower/upper)" in f.message


def test_a_damped_oscillation_is_not_an_oscillation():
    lower, upper = _boxes(1)
    square = np.where(np.sin(2 * np.pi * T / 5.0) >= 0, 10.0, 0.0)
    y = square[:, None, None]
    error = 50.0 * np.exp(-0.08 * T)
    f = diagnose_failure(T, error, y, lower, upper, ["A"], 1e-4, y[:, :, 0])
    assert f.reason == "horizon too short"


def test_decay_gives_the_time_still_needed():
    lower, upper = _boxes(2)
    y = np.full((T.size, 2, 1), 5.0)
    rate = 0.04
    error = 3.0 * np.exp(-rate * T)
    f = diagnose_failure(T, error, y, lower, upper, ["A", "B"], 1e-4, y[:, :, 0])
    assert f.reason == "horizon too short"
    assert f.details["decay_rate_per_s"] == pytest.approx(rate, rel=1e-9)
    # 3 e^{-0.04 (100 + s)} = 1e-4  ⇒  s = ln(3e4)/0.04 − 100
    assert f.details["more_time_s"] == pytest.approx(math.log(3e4) / rate - 100.0, rel=1e-6)
    assert "s more would reach the tolerance" in f.message


def test_growth_non_finite_and_flat():
    lower, upper = _boxes(1)
    y = np.full((T.size, 1, 1), 5.0)
    grow = np.exp(0.05 * T)
    assert diagnose_failure(T, grow, y, lower, upper, ["A"], 1e-4, y[:, :, 0]).reason == "diverged"
    states = np.ones((T.size, 2))
    states[700:, 1] = np.nan
    f = diagnose_failure(T, np.ones(T.size), y, lower, upper, ["A"], 1e-4, states)
    assert f.reason == "diverged" and f.details["at_s"] == pytest.approx(70.0)
    states = np.ones((T.size, 2))
    states[900:, 0] = 1e12
    assert diagnose_failure(T, np.ones(T.size), y, lower, upper, ["A"], 1e-4, states).reason == (
        "diverged"
    )
    flat = 2.0 + 0.01 * np.sin(T)
    f = diagnose_failure(T, flat, y, lower, upper, ["A"], 1e-4, y[:, :, 0])
    assert f.reason == "stalled"


# --------------------------------------------------------------------------- #
# Tables built to fail, simulated
# --------------------------------------------------------------------------- #

SEED = {"order": 3, "k": [3.0, 3.0], "alpha": 1.0, "epsilon": 0.1}
STEEP = {"order": 3, "k": [3.0, 3.0], "alpha": 30.0, "epsilon": 0.1}

# (name, scenario source, overrides, gains, horizon, the failure classes it may show)
BUILT_TO_FAIL = [
    # The estimator as printed with a tiny ε: its boundary layer grows like e^(0.1 t/ε).
    ("printed estimator, tiny epsilon", "seed", {}, {**SEED, "epsilon": 0.01, "estimator": "paper"},
     200.0, {"diverged"}),
    # k = 0.01: s² + 0.01 s + 0.01 has its roots too close to the axis once the
    # consensus and the market feed back; the units swing between their limits.
    ("chain gains far too small", "seed", {}, {**SEED, "k": [0.01, 0.01]}, 200.0,
     {"oscillating between active sets", "diverged"}),
    # A steep price and most units on a limit: locally stable (slowly), not in 200 s.
    ("steep price, many units at limits", ("random", 20, 1, 3.0),
     {"graph": {"builder": "ring-plus-skip"}, "a": 1.0}, STEEP, 200.0,
     {"horizon too short", "stalled", "oscillating between active sets"}),
    # A very steep price: locally unstable.
    ("very steep price", ("random", 20, 0, 3.0), {"graph": {"builder": "ring-plus-skip"}, "a": 5.0},
     STEEP, 200.0, set(FAILURE_REASONS)),
    # The seed's own gains with too short a horizon.
    ("short horizon", "seed", {}, SEED, 15.0, {"horizon too short"}),
]  # fmt: skip


def _source(spec, random_table):
    if isinstance(spec, tuple):
        _, n, seed, spread = spec
        return random_table(n, seed, spread)
    return spec


@pytest.fixture(scope="module")
def runs():
    return {}


@pytest.mark.parametrize(
    ("name", "source", "overrides", "gains", "horizon", "classes"),
    BUILT_TO_FAIL,
    ids=[case[0] for case in BUILT_TO_FAIL],
)
def test_a_run_that_fails_never_confirms_converges(
    name, source, overrides, gains, horizon, classes, random_table
):
    scenario = dispatch.load_scenario(_source(source, random_table), **overrides)
    run = dispatch.simulate(scenario, gains=gains, horizon_s=horizon, samples=1001, plant="chain")
    assert not run.converged
    assert run.failure_reason in classes, run.failure.message
    local = run.stability
    assert local.basis == (BASIS_LOCAL,) and not local.confirmed
    confirmed = local.confirmed_by(run)
    assert confirmed.verdict != "converges"
    assert confirmed.basis == (BASIS_LOCAL, BASIS_SIMULATION) and confirmed.confirmed
    assert confirmed.simulation["failure_reason"] == run.failure_reason
    if local.verdict == "converges":
        assert any("did not converge" in note for note in confirmed.notes)
    if local.verdict == "diverges":
        assert confirmed.verdict == "diverges"
    # The local report is unchanged by confirming it.
    assert local.basis == (BASIS_LOCAL,)
    body = run.to_dict()
    json.dumps(jsonable(body))
    assert body["failure_reason"] == run.failure_reason
    assert body["failure"]["message"] == run.failure.message
    assert confirmed.to_dict()["basis"] == [BASIS_LOCAL, BASIS_SIMULATION]


def test_the_steep_case_is_a_local_converges_that_the_run_refutes(random_table):
    scenario = dispatch.load_scenario(
        random_table(20, 1, 3.0), graph={"builder": "ring-plus-skip"}, a=1.0
    )
    run = dispatch.simulate(scenario, gains=STEEP, horizon_s=200.0, samples=1001, plant="chain")
    assert run.stability.verdict == "converges" and not run.converged
    confirmed = run.stability.confirmed_by(run)
    assert confirmed.verdict == "unconfirmed"
    assert BASIS_SIMULATION in confirmed.summary()
    # The time asked for is what the tail's decay rate says, and that rate is the
    # linearized slowest decay rate (the run is near the equilibrium by then).
    assert run.failure.details["decay_rate_per_s"] == pytest.approx(
        run.stability.slowest_decay_rate, rel=0.1
    )


def test_a_converged_run_confirms_converges():
    run = dispatch.simulate(horizon_s=60, samples=61)
    assert run.converged and run.failure_reason is None and run.failure is None
    confirmed = run.stability.confirmed_by(run)
    assert confirmed.verdict == "converges" and confirmed.basis[-1] == BASIS_SIMULATION
    assert run.diagnostics()["failure_reason"] is None


def test_the_cli_says_why_a_run_did_not_converge(capsys):
    assert cli_main(["simulate", "--horizon", "15"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("not converged:"))
    assert "horizon too short" in line and "s more would reach the tolerance" in line
    assert "basis: local spectrum" in out


# --------------------------------------------------------------------------- #
# The ARPACK path against the dense spectrum, and its failures
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def mid_loop(random_table):
    scenario = dispatch.load_scenario(random_table(16, 3), graph={"builder": "ring-plus-skip"},
                                      p0=80.0, a=0.1)  # fmt: skip
    # The printed rule: its spectrum has no N-fold eigenvalues (the in-box form's
    # normalised interior chains are identical, which ARPACK may count short).
    loop = build_closed_loop(scenario, Gains.paper(k=(3.0, 3.0), consensus_gain=10.0), "physical")
    reference = equilibrium_of_game(loop.game)
    x_star = loop.equilibrium_state(reference.y, np.atleast_1d(reference.multiplier))
    M = loop.affine_system(loop.active_set(x_star))[0]
    dense = scipy.linalg.eigvals(M.toarray())
    # Σz and Σw are conserved: two exact zeros, set aside by the report too.
    dense = dense[np.argsort(np.abs(dense))][2:]
    return loop, reference, dense


def _rightmost(ev, k):
    return ev[np.argsort(-ev.real)][:k]


def test_arpack_rightmost_eigenvalues_match_the_dense_spectrum(mid_loop, monkeypatch):
    loop, reference, dense = mid_loop
    assert loop.layout.size > 100
    monkeypatch.setattr(options, "DENSE_MAX_STATES", 50)
    report = stability_report_for_loop(loop, reference)
    assert any("ARPACK, rightmost" in note for note in report.notes)
    ev = report.eigenvalues
    want = _rightmost(dense, ev.size)
    assert report.spectral_abscissa == pytest.approx(float(np.max(dense.real)), abs=1e-8)
    for z in ev:
        assert np.min(np.abs(dense - z)) < 1e-7
    assert np.sort(ev.real)[::-1][:3] == pytest.approx(np.sort(want.real)[::-1][:3], abs=1e-8)


def test_shift_invert_when_the_rightmost_search_fails(mid_loop, monkeypatch):
    loop, reference, dense = mid_loop
    real_eigs = spla.eigs

    def no_lr(A, **kw):
        if kw.get("which") == "LR":
            raise spla.ArpackNoConvergence("forced", np.zeros(0), np.zeros((A.shape[0], 0)))
        return real_eigs(A, **kw)

    monkeypatch.setattr(options, "DENSE_MAX_STATES", 50)
    monkeypatch.setattr(stability.spla, "eigs", no_lr)
    report = stability_report_for_loop(loop, reference)
    assert any(n.startswith("failed: ARPACK, rightmost") for n in report.notes)
    assert any("shift-invert around sigma" in n for n in report.notes)
    # The eigenvalues nearest σ, each an eigenvalue of the dense matrix.
    for z in report.eigenvalues:
        assert np.min(np.abs(dense - z)) < 1e-7
    nearest = dense[np.argsort(np.abs(dense - options.ARPACK_SHIFT))][: report.eigenvalues.size]
    assert np.sort(np.abs(report.eigenvalues)) == pytest.approx(np.sort(np.abs(nearest)), rel=1e-7)
    assert report.verdict == ("converges" if np.max(dense.real) < -options.MARGIN else "diverges")


def test_arpack_with_too_few_iterations_falls_back_to_a_dense_solve(mid_loop, monkeypatch):
    loop, reference, dense = mid_loop
    monkeypatch.setattr(options, "DENSE_MAX_STATES", 50)
    monkeypatch.setattr(options, "ARPACK_MAXITER_PER_STATE", 0)  # maxiter = 1
    monkeypatch.setattr(options, "ARPACK_SHIFT", 1e3)  # far from every mode: slow too
    report = stability_report_for_loop(loop, reference)
    assert any("after ARPACK failed" in n for n in report.notes), report.notes
    assert any(n.startswith("failed:") for n in report.notes)
    assert report.eigenvalues.size == dense.size
    assert report.spectral_abscissa == pytest.approx(float(np.max(dense.real)), abs=1e-8)


def test_arpack_failure_beyond_the_dense_limit_is_a_named_error(mid_loop, monkeypatch):
    loop, reference, _ = mid_loop

    def never(A, **kw):
        raise spla.ArpackNoConvergence("forced", np.zeros(0), np.zeros((A.shape[0], 0)))

    monkeypatch.setattr(options, "DENSE_MAX_STATES", 50)
    monkeypatch.setattr(options, "DENSE_FALLBACK_MAX_STATES", 60)
    monkeypatch.setattr(stability.spla, "eigs", never)
    with pytest.raises(StabilityError) as info:
        stability_report_for_loop(loop, reference)
    assert isinstance(info.value, DispatchError)
    message = str(info.value)
    assert "ARPACK, rightmost" in message and "shift-invert" in message
    assert "DENSE_FALLBACK_MAX_STATES" in message and info.value.field == "stability"


def test_an_inaccurate_arpack_answer_is_not_used(mid_loop, monkeypatch):
    loop, reference, dense = mid_loop
    real_eigs = spla.eigs

    def sloppy(A, **kw):
        ev, vecs = real_eigs(A, **kw)
        return ev + 0.5, vecs  # claims modes that are not there

    monkeypatch.setattr(options, "DENSE_MAX_STATES", 50)
    monkeypatch.setattr(stability.spla, "eigs", sloppy)
    report = stability_report_for_loop(loop, reference)
    assert any("relative residual" in n and n.startswith("failed:") for n in report.notes)
    assert report.spectral_abscissa == pytest.approx(float(np.max(dense.real)), abs=1e-8)
