"""``/v1/simulations``: stored simulation runs, their trajectories and plots.

Each run belongs to the API key that created it (on a server with keys): other
keys get 404 for it, admin keys see every run. A run is stored only after its
check (the equilibrium, computed by a worker) passed; a run whose outcome
could not be stored is answered 503, never as finished.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
from collections.abc import Awaitable
from concurrent.futures import Future
from dataclasses import replace
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from dispatch import DispatchError
from dispatch.events import Conditions, schedule
from dispatch.model.table import NAME_MAX_LENGTH, preview
from dispatch.result import jsonable

from ..deps import KEY_SECURITY, Caller, CallerDep, RuntimeDep, context
from ..errors import InputError, dispatch_error_item, item
from ..inputs import RawInput, decode_json, read_request
from ..limits import (
    check_equilibrium_cost,
    check_events,
    check_simulation,
    check_simulation_cost,
    describe,
)
from ..openapi import request_body
from ..results import TrajectoryLayout
from ..runtime import NewRun, Runtime, wait_future
from ..schemas import (
    Message,
    PlotKind,
    ScenarioCreate,
    SimulationPublic,
    SimulationsPublic,
    SimulationSummary,
    SimulationTableUpload,
    Status,
    TrajectoriesPublic,
    run_json,
    run_links,
)
from ..settings import env_name
from ..store import RunRecord
from ..trajectories import Selection, count_rows, csv_pieces, json_pieces
from .equilibrium import ERRORS, job_error, parse, solve_once

router = APIRouter(prefix="/v1/simulations", tags=["simulations"])
T = TypeVar("T")

NOT_FOUND = {404: {"model": Message, "description": "No run with this id (for this key)."}}
UNAVAILABLE = {503: ERRORS[503]}
#: Units named in a message, at most.
_LISTED = 10
NOT_READY = {409: {"model": Message, "description": "The run has not succeeded (yet)."}}


# ------------------------------------------------------------------------- helpers
def _root(request: Request) -> str:
    return str(request.scope.get("root_path", ""))


def _links(request: Request, record: RunRecord) -> dict[str, Any]:
    return run_links(record, _root(request))


def _answer(body: bytes, status_code: int = 200, **headers: str) -> Response:
    """A run's JSON (:func:`api.schemas.run_json`), written once: a returned model would be
    validated and encoded again."""
    return Response(body, status_code=status_code, headers=headers,
                    media_type="application/json")  # fmt: skip


def _summary(request: Request, record: RunRecord) -> SimulationSummary:
    return SimulationSummary(
        id=record.id,
        status=record.status,  # type: ignore[arg-type]
        created_at=record.created_at,
        started_at=record.started_at,
        finished_at=record.finished_at,
        scenario_name=record.scenario_name,
        n_units=record.n_units,
        converged=(record.result or {}).get("converged"),
        error=(record.error or {}).get("message"),
        links=_links(request, record),
    )


def _known(runtime: Runtime, record: RunRecord) -> RunRecord:
    """A listed run as it stands: failed if its outcome could not be stored (the store,
    which could not be written, still says running)."""
    lost = runtime.unstored(record.id)
    if lost is None or record.status not in ("queued", "running"):
        return record
    message = f"the run finished but its outcome could not be stored: {lost}"
    return replace(record, status="failed", error={"kind": "storage", "message": message,
                                                   "detail": []})  # fmt: skip


def _get(runtime: Runtime, run_id: str, caller: Caller) -> RunRecord:
    record = runtime.require_store().get(run_id, caller.sees) if len(run_id) <= 64 else None
    if record is None:
        raise HTTPException(404, f"no simulation run {preview(run_id)}")
    _stored(runtime, record.id)
    return record


def _stored(runtime: Runtime, run_id: str) -> None:
    """503 for a run whose outcome could not be stored (the store still says running)."""
    lost = runtime.unstored(run_id)
    if lost is not None:
        raise HTTPException(
            503, f"run {run_id} finished but its outcome could not be stored: {lost}",
            headers={"Retry-After": str(runtime.settings.retry_after_s)},
        )  # fmt: skip


def _succeeded(record: RunRecord) -> None:
    if record.status != "succeeded":
        raise HTTPException(
            409, f"run {record.id} is {record.status}; its results exist once it has succeeded"
        )


def _initial_state(runtime: Runtime, parsed: Any, caller: Caller) -> dict[str, Any] | None:
    """The final state of the run named by ``initial_run``, checked against the scenario."""
    run_id = parsed.initial_run
    if run_id is None:
        return None
    loc = ["body", "initial_run"]
    record = runtime.require_store().get(run_id, caller.sees) if len(run_id) <= 64 else None
    if record is None:
        raise InputError(
            [item(loc, f"no simulation run {run_id!r}", "value_error", field="initial_run")]
        )
    final = (record.result or {}).get("final_state") if record.status == "succeeded" else None
    if final is None:
        raise InputError([item(loc, f"run {run_id} is {record.status}; a run continues only from a "
                               "succeeded one", "value_error", field="initial_run")])  # fmt: skip
    if list(final["names"]) != list(parsed.scenario.names):
        raise InputError([item(loc, f"run {run_id} has units {', '.join(final['names'])}; this "
                               f"scenario {', '.join(parsed.scenario.names)}", "value_error",
                               field="initial_run")])  # fmt: skip
    scenario = parsed.scenario
    horizon = scenario.simulation.horizon_s
    if scenario.varies and final.get("conditions") is not None:
        try:  # the events against the continued run, before it is queued
            base = Conditions.from_dict(final["conditions"], scenario.names)
            end = None if horizon is None else final["time_s"] + horizon
            schedule(scenario.names, base, scenario.events, scenario.profile, final["time_s"], end,
                     Conditions.of_table(scenario.generators).demand_mw)  # fmt: skip
        except DispatchError as exc:
            raise InputError(
                [dispatch_error_item(exc, source=parsed.source, names=parsed.names)]
            ) from None
    return final


def _run_job(runtime: Runtime, **what: Any) -> dict[str, Any]:
    """A run worker's job (:func:`api.worker.run_simulation`): ``what`` and the limits."""
    settings = runtime.settings
    return {
        **what,
        "max_horizon_s": settings.max_horizon_s,
        "timeout_s": settings.run_timeout_s,
        "horizon_setting": env_name("max_horizon_s"),
        "timeout_setting": env_name("run_timeout_s"),
    }


