"""``/v1/scenarios``: the shipped cases as bodies ready to post back."""

from __future__ import annotations

from functools import cache
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse

from dispatch import load_scenario, shipped_scenarios
from dispatch.model.table import preview
from dispatch.result import jsonable

from ..schemas import Message, ScenarioPublic, ScenariosPublic, ScenarioSummary

router = APIRouter(prefix="/v1/scenarios", tags=["scenarios"])


@cache
def _bodies() -> dict[str, dict[str, Any]]:
    return {name: jsonable(load_scenario(name).to_dict()) for name in shipped_scenarios()}


@router.get("", response_model=ScenariosPublic, summary="List the shipped scenarios")
def list_scenarios() -> ScenariosPublic:
    data = []
    for name, body in _bodies().items():
        n = len(body.get("generators") or (body.get("formation") or {}).get("agents") or [])
        data.append(
            ScenarioSummary(
                name=name,
                kind=body.get("kind", "dispatch"),
                description=body.get("description", ""),
                n_units=n,
                href=f"/v1/scenarios/{name}",
            )
        )
    return ScenariosPublic(data=data, count=len(data))


@router.get(
    "/{name}",
    summary="A shipped scenario as a JSON body",
    response_class=JSONResponse,
    responses={
        200: {"model": ScenarioPublic, "description": "The scenario body."},
        404: {"model": Message, "description": "No shipped scenario of that name."},
    },
)
def get_scenario(name: str) -> JSONResponse:
    bodies = _bodies()
    if name not in bodies:  # never hand a client's string to the loader as a path
        raise HTTPException(
            404, f"no shipped scenario {preview(name)}; shipped: {', '.join(sorted(bodies))}"
        )
    return JSONResponse(bodies[name])
