"""Reading a scenario from a request: a JSON body or a CSV table upload.

A JSON body is validated by :class:`api.schemas.ScenarioCreate` (that is,
:class:`dispatch.schema.ScenarioBody`) and handed, validated, to
:func:`dispatch.load_scenario`. An upload's text fields are decoded (numbers
and JSON objects from their text) and passed to :func:`dispatch.load_scenario`
as keyword overrides, which the same schema validates. Both paths end there,
which checks everything the schema cannot (the table's ranges, the graph
against the units, the controller against the plants); the service adds its
limits (units, horizon, samples). Any problem raises
:class:`api.errors.InputError` with the 422 items.
"""

from __future__ import annotations

import io
import json
import re
import tempfile
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd
from fastapi import HTTPException, Request
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from dispatch import DispatchError, Scenario, load_scenario, read_table
from dispatch.model.table import ExtraColumnsWarning, check_name, preview, strip_comment_lines
from dispatch.schema import ControllerSection, validated

from .problems import InputError, Source, dispatch_error_item, item, pydantic_items
from .schemas import ScenarioCreate, SimulationTableUpload, TableUpload
from .settings import Settings, env_name

if TYPE_CHECKING:
    from .runtime import ContentCache

__all__ = ["ParsedScenario", "RawInput", "decode_json", "loads", "parse_scenario", "read_request"]

# warnings.catch_warnings swaps process-wide state: one table parse at a time.
_WARNINGS_LOCK = threading.Lock()
# A lone surrogate (JSON's "\ud800" without its pair) is no character: no answer could
# quote it as UTF-8, and no name or key may hold one.
_SURROGATE = re.compile("[\ud800-\udfff]")


def _refuse_text(text: str, key: str | None, what: str, nul: bool = False) -> None:
    """422 for text no name or key may hold (a lone surrogate) and, with ``nul``, for a
    NUL (in a form field, where numbers are text; the table's check words its own)."""
    found = _SURROGATE.search(text)
    if found is None and not (nul and "\x00" in text):
        return
    char = f"the lone surrogate U+{ord(found.group()):04X}" if found else "a NUL character"
    where = "a JSON key" if what == "key" else f"the value of {preview(key)}" if key else "a value"
    loc: list[str | int] = ["body"] if key is None else ["body", key]
    raise InputError(
        [item(loc, f"{where} ({preview(text)}) contains {char}, which text may not hold",
              "string_unicode", field=key)]
    )  # fmt: skip


def _refuse_values(value: Any, key: str | None) -> None:
    if isinstance(value, str):
        _refuse_text(value, key, "value")
    elif isinstance(value, list):  # objects inside were checked as they were built
        for entry in value:
            _refuse_values(entry, key)


