"""``POST /v1/equilibrium``: the reference equilibrium of a scenario or a table.

The request is parsed and its cost estimated here; the equilibrium itself is
computed by a worker (:meth:`api.runtime.Runtime.compute`).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response
from starlette.concurrency import run_in_threadpool

from ..deps import KEY_SECURITY, context
from ..errors import InputError, is_numerical, item, numerical_item, strict_numerics
from ..inputs import ParsedScenario, RawInput, parse_scenario, read_request
from ..limits import check_equilibrium, check_equilibrium_cost
from ..openapi import request_body
from ..runtime import Runtime
from ..schemas import (
    EquilibriumPublic,
    Message,
    ScenarioCreate,
    TableUpload,
    ValidationErrorResponse,
    equilibrium_json,
)
from ..settings import env_name

router = APIRouter(prefix="/v1", tags=["equilibrium"])

ERRORS = {
    400: {"model": Message, "description": "Malformed request (multipart framing, headers)."},
    401: {"model": Message, "description": "Missing or wrong X-API-Key (when the server sets keys)."},
    408: {"model": Message, "description": "The body did not arrive within `body_timeout_s`."},
    413: {"model": Message, "description": "The body exceeds `max_body_bytes`."},
    415: {"model": Message, "description": "Neither JSON nor multipart/form-data."},
    422: {"model": ValidationErrorResponse, "description": "Bad input, naming the field and the generator, or a request whose estimated cost exceeds a limit (naming the setting that raises it)."},
    429: {"model": Message, "description": "Too many requests waiting; see Retry-After."},
    503: {"model": Message, "description": "The run store or the workers are unavailable; see Retry-After."},
}  # fmt: skip


def parse(raw: RawInput, runtime: Runtime, *, simulation: bool) -> ParsedScenario:
    """Validate a request into a scenario (blocking: run it in a thread); identical bytes
    are parsed once (:attr:`api.runtime.Runtime.cache`)."""
    if raw.parsed is not None:
        return raw.parsed
    try:
        with strict_numerics():
            parsed = parse_scenario(raw, runtime.settings, simulation=simulation)
    except Exception as exc:
        if not is_numerical(exc):
            raise
        raise InputError([numerical_item(exc)]) from None
    runtime.cache.put(raw.key, "parsed", parsed)
    return parsed


def job_error(error: dict[str, Any], runtime: Runtime, what: str) -> Exception:
    """The HTTP error of a failed equilibrium job."""
    kind = error.get("kind")
    if kind == "input":
        return InputError(error.get("detail") or [item(["body"], error["message"], "value_error")])
    if kind == "timeout":
        limit = runtime.settings.equilibrium_timeout_s
        return InputError(
            [item(["body"], f"the {what} did not finish within its time limit of {limit:g} s "
                  f"(raise {env_name('equilibrium_timeout_s')})", "too_large")]
        )  # fmt: skip
    if kind == "worker":
        return HTTPException(
            503, f"the {what} could not be computed: {error['message']}",
            headers={"Retry-After": str(runtime.settings.retry_after_s)},
        )  # fmt: skip
    return RuntimeError(f"the {what} failed: {error.get('message')}")


def solve(runtime: Runtime, parsed: ParsedScenario, what: str) -> dict[str, Any]:
    """The equilibrium payload of a parsed request, computed by a worker (blocking)."""
    check_equilibrium(parsed, runtime.settings, runtime.memory_headroom_bytes())
    job = {"scenario": parsed.scenario, "source": parsed.source, "names": parsed.names}
    outcome = runtime.compute("equilibrium", job, label=f"{what} of {parsed.scenario.name!r:.60}")
    if "error" in outcome:
        raise job_error(outcome["error"], runtime, what)
    return dict(outcome["result"])


def solve_once(
    runtime: Runtime, raw: RawInput, parsed: ParsedScenario, what: str
) -> dict[str, Any]:
    """:func:`solve`, computed once for identical bodies (the equilibrium is exact and
    depends on the scenario alone); its cost is checked every time."""
    payload = runtime.cache.get(raw.key, "equilibrium")
    if payload is None:
        payload = solve(runtime, parsed, what)
        runtime.cache.put(raw.key, "equilibrium", payload)
    else:
        check_equilibrium(parsed, runtime.settings, runtime.memory_headroom_bytes())
    return dict(payload)


def _solve(runtime: Runtime, raw: RawInput) -> bytes:
    if raw.body is not None:
        return _answer_json(runtime, raw)
    parsed = parse(raw, runtime, simulation=False)
    payload = solve_once(runtime, raw, parsed, "equilibrium")
    # Encoded here, in the thread: a returned model would be validated and encoded again
    # on the loop.
    return equilibrium_json(payload, parsed.scenario.name, parsed.scenario.n_players,
                            parsed.warnings)  # fmt: skip


def _answer_json(runtime: Runtime, raw: RawInput) -> bytes:
    """A JSON body's answer, from a request worker (:func:`api.worker.answer_equilibrium`
    decodes, validates and solves it), once for identical bytes; its cost is checked
    every time."""
    settings = runtime.settings
    headroom = runtime.memory_headroom_bytes()
    kept = runtime.cache.get(raw.key, "answer")
    if kept is not None:
        cost, answer = kept
        check_equilibrium_cost(cost, settings, headroom)
        return bytes(answer)
    job = {"body": raw.body, "settings": runtime.job_settings, "headroom": headroom}
    outcome = runtime.compute("answer_equilibrium", job, label="equilibrium of a JSON body")
    if "error" in outcome:
        raise job_error(outcome["error"], runtime, "equilibrium")
    runtime.cache.put(raw.key, "answer", (outcome["cost"], outcome["answer"]))
    return bytes(outcome["answer"])


@router.post(
    "/equilibrium",
    response_model=EquilibriumPublic,
    summary="Compute the reference equilibrium",
    description="Post a scenario as JSON (`GET /v1/scenarios/seed` gives one) or upload a "
    "CSV generator table as the multipart field `table`, with optional form fields `p0` "
    "and `a`. The equilibrium is exact (the variational generalized Nash equilibrium). "
    "A request whose estimated cost exceeds the server's limits is refused with 422 "
    "before any work starts.",
    responses=ERRORS,
    openapi_extra={**request_body(ScenarioCreate, TableUpload), **KEY_SECURITY},
)
async def post_equilibrium(request: Request) -> Response:
    runtime, _ = await context(request)
    # A JSON body is decoded, parsed and solved by a request worker: the server reads it.
    raw = await read_request(request, simulation=False, cache=runtime.cache, decode=False)
    async with runtime.admit():
        body = await run_in_threadpool(_solve, runtime, raw)
    return Response(body, media_type="application/json")
