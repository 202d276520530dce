"""The fast paths agree with a tight-tolerance solve.

Every fast path of the simulation core (batched exact stepping, the explicit
chain-coordinate integration of large systems, the vectorised batch) is
checked against ``scipy.integrate.solve_ivp`` with DOP853 at ``rtol = 1e-10``:
``1e-6`` relative on the final dispatch, ``1e-4`` relative on trajectories (each
block of the state against its own largest value). Sizes are small so that the
file runs in well under a minute; timings are never asserted here (see
``benchmarks/``).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy import integrate

import dispatch
from dispatch import options
from dispatch.batch import random_scenario
from dispatch.control.rule import Gains
from dispatch.control.stability import StabilityReport, stability_report_for_loop
from dispatch.integrate.exact import PiecewiseAffineStepper
from dispatch.integrate.explicit import ChainSystem
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.simulate import build_closed_loop

FINAL_RTOL = 1e-6
TRAJECTORY_RTOL = 1e-4


def tight_reference(loop, t_eval, x0=None):
    """DOP853 at rtol 1e-10 on the assembled right-hand side, sampled at ``t_eval``, from
    ``x0`` (default: the loop's initial state; a run's own start is its first sample)."""
    x0 = loop.initial_state() if x0 is None else x0
    split = loop.affine_split
    ref = equilibrium_of_game(loop.game)
    scale = np.maximum(
        np.abs(x0), np.abs(loop.equilibrium_state(ref.y, np.atleast_1d(ref.multiplier)))
    )
    sol = integrate.solve_ivp(
        lambda t, x: split.rhs(x), (t_eval[0], t_eval[-1]), x0, method="DOP853", t_eval=t_eval,
        rtol=1e-10, atol=1e-10 * np.maximum(scale, 1.0),
    )  # fmt: skip
    assert sol.success
    return sol.y.T


def blocks(loop, X):
    """The state's blocks (plant states one by one, μ, z, η, w) and the outputs y."""
    parts = loop.split(X)
    out = {f"plant[{k}]": parts["plant"][..., k] for k in range(loop.layout.n_states)}
    out.update({k: parts[k] for k in ("mu", "z", "eta", "w")})
    out["y"] = loop.output(X)
    return out


def assert_agrees(loop, X, X_ref):
    got, want = blocks(loop, X), blocks(loop, X_ref)
    for name in want:
        scale = max(float(np.max(np.abs(want[name]))), 1e-9)
        err = float(np.max(np.abs(got[name] - want[name]))) / scale
        assert err <= TRAJECTORY_RTOL, f"{name}: relative trajectory error {err:.2e}"
    y, y_ref = got["y"][-1], want["y"][-1]
    final = float(np.max(np.abs(y - y_ref))) / float(np.max(np.abs(y_ref)))
    assert final <= FINAL_RTOL, f"final dispatch: relative error {final:.2e}"


# --------------------------------------------------------------------------- #
# Exact stepping (the seed's size)
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("name", ["seed", "seed-text-demand"])
def test_exact_path_matches_tight_reference(name, compiled, monkeypatch):
    if compiled:
        pytest.importorskip("numba")
    monkeypatch.setattr(options, "COMPILED_KERNELS", compiled)
    r = dispatch.simulate(name)  # 100 s, 1001 samples
    assert r.solver["method"] == "exact" and r.solver["compiled"] is compiled
    assert_agrees(r.loop, r.states, tight_reference(r.loop, r.time_s, r.states[0]))


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("seed", {"gains": Gains.paper()}),  # the printed rule: other switches
        ("case14", {"start": "table"}),  # from its PG: a transient with switches
        ("seed", {"events": [{"time_s": 20.0, "unit": "G3", "demand_mw": 40.0},
                             {"time_s": 45.0, "unit": "G6", "p_max": 33.0}],
                  "horizon_s": 120.0, "samples": 241}),
    ],
)  # fmt: skip
def test_compiled_exact_checks_reproduce_numpy(name, kwargs, monkeypatch):
    """The compiled block, careful step and interval tests take the numpy path's switches."""
    pytest.importorskip("numba")
    runs = {}
    for compiled in (True, False):
        monkeypatch.setattr(options, "COMPILED_KERNELS", compiled)
        runs[compiled] = dispatch.simulate(name, **kwargs)
        assert runs[compiled].solver["compiled"] is compiled
    fast, slow = runs[True], runs[False]
    assert fast.solver["switches"] == slow.solver["switches"] > 0
    assert fast.solver["refined_intervals"] == slow.solver["refined_intervals"]
    assert fast.time_s.size == slow.time_s.size
    scale = np.maximum(np.abs(slow.states).max(axis=0), 1.0)
    assert float(np.max(np.abs(fast.states - slow.states) / scale)) <= 1e-10


