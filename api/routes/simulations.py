"""``/v1/simulations``: stored simulation runs, their trajectories and plots."""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Any, Literal

import numpy as np
import pandas as pd
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from dispatch import DispatchError, equilibrium
from dispatch.events import Conditions, schedule

from ..deps import RuntimeDep, require_api_key
from ..errors import (
    InputError,
    dispatch_error_item,
    is_numerical,
    item,
    numerical_item,
    strict_numerics,
)
from ..inputs import RawInput, parse_scenario, read_request
from ..openapi import request_body
from ..results import decode_trajectories, equilibrium_payload, jsonable
from ..runtime import Runtime, wait_future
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
)
from ..store import RunRecord
from .equilibrium import ERRORS

router = APIRouter(prefix="/v1/simulations", tags=["simulations"])

NOT_FOUND = {404: {"model": Message, "description": "No run with this id."}}
NOT_READY = {409: {"model": Message, "description": "The run has not succeeded (yet)."}}


# ------------------------------------------------------------------------- helpers
def _links(request: Request, record: RunRecord) -> dict[str, Any]:
    base = f"{request.scope.get('root_path', '')}/v1/simulations/{record.id}"
    plots = (record.result or {}).get("plots", []) if record.status == "succeeded" else []
    return {
        "self": base,
        "trajectories": f"{base}/trajectories" if record.status == "succeeded" else None,
        "plots": {kind: f"{base}/plots/{kind}.png" for kind in plots},
    }


def _public(request: Request, record: RunRecord) -> SimulationPublic:
    result = record.result or {}
    keys = (
        "equilibrium", "dispatch", "strategies", "multiplier", "price", "converged",
        "time_to_converge_s", "gains", "gains_source", "criterion", "diagnostics", "stability",
        "tracking",
    )  # fmt: skip
    fields = {k: result[k] for k in keys if result.get(k) is not None}
    return SimulationPublic(
        id=record.id,
        status=record.status,  # type: ignore[arg-type]
        created_at=record.created_at,
        started_at=record.started_at,
        finished_at=record.finished_at,
        scenario_name=record.scenario_name,
        n_units=record.n_units,
        scenario=record.scenario,
        error=record.error,
        warnings=record.options.get("warnings", []),
        links=_links(request, record),
        initial_run=record.options.get("initial_run"),
        **fields,
    )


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


def _get(runtime: Runtime, run_id: str) -> RunRecord:
    record = runtime.require_store().get(run_id) if len(run_id) <= 64 else None
    if record is None:
        raise HTTPException(404, f"no simulation run {run_id!r}")
    return record


def _succeeded(record: RunRecord) -> None:
    if record.status != "succeeded":
        raise HTTPException(
            409, f"run {record.id} is {record.status}; its results exist once it has succeeded"
        )


def _initial_state(runtime: Runtime, parsed: Any) -> dict[str, Any] | None:
    """The final state of the run named by ``initial_run``, checked against the scenario."""
    run_id = parsed.initial_run
    if run_id is None:
        return None
    loc = ["body", "initial_run"]
    record = runtime.require_store().get(run_id) if len(run_id) <= 64 else None
    if record is None:
        raise InputError([item(loc, f"no simulation run {run_id!r}", "value_error", field="initial_run")])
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
            raise InputError([dispatch_error_item(exc, source=parsed.source, names=parsed.names)]) from None
    return final


def _check_events(parsed: Any) -> None:
    """Event times against the run (a fresh run starts at 0), so that a bad one is a 422 now."""
    scenario = parsed.scenario
    horizon = scenario.simulation.horizon_s
    if parsed.initial_run is not None or not scenario.events or horizon is None:
        return
    try:
        schedule(scenario.names, Conditions.of_table(scenario.generators), scenario.events,
                 scenario.profile, 0.0, horizon)  # fmt: skip
    except DispatchError as exc:
        raise InputError([dispatch_error_item(exc, source=parsed.source, names=parsed.names)]) from None


