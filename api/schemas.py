"""Request and response models of the HTTP service.

Families follow the ``Base`` / ``Create`` / ``Public`` pattern: ``*Base`` holds the
fields shared by input and output, ``*Create`` is what a client sends,
``*Public`` what the service answers. Every physical field states its unit in
its description (and as ``x-unit`` in the JSON schema). The generator columns
take their meaning, unit and valid range from :data:`dispatch.model.table.COLUMNS`,
the one declaration of the table format.

Value ranges that ``dispatch`` checks itself (``T_m > 0``, ``p_min <= p_max``,
a feasible demand, a balanced graph, ...) are documented in the schema and
reported by ``dispatch`` with its own messages; the models enforce types,
shapes and the bounds that keep a request cheap.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Json

from dispatch.control.graph import BUILDERS
from dispatch.control.rule import ESTIMATORS
from dispatch.market.cournot import DEFAULT_A, DEFAULT_P0
from dispatch.model.table import COLUMN_NAMES, COLUMNS

Finite = Annotated[float, Field(allow_inf_nan=False)]
# Gains are O(1) numbers; beyond 1e6 they only overflow the simulation.
Gain = Annotated[float, Field(allow_inf_nan=False, le=1e6)]
Status = Literal["queued", "running", "succeeded", "failed"]
PlotKind = Literal["strategies", "multipliers", "frequency", "price", "formation"]
Builder = Literal[tuple(BUILDERS)]  # type: ignore[valid-type]
# dispatch.model.plant.PLANT_FAMILIES, spelt out: importing dispatch.model.plant loads python-control,
# which the server process never needs (tests/test_api.py checks that both agree).
PlantFamily = Literal["turbine-governor", "reheat", "hydro"]
Estimator = Literal[tuple(ESTIMATORS)]  # type: ignore[valid-type]

_UNIT_TEXT = {"": "dimensionless"}


def _column(name: str) -> Any:
    """A generator-table field documented from the table declaration."""
    col = next(c for c in COLUMNS if c.name == name)
    unit = _UNIT_TEXT.get(col.unit, col.unit)
    extra: dict[str, Any] = {"x-unit": col.unit or "1"}
    if col.lower > -math.inf:
        extra["exclusiveMinimum" if col.lower_strict else "minimum"] = col.lower
    return Field(
        ...,
        description=f"{col.description[0].upper()}{col.description[1:]} ({unit}); "
        f"valid range {col.valid_range}.",
        json_schema_extra=extra,
    )


def _unit(unit: str) -> dict[str, Any]:
    return {"x-unit": unit}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --------------------------------------------------------------------------- inputs
class GeneratorRow(BaseModel):
    """One generating unit: a row of the generator table.

    Keys beyond the table's columns are accepted and ignored with a warning in
    the response, as for CSV tables.
    """

    model_config = ConfigDict(extra="allow")

    name: str = Field(
        ..., min_length=1, max_length=100, description="Unique name of the generating unit."
    )
    T_m: Finite = _column("T_m")
    T_e: Finite = _column("T_e")
    K_m: Finite = _column("K_m")
    K_e: Finite = _column("K_e")
    D: Finite = _column("D")
    H: Finite = _column("H")
    R: Finite = _column("R")
    alpha: Finite = _column("alpha")
    beta: Finite = _column("beta")
    xi: Finite = _column("xi")
    P0: Finite = _column("P0")
    d: Finite = _column("d")
    p_min: Finite = _column("p_min")
    p_max: Finite = _column("p_max")


class MarketBody(_Strict):
    """The Cournot price ``p(σ) = p0 − a·σ``."""

    p0: Finite = Field(
        DEFAULT_P0,
        description="Price intercept, in $/MWh (assumed default: the paper gives none).",
        json_schema_extra=_unit("$/MWh"),
    )
    a: Finite = Field(
        DEFAULT_A,
        description="Price slope, in $/MWh per MW; valid range [0, inf) (assumed default).",
        json_schema_extra={"x-unit": "$/MWh/MW", "minimum": 0},
    )


class PlantBody(_Strict):
    """How each unit's dynamic model is built."""

    model: PlantFamily = Field("turbine-governor", description="Plant family.")
    s_base_mva: Finite = Field(
        100.0,
        description="Power base converting MW to per unit in the swing equation, in MVA; > 0.",
        json_schema_extra={"x-unit": "MVA", "exclusiveMinimum": 0},
    )
    w0_rad_s: Finite = Field(
        2 * math.pi * 50,
        description="Synchronous speed, in rad/s; > 0.",
        json_schema_extra={"x-unit": "rad/s", "exclusiveMinimum": 0},
    )
    load_reference_motor: bool = Field(
        True,
        description="Whether the load reference is driven by an integrating motor "
        "(adds one integrator: order r = 3 for the turbine-governor family).",
    )