def test_compiled_interval_flags_match_the_numpy_test():
    """Node values near the bounds: the kernel flags exactly the intervals numpy flags."""
    pytest.importorskip("numba")
    from dispatch.integrate import compiled
    from dispatch.integrate.exact import FOURTH_SAFETY

    rng = np.random.default_rng(4)
    loop = build_closed_loop(dispatch.load_scenario())
    numpy_path = PiecewiseAffineStepper(loop)
    numpy_path._kernels = None
    # free, clipped above and clipped below channels: both bounds watched, or one
    reg = numpy_path._regime(np.array([0, 1, -1, 0, 0, 1], dtype=np.int8))
    lo, hi = numpy_path._lo, numpy_path._hi
    width = hi - lo
    nodes = 60
    for delta in (1e-3, 0.05, 0.4):
        # values within a tenth of the box of a bound, and fourth derivatives whose share of
        # the bound test is of the same size: crossings, suspects and clear intervals
        V = np.empty((nodes, 3, lo.size))
        low = rng.random((nodes, lo.size)) < 0.5
        inward = rng.uniform(-0.01, 0.1, (nodes, lo.size)) * width
        V[:, 0] = np.where(low, lo + inward, hi - inward)
        V[:, 1] = rng.normal(0.0, 0.01 * width / delta, (nodes, lo.size))
        V[:, 2] = rng.uniform(-1.0, 1.0, (nodes, lo.size)) * 3.6 * width / delta**4
        neg, sus = numpy_path._flags(reg, V, delta)
        assert neg.any() and sus.any() and not (neg | sus).all()
        for safety, same in ((FOURTH_SAFETY, True), (0.9 * FOURTH_SAFETY, False)):
            k_neg, k_sus = np.empty_like(neg), np.empty_like(sus)
            compiled.interval_flags(V, reg.sign, reg.bound, reg.tol, delta, safety, k_neg, k_sus)
            np.testing.assert_array_equal(k_neg, neg)
            # a smaller margin on the fourth derivative passes intervals numpy suspects
            assert np.array_equal(k_sus, sus) is same


def test_exact_path_misses_no_switch_between_coarse_samples():
    # Ten samples over 100 s: every sample interval holds several switches and
    # excursions of the projections; the states must not depend on the sampling.
    fine = dispatch.simulate("seed", horizon_s=100, samples=1001, max_step_s=None)
    coarse = dispatch.simulate("seed", horizon_s=100, samples=11, max_step_s=None)
    scale = np.maximum(np.abs(fine.states).max(axis=0), 1.0)
    err = np.abs(coarse.states - fine.states[::100]) / scale
    assert err.max() <= 1e-9
    assert coarse.solver["switches"] == fine.solver["switches"]


def test_exact_stepper_advance_matches_run():
    loop = build_closed_loop(dispatch.load_scenario())
    x0 = loop.initial_state()
    stepper = PiecewiseAffineStepper(loop)
    x = x0
    for _ in range(40):
        x = stepper.advance(x, 0.1)
    run = dispatch.simulate(horizon_s=4.0, samples=41)
    np.testing.assert_allclose(x, run.states[-1], rtol=0, atol=1e-9 * np.abs(run.states).max())


# --------------------------------------------------------------------------- #
# Explicit integration in chain coordinates (the large-system path)
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(("units", "method"), [(40, "explicit"), (120, "auto")])
@pytest.mark.parametrize("compiled", [True, False])
def test_explicit_path_matches_tight_reference(units, method, compiled, monkeypatch):
    if compiled:
        pytest.importorskip("numba")
    monkeypatch.setattr(options, "COMPILED_KERNELS", compiled)
    # In-box gains on the curvature scale, with the multiplier step that suits these tables'
    # steep price (a = 0.6/N; the library default ρ = 0.3 is tuned for price-taking cases).
    s = random_scenario(units, seed=2, gains=Gains(multiplier_step=1.0))
    r = dispatch.simulate(s, method=method)
    assert r.solver["method"] == "explicit" and r.solver["form"] == "chain"
    assert r.solver["compiled"] is compiled
    assert r.converged
    assert_agrees(r.loop, r.states, tight_reference(r.loop, r.time_s, r.states[0]))


