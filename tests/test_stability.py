"""Tests of dispatch.control.stability: the report predicts convergence before simulating.

The report's spectrum is checked against an independent finite-difference
Jacobian of the closed loop's right-hand side, and its verdicts against the
simulation: the estimator as printed in the paper diverges on the default
six-node digraph and converges on undirected graphs, where it coincides with
the transposed one.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.linalg
from conftest import central_difference_jacobian

import dispatch
import dispatch.control.graph
from dispatch.control.builders import directed_ring
from dispatch.control.estimator import boundary_layer_spectrum
from dispatch.control.gains import frozen_limit_abscissa, search_gains
from dispatch.control.loop import closed_loop
from dispatch.control.rule import Gains
from dispatch.market.cournot import ConvexCost, CournotPrice, Market
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.market.game import dispatch_game
from dispatch.options import TARGET_RATE
from dispatch.simulate import build_closed_loop, choose_gains

# The paper's gains and rule as printed (the seed scenario's gains under the printed form).
SEED_GAINS = {"order": 3, "k": [3.0, 3.0], "alpha": 1.0, "epsilon": 0.1, "output": "paper",
              "normalization": "none", "gradient_gain": 1.0, "multiplier_step": 1.0}  # fmt: skip
PAPER = {**SEED_GAINS, "estimator": "paper"}
UNDIRECTED = [{"builder": "complete"}, {"builder": "path"}]


@pytest.fixture(scope="module")
def seed_report():
    return dispatch.stability_report("seed", gains=SEED_GAINS)


def test_seed_report(seed_report):
    rep = seed_report
    assert rep.verdict == "converges" and rep.converges
    assert rep.gains == Gains.paper()
    # Σz and Σw are the two conserved sums; nothing else is neutral.
    assert rep.conserved_modes == 2 and rep.neutral_modes == 0
    assert rep.eigenvalues.size == 48 - 2
    assert rep.frozen_limits == {"G6": "upper"}
    assert rep.slowest_decay_rate == pytest.approx(0.26383, abs=1e-4)
    assert rep.boundary_layer_abscissa < 0
    body = rep.to_dict()
    json.dumps(body)
    assert body["verdict"] == "converges"
    assert len(body["rightmost_eigenvalues"]) == 12


def test_paper_conditions_are_reported_but_certify_nothing(seed_report):
    paper = seed_report.paper
    assert paper["theorem"].startswith("Theorem 2")
    assert paper["all_hold"] is False
    spr = paper["conditions"][0]
    assert "positive real" in spr["condition"] and spr["holds"] is False
    assert "relative degree" in spr["reason"]
    assert paper["lambda2"] == pytest.approx(1.25)
    # The formation (r = 2) is judged by Theorem 1.
    form = dispatch.stability_report("formation")
    assert form.paper["theorem"].startswith("Theorem 1")
    assert form.verdict == "converges"


@pytest.mark.parametrize("output", ["in-box", "paper"])
def test_spectrum_matches_a_finite_difference_jacobian(output):
    # Independent of the affine assembly: central differences of rhs at the
    # closed loop's equilibrium, away from every switching surface.
    gains = {**SEED_GAINS, "output": output}
    seed_report = dispatch.stability_report("seed", gains=gains)
    loop = build_closed_loop(dispatch.load_scenario("seed"), Gains.from_dict(gains))
    ref = equilibrium_of_game(loop.game)
    x_star = loop.equilibrium_state(ref.y, np.atleast_1d(ref.multiplier))
    jac = central_difference_jacobian(loop, x_star, 1e-5)
    # The affine assembly the report linearizes is the Jacobian (the rhs is affine
    # there, so central differences are exact up to rounding).
    M, _ = loop.affine_system(loop.active_set(x_star))
    np.testing.assert_allclose(jac, M.toarray(), rtol=0, atol=1e-6 * max(1.0, abs(M).max()))
    ev = scipy.linalg.eigvals(jac)
    ev = ev[np.argsort(np.abs(ev))][2:]  # drop the two conserved modes (≈ 0)
    # The rightmost modes are simple, so well conditioned (a cluster near −1 is not).
    assert np.max(ev.real) == pytest.approx(seed_report.spectral_abscissa, abs=1e-6)
    assert seed_report.eigenvalues.size == ev.size


# --------------------------------------------------------------------------- #
# The estimator as printed
# --------------------------------------------------------------------------- #


def test_paper_estimator_is_predicted_to_diverge_on_the_default_digraph():
    rep = dispatch.stability_report("seed", gains=PAPER)
    assert rep.verdict == "diverges"
    # The boundary layer's unstable pair, 0.0999 ± 1.379i in τ = t/ε (docs/model.md, "The model,
    # and where it departs from the paper"): growth like e^(0.1 t/ε).
    assert rep.boundary_layer_abscissa == pytest.approx(0.0999, abs=1e-3)
    assert rep.spectral_abscissa == pytest.approx(rep.boundary_layer_abscissa / 0.1, rel=0.05)


def test_paper_estimator_diverges_in_simulation():
    r = dispatch.simulate("seed", estimator="paper", horizon_s=30, samples=61)
    assert r.stability.verdict == "diverges"
    assert not r.converged
    assert "diverged" in r.solver
    # The estimates leave σ(y) by many orders of magnitude.
    est = r.errors["estimate"]
    assert est[-1] > 1e6 * max(est[1], 1.0)


@pytest.mark.parametrize("graph", UNDIRECTED, ids=lambda g: g["builder"])
def test_paper_estimator_converges_on_undirected_graphs(graph):
    rep = dispatch.stability_report("seed", graph=graph, gains=PAPER)
    assert rep.verdict == "converges"
    # With L = Lᵀ the printed estimator is the transposed one.
    transpose = dispatch.stability_report("seed", graph=graph, gains=SEED_GAINS)
    assert rep.spectral_abscissa == pytest.approx(transpose.spectral_abscissa, abs=1e-10)
    r = dispatch.simulate("seed", graph=graph, gains=PAPER, samples=201)
    assert r.gains.estimator == "paper"
    assert r.converged, r.criterion
    np.testing.assert_allclose(
        r.final_dispatch.to_numpy(), r.equilibrium.dispatch.to_numpy(), atol=1e-4
    )


def test_report_does_not_simulate(monkeypatch):
    import scipy.integrate

    from dispatch.integrate import METHODS
    from dispatch.integrate.exact import PiecewiseAffineStepper

    def forbidden(*args, **kwargs):
        raise AssertionError("the stability report must not integrate")

    for name in METHODS:  # every integrator the package dispatches to
        monkeypatch.setitem(METHODS, name, forbidden)
    monkeypatch.setattr(PiecewiseAffineStepper, "run", forbidden)
    monkeypatch.setattr(PiecewiseAffineStepper, "advance", forbidden)
    monkeypatch.setattr(scipy.integrate, "solve_ivp", forbidden)
    assert dispatch.stability_report("seed", gains=PAPER).verdict == "diverges"
    # The guard is live: a simulation trips it.
    with pytest.raises(AssertionError, match="must not integrate"):
        dispatch.simulate("seed", horizon_s=1.0, samples=2)


# --------------------------------------------------------------------------- #
# The frozen-limit test and the automatic gains
# --------------------------------------------------------------------------- #


def _all_clipped_abscissa(loop) -> float:
    M, _ = loop.affine_system(np.ones(loop.layout.n_channels, dtype=np.int8))
    ev = scipy.linalg.eigvals(M.toarray())
    ev = ev[np.abs(ev) > 1e-6]  # Σz, Σw conserved; Σμ drifts (a Jordan block at 0)
    return float(np.max(ev.real))


@pytest.mark.parametrize(("n", "alpha"), [(30, 1.0), (30, 10.0), (12, 3.0), (6, 1.0)])
def test_frozen_limit_abscissa_is_the_clipped_spectrum(n, alpha, random_table):
    table = random_table(n, 0)
    scenario = dispatch.load_scenario(table, graph={"builder": "directed-ring"})
    gains = Gains(3, (3.0, 3.0), alpha, 0.1)
    loop = build_closed_loop(scenario, gains, plant="chain")
    lam = np.linalg.eigvals(directed_ring(n).laplacian.toarray())
    closed = frozen_limit_abscissa(lam, gains)
    brute = _all_clipped_abscissa(loop)
    # The estimator's modes (stable, in t/ε) may be the rightmost when the consensus is fast.
    bl = boundary_layer_spectrum(directed_ring(n)).max_real_part / 0.1
    assert brute == pytest.approx(max(closed, bl), abs=1e-7)


def test_frozen_limit_abscissa_on_directed_rings():
    for n in (6, 20, 30, 40):
        lam = np.linalg.eigvals(directed_ring(n).laplacian.toarray())
        assert frozen_limit_abscissa(lam, Gains(consensus_gain=1.0)) > 0  # unstable when clipped
        assert frozen_limit_abscissa(lam, Gains(consensus_gain=3000.0)) < -0.9  # → −1 as α grows
    # The seed's digraph (ring plus skip, six nodes) is fine with α = 1.
    lam = dispatch.load_scenario("seed").digraph().laplacian.toarray()
    assert frozen_limit_abscissa(np.linalg.eigvals(lam), Gains()) < -0.4


def test_automatic_gains_for_the_seed_are_the_first_design():
    scenario = dispatch.load_scenario("seed", controller=None)
    choice = choose_gains(scenario)
    # The first design (γ = 2, k = 3, mean multiplier rate 0.25/s) passes at once.
    # ρ by hand: 0.25·(S_all/S_int)·(1 + a·S_int), S = Σ 1/c_i, c_i = 2ξ_i + a, over
    # all units and over those interior at the equilibrium.
    table, a = scenario.generators, scenario.price.a
    c = 2 * table["xi"].to_numpy() + a
    interior = (dispatch.equilibrium(scenario).at_limit == "").to_numpy()
    s_all, s_int = np.sum(1 / c), np.sum(1 / c[interior])
    rho = 0.25 * s_all / s_int * (1 + a * s_int)
    assert choice.gains.multiplier_step == pytest.approx(rho, rel=1e-12)
    assert choice.gains == Gains(3, (3.0, 3.0), 1.0, 0.1, "transpose", "in-box", 2.0,
                                 choice.gains.multiplier_step, "curvature")  # fmt: skip
    assert choice.report.converges
    assert choice.report.slowest_decay_rate >= TARGET_RATE
    assert len(choice.tried) == 1


@pytest.mark.parametrize(
    ("n", "builder"), [(20, "directed-ring"), (20, "ring-plus-skip"), (30, "directed-ring")]
)
def test_automatic_gains_on_a_weakly_connected_graph(n, builder, random_table):
    # Many units on limits and a long ring (λ2 ≈ 0.05 for 20 directed nodes, 0.02
    # for 30): the gentle gains diverge here, and the automatic choice must not.
    scenario = dispatch.load_scenario(random_table(n, 0), graph={"builder": builder})
    assert scenario.controller is None
    ref = dispatch.equilibrium(scenario)
    assert (ref.at_limit != "").sum() >= n / 3
    gentle = dispatch.stability_report(scenario, gains=SEED_GAINS)
    assert gentle.verdict == "diverges"
    choice = choose_gains(scenario)
    assert choice.report.verdict == "converges"
    assert choice.report.slowest_decay_rate >= TARGET_RATE
    lam = np.linalg.eigvals(scenario.digraph().laplacian.toarray())
    assert frozen_limit_abscissa(lam, choice.gains) <= -TARGET_RATE
    # Every candidate the choice passed over either failed a test or was slower.
    for tried in choice.tried[:-1]:
        assert tried["rate_per_s"] is None or tried["rate_per_s"] < TARGET_RATE
    r = dispatch.simulate(scenario, samples=201, stop_early=True)
    assert r.gains == choice.gains and r.gains_source == "automatic"
    assert r.converged, r.criterion


def test_report_with_automatic_gains_is_the_choice(random_table):
    scenario = dispatch.load_scenario(random_table(8, 0))
    rep = dispatch.stability_report(scenario)
    assert rep.gains == choose_gains(scenario).gains
    # The horizon it suggests is long enough for its slowest mode to decay by 1e-8.
    assert rep.suggested_horizon_s() >= 8 * np.log(10) / rep.slowest_decay_rate - 1e-9


def test_automatic_gains_for_a_game_that_is_not_affine():
    # A quadratic cost plus a small quartic term: convex and C², not affine. The
    # search linearizes it by differences (the report's linearization); its local
    # rate is the rightmost mode of the Jacobian at the equilibrium.
    s = dispatch.load_scenario("seed")
    t = s.generators
    beta, xi = t["beta"].to_numpy(), t["xi"].to_numpy()
    cost = ConvexCost(lambda y: beta * y + xi * y**2 + 1e-4 * y**4,
                      lambda y: beta + 2 * xi * y + 4e-4 * y**3,
                      lambda y: 2 * xi + 12e-4 * y**2)  # fmt: skip
    market = Market(tuple(t.index), cost, CournotPrice(80.0, 0.1))
    game = dispatch_game(market, t["p_min"].to_numpy(), t["p_max"].to_numpy(), t["d"].to_numpy())
    assert not game.affine
    laplacian = s.digraph().laplacian
    choice = search_gains(game, s.channels(3), laplacian)
    scored = [e for e in choice.tried if e["rate_per_s"] is not None]
    first = scored[0]
    loop = closed_loop(game, s.channels(3), laplacian, Gains.from_dict(first["gains"]))
    ref = equilibrium_of_game(game)
    x_star = loop.equilibrium_state(ref.y, np.atleast_1d(ref.multiplier))
    jac = central_difference_jacobian(loop, x_star, 1e-5)
    ev = scipy.linalg.eigvals(jac)
    ev = ev[np.argsort(np.abs(ev))][2:]  # the two conserved modes
    assert first["rate_per_s"] == pytest.approx(-np.max(ev.real), rel=1e-5)
    assert choice.gains.output == "in-box"
