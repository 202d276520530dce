"""Tests of dispatch.control.rule: the gains, the closed loop's right-hand side and its
affine pieces (paper eqs. 8–10 and 17)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import dispatch
from dispatch.control.rule import ESTIMATORS, Channels, ClosedLoop, Gains
from dispatch.errors import GainError
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.simulate import build_closed_loop


@pytest.fixture(scope="module")
def seed_loop() -> ClosedLoop:
    # The printed rule (eqs. 8-10, 17) on the paper's swing equations (each unit rests
    # where its own local imbalance puts it): tests/test_units.py covers the in-box form.
    return build_closed_loop(dispatch.load_scenario("seed", network="paper"), Gains.paper())


@pytest.fixture(scope="module")
def seed_star(seed_loop):
    ref = equilibrium_of_game(seed_loop.game)
    return ref, seed_loop.equilibrium_state(ref.y, np.atleast_1d(ref.multiplier))


# --------------------------------------------------------------------------- #
# Gains
# --------------------------------------------------------------------------- #


def test_default_gains_are_the_documented_defaults():
    # data/README.md, "Gaps in the source": r = 3, k = 3, α = 1, ε = 0.1, transposed estimator;
    # the in-box output with gains normalised by the units' curvatures (DESIGN.md 7.2, 8.3).
    g = Gains()
    assert (g.order, g.k, g.consensus_gain, g.epsilon, g.estimator) == (3, (3.0, 3.0), 1.0, 0.1, "transpose")
    assert (g.output, g.normalization) == ("in-box", "curvature")
    np.testing.assert_array_equal(g.K, [1.0, 3.0, 3.0])
    assert ESTIMATORS == ("transpose", "paper")


def test_gains_from_dict_fill_defaults_for_the_order():
    assert Gains.from_dict({}) == Gains()
    g2 = Gains.from_dict({"order": 2})
    assert g2.k == (3.0,) and g2.K.tolist() == [1.0, 3.0]
    assert Gains.from_dict({"order": 4, "k": 5}).k == (5.0, 5.0, 5.0)
    g = Gains.from_dict(
        {"order": 3, "k": [2, 4], "alpha": 3, "epsilon": 0.01, "estimator": "paper"}
    )
    assert Gains.from_dict(g.to_dict()) == g
    assert isinstance(g.consensus_gain, float) and isinstance(g.k[0], float)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"order": 1, "k": ()}, "controller.order"),
        ({"order": True, "k": ()}, "controller.order"),
        ({"order": 3.0, "k": (3, 3)}, "controller.order"),
        ({"k": (3.0,)}, "controller.k"),
        ({"k": (3.0, 0.0)}, "controller.k[1]"),
        ({"k": (-1.0, 3.0)}, "controller.k[0]"),
        ({"k": (math.inf, 3.0)}, "controller.k[0]"),
        ({"consensus_gain": 0.0}, "controller.consensus_gain"),
        ({"consensus_gain": math.nan}, "controller.consensus_gain"),
        ({"consensus_gain": "1"}, "controller.consensus_gain"),
        ({"epsilon": -1e-3}, "controller.epsilon"),
        ({"epsilon": True}, "controller.epsilon"),
        ({"estimator": "Lt"}, "controller.estimator"),
    ],
)
def test_invalid_gains_name_their_field(kwargs, field):
    with pytest.raises(GainError) as info:
        Gains(**kwargs)
    assert info.value.field == field
    assert field in str(info.value)


def test_gain_bodies_are_checked():
    with pytest.raises(GainError, match="must be an object"):
        Gains.from_dict([1, 2])  # type: ignore[arg-type]
    with pytest.raises(GainError, match="unknown key 'kp'"):
        Gains.from_dict({"kp": 1})
    with pytest.raises(GainError, match="list of numbers"):
        Gains.from_dict({"k": "3,3"})


# --------------------------------------------------------------------------- #
# The closed loop
# --------------------------------------------------------------------------- #


def test_layout_and_initial_state(seed_loop):
    lay = seed_loop.layout
    assert (lay.n_channels, lay.n_states, lay.n_players, lay.n_rows, lay.n_aggregate) == (
        6, 4, 6, 1, 1,
    )  # fmt: skip
    assert lay.size == 6 * 4 + 4 * 6
    x0 = seed_loop.initial_state()
    parts = seed_loop.split(x0)
    table = dispatch.load_scenario("seed").generators
    np.testing.assert_allclose(parts["plant"][:, 0], table["P0"])  # P(0)
    np.testing.assert_allclose(parts["plant"][:, 1], table["P0"] / table["K_m"])  # X_e(0)
    np.testing.assert_array_equal(parts["plant"][:, 2], 0.0)  # ω(0)
    np.testing.assert_allclose(parts["plant"][:, 3], parts["plant"][:, 1])  # u(0) = X_e(0)
    for block in ("mu", "z", "eta", "w"):
        np.testing.assert_array_equal(parts[block], 0.0)
    # The plants start at rest: only the rule's terms move them.
    assert seed_loop.channels.state_names == ("P", "X_e", "omega", "u")


def test_output_is_the_projection_of_the_electrical_power(seed_loop):
    x = seed_loop.initial_state()
    y = seed_loop.output(x)[:, 0]
    table = dispatch.load_scenario("seed").generators
    np.testing.assert_allclose(y, np.clip(table["P0"], table["p_min"], table["p_max"]))
    # G2 starts below p_min = 45 and G3 below p_min = 25: clipped low.
    np.testing.assert_array_equal(seed_loop.active_set(x), [0, -1, -1, 0, 0, 0])


def test_equilibrium_state_is_a_rest_point(seed_loop, seed_star):
    ref, x_star = seed_star
    dx = seed_loop.rhs(0.0, x_star)
    assert np.max(np.abs(dx)) <= 1e-9 * max(1.0, np.max(np.abs(x_star)))
    parts = seed_loop.split(x_star)
    np.testing.assert_allclose(seed_loop.output(x_star), ref.y, atol=1e-12)
    np.testing.assert_allclose(parts["mu"][:, 0], ref.multiplier)
    np.testing.assert_allclose(parts["eta"][:, 0], ref.y.sum())  # η_i = σ(y*)
    assert abs(parts["z"].sum()) < 1e-9 and abs(parts["w"].sum()) < 1e-9
    # G6 rests beyond its upper limit.
    assert seed_loop.active_set(x_star).tolist() == [0, 0, 0, 0, 0, 1]
    # Each swing equation rests where D·ω = w0·(P − d)/S_base (its own local demand).
    scenario = dispatch.load_scenario("seed", network="paper")
    t, opts = scenario.generators, scenario.plant
    P = parts["plant"][:, 0]
    omega = opts.w0_rad_s * (P - t["d"].to_numpy()) / (t["D"].to_numpy() * opts.s_base_mva)
    np.testing.assert_allclose(parts["plant"][:, 2], omega, rtol=1e-9)


@pytest.mark.parametrize("output", ["in-box", "paper"])
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_affine_pieces_reproduce_the_right_hand_side(seed_star, estimator, output):
    loop = build_closed_loop(
        dispatch.load_scenario("seed"), Gains(estimator=estimator, output=output)
    )
    rng = np.random.default_rng(7)
    _, x_star = seed_star
    for _ in range(8):
        x = x_star + rng.normal(scale=5.0, size=x_star.size)
        act = loop.active_set(x)
        M, b = loop.affine_system(act)
        np.testing.assert_allclose(M @ x + b, loop.rhs(0.0, x), rtol=1e-12, atol=1e-9)


def test_conserved_sums(seed_loop):
    # Σz' = α·1ᵀLμ = 0 and Σw' = 1ᵀLᵀη/ε = 0 on a balanced digraph, at any state.
    rng = np.random.default_rng(3)
    lay = seed_loop.layout
    for _ in range(5):
        x = rng.normal(scale=10.0, size=lay.size)
        dx = seed_loop.rhs(0.0, x)
        assert abs(dx[lay.z].sum()) < 1e-10
        assert abs(dx[lay.w].sum()) < 1e-9


def test_paper_and_transpose_estimators_differ_only_in_w(seed_loop):
    paper = build_closed_loop(
        dispatch.load_scenario("seed", network="paper"), Gains.paper(estimator="paper")
    )
    act = np.zeros(6, dtype=np.int8)
    Mt, bt = seed_loop.affine_system(act)
    Mp, bp = paper.affine_system(act)
    diff = (Mt - Mp).toarray()
    lay = seed_loop.layout
    rows = np.flatnonzero(np.any(diff != 0, axis=1))
    assert rows.size and np.all((rows >= lay.w.start) & (rows < lay.w.stop))
    L = seed_loop.L.toarray()
    np.testing.assert_allclose(diff[lay.w, lay.eta], (L.T - L) / 0.1)
    np.testing.assert_array_equal(bt, bp)


def test_chain_channels_start_from_the_physical_coordinates():
    scenario = dispatch.load_scenario("seed")
    phys = scenario.channels()
    chain = scenario.channels(plant="chain")
    assert chain.order == phys.order == 3
    assert chain.n_states == 3 and phys.n_states == 4
    # ξ(0) of the chain is T·x(0) (+ t_d·d) of the physical plant: ξ_1 = P, at rest.
    xi0 = np.einsum("crk,ck->cr", phys.T, phys.x0) + phys.t_d * phys.dist[:, None]
    np.testing.assert_allclose(chain.x0, xi0, atol=1e-12)
    np.testing.assert_allclose(xi0[:, 0], scenario.generators["P0"])
    np.testing.assert_allclose(xi0[:, 1:], 0.0, atol=1e-9)
    pure = Channels.integrator_chains(2, np.array([[1.0, 0.0]]))
    np.testing.assert_array_equal(pure.A[0], [[0, 1], [0, 0]])
    np.testing.assert_array_equal(pure.B[0], [0, 1])


def test_closed_loop_refuses_mismatched_parts(seed_loop):
    with pytest.raises(GainError, match="order"):
        ClosedLoop(seed_loop.game, seed_loop.channels, seed_loop.L, Gains(order=2, k=(3.0,)))
    few = Channels.integrator_chains(3, np.zeros((5, 3)))
    with pytest.raises(GainError, match="5 plant channels for 6 players"):
        ClosedLoop(seed_loop.game, few, seed_loop.L, seed_loop.gains)
    with pytest.raises(dispatch.GraphError, match="graph"):
        ClosedLoop(seed_loop.game, seed_loop.channels, np.eye(4), seed_loop.gains)
