"""What a computation will cost, estimated before any of it starts.

A service that takes scenarios from strangers must refuse, before it starts,
what it cannot finish. :func:`simulation_cost` is the cost estimate of a run's
plan (:func:`dispatch.plan_run`: arithmetic on the loaded scenario, nothing
assembled, solved or searched); :func:`equilibrium_cost` that of an
equilibrium. The model of the solvers' work and its constants are in
:mod:`dispatch.estimate`, and named here too.

Examples
--------
>>> import dispatch
>>> from dispatch.budget import equilibrium_cost, simulation_cost
>>> seed = dispatch.load_scenario("seed")
>>> cost = equilibrium_cost(seed)
>>> cost.units, cost.dimension, cost.rows
(6, 1, 1)
>>> sim = simulation_cost(seed, horizon_s=100.0, samples=1001)
>>> sim.states, sim.method
(48, 'exact')
>>> sim.seconds < 5.0
True
"""

from __future__ import annotations

from typing import Any

from dispatch.control.rule import Gains
from dispatch.estimate import (
    DENSE_FLOP_RATE,
    EXACT_CACHE_BYTES,
    EXACT_NODES_PER_STEP,
    FLOP_RATE,
    Cost,
    equilibrium_cost,
    fastest_rate,
    problem_size,
)
from dispatch.plan import DEFAULT_MAX_HORIZON_S, plan_run
from dispatch.scenario import Scenario

__all__ = [
    "DENSE_FLOP_RATE",
    "EXACT_CACHE_BYTES",
    "EXACT_NODES_PER_STEP",
    "FLOP_RATE",
    "Cost",
    "equilibrium_cost",
    "fastest_rate",
    "problem_size",
    "simulation_cost",
]


def simulation_cost(
    scenario: Scenario,
    *,
    horizon_s: float | None = None,
    samples: int | None = None,
    gains: Gains | dict[str, Any] | None = None,
    max_horizon_s: float = DEFAULT_MAX_HORIZON_S,
    **options: Any,
) -> Cost:
    """The estimated cost of :func:`dispatch.simulate` on a scenario: its plan's.

    Parameters
    ----------
    scenario : Scenario
    horizon_s, samples : optional
        As for :func:`dispatch.simulate`; default the scenario's. Without a
        horizon anywhere the run takes an automatic one, estimated here at
        ``max_horizon_s``.
    gains : Gains or dict, optional
        As for :func:`dispatch.simulate`; without gains anywhere the run
        chooses them and the estimate takes the default gains.
    max_horizon_s : float
        The horizon assumed when it is automatic.
    **options
        The other options of :func:`dispatch.plan_run` (``method=``, ``initial=``, …).

    Returns
    -------
    Cost
        :attr:`dispatch.plan.RunPlan.cost`: includes the equilibrium, the gain
        choice (if automatic) and one stability report.

    Examples
    --------
    >>> import dispatch
    >>> seed = dispatch.load_scenario("seed")
    >>> stiff = simulation_cost(seed, horizon_s=3600, gains={"order": 3, "k": [1e6, 1e6]})
    >>> stiff.steps > 10**9
    True
    >>> table_only = dispatch.load_scenario(seed.generators)  # no controller, no horizon
    >>> for note in simulation_cost(table_only).assumptions:
    ...     print(note)
    gains: automatic, estimated with the default gains
    horizon: automatic, estimated at 3600 s
    """
    plan = plan_run(scenario, horizon_s=horizon_s, samples=samples, gains=gains,
                    max_horizon_s=max_horizon_s, **options)  # fmt: skip
    return plan.cost
