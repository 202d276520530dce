"""OpenAPI documentation of the hand-parsed request bodies.

``POST /v1/equilibrium`` and ``POST /v1/simulations`` take either a JSON
scenario or a multipart CSV upload, which one FastAPI body parameter cannot
express; the routes read the body themselves and declare both content types
here, with the shipped scenarios as examples.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from dispatch import load_scenario, shipped_scenarios

__all__ = ["install_openapi", "request_body"]

_REQUEST_MODELS: dict[str, type[BaseModel]] = {}


@cache
def _examples() -> dict[str, dict[str, Any]]:
    out = {}
    for name in shipped_scenarios():
        scenario = load_scenario(name)
        out[name] = {
            "summary": f"shipped scenario {name!r}",
            "description": scenario.description,
            "value": scenario.to_dict(),
        }
    return out


def request_body(json_model: type[BaseModel], form_model: type[BaseModel]) -> dict[str, Any]:
    """``openapi_extra`` declaring a JSON body or a multipart upload."""
    for model in (json_model, form_model):
        _REQUEST_MODELS[model.__name__] = model
    ref = "#/components/schemas/{}"
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": {"$ref": ref.format(json_model.__name__)},
                    "examples": _examples(),
                },
                "multipart/form-data": {
                    "schema": {"$ref": ref.format(form_model.__name__)},
                    "encoding": {"table": {"contentType": "text/csv"}},
                },
            },
        }
    }


def install_openapi(app: FastAPI) -> None:
    """Make ``app.openapi()`` include the request models referenced by :func:`request_body`."""

    ref = "#/components/schemas/{}"

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=app.openapi_tags,
            servers=app.servers,
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for name, model in _REQUEST_MODELS.items():
            js = model.model_json_schema(
                ref_template="#/components/schemas/{model}", mode="validation"
            )
            for def_name, definition in js.pop("$defs", {}).items():
                components.setdefault(def_name, definition)
            components[name] = js
        # Every 422 of this service has one shape (api.errors), FastAPI's default included.
        for path in schema.get("paths", {}).values():
            for operation in path.values():
                response = operation.get("responses", {}).get("422")
                if response is not None:
                    response["content"] = {
                        "application/json": {
                            "schema": {"$ref": ref.format("ValidationErrorResponse")}
                        }
                    }
        for name in ("HTTPValidationError", "ValidationError"):
            components.pop(name, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