def _prepare(runtime: Runtime, raw: RawInput) -> tuple[RunRecord, Any]:
    settings = runtime.settings
    try:
        with strict_numerics():
            parsed = parse_scenario(raw, settings, simulation=True)
            _check_events(parsed)
            warm = _initial_state(runtime, parsed)
            try:
                reference = equilibrium(parsed.scenario)  # infeasible input fails here: 422
            except DispatchError as exc:
                raise InputError(
                    [dispatch_error_item(exc, source=parsed.source, names=parsed.names)]
                ) from None
            initial = {"equilibrium": equilibrium_payload(reference)}
    except Exception as exc:
        if not is_numerical(exc):
            raise
        raise InputError([numerical_item(exc)]) from None
    body = jsonable(parsed.scenario.to_dict())
    options = {
        "source": parsed.source,
        "estimator": parsed.estimator,
        "warnings": parsed.warnings,
        "initial_run": parsed.initial_run,
        "initial": warm,
    }
    job = {
        "scenario": body,
        "initial": warm,
        "estimator": parsed.estimator,
        "source": parsed.source,
        "names": parsed.names,
        "max_horizon_s": settings.max_horizon_s,
        "timeout_s": settings.run_timeout_s,
    }
    return runtime.submit_run(
        body,
        options,
        parsed.scenario.name,
        parsed.scenario.n_players,
        initial,
        job,
    )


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
    "found before the answer give 422 and store nothing.",
    dependencies=[Depends(require_api_key)],
    responses={
        **ERRORS,
        201: {"description": "The run finished (succeeded or failed) within `wait_s`."},
        202: {"model": SimulationPublic, "description": "The run is queued or running."},
        404: {"model": Message, "description": "The run was deleted while the request waited."},
        429: {"model": Message, "description": "Too many runs in progress; see Retry-After."},
    },
    openapi_extra=request_body(ScenarioCreate, SimulationTableUpload),
)
async def create_simulation(
    request: Request, response: Response, runtime: RuntimeDep
) -> SimulationPublic:
    settings = runtime.settings
    if not runtime.reserve():
        raise HTTPException(
            429,
            f"{settings.max_concurrent_runs} runs are in progress; retry later",
            headers={"Retry-After": str(settings.retry_after_s)},
        )
    try:
        raw = await read_request(request, simulation=True)
        record, future = await run_in_threadpool(_prepare, runtime, raw)
    except BaseException:
        runtime.release()
        raise
    await wait_future(future, settings.wait_s)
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
    response.status_code = 201 if current.status in ("succeeded", "failed") else 202
    response.headers["Location"] = _links(request, current)["self"]
    return _public(request, current)


def _cursor(value: str | None) -> int | None:
    if value is None:
        return None
    try:
        text = base64.urlsafe_b64decode(value.encode("ascii") + b"==").decode("ascii")
        kind, number = text.split(":", 1)
        if kind != "seq":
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
    responses={422: ERRORS[422]},
)
def list_simulations(
    request: Request,
    runtime: RuntimeDep,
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
        limit=size, offset=offset, before_seq=before, status=status
    )
    return SimulationsPublic(
        data=[_summary(request, r) for r in rows],
        count=total,
        limit=size,
        offset=offset,
        next_cursor=_encode_cursor(rows[-1].seq) if more and rows else None,
    )


@router.get(
    "/{run_id}",
    response_model=SimulationPublic,
    summary="A run: status, equilibrium, final dispatch, gains, diagnostics, stability",
    responses=NOT_FOUND,
)
def get_simulation(request: Request, runtime: RuntimeDep, run_id: str) -> SimulationPublic:
    return _public(request, _get(runtime, run_id))


@router.delete(
    "/{run_id}",
    status_code=204,
    summary="Delete a run with its trajectories and plots",
    dependencies=[Depends(require_api_key)],
    responses={**NOT_FOUND, 401: ERRORS[401]},
)
def delete_simulation(runtime: RuntimeDep, run_id: str) -> Response:
    _get(runtime, run_id)
    future = runtime.future(run_id)
    if future is not None:
        future.cancel()  # a queued run never starts; a running one is discarded when done
    if not runtime.require_store().delete(run_id):
        raise HTTPException(404, f"no simulation run {run_id!r}")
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
                [item(["query", "variable"], f"unknown variable {name!r}; available: "
                      f"{', '.join(available)}", "value_error", field="variable")]
            )  # fmt: skip
        chosen.extend(m for m in matches if m not in chosen)
    return chosen


_CSV_ROWS = 20_000  # rows per streamed piece


