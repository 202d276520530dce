"""``GET /health``: the store checked for real (a write read back), and the pools.

Everyone gets the status; the version and the workers only a caller with a
valid key (any caller, on a server without keys). The store's location (a
file path in a message) only a caller who presented a valid key. A disk with
less than ``min_free_mb`` free is a failed check.
"""

from __future__ import annotations

import logging
import os
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException
from starlette.concurrency import run_in_threadpool

import dispatch

from ..deps import Caller, RuntimeDep, optional_caller
from ..schemas import Health, Message
from ..settings import env_name
from ..store import StoreError

router = APIRouter(tags=["health"])
log = logging.getLogger("api")


def _without(reason: str, path: str | None) -> str:
    """A store's message with its file's location left out (for callers without a key)."""
    if path is None:  # a server database: its messages name no file
        return reason
    return reason.replace(path, os.path.basename(path)).replace(os.path.dirname(path), "…")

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
    settings = runtime.settings
    retry = {"Retry-After": str(settings.retry_after_s)}
    # Only a caller who presented a key learns where the store is (its path, its URL).
    trusted = caller is not None and bool(settings.keys())
    try:
        await run_in_threadpool(store.check)
        free = await run_in_threadpool(store.free_bytes)
    except StoreError as exc:
        runtime.storage_failure("health check", exc)
        reason = exc.reason if trusted else _without(exc.reason, store.path)
        raise HTTPException(
            503, f"the run store cannot be written and read back: {reason}", headers=retry
        ) from None
    if free is not None and free < settings.min_free_mb * 2**20:
        log.error("run store failure (health check): %d MiB free on its disk", free // 2**20)
        raise HTTPException(
            503,
            f"the run store's disk has {free / 2**20:.0f} MiB free, less than "
            f"{settings.min_free_mb} MiB (free space, or lower {env_name('min_free_mb')})",
            headers=retry,
        )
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