def _run_options(
    source: str, estimator: Any, warnings: list[Any], cost: Any, initial_run: str | None,
    initial: dict[str, Any] | None,
) -> dict[str, Any]:  # fmt: skip
    """The options stored with a run (how it was given, its estimate, what it continues)."""
    return {"source": source, "estimator": estimator, "warnings": warnings,
            "estimate": describe(cost), "initial_run": initial_run, "initial": initial}  # fmt: skip


def _prepare(runtime: Runtime, raw: RawInput, caller: Caller) -> NewRun:
    """The run of a request, checked: parsed by the server for an upload or a body that
    continues a run, by a request worker for any other JSON body (:func:`_prepare_json`).
    It may wait for a request worker and for the store: not on the event loop."""
    if raw.body is not None:
        prepared = _prepare_json(runtime, raw, caller)
        if prepared is not None:
            return prepared
        # A body that continues a run: decoded and checked here, where the store is.
        hit = runtime.cache.get(raw.key, "parsed")
        raw = RawInput("json", key=raw.key, parsed=hit) if hit is not None else decode_json(
            raw.body, simulation=True, key=raw.key)  # fmt: skip
    settings = runtime.settings
    parsed = parse(raw, runtime, simulation=True)
    # Identical bytes were checked before: their estimate and stored body are kept.
    checked = runtime.cache.get(raw.key, "run")
    if checked is None:
        check_events(parsed)
    warm = _initial_state(runtime, parsed, caller)
    _, cost = check_simulation(parsed, settings, runtime.memory_headroom_bytes(),
                               None if checked is None else checked[0])  # fmt: skip
    # The check before the run is stored: infeasible input fails here (422).
    initial = {"equilibrium": solve_once(runtime, raw, parsed, "check of the run")}
    if checked is None:
        checked = (cost, jsonable(parsed.scenario.to_dict()))
        runtime.cache.put(raw.key, "run", checked)
    body = checked[1]
    options = _run_options(parsed.source, parsed.estimator, parsed.warnings, cost,
                           parsed.initial_run, warm)  # fmt: skip
    job = _run_job(runtime, scenario=parsed.scenario, initial=warm, estimator=parsed.estimator,
                   source=parsed.source, names=parsed.names)  # fmt: skip
    return NewRun(body, options, parsed.scenario.name, parsed.scenario.n_players, initial, job,
                  caller.owner)  # fmt: skip


