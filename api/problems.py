"""The 422 error items: from pydantic, from ``dispatch``, from numerical trouble.

Every 422 body of the service is FastAPI's own shape, extended::

    {"detail": [{"loc": ["body", "generators", 3, "T_m"], "msg": "...",
                 "type": "table_error", "field": "T_m", "generator": "G4"}]}

``loc`` is the path of the offending value in the request (``body`` for the
JSON body or the form fields, ``query`` for query parameters), ``field`` the
column, option or dotted path, ``generator`` the unit (or graph nodes) when
there is one. This module has no web framework in it, so that the worker
processes can build the same items without importing one.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Literal

import numpy as np

from dispatch import DispatchError
from dispatch.model.table import COLUMN_NAMES, check_name

__all__ = [
    "InputError",
    "dispatch_error_item",
    "is_numerical",
    "item",
    "numerical_item",
    "pydantic_items",
    "strict_numerics",
]

Source = Literal["json", "form"]
_INDEX = re.compile(r"\[(\d+)\]")


class InputError(Exception):
    """Bad input: answered with 422 and the given error items."""

    def __init__(self, items: Sequence[dict[str, Any]]):
        super().__init__("; ".join(str(i.get("msg")) for i in items))
        self.items = list(items)


def item(
    loc: Sequence[str | int],
    msg: str,
    type_: str,
    *,
    field: str | None = None,
    generator: str | None = None,
) -> dict[str, Any]:
    return {"loc": list(loc), "msg": msg, "type": type_, "field": field, "generator": generator}


@contextmanager
def strict_numerics() -> Iterator[None]:
    """Floating-point overflow and invalid operations raise ``FloatingPointError``.

    Values of absurd size (``xi = 1e-320``, ``p0 = 1e308``) pass every range check
    but overflow double precision; under this context the computation stops
    there and the request gets a 422 (:func:`numerical_item`) instead of a result
    made of infinities. numpy keeps this state per thread and per task.
    """
    with np.errstate(over="raise", divide="raise", invalid="raise", under="ignore"):
        yield


# RuntimeWarning: numpy's and SciPy's numerical warnings, when a filter makes them errors.
NUMERICAL = (
    FloatingPointError,
    OverflowError,
    ZeroDivisionError,
    np.linalg.LinAlgError,
    RuntimeWarning,
)


def is_numerical(exc: BaseException) -> bool:
    """Whether an error is arithmetic breaking down on the input's values.

    Overflow in numpy (under :func:`strict_numerics`) or in Python floats, the
    infinities it leaves for SciPy to refuse ("array must not contain infs or
    NaNs"), and arrays too large to allocate come from values of absurd size,
    not from a bug.
    """
    if isinstance(exc, (*NUMERICAL, MemoryError)):
        return True
    text = str(exc).lower()
    return isinstance(exc, ValueError) and ("inf" in text or "nan" in text)


def numerical_item(exc: BaseException) -> dict[str, Any]:
    """The 422 item of a computation that broke down on the given values."""
    if isinstance(exc, MemoryError):
        return item(
            ["body"],
            f"computing this scenario needs more memory than the server has ({exc}); "
            "extreme time constants or damping make the dynamics too stiff",
            "too_large",
        )
    return item(
        ["body"],
        f"the scenario's values are beyond double-precision arithmetic "
        f"({type(exc).__name__}: {exc}); use values of physical size",
        "numerical_error",
    )


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _row_index(generator: str | None, names: Sequence[str] | None) -> int | None:
    if generator is None:
        return None
    match = re.fullmatch(r"row (\d+)", generator)
    if match:
        return int(match.group(1)) - 1
    if names is not None:
        for k, name in enumerate(names):
            if name == generator:
                return k
    return None


def _path(field: str) -> list[str | int]:
    parts: list[str | int] = []
    for piece in field.split("."):
        head = _INDEX.split(piece)
        if head[0]:
            parts.append(head[0])
        parts.extend(int(x) for x in _INDEX.findall(piece))
    return parts


def dispatch_loc(
    field: str | None, generator: str | None, source: Source, names: Sequence[str] | None
) -> list[str | int]:
    """Where a :class:`~dispatch.DispatchError` points in the request."""
    table: list[str | int] = ["body", "generators" if source == "json" else "table"]
    if field is None or field in ("scenario", "custom"):
        return ["body"]
    if field in COLUMN_NAMES:
        index = _row_index(generator, names)
        return [*table, index, field] if index is not None else table
    if field in ("generators", "table") or field.startswith("/"):
        return table
    if field == "demand_mw":
        return ["body", "demand_mw", generator] if generator else ["body", "demand_mw"]
    if field in ("n", "cycles", "seed"):
        return ["body", "graph"] if field == "n" else ["body", "graph", field]
    if field.startswith("agent."):
        return ["body", "plant"]
    path = _path(field)
    if source == "form" and path[:1] in (["market"], ["simulation"]) and len(path) > 1:
        return ["body", *path[1:]]
    return ["body", *path]


def dispatch_error_item(
    exc: DispatchError, *, source: Source = "json", names: Sequence[str] | None = None
) -> dict[str, Any]:
    """The 422 error item of a :class:`~dispatch.DispatchError`."""
    return item(
        dispatch_loc(exc.field, exc.generator, source, names),
        str(exc),
        _snake(type(exc).__name__),
        field=exc.field,
        generator=exc.generator,
    )


def _generator_name(body: Any, index: int) -> str | None:
    """The name of generator ``index`` as errors show it: a valid name, else its row."""
    try:
        name = body["generators"][index]["name"]
    except (KeyError, IndexError, TypeError):
        return None
    try:
        return check_name(name, row=index + 1) if isinstance(name, str) else None
    except DispatchError:
        return f"row {index + 1}"


def _dotted(parts: Sequence[Any]) -> str | None:
    text = ""
    for p in parts:
        text += f"[{p}]" if isinstance(p, int) else (f".{p}" if text else str(p))
    return text or None


# Names pydantic puts in ``loc`` for the member of a union that failed.
_UNION_TAGS = {"constrained-float", "constrained-int", "constrained-str", "float", "int", "str",
               "bool", "list", "dict", "tuple", "none", "json-or-python"}  # fmt: skip


def _is_union_tag(part: Any) -> bool:
    return isinstance(part, str) and (part in _UNION_TAGS or ("[" in part and part.endswith("]")))


def pydantic_items(errors: Sequence[Any], body: Any = None) -> list[dict[str, Any]]:
    """FastAPI/pydantic validation errors in the service's 422 shape.

    ``loc`` is the path in the request only: the union-member tags pydantic adds
    (``"list[constrained-float]"``) are left out.
    """
    out = []
    for error in errors:
        loc = [p for p in error.get("loc", ()) if not _is_union_tag(p)]
        field: str | None
        generator = None
        rest = loc[1:] if loc and loc[0] in ("body", "query", "path", "header") else loc
        if len(rest) >= 2 and rest[0] == "generators" and isinstance(rest[1], int):
            generator = _generator_name(body, rest[1])
            field = str(rest[2]) if len(rest) > 2 else "generators"
        else:
            field = _dotted(rest)
        where = []
        if generator is not None:
            where.append(f"generator {generator!r}")
        if field is not None:
            where.append(f"field {field!r}")
        msg = str(error.get("msg", "invalid value"))
        out.append(
            item(
                loc,
                f"{', '.join(where)}: {msg}" if where else msg,
                str(error.get("type", "value_error")),
                field=field,
                generator=generator,
            )
        )
    return out