def _object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object whose keys are unique and whose text is text (json's pairs hook)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        _refuse_text(key, key, "key")
        if key in out:
            raise InputError(
                [item(["body", key], f"duplicate key {preview(key)} in a JSON object: give "
                      "each key once", "json_invalid", field=key)]
            )  # fmt: skip
        _refuse_values(value, key)
        out[key] = value
    return out


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """:func:`_object` for text that holds no surrogate (raw or escaped): only a duplicate
    key is left to refuse, and :func:`_object` words it."""
    out = dict(pairs)
    if len(out) != len(pairs):
        return _object(pairs)
    return out


# A JSON escape that may give a surrogate (``\udc00``; an escaped backslash before
# ``udc00`` also matches, which only costs the full check).
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


def loads(text: str | bytes) -> Any:
    """JSON as the service reads it: duplicate keys, lone surrogates and NULs in text
    refused (:class:`api.errors.InputError`), not silently kept or taken last.

    Examples
    --------
    >>> loads('{"p0": 80, "name": "G1"}')
    {'p0': 80, 'name': 'G1'}
    >>> loads('{"p0": 80, "p0": 90}')
    Traceback (most recent call last):
    ...
    api.problems.InputError: duplicate key 'p0' in a JSON object: give each key once
    """
    if isinstance(text, bytes | bytearray):
        text = text.decode(json.detect_encoding(text), "surrogatepass")  # as json.loads does
    # Text without a surrogate anywhere needs no check of each string (most of a small
    # body's decoding): its objects are only checked for duplicate keys.
    clean = _SURROGATE.search(text) is None and _SURROGATE_ESCAPE.search(text) is None
    value = json.loads(text, object_pairs_hook=_unique_object if clean else _object)
    if not isinstance(value, dict):
        _refuse_values(value, None)
    return value


#: Notes (warnings) a response carries at most, each at most this long.
MAX_NOTES = 20
MAX_NOTE = 400


def _too_many(loc: list[str | int], what: str, n: int, limit: int, setting: str) -> InputError:
    return InputError(
        [item(loc, f"{n} {what} are more than the limit of {limit} (raise {env_name(setting)})",
              "too_long", field=str(loc[-1]))]
    )  # fmt: skip


def count_json(data: Any, settings: Settings) -> None:
    """The counts that make validation expensive, checked on the raw body first: events,
    and keys of each generator row (extra columns are ignored, but each costs work)."""
    if not isinstance(data, dict):
        return
    events = data.get("events")
    if isinstance(events, list) and len(events) > settings.max_events:
        raise _too_many(["body", "events"], "events", len(events), settings.max_events,
                        "max_events")  # fmt: skip
    rows = data.get("generators")
    if isinstance(rows, list):
        for k, row in enumerate(rows):
            if isinstance(row, dict) and len(row) > settings.max_columns:
                raise _too_many(["body", "generators", k], "keys of a generator row", len(row),
                                settings.max_columns, "max_columns")  # fmt: skip


def count_csv(data: bytes, settings: Settings) -> None:
    """The columns of an uploaded table, counted on its header line before it is parsed."""
    for line in data.split(b"\n", 4096):
        stripped = line.strip()
        if stripped and not stripped.startswith(b"#"):
            n = stripped.count(b",") + 1
            if n > settings.max_columns:
                raise _too_many(["body", "table"], "columns", n, settings.max_columns,
                                "max_columns")  # fmt: skip
            return


def _refuse_nul(data: bytes, field: str) -> None:
    """A NUL byte in an uploaded CSV ends its cell for the parser: refused, not truncated."""
    at = data.find(b"\x00")
    if at >= 0:
        line = data.count(b"\n", 0, at) + 1
        raise InputError(
            [item(["body", field], f"the uploaded {field} has a NUL byte on line {line}; "
                  "a CSV table holds text only", "value_error", field=field)]
        )  # fmt: skip


@dataclass
class ParsedScenario:
    """A validated scenario and what is needed to report on it."""

    scenario: Scenario
    source: Source
    names: list[str]
    warnings: list[str] = field(default_factory=list)
    estimator: str | None = None
    initial_run: str | None = None


@dataclass
class RawInput:
    """The request body, read on the event loop, parsed later in a thread."""

    source: Source
    json_body: Any = None
    table: bytes | None = None
    #: A MATPOWER/PGLib ``.m`` case uploaded as the multipart field ``case``.
    case: bytes | None = None
    filename: str | None = None
    fields: dict[str, str] = field(default_factory=dict)
    profile: bytes | None = None
    #: ``POST /v1/simulations``: the run to continue (a key beside the scenario, not in it).
    initial_run: str | None = None
    #: The digest of the body's bytes in the runtime's content cache (None: not kept).
    key: bytes | None = None
    #: The parse of identical bytes, found in that cache (then nothing is parsed again).
    parsed: ParsedScenario | None = None
    #: A JSON body read but not decoded (:func:`decode_json` runs where it is answered).
    body: bytes | None = None


async def read_request(
    request: Request, *, simulation: bool, cache: ContentCache | None = None,
    decode: bool = True,
) -> RawInput:  # fmt: skip
    """Read a JSON body or a multipart upload (no validation yet).

    With ``cache``, a body whose bytes were parsed before comes back with that parse
    (``parsed``) and is not decoded again; otherwise its ``key`` is where its parse goes.
    Without ``decode``, a JSON body comes back as its bytes (``body``) with its key.
    """
    kind = b"simulation" if simulation else b"equilibrium"
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        allowed = SimulationTableUpload if simulation else TableUpload
        form = await request.form(max_files=3, max_fields=len(allowed.model_fields) + 2)
        table: bytes | None = None
        case: bytes | None = None
        profile: bytes | None = None
        filename = None
        fields: dict[str, str] = {}
        for key, value in form.multi_items():
            if key == "profile" and simulation:
                profile = await value.read() if isinstance(value, UploadFile) else value.encode("utf-8")
            elif key in ("table", "case"):
                if isinstance(value, UploadFile):
                    data = await value.read()
                    filename = value.filename
                else:
                    data = value.encode("utf-8")
                if key == "table":
                    table = data
                else:
                    case = data
            elif isinstance(value, UploadFile):
                raise InputError(
                    [item(["body", key], "must be a text field, not a file", "string_type",
                          field=key)]
                )  # fmt: skip
            elif value != "":
                fields[key] = value
        await form.close()
        for key, text in fields.items():
            _refuse_text(text, key, "value", nul=True)
        for key, data in (("table", table), ("case", case), ("profile", profile)):
            if data is not None:
                _refuse_nul(data, key)
        if table is None and case is None:
            raise InputError(
                [item(["body", "table"], "Field required: upload the CSV table as `table` (or "
                      "a MATPOWER .m case as `case`)", "missing", field="table")]
            )  # fmt: skip
        if table is not None and case is not None:
            raise InputError(
                [item(["body", "case"], "upload either a CSV table (`table`) or a MATPOWER .m "
                      "case (`case`), not both", "value_error", field="case")]
            )  # fmt: skip
        key = None
        if cache is not None:
            named = json.dumps([filename, sorted(fields.items())], ensure_ascii=True)
            upload = b"T" + table if table is not None else b"C" + (case or b"")
            key = cache.key(b"form", kind, upload, b"-" if profile is None else b"+" + profile,
                            named.encode("ascii"))  # fmt: skip
            hit = cache.get(key, "parsed")
            if hit is not None:
                return RawInput("form", key=key, parsed=hit)
        initial_run = fields.pop("initial_run", None) if simulation else None
        return RawInput("form", table=table, case=case, filename=filename, fields=fields,
                        profile=profile, initial_run=_run_id(initial_run, ["body", "initial_run"]),
                        key=key)  # fmt: skip
    if ctype == "application/json" or ctype.endswith("+json") or ctype == "":
        raw = await request.body()
        if not raw.strip():
            raise InputError([item(["body"], "Field required: a JSON scenario body", "missing")])
        key = None if cache is None else cache.key(b"json", kind, raw)
        if not decode:
            return RawInput("json", key=key, body=raw)
        hit = None if cache is None else cache.get(key, "parsed")
        if hit is not None:
            return RawInput("json", key=key, parsed=hit)
        # A 4 MB body: not on the event loop.
        return await run_in_threadpool(decode_json, raw, simulation, key)
    raise HTTPException(
        415,
        "send a JSON scenario (application/json) or a CSV table upload (multipart/form-data)",
    )


def decode_json(raw: bytes, simulation: bool, key: bytes | None = None) -> RawInput:
    """A JSON body decoded (:func:`loads`), ``initial_run`` taken out of a run's body;
    :class:`api.errors.InputError` for text that is no JSON object of the service.

    Examples
    --------
    >>> decode_json(b'{"p0": 80}', simulation=False).json_body
    {'p0': 80}
    >>> decode_json(b'{"p0": 80', simulation=False)
    Traceback (most recent call last):
    ...
    api.problems.InputError: JSON decode error: Expecting ',' delimiter
    """
    try:
        data = loads(raw)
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
    initial_run = None
    if simulation and isinstance(data, dict) and "initial_run" in data:
        data = dict(data)
        initial_run = _run_id(data.pop("initial_run"), ["body", "initial_run"])
    return RawInput("json", json_body=data, initial_run=initial_run, key=key)


def _run_id(value: Any, loc: list[str | int]) -> str | None:
    """A run id given as ``initial_run`` (text of at most 64 characters), or None."""
    if value is None:
        return None
    if not isinstance(value, str) or not 0 < len(value) <= 64:
        raise InputError(
            [item(loc, f"initial_run = {value!r} is not a run id", "value_error", field="initial_run")]
        )
    return value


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
    scenario: Scenario,
    source: Source,
    settings: Settings,
    simulation: bool = False,
    upload: str = "table",
) -> None:
    limit, _ = _unit_limit(settings, simulation)
    if scenario.n_players > limit:
        loc = ["body", upload] if source == "form" else (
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
    errors = []
    sim = scenario.simulation
    where = ["body"] if source == "form" else ["body", "simulation"]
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
    count_json(data, settings)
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
    names = [row.name.strip() for row in model.generators or []]
    # The table's check warns about extra columns: those warnings go into the response.
    with _WARNINGS_LOCK, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ExtraColumnsWarning)
        try:
            scenario = load_scenario(model)
        except DispatchError as exc:
            raise _dispatch_failure(exc, "json", names) from None
    notes = _notes(caught)
    _check_limits(scenario, "json", settings, simulation)
    return ParsedScenario(scenario, "json", list(scenario.names), notes, initial_run=raw.initial_run)