def _prepare_json(runtime: Runtime, raw: RawInput, caller: Caller) -> NewRun | None:
    """A JSON body's run, checked by a request worker (:func:`api.worker.prepare_simulation`
    decodes, validates, checks and solves it) once for identical bytes (later copies:
    :func:`_checked_before`), and parsed again by the run worker: the server parses
    nothing. None for a body that continues a run (``initial_run``)."""
    assert raw.body is not None
    if b"initial_run" in raw.body:  # the worker would find it too, after a round trip
        return None
    job = {"body": raw.body, "settings": runtime.job_settings,
           "headroom": runtime.memory_headroom_bytes()}  # fmt: skip
    checked = runtime.compute("prepare_simulation", job, label="check of a run's JSON body")
    if "error" in checked:
        raise job_error(checked["error"], runtime, "check of the run")
    if "initial_run" in checked:  # spelled with escapes: not found in the bytes
        return None
    runtime.cache.put(raw.key, "prepared", checked)
    return _json_run(runtime, raw, caller, checked)


def _checked_before(runtime: Runtime, raw: RawInput, caller: Caller) -> NewRun | None:
    """The run of a JSON body whose identical bytes were checked before, its costs checked
    against the server's limits now; None for any other body. Nothing here waits: the
    event loop calls it. (Only a body that continues no run is kept as checked.)"""
    if raw.body is None:
        return None
    checked = runtime.cache.get(raw.key, "prepared")
    if checked is None:
        return None
    settings, headroom = runtime.settings, runtime.memory_headroom_bytes()
    first, cost = checked["costs"]
    check_equilibrium_cost(first, settings, headroom)
    check_simulation_cost(cost, settings, headroom)
    return _json_run(runtime, raw, caller, checked)


def _json_run(runtime: Runtime, raw: RawInput, caller: Caller, checked: dict[str, Any]) -> NewRun:
    """The run of a JSON body as its request worker checked it (``checked``)."""
    options = _run_options("json", None, checked["warnings"], checked["costs"][1], None, None)
    job = _run_job(runtime, body=raw.body, settings=runtime.job_settings, initial=None,
                   estimator=None, source="json", names=checked["names"])  # fmt: skip
    initial = {"equilibrium": dict(checked["equilibrium"])}
    return NewRun(checked["scenario"], options, checked["name"], checked["n_units"], initial,
                  job, caller.owner)  # fmt: skip


