"""``GET /health``: the store checked for real (a write read back), and the pools.

Everyone gets the status; the version and the workers only a caller with a
valid key (any caller, on a server without keys).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException
from starlette.concurrency import run_in_threadpool

import dispatch

from ..deps import Caller, RuntimeDep, optional_caller
from ..schemas import Health, Message
from ..store import StoreError

router = APIRouter(tags=["health"])


@router.get(
    "/health",
    response_model=Health,
    response_model_exclude_none=True,
    summary="Service health",
    responses={
        503: {"model": Message, "description": "The run store cannot be written and read back."}
    },
)
async def health(
    runtime: RuntimeDep, caller: Annotated[Caller | None, Depends(optional_caller)]
) -> Health:
    store = runtime.require_store()
    try:
        await run_in_threadpool(store.check)
    except StoreError as exc:
        runtime.storage_failure("health check", exc)
        raise HTTPException(
            503,
            f"the run store cannot be written and read back: {exc.reason}",
            headers={"Retry-After": str(runtime.settings.retry_after_s)},
        ) from None
    if caller is None:
        return Health(status="ok")
    return Health(
        status="ok",
        version=dispatch.__version__,
        store=store.engine.url.get_backend_name(),
        executor=runtime.settings.executor,
        workers=runtime.settings.workers,
        active_runs=runtime.active_runs,
    )