def _notes(caught: list[warnings.WarningMessage]) -> list[str]:
    """The extra-column notes of a table check; other warnings are passed on."""
    notes = []
    for w in caught:
        if issubclass(w.category, ExtraColumnsWarning):
            notes.append(str(w.message))
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return _bounded_notes(notes)


def _bounded_notes(notes: list[str]) -> list[str]:
    """At most :data:`MAX_NOTES` notes of at most :data:`MAX_NOTE` characters each."""
    out = [n if len(n) <= MAX_NOTE else f"{n[: MAX_NOTE - 1]}…" for n in notes[:MAX_NOTES]]
    if len(notes) > MAX_NOTES:
        out.append(f"… and {len(notes) - MAX_NOTES} more notes")
    return out


# Form fields given as text: the others are numbers or JSON objects in their text.
_TEXT_FIELDS = ("name", "estimator", "line_limits")
_JSON_FIELDS = ("controller", "graph", "events")


def _form_value(key: str, text: str) -> Any:
    """A form field's value: text, a JSON object, or a number (else the text, for the
    schema to refuse with the field's name)."""
    if key in _TEXT_FIELDS:
        return text
    try:
        value = loads(text)
    except (ValueError, RecursionError) as exc:
        if key in _JSON_FIELDS:
            reason = exc.msg if isinstance(exc, json.JSONDecodeError) else str(exc)
            raise InputError(
                [item(["body", key], f"JSON decode error: {reason}", "json_invalid", field=key)]
            ) from None
        return text
    if key in _JSON_FIELDS or (isinstance(value, (int, float)) and not isinstance(value, bool)):
        return value
    return text


