"""Reading a scenario from a request: a JSON body or a CSV table upload.

Both paths end in :func:`dispatch.load_scenario`, which validates everything
(the table, the market, the graph, the controller); the service adds its
limits (units, horizon, samples). Any problem raises :class:`api.errors.InputError`
with the 422 items.
"""

from __future__ import annotations

import io
import json
import threading
import warnings
from dataclasses import dataclass, field
from typing import Any

import pandas as pd
from fastapi import HTTPException, Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile

from dispatch import DispatchError, Scenario, load_scenario, read_table
from dispatch.model.table import check_name, strip_comment_lines

from .errors import InputError, Source, dispatch_error_item, item, pydantic_items
from .schemas import ScenarioCreate, SimulationTableFields, TableFields
from .settings import Settings, env_name

__all__ = ["ParsedScenario", "RawInput", "parse_scenario", "read_request"]

# warnings.catch_warnings swaps process-wide state: one table parse at a time.
_WARNINGS_LOCK = threading.Lock()


@dataclass
class ParsedScenario:
    """A validated scenario and what is needed to report on it."""

    scenario: Scenario
    source: Source
    names: list[str]
    warnings: list[str] = field(default_factory=list)
    estimator: str | None = None


@dataclass
class RawInput:
    """The request body, read on the event loop, parsed later in a thread."""

    source: Source
    json_body: Any = None
    table: bytes | None = None
    filename: str | None = None
    fields: dict[str, str] = field(default_factory=dict)


