"""A new loop for a new price: what it shares with earlier loops, and that sharing changes nothing.

A scenario that differs from an earlier one only in its price intercept gets a new
closed loop on the earlier one's channels, Laplacian and network
(:mod:`dispatch.loops`), and the exact stepper builds its regimes from each active
set's linear part and its stacks from the ``[x; b]`` propagator
(:mod:`dispatch.integrate.exact`). Runs on those shared parts must be the runs of a
process that never saw the earlier scenario, and both must match scipy's DOP853.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
from scipy import integrate

import dispatch
from dispatch import loops
from dispatch.control import loop as network_loop
from dispatch.control import rule
from dispatch.control.rule import Gains
from dispatch.errors import GainError
from dispatch.estimate import given_gains
from dispatch.integrate import exact
from dispatch.market.cournot import CournotPrice
from dispatch.market.equilibrium import equilibrium_of_game

T = np.linspace(0.0, 40.0, 401)


def _with_p0(s: dispatch.Scenario, dp0: float) -> dispatch.Scenario:
    return s.replace(price=CournotPrice(s.price.p0 + dp0, s.price.a))


def _gains(s: dispatch.Scenario) -> Gains:
    gains = given_gains(s, None)
    return Gains() if gains is None else gains


@pytest.mark.parametrize("name", ["seed", "case14"])
def test_a_new_price_shares_the_parts_and_gets_its_own_loop(name):
    # Both loops are built here: a loop cached by an earlier test may hold matrices
    # that the bounded caches have since let go, which would be shared by content only.
    for cache in (loops._BUILT, loops._PARTS, rule._SPLIT_MATRICES, network_loop._NETWORK_A0):
        cache.clear()
    s = dispatch.load_scenario(name)
    gains = _gains(s)
    loop, reference, _ = loops.shared_loop(s, gains)
    other, other_reference, _ = loops.shared_loop(_with_p0(s, 3.0), gains)
    assert other is not loop
    assert other.channels is loop.channels
    assert getattr(other, "network", None) is getattr(loop, "network", None)
    np.testing.assert_array_equal(other.L.toarray(), loop.L.toarray())
    # the linear part is shared, the affine term is the new price's
    a, b = loop.affine_split, other.affine_split
    assert b.A0 is a.A0
    assert not np.array_equal(a.c0, b.c0) or not np.array_equal(a.c1, b.c1)
    # each loop's reference is its own game's equilibrium, and it is the game's
    np.testing.assert_allclose(other_reference.y, equilibrium_of_game(other.game).y)
    # (the balance Σy = Σd holds the dispatch: a new intercept moves the multiplier)
    assert not np.allclose(other_reference.multiplier, reference.multiplier)
    # a unit changed: new channels
    table = s.generators.copy()
    table.loc[table.index[0], "H"] *= 1.01
    changed = loops.shared_loop(s.replace(generators=table), gains)[0]
    assert changed.channels is not loop.channels


def _fresh_run(loop):
    """The run of a process whose stepper caches hold nothing."""
    exact._PROPAGATORS.clear()
    return exact.integrate_exact(loop, loop.initial_state(), T).states


@pytest.mark.parametrize("name", ["seed", "case14"])
def test_a_run_on_shared_regimes_is_the_run_from_nothing(name):
    s = dispatch.load_scenario(name)
    gains = _gains(s)
    first, _, _ = loops.shared_loop(_with_p0(s, 1.0), gains)
    exact._PROPAGATORS.clear()
    exact.integrate_exact(first, first.initial_state(), T)  # regimes and stacks for one term
    loop, _, _ = loops.shared_loop(_with_p0(s, 2.5), gains)
    stepper = exact.PiecewiseAffineStepper(loop)
    done, shared, diverged = stepper.run(loop.initial_state(), T, 1e12)
    assert done == T.size and diverged is None
    assert stepper.n_reused_terms > 0  # stacks derived from [x; b], not exponentiated
    alone = _fresh_run(loop)
    scale = np.maximum(1.0, np.abs(alone).max(axis=0))
    # The same flow by two exponentials (of [[M, I], [0, 0]] times b, and of
    # [[M, b], [0, 0]]): they agree to rounding, carried over 400 samples and their
    # substeps (measured: 0 on the seed, 5e-12 of a state's size on case14).
    assert np.max(np.abs(shared - alone) / scale) < 1e-10


def test_a_new_term_on_shared_regimes_matches_dop853():
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    for dp0 in (0.5, 1.5):  # the second term meets the first one's active sets
        loop, _, _ = loops.shared_loop(_with_p0(s, dp0), gains)
        states = exact.integrate_exact(loop, loop.initial_state(), T).states
    ref = integrate.solve_ivp(
        loop.rhs, (T[0], T[-1]), loop.initial_state(), method="DOP853", t_eval=T,
        rtol=1e-10, atol=1e-10,
    )  # fmt: skip
    y, y_ref = loop.output(states.T), loop.output(ref.y)
    assert np.max(np.abs(y - y_ref)) < 1e-6 * np.max(np.abs(y_ref))


def test_a_regime_from_the_set_part_is_the_augmented_system():
    """Rows, balancing and the propagator of a regime against the matrices assembled
    directly: ``aug = [[M_S, b_S], [0, 0]]`` from ``affine_system`` and scipy's expm."""
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    loop, _, _ = loops.shared_loop(_with_p0(s, 0.25), gains)
    stepper = exact.PiecewiseAffineStepper(loop)
    x0 = loop.initial_state()
    for x in (x0, stepper.advance(x0, 20.0)):
        act = stepper.active(x)
        reg = stepper._regime(act)
        n = x0.size
        split = loop.affine_split
        linear = split.A0.toarray()
        if split.U is not None:
            linear += split.U.toarray() @ split.V.toarray()
        C1, G = split.C1.toarray(), split.G.toarray()
        free = act == 0
        bound = np.where(act < 0, split.lo, np.where(act > 0, split.hi, 0.0))
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n] = linear + (G * free) @ C1
        aug[:n, n] = split.c0 + G @ bound + G @ (free * split.c1)
        np.testing.assert_allclose(reg.aug, aug, rtol=1e-13, atol=1e-12)
        r0 = np.hstack([C1, split.c1[:, None]])
        r1 = r0 @ aug
        rows = np.vstack([r0, r1, r1 @ aug @ aug @ aug])
        np.testing.assert_allclose(reg.rows, rows, rtol=1e-12, atol=1e-9)
        # the balanced matrix is D⁻¹·aug·D, and its exponential gives aug's
        D = reg.scale
        np.testing.assert_allclose(reg.balanced, aug / D[:, None] * D[None, :], rtol=1e-14)
        h = 0.05
        np.testing.assert_allclose(
            exact._expm(reg.balanced * h, reg.scale), scipy.linalg.expm(aug * h),
            rtol=1e-11, atol=1e-11,
        )  # fmt: skip