# -------------------------------------------------------------------------- routes
@router.post(
    "",
    status_code=201,
    response_model=SimulationPublic,
    summary="Start a simulation run",
    description="Post a scenario as JSON (with optional `graph`, `controller`, "
    "`simulation`, `events` and `profile` sections, and beside them `initial_run`: the id of "
    "a succeeded run to continue from its final state, nothing reset) or upload a CSV table as the multipart field `table` with optional form "
    "fields `p0`, `a`, `horizon_s`, `samples`, `estimator`, `controller`, `graph` and "
    "`events` (the last three as JSON text), `initial_run`, and a demand profile as the CSV "
    "file `profile`. The server waits up to `wait_s` for the "
    "run: 201 with the finished run, else 202 with a `Location` to poll. Input errors "
    "found before the answer give 422 and store nothing, and so does a run whose "
    "estimated cost exceeds the server's limits.",
    responses={
        **ERRORS,
        201: {"description": "The run finished (succeeded or failed) within `wait_s`."},
        202: {"model": SimulationPublic, "description": "The run is queued or running."},
        404: {"model": Message, "description": "The run was deleted while the request waited."},
        429: {"model": Message, "description": "Too many runs in progress; see Retry-After."},
    },
    openapi_extra={**request_body(ScenarioCreate, SimulationTableUpload), **KEY_SECURITY},
)
async def create_simulation(request: Request) -> Response:
    runtime, caller = await context(request)
    settings = runtime.settings
    retry = {"Retry-After": str(settings.retry_after_s)}
    if runtime.closing.is_set():
        raise HTTPException(503, runtime.stopping_message(), headers=retry)
    if not runtime.reserve():
        raise HTTPException(
            429,
            f"{settings.max_concurrent_runs} runs are in progress; retry later "
            f"(raise {env_name('max_concurrent_runs')})",
            headers={"Retry-After": str(settings.retry_after_s)},
        )
    try:
        # A JSON body is decoded and checked by a request worker: the server reads it.
        raw = await read_request(request, simulation=True, cache=runtime.cache, decode=False)
        stored, future = await _start(runtime, raw, caller)
    except BaseException:
        runtime.release()
        raise
    # From here the slot is the run's, whether it was stored or not.
    await wait_future(future, settings.wait_s, runtime.closed())
    if not future.done():
        await wait_future(stored, None, runtime.closed())
    if not stored.done():
        raise HTTPException(503, runtime.stopping_message(), headers=retry)
    record = stored.result()  # the check's error (4xx), or the store's (503)
    if runtime.closing.is_set() and not future.done():
        raise HTTPException(503, runtime.stopping_message(record.id), headers=retry)
    lost = runtime.unstored(record.id)
    if lost is not None:
        raise HTTPException(
            503, f"run {record.id} finished but its outcome could not be stored: {lost}",
            headers={"Retry-After": str(settings.retry_after_s)},
        )  # fmt: skip
    # A run that finished is answered with what was stored, as encoded then: not read back.
    done = future.done() and not future.cancelled() and future.exception() is None
    finished = future.result() if done else None
    if finished is not None and finished.error_kind != "input" and not _root(request):
        return _answer(finished.public, 201, Location=f"/v1/simulations/{record.id}")
    store = runtime.require_store()
    current = await run_in_threadpool(store.get, record.id)
    if current is None:
        raise HTTPException(404, f"run {record.id} was deleted meanwhile")
    error = current.error or {}
    if current.status == "failed" and error.get("kind") == "input":
        await run_in_threadpool(store.delete, current.id)
        raise InputError(
            error.get("detail") or [item(["body"], error.get("message", ""), "value_error")]
        )
    return _answer(run_json(current, _root(request)),
                   201 if current.status in ("succeeded", "failed") else 202,
                   Location=_links(request, current)["self"])  # fmt: skip


async def _start(
    runtime: Runtime, raw: RawInput, caller: Caller
) -> tuple[Future[RunRecord], Future[Any]]:
    """Check the run of ``raw``, store it and start it: the future of its record and the
    future of the run (:meth:`api.runtime.Runtime.start_run`).

    A free runner thread checks, stores and runs it; when none is free, a thread of the
    pool checks and stores it and the run waits for a runner. The check holds one of
    the places of requests being parsed and computed, unless the same bytes were
    checked before (then only their costs are checked, here).
    """
    new = _checked_before(runtime, raw, caller)
    if new is not None:
        started = runtime.start_run(lambda: new)
        return started or await run_in_threadpool(runtime.submit_run, new)
    give_back = await runtime.take_place()

    def checked() -> NewRun:
        try:
            return _prepare(runtime, raw, caller)
        finally:
            give_back()

    started = runtime.start_run(checked)
    if started is not None:
        return started
    try:
        return await run_in_threadpool(lambda: runtime.submit_run(_prepare(runtime, raw, caller)))
    finally:
        give_back()


