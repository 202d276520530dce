"""Validation of scenario sections: the base models and the wording of their errors.

Every section of a scenario body (:mod:`dispatch.schema`, and the controller
section of :mod:`dispatch.control.section`) is a pydantic model built on
:class:`_Section` (unknown keys refused, naming the known ones) or
:class:`_Options` (plain data: built by hand, a bad value raises a
:class:`~dispatch.errors.DispatchError`). A :class:`pydantic.ValidationError`
becomes one :class:`~dispatch.errors.DispatchError` (:func:`validated`) whose
field is the path of the value (``controller.k[1]``, ``generators[3].H``),
whose generator is the row's name, and whose reason quotes the value:
:class:`~dispatch.errors.GainError` inside ``controller``,
:class:`~dispatch.errors.GraphError` inside ``graph``,
:class:`~dispatch.errors.TableError` inside ``generators``,
:class:`~dispatch.errors.EventError` inside ``events`` and ``profile``,
:class:`~dispatch.errors.CaseError` inside ``grid`` and
:class:`~dispatch.errors.ScenarioError` otherwise. :func:`problems` gives the
same wording to the HTTP layer for its 422 items.

It sits below every package that declares a section, so that a section is
declared where its knowledge lives (the gains with the rule) and the schema
only assembles them.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar, TypeVar

from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from dispatch.errors import (
    CaseError,
    DispatchError,
    EventError,
    GainError,
    GraphError,
    ScenarioError,
    TableError,
)

__all__ = ["Finite", "Integer", "Problem", "Text", "problems", "read_json_file", "validated"]

# ----------------------------------------------------------------------------- types
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Integer = Annotated[int, Strict()]
Text = Annotated[str, Strict()]

# Tags of the unions below; they appear in pydantic's error locations and are left out
# of every path this module reports.
_TAGS = frozenset({"<list>", "<number>", "<name>", "<index>", "<records>", "<file>"})


def _unit(unit: str) -> dict[str, Any]:
    return {"x-unit": unit}


def _error(kind: str, message: str, at: Sequence[str | int] = (), **context: Any) -> Exception:
    """A validation error located at ``at`` below the model that raises it."""
    return PydanticCustomError(kind, message, {**context, "at": tuple(at)})


def _keys(model: type[BaseModel]) -> list[str]:
    keys = []
    for name, info in model.model_fields.items():
        keys.append(name)
        if isinstance(info.validation_alias, AliasChoices):
            keys.extend(str(c) for c in info.validation_alias.choices if c != name)
    return keys


@functools.cache  # a model's fields are fixed when its class is made
def _known(model: type[BaseModel]) -> frozenset[str]:
    """:func:`_keys` as a set, kept by model: a body's sections and each generator row
    look them up on every validation."""
    return frozenset(_keys(model))


M = TypeVar("M", bound=BaseModel)


# Set while pydantic validates: a section built inside a validation reports its errors
# to that validation (with their paths); one built by hand raises a DispatchError.
_VALIDATING: ContextVar[bool] = ContextVar("dispatch_schema_validating", default=False)


class _Section(BaseModel):
    """A section of the body: unknown keys are refused, naming the known ones."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    #: Where the section sits in a body (the path of errors on direct construction).
    _path: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def model_validate(cls, obj: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        token = _VALIDATING.set(True)
        try:
            return super().model_validate(obj, **kwargs)
        finally:
            _VALIDATING.reset(token)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            known = _known(cls)
            for key in data:
                if key not in known:
                    raise _error(
                        "extra_forbidden",
                        "unknown key {key}; known: {known}",
                        (key,),
                        key=repr(key),
                        known=", ".join(sorted(known)),
                    )
        return data


class _Options(_Section):
    """A section that is plain data: built by hand, a bad value raises a DispatchError."""

    def __init__(self, /, **data: Any) -> None:
        if _VALIDATING.get():
            super().__init__(**data)
            return
        token = _VALIDATING.set(True)
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise _dispatch_error(exc, self._path, data) from None
        finally:
            _VALIDATING.reset(token)


# ---------------------------------------------------------------------------- errors
@dataclass(frozen=True)
class Problem:
    """One validation error, worded for people.

    Attributes
    ----------
    loc : tuple of str and int
        Path of the offending value (union tags left out).
    field : str or None
        The same path dotted (``controller.k[1]``); for a missing key, the object
        that lacks it; for a demand override, ``demand_mw``.
    generator : str or None
        The row's unit name (``generators[i]``) or the demand override's key.
    reason : str
        What is wrong, quoting the value.
    type : str
        pydantic's error type (or this module's).
    error : type of DispatchError
        The class :func:`validated` raises for it.
    """

    loc: tuple[str | int, ...]
    field: str | None
    generator: str | None
    reason: str
    type: str
    error: type[DispatchError]


_SECTION_ERRORS: dict[str, type[DispatchError]] = {
    "controller": GainError,
    "graph": GraphError,
    "generators": TableError,
    "events": EventError,
    "profile": EventError,
    "grid": CaseError,
}
_CONTAINERS = {
    "dict_type": "an object",
    "model_type": "an object",
    "model_attributes_type": "an object",
    "list_type": "a list",
    "tuple_type": "a list",
}
_NOT_A = {
    "float_type": "a number",
    "float_parsing": "a number",
    "int_type": "an integer",
    "int_parsing": "an integer",
    "int_from_float": "an integer",
    "bool_type": "true or false",
    "bool_parsing": "true or false",
    "string_type": "text",
}
_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}


