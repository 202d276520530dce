"""The benchmark's lean baselines solve the same problems as dispatch (benchmarks/baselines.py).

A baseline that integrated another closed loop, or stopped short of the
equilibrium, would make the benchmark's ratios meaningless. The lean closed
loop is written from the equations alone (no ``dispatch`` code); these tests
check that its right-hand side is the project's closed loop in chain
coordinates, that python-control and ``solve_ivp`` on it end at the final
dispatch of ``dispatch.simulate`` and at the exact equilibrium (to 1e-6 MW),
and that the dual bisection finds the exact equilibrium.
"""

from __future__ import annotations

import numpy as np
import pytest

import dispatch
from benchmarks import baselines
from dispatch.batch import random_scenario
from dispatch.simulate import build_closed_loop

TIME_S = np.linspace(0.0, 100.0, 1001)


@pytest.fixture(scope="module")
def seed_runs() -> dict[str, np.ndarray]:
    scenario = dispatch.load_scenario("seed")
    loop = baselines.seed_closed_loop()
    return {
        "simulate": dispatch.simulate(scenario).final_dispatch.to_numpy(),
        "equilibrium": dispatch.equilibrium(scenario).dispatch.to_numpy(),
        "python-control": loop.dispatch(baselines.python_control_run(loop, TIME_S)[-1]),
        "solve_ivp": loop.dispatch(baselines.solve_ivp_run(loop, TIME_S)[-1]),
    }


def test_lean_right_hand_side_is_the_closed_loop_in_chain_coordinates() -> None:
    # At random states of the project's closed loop, the lean right-hand side of the
    # chain coordinates ξ = T·x + t_d·d (and of μ, z, η, w) equals the loop's own.
    loop = build_closed_loop(dispatch.load_scenario("seed"))
    lean = baselines.seed_closed_loop()
    rng = np.random.default_rng(3)
    N, lay = lean.n_units, loop.layout
    for _ in range(20):
        x = loop.initial_state() + rng.normal(0.0, 5.0, lay.size)
        parts = loop.split(x)
        xi = loop.chain_coordinates(parts["plant"])  # (N, 3)
        dx = loop.rhs(0.0, x)
        dxi = np.einsum("crk,ck->cr", loop.channels.T, loop.split(dx)["plant"])
        state = np.concatenate(
            [xi[:, 0], xi[:, 1], xi[:, 2], *(parts[k].ravel() for k in ("mu", "z", "eta", "w"))]
        )
        expected = np.concatenate(
            [dxi[:, 0], dxi[:, 1], dxi[:, 2], *(loop.split(dx)[k].ravel() for k in ("mu", "z", "eta", "w"))]
        )  # fmt: skip
        np.testing.assert_allclose(lean.rhs(0.0, state), expected, rtol=1e-9, atol=1e-9)
    # and it starts where the loop starts
    x0 = loop.initial_state()
    np.testing.assert_allclose(lean.x0[:N], loop.chain_coordinates(loop.split(x0)["plant"])[:, 0], atol=1e-12)
    np.testing.assert_allclose(lean.x0[N:3 * N], 0.0, atol=1e-9)


@pytest.mark.parametrize("baseline", ["python-control", "solve_ivp"])
def test_lean_runs_end_at_the_simulated_dispatch_and_the_equilibrium(
    seed_runs: dict[str, np.ndarray], baseline: str
) -> None:
    final = seed_runs[baseline]
    assert np.max(np.abs(final - seed_runs["simulate"])) <= 1e-6
    assert np.max(np.abs(final - seed_runs["equilibrium"])) <= 1e-6


def test_dual_bisection_finds_the_exact_equilibrium() -> None:
    for scenario in (dispatch.load_scenario("seed"), random_scenario(10_000, seed=5)):
        t = scenario.generators
        y, mu = baselines.dual_bisection(
            *(t[c].to_numpy(float) for c in ("beta", "xi", "p_min", "p_max", "d")),
            scenario.price.p0,
            scenario.price.a,
        )
        exact = dispatch.equilibrium(scenario)
        assert np.max(np.abs(y - exact.dispatch.to_numpy())) <= 1e-9
        assert mu == pytest.approx(exact.multiplier, abs=1e-9)
