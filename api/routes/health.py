"""``GET /health``: liveness and the state of the store and the pool."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

import dispatch

from ..deps import RuntimeDep
from ..schemas import Health, Message

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=Health,
    summary="Service health",
    responses={503: {"model": Message, "description": "The run store does not answer."}},
)
def health(runtime: RuntimeDep) -> Health:
    try:
        runtime.require_store().ping()
    except Exception as exc:
        raise HTTPException(503, f"the run store does not answer: {type(exc).__name__}") from None
    return Health(
        status="ok",
        version=dispatch.__version__,
        store=runtime.require_store().engine.url.get_backend_name(),
        executor=runtime.settings.executor,
        workers=runtime.settings.workers,
        active_runs=runtime.active_runs,
    )