def _show(value: Any) -> str:
    if isinstance(value, float):
        return (
            f"{value:g}" if math.isfinite(value) and value == float(f"{value:g}") else repr(value)
        )
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _dotted(parts: Iterable[str | int]) -> str | None:
    text = ""
    for p in parts:
        text += f"[{p}]" if isinstance(p, int) else (f".{p}" if text else str(p))
    return text or None


def _leaf(loc: Sequence[str | int]) -> str | None:
    """The last key of a path with the indices after it: ``k[1]``, ``edges[0][2]``."""
    for i in range(len(loc) - 1, -1, -1):
        if isinstance(loc[i], str):
            return _dotted(loc[i:])
    return None


def _row_name(body: Any, index: int) -> str:
    try:
        name = body["generators"][index]["name"]
    except (KeyError, IndexError, TypeError):
        name = None
    return name.strip() if isinstance(name, str) and name.strip() else f"row {index + 1}"


def _reason(kind: str, loc: Sequence[str | int], value: Any, msg: str, ctx: Mapping) -> str:
    leaf = None if loc[:1] == ("demand_mw",) else _leaf(loc)
    subject = f"{leaf} = {_show(value)}" if leaf else _show(value)
    if kind in ("number_or_list", "node_type"):
        return f"{subject} {msg}"
    if "at" in ctx:  # raised here, worded already
        return msg
    if kind == "extra_forbidden":
        return f"unknown key {loc[-1]!r}" if loc else msg
    if kind == "missing":
        last = loc[-1] if loc else None
        return f"item {last} is missing" if isinstance(last, int) else f"missing key {last!r}"
    if kind in _CONTAINERS:
        return f"{leaf or 'the value'} must be {_CONTAINERS[kind]}, not {type(value).__name__}"
    if kind in _NOT_A:
        if value is None:
            return f"{leaf or 'the value'} is null; give {_NOT_A[kind]}"
        return f"{subject} is not {_NOT_A[kind]}"
    if kind in _BOUNDS:
        key, relation = _BOUNDS[kind]
        return f"{subject} must be {relation} {_show(ctx.get(key))}"
    if kind == "finite_number":
        return f"{subject} is not finite"
    if kind == "literal_error":
        return f"unknown {leaf or 'value'} {_show(value)}; use {ctx.get('expected')}"
    if kind in ("too_short", "string_too_short") and ctx.get("min_length") == 1:
        return f"{leaf or 'the value'} must not be empty"
    if kind.startswith("string_too_long"):
        return f"{leaf or 'the value'} is longer than {ctx.get('max_length')} characters"
    return f"{subject}: {msg[0].lower()}{msg[1:]}" if msg else subject


