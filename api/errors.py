"""Error responses: one 422 shape for every bad input, and the safety nets.

Errors from request validation (pydantic) and errors raised by ``dispatch``
(:class:`dispatch.DispatchError`) come out alike, as the items of
:mod:`api.problems`; other errors are ``{"detail": "message"}`` as for
FastAPI's ``HTTPException``. Storage faults are 503 with the reason and one
log line; a full queue is 429 with ``Retry-After``. The middlewares here
refuse oversized or too slow bodies before anything parses them, turn a
failed startup into one line, and turn a genuine bug into one log line and a 500.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from dispatch import DispatchError

from .problems import (
    InputError,
    Source,
    dispatch_error_item,
    is_numerical,
    item,
    numerical_item,
    pydantic_items,
    strict_numerics,
)
from .runtime import Busy
from .store import StoreError
from .workers import PoolBusy

__all__ = [
    "BodyLimitMiddleware",
    "InputError",
    "InternalErrorMiddleware",
    "Source",
    "StartupMessageMiddleware",
    "dispatch_error_item",
    "install_handlers",
    "is_numerical",
    "item",
    "numerical_item",
    "pydantic_items",
    "strict_numerics",
]

log = logging.getLogger("api")


#: A 422 answer lists at most this many items, each message at most this long.
MAX_ITEMS = 20
MAX_MESSAGE = 400


class AsciiJSONResponse(JSONResponse):
    """JSON with every non-ASCII character escaped: text that UTF-8 cannot carry (a lone
    surrogate quoted from the request) still makes a valid answer, not a 500."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content, ensure_ascii=True, allow_nan=False,
                          separators=(",", ":")).encode("ascii")  # fmt: skip


def _cut(text: Any, limit: int) -> Any:
    if isinstance(text, str) and len(text) > limit:
        return f"{text[: limit - 1]}…"
    return text


def bounded(items: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """At most :data:`MAX_ITEMS` items, messages and names cut to :data:`MAX_MESSAGE` and 40
    characters: an answer's size does not grow with the values it quotes."""
    out = [{**i, "msg": _cut(i.get("msg"), MAX_MESSAGE), "generator": _cut(i.get("generator"), 40),
            "field": _cut(i.get("field"), 80),
            "loc": [_cut(p, 40) for p in i.get("loc", [])]} for i in items[:MAX_ITEMS]]  # fmt: skip
    if len(items) > MAX_ITEMS:
        out.append(item(["body"], f"… and {len(items) - MAX_ITEMS} more problems", "value_error"))
    return out


def unprocessable(items: list[dict[str, Any]]) -> JSONResponse:
    """The 422 answer of these items (bounded, always encodable)."""
    return AsciiJSONResponse({"detail": bounded(items)}, status_code=422)


async def _input_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, InputError)
    return unprocessable(exc.items)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return unprocessable(pydantic_items(exc.errors(), exc.body))


async def _dispatch_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, DispatchError)
    return unprocessable([dispatch_error_item(exc)])


def _retry_after(request: Request) -> dict[str, str]:
    return {"Retry-After": str(request.app.state.runtime.settings.retry_after_s)}


async def _store_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StoreError)
    request.app.state.runtime.storage_failure(f"{request.method} {request.url.path}", exc)
    return JSONResponse(
        {"detail": f"the run store is unavailable: {exc.reason}"},
        status_code=503,
        headers=_retry_after(request),
    )


async def _busy(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status_code=429, headers=_retry_after(request))


async def _pool_busy(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(
        {"detail": f"the workers are busy: {exc}; retry later"},
        status_code=503,
        headers=_retry_after(request),
    )


def install_handlers(app: FastAPI) -> None:
    """Register the 422 handlers (validation, ``DispatchError``, :class:`InputError`), the
    503 of storage faults and busy workers, and the 429 of a full queue."""
    app.add_exception_handler(InputError, _input_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(DispatchError, _dispatch_error)
    app.add_exception_handler(StoreError, _store_error)
    app.add_exception_handler(Busy, _busy)
    app.add_exception_handler(PoolBusy, _pool_busy)


async def _send_json(
    send: Send, status: int, body: Any, headers: dict[str, str] | None = None
) -> None:
    response = JSONResponse(body, status_code=status, headers=headers)
    await send(
        {
            "type": "http.response.start",
            "status": response.status_code,
            "headers": response.raw_headers,
        }
    )
    await send({"type": "http.response.body", "body": response.body})


class BodyLimitMiddleware:
    """Refuse request bodies over ``max_bytes`` (413) or slower than ``timeout_s`` (408).

    A declared ``Content-Length`` over the limit is refused at once; otherwise
    the body is read (counting the bytes actually received, so a chunked or
    mis-declared body cannot slip through) and then replayed to the app. The
    whole body must arrive within ``timeout_s`` of the request's start: a
    client sending a byte a second holds its connection for that long at most
    (uvicorn's own timeouts cover idle keep-alive connections only).
    """

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float = 30.0):
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        too_large = {
            "detail": f"the request body exceeds the limit of {self.max_bytes} bytes "
            "(raise DISPATCH_MAX_BODY_BYTES)"
        }
        declared = None
        for key, value in scope.get("headers", []):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _send_json(send, 400, {"detail": "invalid Content-Length header"})
                    return
        if declared is not None and declared > self.max_bytes:
            await _send_json(send, 413, too_large)
            return
        chunks: list[bytes] = []
        size = 0
        # One deadline over the whole body (no task per chunk, as wait_for would make).
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    message = await receive()
                    if message["type"] == "http.disconnect":
                        return
                    chunk = message.get("body", b"")
                    size += len(chunk)
                    if size > self.max_bytes:
                        break
                    chunks.append(chunk)
                    if not message.get("more_body", False):
                        break
        except TimeoutError:
            await _send_json(
                send,
                408,
                {"detail": f"the request body did not arrive within {self.timeout_s:g} s "
                 "(raise DISPATCH_BODY_TIMEOUT_S)"},
                {"Connection": "close"},
            )  # fmt: skip
            return
        if size > self.max_bytes:
            await _send_json(send, 413, too_large)
            return
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class StartupMessageMiddleware:
    """A failed startup reported as its one-line reason, not as a traceback.

    Starlette reports an exception in the lifespan with its whole traceback
    as the ``lifespan.startup.failed`` message, which uvicorn logs; the
    runtime keeps the reason of a failed start (``startup_error``), and this
    middleware sends that instead.
    """

    def __init__(self, app: ASGIApp, runtime: Any):
        self.app = app
        self.runtime = runtime

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "lifespan":
            await self.app(scope, receive, send)
            return

        async def one_line(message: Message) -> None:
            if message["type"] == "lifespan.startup.failed" and self.runtime.startup_error:
                message = {**message, "message": self.runtime.startup_error}
            await send(message)

        await self.app(scope, receive, one_line)


class InternalErrorMiddleware:
    """Last resort for genuine bugs: one log line and a 500, never a traceback.

    Bad input never gets here (it is answered with 4xx before); the counter
    ``app.state.internal_errors`` lets tests check that.
    """

    def __init__(self, app: ASGIApp, counter: Any):
        self.app = app
        self.counter = counter

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            self.counter.internal_errors += 1
            log.error(
                "internal error on %s %s: %s: %s",
                scope.get("method"),
                scope.get("path"),
                type(exc).__name__,
                str(exc).splitlines()[0] if str(exc) else "",
            )
            if not started:
                await _send_json(send, 500, {"detail": "internal server error"})
