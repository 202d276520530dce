"""The FastAPI application of ``dispatch``: ``create_app()``.

Run it with ``dispatch serve [--host H] [--port P] [--<setting> …]`` or
``uvicorn --factory api.main:create_app``. Settings come from flags of
``dispatch serve`` and from ``DISPATCH_*`` environment variables (see
:class:`api.settings.Settings`). Log lines carry a timestamp and a level.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from types import FrameType
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

import dispatch

from .errors import (
    BodyLimitMiddleware,
    InternalErrorMiddleware,
    StartupMessageMiddleware,
    install_handlers,
)
from .openapi import install_openapi
from .routes import equilibrium, health, scenarios, simulations, web
from .runtime import Runtime
from .settings import Settings
from .worker import LOG_FORMAT

__all__ = ["LOG_FORMAT", "create_app", "log_config"]

_HANDLER_NAME = "dispatch-stderr"


def log_config(level: str = "info") -> dict[str, Any]:
    """uvicorn's ``log_config`` for ``dispatch serve``: one format (time, level, logger,
    message) for uvicorn's lines and the service's."""
    handler = {"class": "logging.StreamHandler", "formatter": "plain", "stream": "ext://sys.stderr"}
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"plain": {"format": LOG_FORMAT}},
        "handlers": {"stderr": handler},
        "loggers": {
            name: {"handlers": ["stderr"], "level": level.upper(), "propagate": False}
            for name in ("uvicorn", "uvicorn.access", "api")
        } | {"uvicorn.error": {"level": level.upper()}},
    }


def _configure_logging() -> None:
    """Give the ``api`` logger a timestamped handler unless logging is configured already."""
    logger = logging.getLogger("api")
    if logger.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.set_name(_HANDLER_NAME)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)

def _on_terminate(runtime: Runtime) -> Callable[[], None]:
    """Tell the runtime at SIGTERM (before the server's own handler, which it then calls),
    so that requests waiting for runs answer 503 instead of 202 for runs about to fail."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    loop = asyncio.get_running_loop()
    previous = signal.getsignal(signal.SIGTERM)

    def terminate(signum: int, frame: FrameType | None) -> None:
        loop.call_soon_threadsafe(runtime.begin_stop)
        if callable(previous):
            previous(signum, frame)

    signal.signal(signal.SIGTERM, terminate)

    def restore() -> None:
        if signal.getsignal(signal.SIGTERM) is terminate:
            signal.signal(signal.SIGTERM, previous)

    return restore


DESCRIPTION = """\
Economic dispatch as an aggregative game, over HTTP.

Post a scenario (JSON, as `GET /v1/scenarios/seed` returns) or upload a CSV generator
table to get the exact reference equilibrium (`POST /v1/equilibrium`) or to start a
stored simulation of the distributed strategy-updating rule (`POST /v1/simulations`),
then fetch its status, diagnostics, trajectories (JSON or CSV) and plots (PNG).
Bad input gets 422 naming the field and the generator.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application; the run store and worker pools start with it."""
    settings = settings if settings is not None else Settings()
    _configure_logging()
    runtime = Runtime(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        runtime.start()
        restore = _on_terminate(runtime)
        try:
            yield
        finally:
            restore()
            runtime.stop()

    app = FastAPI(
        title="dispatch",
        version=dispatch.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "health"},
            {"name": "scenarios", "description": "The shipped cases."},
            {"name": "equilibrium", "description": "The exact reference equilibrium."},
            {"name": "simulations", "description": "Stored simulation runs."},
        ],
    )
    app.state.runtime = runtime
    app.state.settings = settings
    install_handlers(app)
    # A request is matched against the routers in turn: those of the runs and the
    # equilibria, which carry the load, first (the document groups routes by tag).
    for module in (simulations, equilibrium, scenarios, health, web):
        app.include_router(module.router)
    install_openapi(app)
    # Added innermost first: the body limit sees requests before any parsing, CORS
    # wraps its answers too, and the last resort wraps everything.
    app.add_middleware(
        BodyLimitMiddleware, max_bytes=settings.max_body_bytes, timeout_s=settings.body_timeout_s
    )
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Content-Type", "Accept", "X-API-Key"],
            expose_headers=["Location", "Retry-After"],
        )
    app.add_middleware(InternalErrorMiddleware, counter=runtime)
    app.add_middleware(StartupMessageMiddleware, runtime=runtime)
    return app