class GraphSpec(_Strict):
    """The communication digraph: a builder, an edge list or a weight matrix.

    Absent: the default graph (ring plus skip ring for three or more units).
    The graph must be weight-balanced and strongly connected.
    """

    builder: Builder | None = Field(None, description="Name of a graph builder.")
    ring_weight: Finite | None = Field(None, description="`ring-plus-skip`: ring weight, > 0.")
    skip_weight: Finite | None = Field(None, description="`ring-plus-skip`: skip-ring weight, > 0.")
    weight: Finite | None = Field(None, description="`directed-ring`: edge weight, > 0.")
    cycles: int | None = Field(
        None, ge=1, le=64, description="`random-hamiltonian-cycles`: number of cycles."
    )
    seed: int | None = Field(
        None, ge=0, le=2**63 - 1, description="`random-hamiltonian-cycles`: random seed."
    )
    edges: list[tuple[str | int, str | int, Finite]] | None = Field(
        None,
        max_length=100_000,
        description="Edges `[i, j, w]`: node i receives from node j with weight w > 0 "
        "(nodes by name or index).",
    )
    nodes: list[str] | None = Field(
        None, max_length=10_000, description="Node names of `edges` (default: the units)."
    )
    weights: list[list[Finite]] | None = Field(
        None, max_length=10_000, description="Weight matrix `W[i][j]` = w_ij, N×N."
    )


class ControllerBody(_Strict):
    """Gains of the strategy-updating rule; absent keys take their defaults."""

    order: int | None = Field(
        None, ge=2, le=8, description="Order r of each agent's integrator chain (default 3)."
    )
    k: Annotated[list[Gain], Field(max_length=7)] | Gain | None = Field(
        None,
        description="Feedback gains k_1..k_(r-1) > 0 (one number: the same for all).",
    )
    alpha: Gain | None = Field(
        None, description="Gain of the multiplier consensus, > 0 (default 1).",
    )  # fmt: skip
    epsilon: Gain | None = Field(
        None, description="Time-scale separation of the aggregate estimator, > 0 (default 0.1).",
    )  # fmt: skip
    estimator: Estimator | None = Field(
        None,
        description="Aggregate estimator: `transpose` (stable on every balanced digraph, "
        "default) or `paper` (as printed).",
    )


class SimulationBody(_Strict):
    """Horizon and sampling (absent or null: chosen automatically)."""

    horizon_s: Finite | None = Field(
        None,
        description="Simulated time, in s; > 0 and at most the server's `max_horizon_s`.",
        json_schema_extra={"x-unit": "s", "exclusiveMinimum": 0},
    )
    samples: int | None = Field(
        None,
        ge=2,
        description="Output samples from 0 to the horizon (default 1001); at most the "
        "server's `max_samples`.",
    )


class FormationBody(_Strict):
    """The formation game of the paper's Sec. V.A (`kind: formation`)."""

    agents: list[str] = Field(..., max_length=10_000, description="Agent names.")
    landmarks: list[list[Finite]] = Field(..., description="Landmark Q_i of each agent.")
    offsets: list[list[Finite]] = Field(..., description="Desired offset h_i of each agent.")
    beta: Finite = Field(..., description="Weight of the formation cost.")
    box: tuple[Finite, Finite] = Field(..., description="Interval of every coordinate.")
    y0: list[list[Finite]] = Field(..., description="Initial position of each agent.")


class ScenarioBase(_Strict):
    """The players and the market of a scenario."""

    name: str = Field("custom", max_length=200, description="Name of the scenario.")
    description: str = Field("", max_length=10_000, description="Free text.")
    kind: Literal["dispatch", "formation"] = Field(
        "dispatch", description="`dispatch` (generator table) or `formation` (Sec. V.A)."
    )
    generators: list[GeneratorRow] | None = Field(
        None,
        min_length=1,
        description="The generator table, one object per unit (dispatch scenarios); at most "
        "the server's `max_units` rows.",
    )
    market: MarketBody | None = None
    plant: PlantBody | None = None
    demand_mw: dict[str, Finite] | None = Field(
        None,
        description="Demand overrides by unit name, in MW.",
        json_schema_extra=_unit("MW"),
    )
    formation: FormationBody | None = None