def problems(
    errors: Iterable[Mapping[str, Any]],
    body: Any = None,
    at: Sequence[str | int] = (),
) -> list[Problem]:
    """Word pydantic's errors: path, field, generator, reason and error class.

    Parameters
    ----------
    errors : iterable of dict
        ``ValidationError.errors()``.
    body : optional
        The validated input, to name the unit of a ``generators[i]`` error.
    at : sequence
        Where the validated value sits in a scenario body (``("controller",)``
        when a controller section is validated on its own).

    Examples
    --------
    >>> from dispatch.schema import ScenarioBody
    >>> try:
    ...     ScenarioBody.model_validate({"market": {"a": "steep"}}, context={"partial": True})
    ... except ValidationError as exc:
    ...     p = problems(exc.errors())[0]
    >>> p.field, p.reason, p.error.__name__
    ('market.a', "a = 'steep' is not a number", 'ScenarioError')
    """
    out = []
    for error in errors:
        ctx = error.get("ctx") or {}
        kind = str(error.get("type", "value_error"))
        loc = tuple(p for p in error.get("loc", ()) if p not in _TAGS)
        loc = (*at, *loc, *ctx.get("at", ()))
        msg = str(error.get("msg", ""))
        if kind == "value_error" and msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        reason = _reason(kind, loc, error.get("input"), msg, ctx)
        generator = None
        if kind == "missing" and "at" not in ctx and len(loc) > 1:
            field = _dotted(loc[:-1])
        else:
            field = _dotted(loc)
        if loc[:1] == ("demand_mw",) and len(loc) > 1:
            field, generator = "demand_mw", str(loc[1])
        elif loc[:1] == ("generators",) and len(loc) > 1 and isinstance(loc[1], int):
            generator = _row_name(body, loc[1]) if not at else f"row {loc[1] + 1}"
        # A section that is not an object is the scenario's concern; what it holds, the
        # section's (a controller section checked on its own: all of it).
        whole = len(loc) == 1 and not at and kind in _CONTAINERS
        cls = ScenarioError if whole or not loc else _SECTION_ERRORS.get(str(loc[0]), ScenarioError)
        out.append(Problem(loc, field, generator, reason, kind, cls))
    return out


def _dispatch_error(exc: ValidationError, at: Sequence[str | int], body: Any) -> DispatchError:
    first = problems(exc.errors(), body=body, at=at)[0]
    return first.error(first.reason, field=first.field, generator=first.generator)


def validated(
    model: type[M], data: Any, *, at: Sequence[str | int] = (), partial: bool = False
) -> M:
    """``model.model_validate(data)``, raising a :class:`~dispatch.errors.DispatchError`.

    Parameters
    ----------
    model : type
        A section model (:mod:`dispatch.schema`).
    data : any
        The input.
    at : sequence, optional
        Where ``data`` sits in a scenario body, for the error's field.
    partial : bool, default False
        A :class:`dispatch.schema.ScenarioBody` that only carries changes: no
        section is required.

    Raises
    ------
    DispatchError
        The first problem (:func:`problems`), as its class.

    Examples
    --------
    >>> from dispatch.control.section import ControllerSection
    >>> from dispatch.schema import MarketSection
    >>> validated(MarketSection, {"p0": 90}).p0
    90.0
    >>> validated(ControllerSection, {"k": [3, 0]}, at=["controller"])
    Traceback (most recent call last):
    ...
    dispatch.errors.GainError: field 'controller.k[1]': k[1] = 0 must be >= 1e-06
    """
    try:
        return model.model_validate(data, context={"partial": partial})
    except ValidationError as exc:
        raise _dispatch_error(exc, at, data) from None
    except RecursionError:
        raise ScenarioError("the value is nested too deeply", field=_dotted(at)) from None


def read_json_file(path: Path, error: type[DispatchError] = ScenarioError) -> Any:
    """The JSON value in the file ``path``; a syntax error raises ``error`` naming where.

    Parameters
    ----------
    path : pathlib.Path
        A UTF-8 JSON file.
    error : type, default ScenarioError
        The :class:`~dispatch.errors.DispatchError` to raise; its field is the path.

    Raises
    ------
    DispatchError
        The text is not JSON (as ``error``; the reason gives line and column).

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from dispatch.errors import TableError
    >>> bad = Path(tempfile.mkdtemp()) / "units.json"
    >>> _ = bad.write_text('[{"name": "G1",}]')
    >>> read_json_file(bad, TableError)
    Traceback (most recent call last):
    ...
    dispatch.errors.TableError: field '.../units.json': cannot parse JSON: Expecting property name enclosed in double quotes (line 1, column 16)
    """
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise error(
            f"cannot parse JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
            field=str(path),
        ) from exc
