"""``POST /v1/equilibrium``: the reference equilibrium of a scenario or a table."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from dispatch import DispatchError, equilibrium

from ..deps import RuntimeDep, require_api_key
from ..errors import InputError, dispatch_error_item, is_numerical, numerical_item, strict_numerics
from ..inputs import RawInput, parse_scenario, read_request
from ..openapi import request_body
from ..results import equilibrium_payload
from ..schemas import (
    EquilibriumPublic,
    Message,
    ScenarioCreate,
    TableUpload,
    ValidationErrorResponse,
)
from ..settings import Settings

router = APIRouter(prefix="/v1", tags=["equilibrium"])

ERRORS = {
    400: {"model": Message, "description": "Malformed request (multipart framing, headers)."},
    401: {"model": Message, "description": "Missing or wrong X-API-Key (when the server sets one)."},
    413: {"model": Message, "description": "The body exceeds `max_body_bytes`."},
    415: {"model": Message, "description": "Neither JSON nor multipart/form-data."},
    422: {"model": ValidationErrorResponse, "description": "Bad input, naming the field and the generator."},
}  # fmt: skip


def _solve(raw: RawInput, settings: Settings) -> EquilibriumPublic:
    try:
        with strict_numerics():
            parsed = parse_scenario(raw, settings, simulation=False)
            try:
                result = equilibrium(parsed.scenario)
            except DispatchError as exc:
                raise InputError(
                    [dispatch_error_item(exc, source=parsed.source, names=parsed.names)]
                ) from None
            payload = equilibrium_payload(result)
    except Exception as exc:
        if not is_numerical(exc):
            raise
        raise InputError([numerical_item(exc)]) from None
    return EquilibriumPublic(
        **payload,
        scenario_name=parsed.scenario.name,
        n_units=parsed.scenario.n_players,
        warnings=parsed.warnings,
    )


@router.post(
    "/equilibrium",
    response_model=EquilibriumPublic,
    summary="Compute the reference equilibrium",
    description="Post a scenario as JSON (`GET /v1/scenarios/seed` gives one) or upload a "
    "CSV generator table as the multipart field `table`, with optional form fields `p0` "
    "and `a`. The equilibrium is exact (the variational generalized Nash equilibrium).",
    dependencies=[Depends(require_api_key)],
    responses=ERRORS,
    openapi_extra=request_body(ScenarioCreate, TableUpload),
)
async def post_equilibrium(request: Request, runtime: RuntimeDep) -> EquilibriumPublic:
    raw = await read_request(request, simulation=False)
    return await run_in_threadpool(_solve, raw, runtime.settings)