async def read_request(request: Request, *, simulation: bool) -> RawInput:
    """Read a JSON body or a multipart upload (no validation yet)."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        allowed = SimulationTableFields if simulation else TableFields
        form = await request.form(max_files=2, max_fields=len(allowed.model_fields) + 2)
        table: bytes | None = None
        filename = None
        fields: dict[str, str] = {}
        for key, value in form.multi_items():
            if key == "table":
                if isinstance(value, UploadFile):
                    table = await value.read()
                    filename = value.filename
                else:
                    table = value.encode("utf-8")
            elif isinstance(value, UploadFile):
                raise InputError(
                    [item(["body", key], "must be a text field, not a file", "string_type",
                          field=key)]
                )  # fmt: skip
            elif value != "":
                fields[key] = value
        await form.close()
        if table is None:
            raise InputError(
                [item(["body", "table"], "Field required: upload the CSV table as `table`",
                      "missing", field="table")]
            )  # fmt: skip
        return RawInput("form", table=table, filename=filename, fields=fields)
    if ctype == "application/json" or ctype.endswith("+json") or ctype == "":
        raw = await request.body()
        if not raw.strip():
            raise InputError([item(["body"], "Field required: a JSON scenario body", "missing")])
        try:
            data = json.loads(raw)
        except (ValueError, RecursionError) as exc:
            pos = getattr(exc, "pos", 0)
            if isinstance(exc, json.JSONDecodeError):
                reason = exc.msg
            elif isinstance(exc, RecursionError):
                reason = "the value is nested too deeply"
            elif isinstance(exc, UnicodeError):
                reason = "the body is not UTF-8 text"
            else:
                reason = str(exc)
            raise InputError(
                [item(["body", pos], f"JSON decode error: {reason}", "json_invalid")]
            ) from None
        return RawInput("json", json_body=data)
    raise HTTPException(
        415,
        "send a JSON scenario (application/json) or a CSV table upload (multipart/form-data)",
    )


def _validate(model: type[BaseModel], data: Any, prefix: list[str | int]) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = [{**e, "loc": (*prefix, *e["loc"])} for e in exc.errors()]
        raise InputError(pydantic_items(errors, data)) from None
    except RecursionError:
        raise InputError([item(prefix, "the value is nested too deeply", "value_error")]) from None


def _dispatch_failure(exc: DispatchError, source: Source, names: list[str] | None) -> InputError:
    return InputError([dispatch_error_item(exc, source=source, names=names)])


def _csv_names(data: bytes) -> list[str] | None:
    """Best-effort unit names of a CSV table, to locate an error in it."""
    try:
        text = strip_comment_lines(data.decode("utf-8-sig"))
        frame = pd.read_csv(io.StringIO(text), skipinitialspace=True, dtype=str)
        return [str(x).strip() for x in frame["name"]]
    except Exception:
        return None


def _unit_limit(settings: Settings, simulation: bool) -> tuple[int, str]:
    field_ = "max_simulation_units" if simulation else "max_units"
    return getattr(settings, field_), env_name(field_)


def _check_limits(
    scenario: Scenario, source: Source, settings: Settings, simulation: bool = False
) -> None:
    errors = []
    sim = scenario.simulation
    where = ["body"] if source == "form" else ["body", "simulation"]
    limit, _ = _unit_limit(settings, simulation)
    if scenario.n_players > limit:
        loc = ["body", "table"] if source == "form" else (
            ["body", "generators"] if scenario.kind == "dispatch" else ["body", "formation", "agents"]
        )  # fmt: skip
        raise _too_many_units(scenario.n_players, loc, settings, simulation)
    if scenario.formation is not None:
        for k, agent in enumerate(scenario.formation.agents):
            try:
                check_name(agent, row=k + 1)
            except DispatchError as exc:
                raise InputError(
                    [item(["body", "formation", "agents", k], exc.reason, "table_error",
                          field="formation.agents", generator=exc.generator)]
                ) from None  # fmt: skip
    if sim.horizon_s is not None and sim.horizon_s > settings.max_horizon_s:
        errors.append(
            item(
                [*where, "horizon_s"],
                f"horizon_s = {sim.horizon_s:g} s exceeds the limit of "
                f"{settings.max_horizon_s:g} s (raise {env_name('max_horizon_s')})",
                "too_large",
                field="simulation.horizon_s",
            )
        )
    if sim.samples is not None and sim.samples > settings.max_samples:
        errors.append(
            item(
                [*where, "samples"],
                f"samples = {sim.samples} exceeds the limit of {settings.max_samples} "
                f"(raise {env_name('max_samples')})",
                "too_large",
                field="simulation.samples",
            )
        )
    if errors:
        raise InputError(errors)


def _too_many_units(
    n: int, loc: list[str | int], settings: Settings, simulation: bool = False
) -> InputError:
    limit, setting = _unit_limit(settings, simulation)
    what = "simulation" if simulation else "equilibrium"
    return InputError(
        [
            item(
                loc,
                f"{n} units are more than the limit of {limit} per {what} (raise {setting})",
                "too_long",
                field=str(loc[-1]),
            )
        ]
    )


def _from_json(raw: RawInput, settings: Settings, simulation: bool = False) -> ParsedScenario:
    data = raw.json_body
    limit, _ = _unit_limit(settings, simulation)
    if isinstance(data, dict) and isinstance(data.get("generators"), list):
        if len(data["generators"]) > limit:
            raise _too_many_units(
                len(data["generators"]), ["body", "generators"], settings, simulation
            )
    if isinstance(data, dict) and isinstance(data.get("formation"), dict):
        agents = data["formation"].get("agents")
        if isinstance(agents, list) and len(agents) > limit:
            raise _too_many_units(len(agents), ["body", "formation", "agents"], settings,
                                  simulation)  # fmt: skip
    model = _validate(ScenarioCreate, data, ["body"])
    body, notes = model.to_body()
    names = [str(r["name"]).strip() for r in body.get("generators") or []]
    try:
        scenario = load_scenario(body)
    except DispatchError as exc:
        raise _dispatch_failure(exc, "json", names) from None
    _check_limits(scenario, "json", settings, simulation)
    return ParsedScenario(scenario, "json", list(scenario.names), notes)


def _from_form(raw: RawInput, settings: Settings, simulation: bool) -> ParsedScenario:
    model_type = SimulationTableFields if simulation else TableFields
    fields = _validate(model_type, raw.fields, ["body"])
    assert raw.table is not None
    with _WARNINGS_LOCK, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            table = read_table(raw.table)
        except DispatchError as exc:
            raise _dispatch_failure(exc, "form", _csv_names(raw.table)) from None
    notes = [str(w.message) for w in caught]
    names = [str(n) for n in table.index]
    if len(table) > _unit_limit(settings, simulation)[0]:
        raise _too_many_units(len(table), ["body", "table"], settings, simulation)
    name = fields.name
    if name is None and raw.filename:
        name = raw.filename.rsplit("/", 1)[-1].rsplit(".", 1)[0][:200] or None
    overrides: dict[str, Any] = {"p0": fields.p0, "a": fields.a, "name": name or "upload"}
    estimator = None
    if isinstance(fields, SimulationTableFields):
        overrides["horizon_s"] = fields.horizon_s
        overrides["samples"] = fields.samples
        if fields.graph is not None:
            overrides["graph"] = fields.graph.model_dump(exclude_none=True)
        if fields.controller is not None:
            controller = fields.controller.model_dump(exclude_none=True)
            if fields.estimator is not None:
                controller["estimator"] = fields.estimator
            overrides["controller"] = controller
        else:
            estimator = fields.estimator
    try:
        scenario = load_scenario(table, **{k: v for k, v in overrides.items() if v is not None})
    except DispatchError as exc:
        raise _dispatch_failure(exc, "form", names) from None
    _check_limits(scenario, "form", settings, simulation)
    return ParsedScenario(scenario, "form", names, notes, estimator)


def parse_scenario(raw: RawInput, settings: Settings, *, simulation: bool) -> ParsedScenario:
    """Validate a read request into a scenario (blocking: run it in a thread)."""
    if raw.source == "json":
        return _from_json(raw, settings, simulation)
    return _from_form(raw, settings, simulation)