def _from_form(raw: RawInput, settings: Settings, simulation: bool) -> ParsedScenario:
    upload = SimulationTableUpload if simulation else TableUpload
    known = [k for k in upload.model_fields if k not in ("table", "case", "profile")]
    unknown = [k for k in raw.fields if k not in known]
    if unknown:
        raise InputError(
            [
                item(["body", k], f"unknown form field {k!r}; this endpoint takes table, "
                     f"{', '.join(known)}", "extra_forbidden", field=k)
                for k in unknown
            ]
        )  # fmt: skip
    values = {k: _form_value(k, v) for k, v in raw.fields.items()}
    if raw.case is not None:
        return _from_case(raw, values, settings, simulation)
    assert raw.table is not None
    count_csv(raw.table, settings)
    count_json({"events": values.get("events")}, settings)
    with _WARNINGS_LOCK, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            table = read_table(raw.table)
        except DispatchError as exc:
            raise _dispatch_failure(exc, "form", _csv_names(raw.table)) from None
    notes = _bounded_notes([str(w.message) for w in caught])
    names = [str(n) for n in table.index]
    if len(table) > _unit_limit(settings, simulation)[0]:
        raise _too_many_units(len(table), ["body", "table"], settings, simulation)
    if "name" not in values and raw.filename:
        values["name"] = raw.filename.rsplit("/", 1)[-1].rsplit(".", 1)[0][:200] or "upload"
    values.setdefault("name", "upload")
    if raw.profile is not None:
        values["profile"] = raw.profile  # CSV bytes: load_scenario reads them as a profile
    estimator = values.pop("estimator", None)
    if estimator is not None:
        controller = values.get("controller")
        if isinstance(controller, dict):
            controller["estimator"] = estimator
            estimator = None
        else:  # no controller: the estimator of the automatic gains, checked now
            try:
                validated(ControllerSection, {"estimator": estimator}, at=["controller"])
            except DispatchError as exc:
                raise InputError(
                    [item(["body", "estimator"], str(exc), "gain_error", field=exc.field)]
                ) from None
    try:  # the other form fields are load_scenario's keyword overrides by name
        scenario = load_scenario(table, **values)
    except DispatchError as exc:
        raise _dispatch_failure(exc, "form", names) from None
    _check_limits(scenario, "form", settings, simulation)
    return ParsedScenario(scenario, "form", names, notes, estimator, raw.initial_run)