async def _unless_gone(request: Request, work: Awaitable[T]) -> T | None:
    """``work``'s value, or None as soon as the client disconnects."""

    async def gone() -> None:
        while (await request.receive())["type"] != "http.disconnect":
            pass

    task = asyncio.ensure_future(work)
    watch = asyncio.ensure_future(gone())
    try:
        await asyncio.wait({task, watch}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        watch.cancel()
    if task.done():
        return task.result()
    task.cancel()
    return None


def _cursor(value: str | None) -> int | None:
    """The ``seq`` of a listing cursor; 422 for anything this listing did not give."""
    if value is None:
        return None
    try:
        text = base64.urlsafe_b64decode(value.encode("ascii") + b"==").decode("ascii")
        kind, number = text.split(":", 1)
        # A seq is a positive 64-bit integer: anything longer cannot be one (and would
        # overflow the database's integers).
        if kind != "seq" or not (number.isascii() and number.isdigit()) or len(number) > 18:
            raise ValueError(kind)
        return int(number)
    except (ValueError, UnicodeError, binascii.Error):
        raise InputError(
            [item(["query", "cursor"], "not a cursor given by this listing", "value_error",
                  field="cursor")]
        ) from None  # fmt: skip


def _encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"seq:{seq}".encode("ascii")).decode("ascii").rstrip("=")


@router.get(
    "",
    response_model=SimulationsPublic,
    summary="List runs, newest first",
    responses={401: ERRORS[401], 422: ERRORS[422], **UNAVAILABLE},
)
def list_simulations(
    request: Request,
    runtime: RuntimeDep,
    caller: CallerDep,
    limit: Annotated[int | None, Query(ge=1, le=10_000, description="Page size.")] = None,
    offset: Annotated[int, Query(ge=0, le=10**9, description="Runs to skip.")] = 0,
    cursor: Annotated[
        str | None, Query(max_length=200, description="`next_cursor` of the previous page.")
    ] = None,
    status: Annotated[Status | None, Query(description="Only runs in this status.")] = None,
) -> SimulationsPublic:
    settings = runtime.settings
    size = min(limit or settings.page_size, settings.max_page_size)
    before = _cursor(cursor)
    rows, total, more = runtime.require_store().page(
        limit=size, offset=offset, before_seq=before, status=status, owner=caller.sees
    )
    return SimulationsPublic(
        data=[_summary(request, _known(runtime, r)) for r in rows],
        count=total,
        limit=size,
        offset=offset,
        next_cursor=_encode_cursor(rows[-1].seq) if more and rows else None,
    )


@router.get(
    "/{run_id}",
    response_model=SimulationPublic,
    summary="A run: status, equilibrium, final dispatch, gains, diagnostics, stability",
    responses={**NOT_FOUND, 401: ERRORS[401], **UNAVAILABLE},
    openapi_extra=KEY_SECURITY,
)
async def get_simulation(request: Request, run_id: str) -> Response:
    runtime, caller = await context(request)
    root, store = _root(request), runtime.store
    if store is not None and not root and len(run_id) <= 64:
        # A finished run's JSON as stored, read here if the store answers without waiting.
        public = store.public_at_once(run_id, caller.sees)
        if public is not None:
            return _answer(public)
    return await run_in_threadpool(_simulation, runtime, caller, run_id, root)


def _simulation(runtime: Runtime, caller: Caller, run_id: str, root: str) -> Response:
    # A finished run is answered with the JSON stored when it finished (under the root
    # path "": another root path encodes it anew).
    found = runtime.require_store().get_public(run_id, caller.sees) if len(run_id) <= 64 else None
    if found is None:
        raise HTTPException(404, f"no simulation run {preview(run_id)}")
    _stored(runtime, run_id)
    if isinstance(found, bytes) and not root:
        return _answer(found)
    record = found if isinstance(found, RunRecord) else _get(runtime, run_id, caller)
    return _answer(run_json(record, root))


@router.delete(
    "/{run_id}",
    status_code=204,
    summary="Delete a run with its trajectories and plots",
    responses={**NOT_FOUND, 401: ERRORS[401], **UNAVAILABLE},
)
def delete_simulation(runtime: RuntimeDep, caller: CallerDep, run_id: str) -> Response:
    record = runtime.require_store().get(run_id, caller.sees) if len(run_id) <= 64 else None
    if record is None:
        raise HTTPException(404, f"no simulation run {preview(run_id)}")
    future = runtime.future(run_id)
    if future is not None:
        future.cancel()  # a queued run never starts; a running one is discarded when done
    if not runtime.require_store().delete(run_id, caller.sees):
        raise HTTPException(404, f"no simulation run {preview(run_id)}")
    return Response(status_code=204)


