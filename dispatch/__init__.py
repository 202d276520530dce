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

from .batch import simulate_batch
from .equilibrium import EquilibriumResult, equilibrium
from .errors import (
    DispatchError,
    GainError,
    GraphError,
    InfeasibleError,
    ModelError,
    ScenarioError,
    SolverError,
    TableError,
)
from .scenario import Scenario, load_scenario, shipped_scenarios
from .simulate import simulate
from .stability import stability_report
from .table import read_table

__version__ = "0.1.0"

__all__ = [
    "DispatchError",
    "EquilibriumResult",
    "GainError",
    "GraphError",
    "InfeasibleError",
    "ModelError",
    "Scenario",
    "ScenarioError",
    "SolverError",
    "TableError",
    "equilibrium",
    "load_scenario",
    "read_table",
    "shipped_scenarios",
    "simulate",
    "simulate_batch",
    "stability_report",
]
