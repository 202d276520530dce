"""dispatch: power-system economic dispatch as an aggregative game.

Give it a table of generators; it builds each unit's turbine-governor model,
wraps it as a multi-integrator agent, defines the Cournot market with its
demand balance, computes the variational generalized Nash equilibrium exactly
and simulates the distributed strategy-updating rule that steers every unit to
it over a communication digraph.

Examples
--------
>>> import dispatch
>>> result = dispatch.equilibrium()
>>> round(result.price, 3)
59.9
"""

from __future__ import annotations

from dispatch.analysis import equilibrium, stability_report
from dispatch.batch import simulate_batch
from dispatch.errors import (
    DispatchError,
    GainError,
    GraphError,
    InfeasibleError,
    ModelError,
    OptionError,
    OptionWarning,
    ScenarioError,
    SolverError,
    TableError,
)
from dispatch.market.equilibrium import EquilibriumResult
from dispatch.model.table import read_table
from dispatch.plan import RunPlan, plan_run
from dispatch.scenario import Scenario, load_scenario, shipped_scenarios
from dispatch.simulate import simulate

__version__ = "0.1.0"

__all__ = [
    "DispatchError",
    "EquilibriumResult",
    "GainError",
    "GraphError",
    "InfeasibleError",
    "ModelError",
    "OptionError",
    "OptionWarning",
    "RunPlan",
    "Scenario",
    "ScenarioError",
    "SolverError",
    "TableError",
    "equilibrium",
    "load_scenario",
    "plan_run",
    "read_table",
    "shipped_scenarios",
    "simulate",
    "simulate_batch",
    "stability_report",
]