class ScenarioCreate(ScenarioBase):
    """A scenario as posted: players, market, graph, controller and run settings.

    Exactly the body `GET /v1/scenarios/{name}` returns, so shipped cases can be
    posted back as they are.
    """

    graph: GraphSpec | None = None
    controller: ControllerBody | None = None
    simulation: SimulationBody | None = None

    def to_body(self) -> tuple[dict[str, Any], list[str]]:
        """The ``dispatch.load_scenario`` body and the warnings about ignored keys."""
        body: dict[str, Any] = {}
        warnings: list[str] = []
        for key in self.model_fields_set:
            value = getattr(self, key)
            if key == "generators" and value is not None:
                extra = sorted({k for row in value for k in (row.model_extra or {})})
                if extra:
                    warnings.append(
                        "ignoring column(s) not in the generator table format: " + ", ".join(extra)
                    )
                body[key] = [row.model_dump(include=set(COLUMN_NAMES)) for row in value]
            elif key in ("graph", "controller") and value is not None:
                body[key] = value.model_dump(exclude_none=True)
            elif isinstance(value, BaseModel):
                body[key] = value.model_dump(exclude_unset=True)
            else:
                body[key] = value
        return body, warnings


class ScenarioPublic(ScenarioCreate):
    """A shipped scenario, as a body ready to post back."""


class ScenarioSummary(BaseModel):
    name: str = Field(..., description="Name to fetch with `GET /v1/scenarios/{name}`.")
    kind: str = Field(..., description="`dispatch` or `formation`.")
    description: str
    n_units: int = Field(..., description="Number of units (or agents).")
    href: str = Field(..., description="URL of the scenario body.")


class ScenariosPublic(BaseModel):
    data: list[ScenarioSummary]
    count: int


class TableUpload(BaseModel):
    """A CSV generator table upload (`multipart/form-data`)."""

    table: bytes = Field(
        ...,
        description="The generator table as CSV: header `"
        + ",".join(COLUMN_NAMES)
        + "`; `#` starts a comment line.",
        json_schema_extra={"format": "binary"},
    )
    p0: Finite | None = Field(None, description="Price intercept, in $/MWh.")
    a: Finite | None = Field(None, description="Price slope, in $/MWh per MW, >= 0.")
    name: str | None = Field(None, max_length=200, description="Scenario name.")


class SimulationTableUpload(TableUpload):
    """A CSV generator table upload that starts a simulation (`multipart/form-data`)."""

    horizon_s: Finite | None = Field(None, description="Simulated time, in s.")
    samples: int | None = Field(None, ge=2, description="Output samples.")
    estimator: Estimator | None = Field(None, description="Aggregate estimator.")
    controller: str | None = Field(
        None, description="Controller gains as a JSON object (see `ControllerBody`)."
    )
    graph: str | None = Field(
        None, description="Communication graph as a JSON object (see `GraphSpec`)."
    )


class TableFields(_Strict):
    """The text fields of a table upload, validated."""

    p0: Finite | None = None
    a: Finite | None = None
    name: str | None = Field(None, max_length=200)


class SimulationTableFields(TableFields):
    horizon_s: Finite | None = None
    samples: int | None = Field(None, ge=2)
    estimator: Estimator | None = None
    controller: Json[ControllerBody] | None = None
    graph: Json[GraphSpec] | None = None


# -------------------------------------------------------------------------- outputs
class ErrorItem(BaseModel):
    """One reason a request was refused (FastAPI's shape plus field and generator)."""

    loc: list[str | int] = Field(..., description="Path of the offending value in the request.")
    msg: str = Field(..., description="What is wrong, naming the field and the generator.")
    type: str = Field(..., description="Error type (pydantic's, or the `dispatch` error class).")
    field: str | None = Field(None, description="The column, option or dotted path.")
    generator: str | None = Field(None, description="The generator (or graph nodes) concerned.")


class ValidationErrorResponse(BaseModel):
    detail: list[ErrorItem]


class Message(BaseModel):
    detail: str


class DispatchEntry(BaseModel):
    name: str = Field(..., description="Generator name.")
    p_mw: float | None = Field(..., description="Output, in MW.", json_schema_extra=_unit("MW"))
    at_limit: str | None = Field(
        None, description="`lower` or `upper` when the unit sits at its limit (equilibrium)."
    )
    profit_per_h: float | None = Field(
        None, description="Profit at the equilibrium, in $/h.", json_schema_extra=_unit("$/h")
    )


class StrategyEntry(BaseModel):
    name: str = Field(..., description="Agent name.")
    y: list[float | None] = Field(..., description="Strategy vector.")


class LeastCost(BaseModel):
    """The price-taking least-cost dispatch, for comparison."""

    dispatch: list[DispatchEntry]
    system_marginal_price: float | None = Field(
        None, description="In $/MWh.", json_schema_extra=_unit("$/MWh")
    )
    total_cost_per_h: float | None = Field(
        None, description="In $/h.", json_schema_extra=_unit("$/h")
    )


Multiplier = float | list[float | None] | None


