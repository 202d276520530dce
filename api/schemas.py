"""Request and response models of the HTTP service.

The scenario body is :class:`dispatch.schema.ScenarioBody`, declared once in
``dispatch``: :class:`ScenarioCreate` extends it and this module holds no
second copy of any scenario field. Every physical field states its unit in
its description (and as ``x-unit`` in the JSON schema); the generator columns
take theirs from :data:`dispatch.model.table.COLUMNS`.

Families follow the ``Base`` / ``Create`` / ``Public`` pattern: ``*Base`` holds the
fields shared by input and output, ``*Create`` is what a client sends,
``*Public`` what the service answers.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, create_model

from dispatch.model.table import COLUMN_NAMES
from dispatch.result import PLOT_KINDS
from dispatch.schema import ControllerSection, MarketSection, ScenarioBody, SimulationOptions

from .store import RunRecord

Status = Literal["queued", "running", "succeeded", "failed"]
PlotKind = Literal[PLOT_KINDS]  # type: ignore[valid-type]


def _unit(unit: str) -> dict[str, Any]:
    return {"x-unit": unit}


# --------------------------------------------------------------------------- inputs
class ScenarioCreate(ScenarioBody):
    """A scenario as posted: players, market, graph, controller and run settings.

    Exactly the body `GET /v1/scenarios/{name}` returns, so shipped cases can be
    posted back as they are. The service limits the units (`max_units`), the
    horizon (`max_horizon_s`) and the samples (`max_samples`).
    """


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


def _form_field(section: type[BaseModel], key: str) -> tuple[Any, Any]:
    """A multipart text field carrying one scenario field (documented from the schema)."""
    info = section.model_fields[key]
    kind = Annotated[info.annotation, *info.metadata] if info.metadata else info.annotation
    return kind | None, Field(
        None, description=info.description, json_schema_extra=info.json_schema_extra
    )


_TABLE = Field(
    None,
    description="The generator table as CSV (or upload `case`): header `"
    + ",".join(COLUMN_NAMES)
    + "`; `#` starts a comment line.",
    json_schema_extra={"format": "binary"},
)

#: The multipart upload of ``POST /v1/equilibrium``: a CSV table and text fields, each
#: one scenario field (a keyword override of ``dispatch.load_scenario`` by that name).
_CASE = Field(
    None,
    description="Instead of `table`: a MATPOWER or PGLib-OPF `.m` case file, read with its "
    "line ratings (as `dispatch.load_scenario` reads a `.m` path); at most `max_case_bytes`.",
    json_schema_extra={"format": "binary"},
)

TableUpload = create_model(
    "TableUpload",
    __doc__="A CSV generator table or a MATPOWER `.m` case upload (`multipart/form-data`).",
    table=(bytes | None, _TABLE),
    case=(bytes | None, _CASE),
    line_limits=_form_field(ScenarioBody, "line_limits"),
    p0=_form_field(MarketSection, "p0"),
    a=_form_field(MarketSection, "a"),
    name=_form_field(ScenarioBody, "name"),
)
#: The multipart upload of ``POST /v1/simulations``.
SimulationTableUpload = create_model(
    "SimulationTableUpload",
    __base__=TableUpload,
    __doc__="A CSV generator table upload that starts a simulation (`multipart/form-data`).",
    horizon_s=_form_field(SimulationOptions, "horizon_s"),
    samples=_form_field(SimulationOptions, "samples"),
    estimator=_form_field(ControllerSection, "estimator"),
    controller=(
        str | None,
        Field(None, description="Controller gains as a JSON object (see `ControllerSection`)."),
    ),
    graph=(
        str | None,
        Field(None, description="Communication graph as a JSON object (see `GraphSection`)."),
    ),
    events=(
        str | None,
        Field(None, description="Events as a JSON list: `[{\"time_s\", \"unit\", "
              "\"demand_mw\" | \"p_min\" | \"p_max\"}, ...]` (see `EventSection`)."),
    ),
    profile=(
        bytes | None,
        Field(None, description="A demand profile as CSV: `time_s` and one column per unit "
              "(MW), or `time_s,total_mw` (split by the table's demand shares).",
              json_schema_extra={"format": "binary"}),
    ),
)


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


class BusPrice(BaseModel):
    """The locational marginal price at one bus (PYPOWER's ``LAM_P`` sign)."""

    bus: int
    lmp: float = Field(..., description="LMP, in $/MWh.", json_schema_extra=_unit("$/MWh"))
    congestion: float = Field(
        ..., description="Its congestion part (LMP − energy price), in $/MWh.",
        json_schema_extra=_unit("$/MWh"),
    )  # fmt: skip


class LineFlow(BaseModel):
    """One branch's DC flow at the equilibrium."""

    branch: int = Field(..., description="1-based row of the case's branch matrix.")
    from_bus: int
    to_bus: int
    flow_mw: float = Field(..., description="From → to, in MW.", json_schema_extra=_unit("MW"))
    rating_mw: float | None = Field(None, description="RATE_A in MW; null: unrated.")
    loading: float = Field(..., description="|flow| / rating (0 when unrated).")
    multiplier: float = Field(
        ..., description="μ⁺ − μ⁻ of its limits, in $/MWh (0 unless binding).",
        json_schema_extra=_unit("$/MWh"),
    )  # fmt: skip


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
    line_limits: Literal["enforce", "ignore"] | None = Field(
        None, description="Grid cases: whether the branch ratings constrained the equilibrium."
    )
    lmp: list[BusPrice] | None = Field(None, description="Grid cases: the LMP of every bus.")
    energy_price: float | None = Field(
        None, description="Grid cases: the LMP's energy part (the slack bus's LMP), in $/MWh.",
        json_schema_extra=_unit("$/MWh"),
    )  # fmt: skip
    congestion_rent_per_h: float | None = Field(
        None, description="Grid cases: what loads pay less what units earn at the LMPs, in $/h."
    )
    line_flows: list[LineFlow] | None = Field(
        None, description="Grid cases: every branch's flow and loading, in the case's order."
    )


class EquilibriumPublic(EquilibriumBase):
    scenario_name: str
    n_units: int
    warnings: list[str] = Field(default_factory=list)


class GainsPublic(ControllerSection):
    """The controller gains a run used (every key given)."""


class Criterion(BaseModel):
    """The convergence criterion and its errors at the last sample."""

    statement: str
    tolerance: float
    output_error: float | None = Field(None, description="max|y − y*|, in MW.")
    multiplier_error: float | None = Field(None, description="max|μ_i − μ*|, in $/MWh.")
    balance_error: float | None = Field(None, description="|Σy − Σd|, in MW.")
    estimate_error: float | None = Field(None, description="max|η_i − σ|, in MW.")
    power_scale: float | None = Field(
        None, description="The largest unit's p_max, in MW: the tolerance is relative to it."
    )
    multiplier_scale: float | None = Field(
        None, description="c_ref times the power scale, in $/MWh (the multiplier's scale)."
    )
    relative_error: float | None = Field(
        None, description="The largest of the errors over their scales (compare to tolerance)."
    )


class Diagnostics(BaseModel):
    horizon_s: float = Field(..., description="Simulated time, in s.")
    samples: int
    within_limits: bool = Field(..., description="Whether every y(t) stayed in its box.")
    solver: dict[str, Any] = Field(..., description="Method and statistics of the solver.")
    failure_reason: str | None = Field(
        None,
        description="Why the run did not converge (None when it did): `diverged`, `oscillating "
        "between active sets`, `horizon too short` or `stalled`.",
    )
    failure: dict[str, Any] | None = Field(
        None, description="The failure's message and the numbers behind it."
    )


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
    lines: dict[str, Any] | None = Field(
        None, description="Grid cases: the branches that are rows of the rule, the worst final "
        "loading and the largest transient overload (MW, branch, time).",
    )
    line_loading: list[dict[str, Any]] | None = Field(
        None, description="Grid cases: every branch's largest loading over the run, when, its "
        "final loading and whether it is a row of the rule.",
    )
    simulated_lmp: list[dict[str, Any]] | None = Field(
        None, description="Grid cases: each unit's multiplier-implied price at the end beside "
        "its bus's equilibrium LMP ($/MWh).",
    )
    error: RunError | None = None
    warnings: list[str] = Field(default_factory=list)
    links: Links
    initial_run: str | None = Field(None, description="The run this one continues, if any.")
    physics: dict[str, Any] | None = Field(
        None,
        description="Frequency (nadir, RoCoF, settling, final |Δf|), box excursions of the "
        "physical outputs, physical beside strategic balance, and on dc the line flows "
        "(dispatch.SimulationResult.physics).",
    )
    tracking: list[dict[str, Any]] | None = Field(
        None,
        description="Runs with events or a profile: per segment its start and end (s), cause, "
        "demand (MW), reference price ($/MWh) and multiplier, the tracking error (MW: max, rms, "
        "final) and the time to re-converge after its start (s; null if it did not).",
    )


def run_links(record: RunRecord, root_path: str = "") -> dict[str, Any]:
    """A run's links under the app's ``root_path``: itself, its trajectories and plots
    (the last two once it has succeeded)."""
    base = f"{root_path}/v1/simulations/{record.id}"
    plots = (record.result or {}).get("plots", []) if record.status == "succeeded" else []
    return {
        "self": base,
        "trajectories": f"{base}/trajectories" if record.status == "succeeded" else None,
        "plots": {kind: f"{base}/plots/{kind}.png" for kind in plots},
    }


def run_public(record: RunRecord, root_path: str = "") -> SimulationPublic:
    """A stored run as the service answers it.

    The record's own columns, then the stored result (:func:`api.results.simulation_payload`)
    as far as :class:`SimulationPublic` declares its keys, so that neither list is
    spelled a second time.
    """
    own: dict[str, Any] = {
        "id": record.id,
        "status": record.status,
        "created_at": record.created_at,
        "started_at": record.started_at,
        "finished_at": record.finished_at,
        "scenario_name": record.scenario_name,
        "n_units": record.n_units,
        "scenario": record.scenario,
        "error": record.error,
        "warnings": record.options.get("warnings", []),
        "links": run_links(record, root_path),
        "initial_run": record.options.get("initial_run"),
    }
    fields = SimulationPublic.model_fields
    result = {k: v for k, v in (record.result or {}).items()
              if k in fields and k not in own and v is not None}  # fmt: skip
    return SimulationPublic(**own, **result)


def run_json(record: RunRecord, root_path: str = "") -> bytes:
    """:func:`run_public` as JSON, as FastAPI writes the declared model (by alias,
    nothing left out): what ``GET /v1/simulations/{id}`` answers.

    Examples
    --------
    >>> import datetime as dt
    >>> from api.store import RunRecord
    >>> now = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    >>> record = RunRecord(1, "abc", "failed", now, now, now, "seed", 6, {}, {}, None,
    ...                    {"kind": "timeout", "message": "too slow", "detail": []})
    >>> import json
    >>> json.loads(run_json(record))["links"]["self"]
    '/v1/simulations/abc'
    """
    return run_public(record, root_path).model_dump_json(by_alias=True).encode()


@dataclass
class FinishedRun:
    """A run's outcome as it was stored: an encoder for :meth:`api.store.RunStore.finish`
    that keeps what it encoded (:func:`run_json`, under the root path ``""``), so that
    the request that waited for the run answers it without reading it back.

    Examples
    --------
    >>> import datetime as dt
    >>> from api.store import RunRecord
    >>> now = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    >>> finished = FinishedRun()
    >>> body = finished(RunRecord(1, "abc", "succeeded", now, now, now, "seed", 6, {}, {},
    ...                           {"plots": []}, None))
    >>> finished.status, finished.error_kind, body == finished.public
    ('succeeded', None, True)
    """

    status: str = ""
    error_kind: str | None = None
    public: bytes = b""

    def __call__(self, record: RunRecord) -> bytes:
        self.status = record.status
        self.error_kind = (record.error or {}).get("kind")
        self.public = run_json(record)
        return self.public


def equilibrium_json(
    payload: dict[str, Any], scenario_name: str, n_units: int, warnings: list[str]
) -> bytes:
    """``POST /v1/equilibrium``'s answer: an equilibrium payload
    (:func:`api.results.equilibrium_payload`) as JSON, as FastAPI writes the declared
    model (by alias, nothing left out)."""
    model = EquilibriumPublic(**payload, scenario_name=scenario_name, n_units=n_units,
                              warnings=warnings)  # fmt: skip
    return model.model_dump_json(by_alias=True).encode()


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
    offset: int = Field(0, description="Index of the first selected sample returned.")
    next_offset: int | None = Field(
        None, description="Pass as `offset` for the next page; null on the last page."
    )
    total_samples: int | None = Field(
        None, description="Selected samples in all pages together."
    )
    units: list[str]
    variables: list[str]
    columns: dict[str, list[float | str | None]] = Field(
        ...,
        description="Tidy trajectories by column: time_s (s), unit, P_mw, X_e_mw, "
        "omega_rad_s, u_mw, y_mw (MW), reference_mw (MW: the equilibrium of the sample's "
        "segment), mu ($/MWh), z, eta_mw (MW), w, price ($/MWh), imbalance_mw (MW).",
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
