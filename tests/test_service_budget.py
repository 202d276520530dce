"""The cost estimate (``dispatch.budget``) against what the solvers actually do.

A Hypothesis search for requests whose estimate passes the service's guard
but whose run exceeds it:

* the rate bound ``ρ̂`` is above the spectral radius of the closed loop
  (numpy's eigenvalues of the assembled matrix) under every active set tried:
  all free, all at their lower or upper limits, a random mixture;
* for runs the guard lets through, the explicit integrator takes no more
  steps than estimated and no run allocates more memory than estimated
  (tracemalloc's peak, which sees numpy's buffers).

No timing is asserted: steps and bytes are counted, not timed. The estimate
itself never allocates what it estimates (a formation of dimension 10⁴ is
costed in microseconds and kilobytes).
"""

from __future__ import annotations

import importlib
import math
import tracemalloc
from typing import Any

import numpy as np
import pytest
from conftest import make_random_table as random_table
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dispatch
from dispatch import budget, options
from dispatch.simulate import build_closed_loop

SEARCH = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
log_uniform = st.floats(-2.0, 3.0).map(lambda e: float(10.0**e))
graphs = st.sampled_from([None, {"builder": "complete"}, {"builder": "directed-ring"},
                          {"builder": "path"}, {"builder": "ring-plus-skip"}])  # fmt: skip


@st.composite
def dispatch_scenarios(draw: Any, units: tuple[int, int] = (2, 12)) -> dispatch.Scenario:
    n = draw(st.integers(*units))
    table = random_table(n, draw(st.integers(0, 10_000)))
    for column, low, high in (("xi", -2, 3), ("H", -2, 1), ("D", -1, 2), ("R", -1, 1),
                              ("T_m", -2, 1), ("T_e", -1, 1)):  # fmt: skip
        if draw(st.booleans()):
            table[column] = table[column] * 10.0 ** draw(st.floats(low, high))
    controller = {
        "order": 3,
        "k": [draw(log_uniform), draw(log_uniform)],
        "alpha": draw(log_uniform),
        "epsilon": draw(st.floats(-3.0, 0.5).map(lambda e: float(10.0**e))),
    }
    graph = draw(graphs)
    if n < 3 and graph == {"builder": "ring-plus-skip"}:
        graph = None  # the ring with a skip ring needs three nodes; two get the default edge
    return dispatch.load_scenario(
        table, a=draw(st.sampled_from([0.0, 0.01, 0.1, 1.0, 10.0])), graph=graph,
        controller=controller,
    )  # fmt: skip


@st.composite
def formations(draw: Any) -> dispatch.Scenario:
    body = dispatch.load_scenario("formation").to_dict()
    n = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    f = body["formation"]
    for key in ("landmarks", "offsets", "y0"):
        f[key] = rng.uniform(-3, 3, (len(f["agents"]), n)).tolist()
    f["beta"] = draw(st.sampled_from([0.1, 1.0, 5.0, 50.0]))
    body["controller"] = {"order": 2, "k": [draw(log_uniform)], "alpha": draw(log_uniform),
                          "epsilon": draw(st.floats(-3.0, 0.5).map(lambda e: float(10.0**e)))}  # fmt: skip
    return dispatch.load_scenario(body)


def spectral_radius(scenario: dispatch.Scenario, rng: np.random.Generator) -> float:
    loop = build_closed_loop(scenario)
    channels = loop.layout.n_channels
    sets = [np.zeros(channels), -np.ones(channels), np.ones(channels),
            rng.integers(-1, 2, channels).astype(float)]  # fmt: skip
    return max(
        float(np.max(np.abs(np.linalg.eigvals(loop.affine_system(s)[0].toarray())))) for s in sets
    )


@SEARCH
@given(scenario=st.one_of(dispatch_scenarios(), formations()), seed=st.integers(0, 100))
def test_the_rate_bound_is_above_the_spectral_radius(scenario: Any, seed: int) -> None:
    bound = budget.fastest_rate(scenario)
    true = spectral_radius(scenario, np.random.default_rng(seed))
    assert bound >= true, (bound, true, scenario.controller)


# The guard of these tests: what a worker may spend on one run.
GUARD_SECONDS = 1.0
GUARD_BYTES = 400 * 2**20


def run_within_guard(scenario: Any, horizon_s: float, samples: int) -> tuple[Any, Any, int] | None:
    cost = budget.simulation_cost(scenario, horizon_s=horizon_s, samples=samples)
    if cost.seconds > GUARD_SECONDS or cost.bytes > GUARD_BYTES:
        return None  # refused before any work: nothing can exceed its budget
    tracemalloc.start()
    try:
        result = dispatch.simulate(scenario, horizon_s=horizon_s, samples=samples)
        _ = result.stability.verdict  # the service reports it: part of the run
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return cost, result, peak


@settings(SEARCH, max_examples=12)
@given(
    scenario=st.one_of(dispatch_scenarios((2, 8)), dispatch_scenarios((33, 40)), formations()),
    horizon_s=st.floats(1.0, 30.0),
    samples=st.integers(2, 400),
)
def test_runs_the_guard_lets_through_stay_within_their_estimate(
    scenario: Any, horizon_s: float, samples: int
) -> None:
    outcome = run_within_guard(scenario, horizon_s, samples)
    if outcome is None:
        return
    cost, result, peak = outcome
    assert result.solver["method"] == cost.method
    if cost.method == "explicit":
        taken = result.solver["steps"] + result.solver["rejected"]
        assert taken <= cost.steps, (taken, cost.to_dict())
    assert peak <= cost.bytes, (peak, cost.to_dict())


def test_the_estimate_of_a_huge_request_costs_nothing() -> None:
    body = dispatch.load_scenario("formation").to_dict()
    body["formation"].update(
        {k: [[0.0] * 10_000 for _ in range(5)] for k in ("landmarks", "offsets", "y0")}
    )
    scenario = dispatch.load_scenario(body)
    tracemalloc.start()
    try:
        eq = budget.equilibrium_cost(scenario)
        sim = budget.simulation_cost(scenario)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2**20
    assert eq.bytes > 10 * 2**30 and eq.seconds > 3600
    assert sim.states == 5 * 10_000 * 2 + 4 * 25 * 10_000
    assert math.isfinite(sim.seconds)


def test_the_estimate_mirrors_the_solvers_thresholds() -> None:
    module = importlib.import_module("dispatch.integrate.exact")
    assert budget.EXACT_NODES_PER_STEP == module.MAX_NODES
    assert budget.EXACT_CACHE_BYTES == module._STACK_BYTES
    assert module.THETA == 1.0  # ρ/THETA check nodes per second: the estimate's count
    seed = dispatch.load_scenario("seed")
    # the estimate reads the method's threshold where the run does: changed, both follow
    for limit in (options.get("exact_max_states"), 0):
        with options.set(exact_max_states=limit):
            method = dispatch.simulate(seed).solver["method"]
            assert budget.simulation_cost(seed).method == method
    assert method == "explicit"


@pytest.mark.parametrize("name", ["seed", "formation"])
def test_shipped_cases_pass_the_default_guard(name: str) -> None:
    from api.settings import Settings

    limits = Settings()
    scenario = dispatch.load_scenario(name)
    assert budget.equilibrium_cost(scenario).seconds < limits.equilibrium_timeout_s
    cost = budget.simulation_cost(scenario, max_horizon_s=limits.max_horizon_s)
    assert cost.seconds < limits.run_timeout_s
    assert cost.bytes < (limits.worker_memory_mb - 400) * 2**20