def _select_samples(n: int, every: int | None, max_samples: int | None) -> np.ndarray:
    index = np.arange(n)
    if every is not None and every > 1:
        index = np.union1d(index[::every], [n - 1])
    if max_samples is not None and index.size > max_samples:
        picks = np.unique(np.round(np.linspace(0, index.size - 1, max_samples)).astype(int))
        index = index[picks]
    return index


def _variables(requested: list[str], available: list[str]) -> list[str]:
    chosen: list[str] = []
    for name in requested:
        matches = (
            [name] if name in available else [c for c in available if c.startswith(f"{name}_")]
        )
        if not matches:
            raise InputError(
                [item(["query", "variable"], f"unknown variable {preview(name)}; available: "
                      f"{', '.join(available)}", "value_error", field="variable")]
            )  # fmt: skip
        chosen.extend(m for m in matches if m not in chosen)
    return chosen


def _wants_csv(request: Request, fmt: str | None) -> bool:
    if fmt is not None:
        return fmt == "csv"
    accept = request.headers.get("accept", "").lower()
    return "text/csv" in accept and not accept.strip().startswith("application/json")


@router.get(
    "/{run_id}/trajectories",
    response_model=TrajectoriesPublic,
    summary="Trajectories of a run, as JSON columns or CSV",
    description="Tidy rows (one per time sample and unit). `format=csv` or "
    "`Accept: text/csv` gives CSV. Filter with `unit=` and `variable=` (both repeatable; a "
    "variable's base name selects its numbered columns); thin with `every=k` (every k-th "
    "sample) or `max_samples=m` (at most m evenly spread samples); the first and the last "
    "sample are always kept. Page a long run with `offset` and `limit` (selected samples; "
    "`next_offset` gives the next page); CSV is streamed in pieces.",
    responses={
        200: {
            "content": {"text/csv": {"schema": {"type": "string"}}},
            "description": "The trajectories.",
        },
        **NOT_FOUND,
        **NOT_READY,
        401: ERRORS[401],
        422: ERRORS[422],
        **UNAVAILABLE,
    },
)
def get_trajectories(
    request: Request,
    runtime: RuntimeDep,
    caller: CallerDep,
    run_id: str,
    format: Annotated[Literal["json", "csv"] | None, Query(description="Output format.")] = None,
    unit: Annotated[list[str] | None, Query(description="Only these units.")] = None,
    variable: Annotated[list[str] | None, Query(description="Only these variables.")] = None,
    every: Annotated[int | None, Query(ge=1, le=10**9, description="Keep every k-th sample.")] = None,
    max_samples: Annotated[int | None, Query(ge=2, le=10**9, description="At most this many samples.")] = None,
    offset: Annotated[int, Query(ge=0, le=10**9, description="Selected samples to skip.")] = 0,
    limit: Annotated[int | None, Query(ge=1, le=10**9, description="At most this many selected samples (a page).")] = None,
) -> Any:  # fmt: skip
    record = _get(runtime, run_id, caller)
    _succeeded(record)
    store = runtime.require_store()
    stored = store.trajectory_layout(run_id)
    if stored is None:
        raise HTTPException(409, f"run {run_id} has no stored trajectories")
    seq, blob = stored
    key = runtime.layouts.key(blob)
    layout = runtime.layouts.get(key, "layout")
    if layout is None:  # decoded once per stored table (a poll of a long run reads it often)
        layout = TrajectoryLayout.from_bytes(blob)
        runtime.layouts.put(key, "layout", layout)
    units = layout.units
    available = [c for c in layout.columns if c not in ("time_s", "unit")]
    if unit:
        unknown = [u for u in unit if u not in units]
        if unknown:
            listed = ", ".join(units[:_LISTED]) + (", …" if len(units) > _LISTED else "")
            raise InputError(
                [item(["query", "unit"], f"unknown unit {preview(unknown[0])}; units: {listed}",
                      "value_error", field="unit",
                      generator=unknown[0] if len(unknown[0]) <= NAME_MAX_LENGTH else None)]
            )  # fmt: skip
    columns = _variables(variable, available) if variable else available
    selected = _select_samples(len(layout.times), every, max_samples)
    keep = selected[offset : None if limit is None else offset + limit]
    following = offset + keep.size
    next_offset = following if following < selected.size else None
    codes = None if not unit else np.flatnonzero(np.isin(units, unit)).astype(np.int32)
    chosen = [layout.columns.index(c) for c in ("time_s", "unit", *columns)]
    selection = Selection(layout, keep, chosen, codes)

    def fetch(block: int, wanted: list[int]) -> dict[int, bytes]:
        return store.trajectory_block(seq, block, wanted)

    if _wants_csv(request, format):
        headers = {"Content-Disposition": f'attachment; filename="{run_id}-trajectories.csv"'}
        if next_offset is not None:
            headers["X-Next-Offset"] = str(next_offset)
        return StreamingResponse(
            csv_pieces(selection, fetch), media_type="text/csv; charset=utf-8", headers=headers
        )
    head = {
        "run_id": run_id,
        "rows": count_rows(selection, fetch),
        "samples": int(keep.size),
        "offset": offset,
        "next_offset": next_offset,
        "total_samples": int(selected.size),
        "units": [u for u in units if not unit or u in unit],
        "variables": columns,
    }
    return StreamingResponse(json_pieces(selection, fetch, head), media_type="application/json")