#: The file name an uploaded case is read from: the client's name never becomes a path.
_CASE_FILE = "upload.m"


def _case_item(exc: DispatchError, folder: str, filename: str | None) -> dict[str, Any]:
    """The 422 item of a case that cannot be read, naming the upload, not the temporary file."""
    shown = preview(filename or _CASE_FILE)
    at_file = exc.field is not None and folder in exc.field  # the reader names the file read
    text = exc.reason if at_file else str(exc)
    reason = text.replace(str(Path(folder) / _CASE_FILE), shown).replace(folder, "")
    field = "case" if at_file or exc.field is None else exc.field
    return item(["body", "case"], f"the uploaded case {shown}: {reason}", "case_error",
                field=field, generator=exc.generator)  # fmt: skip


def _from_case(
    raw: RawInput, values: dict[str, Any], settings: Settings, simulation: bool
) -> ParsedScenario:
    """A MATPOWER/PGLib ``.m`` upload, read as :func:`dispatch.load_scenario` reads a
    ``.m`` path (its ratings with it), with the form fields as keyword overrides."""
    assert raw.case is not None
    if len(raw.case) > settings.max_case_bytes:
        raise InputError(
            [item(["body", "case"], f"the uploaded case has {len(raw.case):,} bytes, more than "
                  f"the limit of {settings.max_case_bytes:,} (raise "
                  f"{env_name('max_case_bytes')})", "too_large", field="case")]
        )  # fmt: skip
    if raw.profile is not None:
        values["profile"] = raw.profile
    estimator = values.pop("estimator", None)
    if estimator is not None:
        controller = values.setdefault("controller", {})
        if isinstance(controller, dict):
            controller["estimator"] = estimator
    with tempfile.TemporaryDirectory(prefix="dispatch-case-") as folder:
        path = Path(folder) / _CASE_FILE
        path.write_bytes(raw.case)
        with _WARNINGS_LOCK, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                scenario = load_scenario(path, **values)
            except DispatchError as exc:
                raise InputError([_case_item(exc, folder, raw.filename)]) from None
    notes = _bounded_notes([str(w.message) for w in caught])
    _check_limits(scenario, "form", settings, simulation, upload="case")
    return ParsedScenario(scenario, "form", list(scenario.names), notes, None, raw.initial_run)


def parse_scenario(raw: RawInput, settings: Settings, *, simulation: bool) -> ParsedScenario:
    """Validate a read request into a scenario (blocking: run it in a thread)."""
    if raw.source == "json":
        return _from_json(raw, settings, simulation)
    return _from_form(raw, settings, simulation)