def test_equal_controller_sections_share_their_gains_and_bad_ones_still_fail():
    s = dispatch.load_scenario("seed")
    body = {"order": 3, "k": [3, 3], "consensus_gain": 1.0, "epsilon": 0.1}
    assert given_gains(s, dict(body)) is given_gains(s, dict(body))
    assert given_gains(s, dict(body)) == Gains.from_dict(body)
    for _ in range(2):
        with pytest.raises(GainError, match="k"):
            given_gains(s, {**body, "k": [3, 0]})


def _built_anew(s: dispatch.Scenario, gains: Gains):
    """The scenario's loop assembled from nothing but the shared parts (no earlier loop)."""
    channels, laplacian, network = loops.loop_parts(s, gains)
    return network_loop.closed_loop(s.rule_game(), channels, laplacian, gains, network)


@pytest.mark.parametrize(
    ("name", "output"), [("seed", "in-box"), ("case14", "in-box"), ("seed", "paper")]
)
def test_a_loop_for_a_new_price_is_the_loop_built_anew(name, output):
    s = dispatch.load_scenario(name)
    gains = _gains(s).with_changes(output=output)
    loop = _built_anew(s, gains)
    other_s = _with_p0(s, 4.0)
    other = loop.with_game(other_s.rule_game())
    assert other is not None and type(other) is type(loop)
    anew = _built_anew(other_s, gains)
    a, b = other.affine_split, anew.affine_split
    # the linear part is the earlier loop's own, not a copy
    for f in ("A0", "G", "C1", "U", "V", "H"):
        assert getattr(a, f) is getattr(loop.affine_split, f)
        if getattr(a, f) is not None:
            assert (getattr(a, f) != getattr(b, f)).nnz == 0
    # the affine terms are the new price's, to the last bit, and they moved
    for f in ("c0", "c1", "lo", "hi"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    moved = "c1" if output == "in-box" else "c0"
    assert not np.array_equal(getattr(a, moved), getattr(loop.affine_split, moved))
    # the right-hand side (which reads the game, not the split) agrees with the split
    x = anew.equilibrium_state(equilibrium_of_game(anew.game).y, [0.0]) + 0.3
    np.testing.assert_array_equal(other.rhs(0.0, x), anew.rhs(0.0, x))
    np.testing.assert_allclose(a.rhs(x), other.rhs(0.0, x), rtol=1e-12, atol=1e-9)
    exact._PROPAGATORS.clear()
    ours = exact.integrate_exact(other, other.initial_state(), T).states
    np.testing.assert_array_equal(ours, _fresh_run(anew))


def test_a_loop_is_not_made_for_a_game_that_differs_in_more_than_its_price():
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    loop = _built_anew(s, gains)
    table = s.generators.copy()
    table.loc[table.index[0], "p_max"] *= 0.9
    demand = s.generators.copy()
    demand.loc[demand.index[1], "d"] += 5.0
    for other in (
        s.replace(price=CournotPrice(s.price.p0, 1.5 * s.price.a)),  # the slope: curvatures
        s.replace(generators=table),  # a limit: the boxes
        s.replace(generators=demand),  # a demand: the coupled row
    ):
        assert loop.with_game(other.rule_game()) is None
    # units without curvature have proximal anchors, whose rate reads the equilibrium
    flat = dispatch.load_scenario(s.generators.assign(xi=0.0), a=0.0)
    anchored = _built_anew(flat, _gains(flat))
    assert anchored.layout.n_anchor
    assert anchored.with_game(_with_p0(flat, 1.0).rule_game()) is None


def test_shared_loop_makes_new_price_loops_from_the_earlier_one_and_runs_them_as_from_nothing():
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    first, _, _ = loops.shared_loop(_with_p0(s, 0.125), gains)
    others = [_with_p0(s, 0.125 + 0.5 * k) for k in range(1, 4)]
    runs = {}
    for sc in others:
        loop, reference, _ = loops.shared_loop(sc, gains)
        assert loop.affine_split.A0 is first.affine_split.A0  # made from the family's loop
        # its reference is its own game's equilibrium, computed for it
        assert reference.multiplier == equilibrium_of_game(sc.rule_game()).multiplier
        runs[sc.price.p0] = dispatch.simulate(sc, horizon_s=40.0).states
    # a process that saw none of them: every cache empty
    for cache in (loops._BUILT, loops._PARTS, loops._FAMILIES, rule._SPLIT_MATRICES,
                  network_loop._NETWORK_A0, network_loop._ZERO_DYNAMICS, exact._PROPAGATORS):  # fmt: skip
        cache.clear()
    for sc in others[::-1]:
        alone = dispatch.simulate(sc, horizon_s=40.0).states
        ours = runs[sc.price.p0]
        assert alone.shape == ours.shape
        # the earlier runs' stacks came from the [x; b] propagators (rounding apart, as in
        # test_a_run_on_shared_regimes_is_the_run_from_nothing)
        scale = np.maximum(1.0, np.abs(alone).max(axis=0))
        assert np.max(np.abs(ours - alone) / scale) < 1e-10
        for cache in (loops._BUILT, loops._FAMILIES, exact._PROPAGATORS):
            cache.clear()


def test_new_price_loops_built_in_threads_at_once_run_as_alone():
    s = dispatch.load_scenario("seed")
    scenarios = [_with_p0(s, 0.03 * k) for k in range(1, 9)]
    alone = [dispatch.simulate(sc, horizon_s=30.0).states for sc in scenarios]
    for cache in (loops._BUILT, exact._PROPAGATORS):
        cache.clear()  # the family's loop stays: every thread derives from it
    with ThreadPoolExecutor(4) as pool:
        together = list(
            pool.map(lambda sc: dispatch.simulate(sc, horizon_s=30.0).states, scenarios)
        )
    for a, b in zip(alone, together, strict=True):
        # which term's stacks are exponentiated and which derived from [x; b] depends on
        # which thread comes first: the same flows, to rounding
        assert a.shape == b.shape
        assert np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a).max(axis=0))) < 1e-10


