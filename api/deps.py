"""Dependencies shared by the routers: the runtime and the optional API key."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader

from .runtime import Runtime

__all__ = ["RuntimeDep", "require_api_key"]

_api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="Required on POST and DELETE when the server sets `DISPATCH_API_KEY`.",
)


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    runtime.require_store()
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def require_api_key(
    request: Request, key: Annotated[str | None, Depends(_api_key_header)] = None
) -> None:
    """401 unless the server has no API key or the header carries it."""
    expected = request.app.state.runtime.settings.api_key
    if expected is None:
        return
    if key is None or not secrets.compare_digest(
        key.encode("utf-8"), expected.get_secret_value().encode("utf-8")
    ):
        raise HTTPException(
            401, "a valid X-API-Key header is required", headers={"WWW-Authenticate": "X-API-Key"}
        )
