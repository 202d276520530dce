"""Every public function documents its parameters (numpydoc), as python-control checks.

"Public": listed in a module's ``__all__`` under ``dispatch/``; for a class, its
public methods (each must have a docstring) and its constructor. A parameter
counts as documented when the ``Parameters`` (or ``Other Parameters``) section
names it (``a, b : float`` names both); ``*args`` and ``**kwargs`` given as
``**name`` are matched by their bare name. A class documents its constructor in
its own docstring (numpydoc's convention); a dataclass, whose constructor
parameters are its fields, may do so under ``Attributes``. The check runs both
ways: a documented parameter the signature does not have is stale and fails too.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil
from typing import Protocol

import pydantic
import pytest
from numpydoc.docscrape import ClassDoc, FunctionDoc

import dispatch


def _public_objects():
    seen = set()
    for info in pkgutil.walk_packages(dispatch.__path__, "dispatch."):
        module = importlib.import_module(info.name)
        for name in getattr(module, "__all__", ()):
            obj = getattr(module, name, None)
            if obj is None or id(obj) in seen or getattr(obj, "__module__", "") != module.__name__:
                continue
            seen.add(id(obj))
            if inspect.isfunction(obj) or inspect.isclass(obj):
                yield f"{info.name}.{name}", obj


def _public_callables():
    for qualname, obj in _public_objects():
        if inspect.isfunction(obj):
            yield qualname, obj
            continue
        for attr, member in vars(obj).items():
            if attr.startswith("_") and attr != "__init__":
                continue
            if isinstance(member, (staticmethod, classmethod)):
                member = member.__func__
            # (members written elsewhere, such as typing's Protocol.__init__, are not the class's)
            if inspect.isfunction(member) and member.__module__ == obj.__module__:
                yield f"{qualname}.{attr}", member


def _constructed_classes():
    for qualname, obj in _public_objects():
        # A Protocol is a type to check against, never constructed; an exception's
        # constructor is its base class's (documented in dispatch.errors).
        if not inspect.isclass(obj) or Protocol in obj.__mro__ or issubclass(obj, BaseException):
            continue
        yield qualname, obj


CALLABLES = sorted(_public_callables(), key=lambda item: item[0])
CLASSES = sorted(_constructed_classes(), key=lambda item: item[0])


def _parameters(fn) -> list[str]:
    names = []
    for p in inspect.signature(fn).parameters.values():
        if p.name in {"self", "cls"} or p.name.startswith("_"):
            continue
        names.append(p.name)
    return names


def _names(doc, *sections: str) -> set[str]:
    names: set[str] = set()
    for section in sections:
        for param in doc[section]:
            for part in param.name.split(","):
                names.add(part.strip().lstrip("*"))
    return names


def _documented(fn) -> set[str]:
    return _names(FunctionDoc(fn), "Parameters", "Other Parameters")


@pytest.mark.parametrize(("qualname", "fn"), CALLABLES, ids=[q for q, _ in CALLABLES])
def test_public_function_documents_its_parameters(qualname, fn):
    if fn.__name__ == "__init__" and not fn.__doc__:
        return  # the class docstring documents the constructor (test below)
    assert fn.__doc__, f"{qualname} has no docstring"
    params = _parameters(fn)
    documented = _documented(fn)
    missing = [p for p in params if p not in documented]
    assert not missing, f"{qualname}: parameters not documented: {', '.join(missing)}"
    stale = sorted(documented - set(params))
    assert not stale, f"{qualname}: documents parameters it does not have: {', '.join(stale)}"


@pytest.mark.parametrize(("qualname", "cls"), CLASSES, ids=[q for q, _ in CLASSES])
def test_public_class_documents_its_constructor(qualname, cls):
    assert cls.__doc__, f"{qualname} has no docstring"
    params = _parameters(cls)
    doc = ClassDoc(cls)
    documented = _names(doc, "Parameters", "Other Parameters")
    described = documented | (_names(doc, "Attributes") if dataclasses.is_dataclass(cls) else set())
    if issubclass(cls, pydantic.BaseModel):
        # A schema model documents its fields where OpenAPI and the errors read them:
        # each field's ``description``.
        described |= {n for n, f in cls.model_fields.items() if f.description}
        # ``**extra_data``: the keys a model with ``extra="allow"`` accepts beyond its fields
        params = [p for p in params if p != "extra_data"]
    missing = [p for p in params if p not in described]
    assert not missing, f"{qualname}: constructor parameters not documented: {', '.join(missing)}"
    stale = sorted(documented - set(params))
    assert not stale, f"{qualname}: documents parameters it does not have: {', '.join(stale)}"


def test_the_check_sees_the_package():
    assert len(CALLABLES) > 50 and len(CLASSES) > 20