@pytest.mark.parametrize("variants", [1, 7])
def test_compiled_chain_rhs_reproduces_numpy(variants):
    pytest.importorskip("numba")
    from dispatch.integrate.compiled import chain_evaluator

    loop = build_closed_loop(random_scenario(30, seed=4))
    rng = np.random.default_rng(1)
    N = loop.game.n_players
    demand = loop.channels.dist * rng.uniform(0.9, 1.1, (variants, N))
    chain = ChainSystem(loop, demand=demand, g0=rng.uniform(-70, -60, (variants, N)),
                        gy=rng.uniform(1.0, 2.0, (variants, N)), row_d=demand)  # fmt: skip
    fun = chain_evaluator(chain)
    assert fun is not None
    for _ in range(3):
        X = rng.standard_normal(chain.size) * 30.0
        want = chain.rhs(X)
        np.testing.assert_allclose(fun(X), want, rtol=1e-13, atol=1e-13 * np.max(np.abs(want)))


def test_compiled_rhs_is_refused_when_it_disagrees():
    pytest.importorskip("numba")
    from dispatch.integrate.compiled import chain_evaluator

    chain = ChainSystem(build_closed_loop(random_scenario(12, seed=4)))
    chain.inv_eps *= 1.0 + 1e-6  # the numpy right-hand side reads it too: still agrees
    assert chain_evaluator(chain) is not None

    class Changed(ChainSystem):
        def rhs(self, X, out=None):
            return 1.5 * super().rhs(X, out)

    changed = Changed(build_closed_loop(random_scenario(12, seed=4)))
    assert chain_evaluator(changed) is None


def test_explicit_path_on_the_seed_matches_exact():
    exact = dispatch.simulate("seed")
    explicit = dispatch.simulate("seed", method="explicit")
    assert_agrees(exact.loop, explicit.states, exact.states)


def test_explicit_split_form_for_vector_games():
    # The formation game (n = 2, m = 10) has no scalar chain form: the split system.
    r = dispatch.simulate("formation", method="explicit", horizon_s=20, samples=81)
    assert r.solver["form"] == "split"
    exact = dispatch.simulate("formation", horizon_s=20, samples=81)
    assert_agrees(exact.loop, r.states, exact.states)


@pytest.mark.parametrize("model", ["turbine-governor", "reheat"])
def test_chain_coordinates_reproduce_the_assembled_system(model):
    s = random_scenario(30, seed=5).replace(plant=dispatch.scenario.PlantOptions(model=model))
    loop = build_closed_loop(s)
    chain = ChainSystem(loop)
    rng = np.random.default_rng(0)
    x0 = loop.initial_state()
    for x in (x0, x0 + rng.standard_normal(x0.size) * np.maximum(np.abs(x0), 1.0)):
        X = chain.from_loop_state(x)
        np.testing.assert_allclose(chain.to_loop_state(X)[0], x, rtol=1e-12, atol=1e-9)
        dx = chain.to_loop_state(X + chain.rhs(X))[0] - chain.to_loop_state(X)[0]
        want = loop.affine_split.rhs(x)
        np.testing.assert_allclose(dx, want, rtol=1e-8, atol=1e-8 * np.max(np.abs(want)))


# --------------------------------------------------------------------------- #
# Batch: the vectorised sweep against single runs is in tests/test_batch.py;
# here against the tight reference.
# --------------------------------------------------------------------------- #


def test_batch_matches_tight_reference():
    s = dispatch.load_scenario("seed")
    t_eval = np.linspace(0.0, 100.0, 201)
    df = dispatch.simulate_batch(s, variants=[{}, {"demand_mw": {"G5": 23.0}}], samples=201)
    for k, case in enumerate([s, dispatch.load_scenario("seed-text-demand")]):
        loop = build_closed_loop(case)
        y_ref = loop.output(tight_reference(loop, t_eval)[-1]).ravel()
        y = df.loc[k, [f"p_mw[{n}]" for n in case.generators.index]].to_numpy(float)
        assert np.max(np.abs(y - y_ref)) / np.max(np.abs(y_ref)) <= FINAL_RTOL


# --------------------------------------------------------------------------- #
# The report of a run is computed on first use, and is the same report
# --------------------------------------------------------------------------- #


def test_stability_report_is_deferred_and_unchanged():
    r = dispatch.simulate("seed", horizon_s=10, samples=11)
    assert isinstance(r.stability, StabilityReport)
    assert not r.stability.computed
    eager = stability_report_for_loop(r.loop, r.equilibrium)
    # The local verdict, then confirmed by the run: 10 s is too short to show it.
    assert eager.verdict == "converges"
    assert r.stability.verdict == "unconfirmed"
    assert r.stability.computed
    assert r.stability.spectral_abscissa == pytest.approx(eager.spectral_abscissa, rel=1e-12)
    assert r.stability.to_dict() == eager.confirmed_by(r).to_dict()
    again = pickle.loads(pickle.dumps(r.stability))
    assert type(again) is StabilityReport and again.verdict == "unconfirmed"