class EquilibriumBase(BaseModel):
    """The reference equilibrium (variational generalized Nash equilibrium)."""

    dispatch: list[DispatchEntry] = Field(
        ..., description="Output of each unit, in MW (empty for formation games)."
    )
    strategies: list[StrategyEntry] | None = Field(
        None, description="Strategy vectors (formation games only)."
    )
    multiplier: Multiplier = Field(
        None,
        description="Lagrange multiplier μ* of the demand balance, in $/MWh.",
        json_schema_extra=_unit("$/MWh"),
    )
    price: float | None = Field(
        None, description="Market price p(σ*), in $/MWh.", json_schema_extra=_unit("$/MWh")
    )
    kkt_residual: float | None = Field(None, description="KKT residual of the solution.")
    converged: bool = Field(..., description="Whether the solver met its tolerance.")
    method: str = Field(..., description="Solver used.")
    least_cost: LeastCost | None = None


class EquilibriumPublic(EquilibriumBase):
    scenario_name: str
    n_units: int
    warnings: list[str] = Field(default_factory=list)


class GainsPublic(BaseModel):
    order: int
    k: list[float]
    alpha: float
    epsilon: float
    estimator: str


class Criterion(BaseModel):
    """The convergence criterion and its errors at the last sample."""

    statement: str
    tolerance: float
    output_error: float | None = Field(None, description="max|y − y*|, in MW.")
    multiplier_error: float | None = Field(None, description="max|μ_i − μ*|, in $/MWh.")
    balance_error: float | None = Field(None, description="|Σy − Σd|, in MW.")
    estimate_error: float | None = Field(None, description="max|η_i − σ|, in MW.")


class Diagnostics(BaseModel):
    horizon_s: float = Field(..., description="Simulated time, in s.")
    samples: int
    within_limits: bool = Field(..., description="Whether every y(t) stayed in its box.")
    solver: dict[str, Any] = Field(..., description="Method and statistics of the solver.")


class RunError(BaseModel):
    kind: str = Field(
        ..., description="`input`, `timeout`, `interrupted`, `worker` (its worker process "
        "died) or `internal`."
    )
    message: str
    detail: list[ErrorItem] = Field(default_factory=list)


class Links(BaseModel):
    self: str
    trajectories: str | None = None
    plots: dict[str, str] = Field(default_factory=dict)


class SimulationBase(BaseModel):
    id: str = Field(..., description="Run id.")
    status: Status
    created_at: dt.datetime
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    scenario_name: str
    n_units: int


class SimulationSummary(SimulationBase):
    converged: bool | None = None
    error: str | None = Field(None, description="Why the run failed.")
    links: Links


class SimulationPublic(SimulationBase):
    """A stored simulation run."""

    scenario: dict[str, Any] = Field(
        ..., description="The scenario as run (a body that can be posted again)."
    )
    equilibrium: EquilibriumBase | None = None
    dispatch: list[DispatchEntry] = Field(
        default_factory=list, description="Simulated final dispatch, in MW."
    )
    strategies: list[StrategyEntry] | None = None
    multiplier: Multiplier = Field(
        None, description="Mean simulated multiplier at the end, in $/MWh."
    )
    price: float | None = Field(None, description="Simulated final price, in $/MWh.")
    converged: bool | None = None
    time_to_converge_s: float | None = Field(None, description="In s.")
    gains: GainsPublic | None = Field(None, description="The controller gains used.")
    gains_source: str | None = Field(None, description="`scenario`, `given` or `automatic`.")
    criterion: Criterion | None = None
    diagnostics: Diagnostics | None = None
    stability: dict[str, Any] | None = Field(
        None, description="Stability report: the paper's conditions and the spectrum."
    )
    error: RunError | None = None
    warnings: list[str] = Field(default_factory=list)
    links: Links


class SimulationsPublic(BaseModel):
    data: list[SimulationSummary]
    count: int = Field(..., description="Number of runs matching the filter.")
    limit: int
    offset: int
    next_cursor: str | None = Field(
        None, description="Pass as `cursor` for the next page; null on the last page."
    )


class TrajectoriesPublic(BaseModel):
    run_id: str
    rows: int = Field(..., description="Number of rows (samples × units).")
    samples: int = Field(..., description="Number of time samples.")
    units: list[str]
    variables: list[str]
    columns: dict[str, list[float | str | None]] = Field(
        ...,
        description="Tidy trajectories by column: time_s (s), unit, P_mw, X_e_mw, "
        "omega_rad_s, u_mw, y_mw (MW), mu ($/MWh), z, eta_mw (MW), w, price ($/MWh), "
        "imbalance_mw (MW).",
    )


class Health(BaseModel):
    """``status`` for everyone; the details only for a caller with a valid key (or any
    caller, on a server without keys)."""

    status: Literal["ok"]
    version: str | None = None
    store: str | None = None
    executor: str | None = None
    workers: int | None = None
    active_runs: int | None = None