def test_the_dense_blocks_are_shared_by_the_splits_of_one_linear_part_only():
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    loop = _built_anew(s, gains)
    other = loop.with_game(_with_p0(s, 2.0).rule_game())
    assert exact._dense(other.affine_split) is exact._dense(loop.affine_split)
    split = loop.affine_split
    changed = dataclasses.replace(split, G=sp.csr_array(split.G * 2.0))
    blocks = exact._dense(changed)
    assert blocks is not exact._dense(split)
    np.testing.assert_array_equal(blocks[1], 2.0 * exact._dense(split)[1])
    assert blocks[3] != exact._dense(split)[3]  # another digest: other propagators


def test_derived_stacks_step_the_same_without_the_compiled_kernels():
    """A stack derived for a new term keeps its own last column (the x columns shared):
    the numpy steps read it as the compiled block does."""
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    first, _, _ = loops.shared_loop(_with_p0(s, 0.75), gains)
    exact._PROPAGATORS.clear()
    exact.integrate_exact(first, first.initial_state(), T)  # the exponentiated stacks
    loop, _, _ = loops.shared_loop(_with_p0(s, 1.75), gains)
    compiled = exact.PiecewiseAffineStepper(loop)
    states = compiled.run(loop.initial_state(), T, 1e12)[1]
    assert compiled.n_reused_terms > 0
    with dispatch.options.set(compiled_kernels=False):
        stepper = exact.PiecewiseAffineStepper(loop)
        assert stepper._kernels is None
        plain = stepper.run(loop.initial_state(), T, 1e12)[1]
    scale = np.maximum(1.0, np.abs(states).max(axis=0))
    assert np.max(np.abs(plain - states) / scale) < 1e-10


def test_a_new_intercept_builds_no_loop_whatever_the_slope(monkeypatch):
    s = dispatch.load_scenario("seed")
    gains = _gains(s)
    built = []
    assemble = loops.closed_loop
    monkeypatch.setattr(loops, "closed_loop", lambda *a, **k: built.append(1) or assemble(*a, **k))
    for a in (s.price.a, 1.5 * s.price.a):  # each slope is a family of its own
        steep = s.replace(price=CournotPrice(s.price.p0 + 0.01, a))
        loops.shared_loop(steep, gains)
        built.clear()
        for dp0 in (0.5, 1.0):
            loop, reference, _ = loops.shared_loop(_with_p0(steep, dp0), gains)
            assert loop.game.market.price.a == a
            assert reference.multiplier == equilibrium_of_game(loop.game).multiplier
        assert not built  # both made from the family's loop by with_game