def _csv_pieces(frame: pd.DataFrame) -> Any:
    """The CSV of ``frame`` in pieces: header first, then blocks of rows."""
    yield frame.iloc[:0].to_csv(index=False)
    for start in range(0, len(frame), _CSV_ROWS):
        yield frame.iloc[start : start + _CSV_ROWS].to_csv(index=False, header=False, float_format="%.12g")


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
        422: ERRORS[422],
    },
)
def get_trajectories(
    request: Request,
    runtime: RuntimeDep,
    run_id: str,
    format: Annotated[Literal["json", "csv"] | None, Query(description="Output format.")] = None,
    unit: Annotated[list[str] | None, Query(description="Only these units.")] = None,
    variable: Annotated[list[str] | None, Query(description="Only these variables.")] = None,
    every: Annotated[int | None, Query(ge=1, le=10**9, description="Keep every k-th sample.")] = None,
    max_samples: Annotated[int | None, Query(ge=2, le=10**9, description="At most this many samples.")] = None,
    offset: Annotated[int, Query(ge=0, le=10**9, description="Selected samples to skip.")] = 0,
    limit: Annotated[int | None, Query(ge=1, le=10**9, description="At most this many selected samples (a page).")] = None,
) -> Any:  # fmt: skip
    record = _get(runtime, run_id)
    _succeeded(record)
    stored = runtime.require_store().trajectories(run_id)
    if stored is None:
        raise HTTPException(409, f"run {run_id} has no stored trajectories")
    frame = decode_trajectories(stored[1])
    units = list(dict.fromkeys(frame["unit"]))
    available = [c for c in frame.columns if c not in ("time_s", "unit")]
    if unit:
        unknown = [u for u in unit if u not in units]
        if unknown:
            raise InputError(
                [item(["query", "unit"], f"unknown unit {unknown[0]!r}; units: {', '.join(units)}",
                      "value_error", field="unit", generator=unknown[0])]
            )  # fmt: skip
    columns = _variables(variable, available) if variable else available
    codes, times = pd.factorize(frame["time_s"])
    selected = _select_samples(len(times), every, max_samples)
    keep = selected[offset : None if limit is None else offset + limit]
    following = offset + keep.size
    next_offset = following if following < selected.size else None
    mask = np.isin(codes, keep)
    if unit:
        mask &= frame["unit"].isin(unit).to_numpy()
    out = frame.loc[mask, ["time_s", "unit", *columns]].reset_index(drop=True)
    if _wants_csv(request, format):
        headers = {"Content-Disposition": f'attachment; filename="{run_id}-trajectories.csv"'}
        if next_offset is not None:
            headers["X-Next-Offset"] = str(next_offset)
        return StreamingResponse(
            _csv_pieces(out), media_type="text/csv; charset=utf-8", headers=headers
        )
    return TrajectoriesPublic(
        run_id=run_id,
        rows=len(out),
        samples=int(keep.size),
        offset=offset,
        next_offset=next_offset,
        total_samples=int(selected.size),
        units=[u for u in units if not unit or u in unit],
        variables=columns,
        columns={c: jsonable(out[c].tolist()) for c in out.columns},
    )


@router.get(
    "/{run_id}/plots/{kind}.png",
    summary="A plot of a run as PNG",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
              "description": "The plot."},
        404: {"model": Message, "description": "No such run, or the plot does not apply."},
        **NOT_READY,
        503: {"model": Message, "description": "The workers are busy; see Retry-After."},
    },
)  # fmt: skip
async def get_plot(runtime: RuntimeDep, run_id: str, kind: PlotKind) -> Response:
    record = await run_in_threadpool(_get, runtime, run_id)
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
        future = runtime.render(job)
        if not await wait_future(future, runtime.settings.run_timeout_s):
            raise HTTPException(
                503, "the plot is not ready; retry later",
                headers={"Retry-After": str(runtime.settings.retry_after_s)},
            )  # fmt: skip
        outcome = future.result()
        if "png" not in outcome:
            raise HTTPException(409, f"the plot cannot be rendered: {outcome['error']['message']}")
        png = outcome["png"]
        await run_in_threadpool(store.save_plot, run_id, kind, png)
    return Response(png, media_type="image/png")
