"""The ``dispatch`` command: the library's commands and ``serve``, the HTTP service.

The library's commands are :func:`dispatch.cli.main`'s; ``serve`` is declared
here because the service sits above the library (``dispatch`` never imports
``api``). Every setting of :class:`api.settings.Settings` is a flag of
``serve`` as well as an environment variable (the flag wins).
"""

from __future__ import annotations

import argparse
import sys
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import uvicorn
from pydantic import ValidationError

from dispatch import cli as library
from dispatch.errors import DispatchError

from .main import create_app, log_config
from .runtime import Runtime, StartupError
from .server import protocol
from .settings import Settings, env_name

__all__ = ["main"]


def _setting_type(annotation: Any) -> tuple[Any, list[str] | None]:
    """The argparse ``type`` and ``choices`` of a settings field (lists and keys as text)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return str, [str(a) for a in args]
    if origin is typing.Annotated:
        return _setting_type(args[0])
    if args and origin is not list:  # X | None
        return _setting_type(args[0])
    if annotation in (int, float):
        return annotation, None
    if annotation is Path:
        return Path, None
    return str, None  # str, SecretStr, comma-separated lists


def _serve_args(p: argparse.ArgumentParser) -> None:
    """One flag per field of :class:`api.settings.Settings`, with its description."""
    for name, info in Settings.model_fields.items():
        kind, choices = _setting_type(info.annotation)
        default = "" if info.is_required() else f" (default: {_default_text(info)})"
        text = (info.description or "").replace("%", "%%")
        p.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            type=kind,
            choices=choices,
            default=argparse.SUPPRESS,
            metavar=None if choices else name.split("_")[-1].upper(),
            help=f"{text}{default} [env {env_name(name)}]",
        )


def _default_text(info: Any) -> str:
    if info.default_factory is not None:
        value = info.default_factory()
        return ", ".join(map(str, value)) if isinstance(value, list) else str(value) or "none"
    return "none" if info.default is None else str(info.default)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="start the HTTP service",
        description="Start the HTTP service. Every setting is a flag here and an environment "
        "variable (the flag wins); see docs/service.md.",
    )
    _serve_args(p)


def _cmd_serve(args: argparse.Namespace) -> None:
    given = {k: v for k, v in vars(args).items() if k in Settings.model_fields}
    try:
        settings = Settings(**given)
    except ValidationError as exc:
        first = exc.errors()[0]
        name = str(first["loc"][0]) if first.get("loc") else "settings"
        raise DispatchError(
            f"invalid setting --{name.replace('_', '-')} / {env_name(name)}: {first['msg']}"
        ) from None
    # The store is checked before the server starts, so that a broken one stops it
    # with one line rather than a traceback from inside the server's startup.
    try:
        Runtime(settings).open_store().close()
    except StartupError as exc:
        raise DispatchError(str(exc)) from None
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        timeout_keep_alive=int(max(1, round(settings.keep_alive_s))),
        limit_concurrency=settings.max_connections,
        http=protocol(settings.header_timeout_s),
        log_config=log_config(settings.log_level),
        log_level=settings.log_level,
    )


def _parser() -> argparse.ArgumentParser:
    """The whole command line (for tests and help)."""
    return library._parser(_add_serve)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dispatch`` console script; returns the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        As :func:`dispatch.cli.main`.

    Examples
    --------
    >>> main(["serve", "--workers", "0"])
    2
    """
    return library.main(argv, {"serve": (_add_serve, _cmd_serve)})


if __name__ == "__main__":
    sys.exit(main())
