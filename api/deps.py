"""Dependencies shared by the routers: the runtime and the caller (by API key)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import APIKeyHeader
from starlette.concurrency import run_in_threadpool

from .runtime import Runtime
from .settings import Settings

__all__ = [
    "KEY_SECURITY",
    "Caller",
    "CallerDep",
    "RuntimeDep",
    "context",
    "optional_caller",
    "require_caller",
]

_api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="Required on every `/v1/equilibrium` and `/v1/simulations` request when the "
    "server sets `DISPATCH_API_KEYS` (or `DISPATCH_ADMIN_KEYS`).",
)


@dataclass(frozen=True)
class Caller:
    """Who is asking: the owner id of their key (None on a server without keys)."""

    owner: str | None
    admin: bool

    @property
    def sees(self) -> str | None:
        """The owner whose runs this caller sees (None: every run)."""
        return None if self.admin else self.owner


OPEN = Caller(owner=None, admin=True)


# The dependencies are coroutines: FastAPI runs a plain function in a worker thread, and
# three thread hops per request were a tenth of the server's time per request.
async def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    if runtime.store is None:  # an app used without its lifespan starts on first use
        await run_in_threadpool(runtime.require_store)
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def _identify(request: Request, key: str | None) -> Caller | None:
    settings: Settings = request.app.state.runtime.settings
    if not settings.keys():
        return OPEN
    found = settings.identify(key)
    return None if found is None else Caller(owner=found[0], admin=found[1])


async def optional_caller(
    request: Request, key: Annotated[str | None, Depends(_api_key_header)] = None
) -> Caller | None:
    """The caller, or None when the server has keys and the request carries none that fits."""
    return _identify(request, key)


# The key header is read here rather than through optional_caller: each dependency
# level costs FastAPI a resolution per request.
async def require_caller(
    request: Request, key: Annotated[str | None, Depends(_api_key_header)] = None
) -> Caller:
    """401 unless the server has no keys or the header carries one of them."""
    return _required(request, key)


def _required(request: Request, key: str | None) -> Caller:
    caller = _identify(request, key)
    if caller is None:
        raise HTTPException(
            401, "a valid X-API-Key header is required", headers={"WWW-Authenticate": "X-API-Key"}
        )
    return caller


CallerDep = Annotated[Caller, Depends(require_caller)]

#: ``openapi_extra`` of a route that calls :func:`context`: the key it requires, as
#: FastAPI documents the key header of the routes that declare :data:`CallerDep`.
KEY_SECURITY: dict[str, Any] = {"security": [{_api_key_header.scheme_name: []}]}


async def context(request: Request) -> tuple[Runtime, Caller]:
    """The runtime and the caller, as :data:`RuntimeDep` and :data:`CallerDep` give them
    (401 the same way), read by the route itself.

    The routes that carry the service's load (``POST /v1/equilibrium``, ``POST`` and
    ``GET`` of a run) call this instead of declaring the two dependencies: FastAPI
    resolves each declared dependency anew per request, which was about a fifth of
    such a request's time in the server. Such a route declares :data:`KEY_SECURITY`.
    """
    runtime = await get_runtime(request)
    # As APIKeyHeader reads it: an empty header is no key.
    return runtime, _required(request, request.headers.get(_api_key_header.model.name) or None)