@router.get(
    "/{run_id}/plots/{kind}.png",
    summary="A plot of a run as PNG",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
              "description": "The plot."},
        404: {"model": Message, "description": "No such run, or the plot does not apply."},
        **NOT_READY,
        401: ERRORS[401],
        429: {"model": Message, "description": "Too many runs and plots in progress; see Retry-After."},
        503: {"model": Message, "description": "The workers are busy or the store is unavailable; see Retry-After."},
    },
)  # fmt: skip
async def get_plot(
    request: Request, runtime: RuntimeDep, caller: CallerDep, run_id: str, kind: PlotKind
) -> Response:
    record = await run_in_threadpool(_get, runtime, run_id, caller)
    _succeeded(record)
    result = record.result or {}
    available = result.get("plots", [])
    if kind not in available:
        raise HTTPException(
            404, f"plot {kind!r} does not apply to this run; available: {', '.join(available)}"
        )
    store = runtime.require_store()
    png = await run_in_threadpool(store.plot, run_id, kind)
    if png is None:
        diagnostics = result.get("diagnostics") or {}
        job = {
            "scenario": record.scenario,
            "gains": result.get("gains"),
            "horizon_s": diagnostics.get("horizon_s"),
            "samples": diagnostics.get("samples"),
            "kind": kind,
            "source": record.options.get("source", "json"),
            "initial": record.options.get("initial"),
        }
        render = runtime.render(run_id, kind, job)
        if render is None:
            settings = runtime.settings
            raise HTTPException(
                429, f"{settings.max_concurrent_runs} runs and plots are in progress; retry "
                f"later (raise {env_name('max_concurrent_runs')})",
                headers={"Retry-After": str(settings.retry_after_s)},
            )  # fmt: skip
        try:
            done = await _unless_gone(
                request, wait_future(render.future, runtime.settings.run_timeout_s)
            )
        finally:
            runtime.leave(render)
        if done is None:  # the client left: nobody reads the answer
            return Response(status_code=499)
        future = render.future
        if not done or future.cancelled():
            raise HTTPException(
                503, "the plot is not ready; retry later",
                headers={"Retry-After": str(runtime.settings.retry_after_s)},
            )  # fmt: skip
        outcome = future.result()
        if "png" not in outcome:
            error = outcome["error"]
            if error.get("kind") in ("worker", "cancelled", "internal"):
                raise HTTPException(
                    503, f"the plot could not be rendered: {error['message']}; retry later",
                    headers={"Retry-After": str(runtime.settings.retry_after_s)},
                )  # fmt: skip
            raise HTTPException(409, f"the plot cannot be rendered: {error['message']}")
        png = outcome["png"]
    return Response(png, media_type="image/png")
