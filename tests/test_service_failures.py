"""Failures found by trying the service as a hostile client would, reproduced.

* Denial of service by dimension: a formation of dimension 500 took the
  server 89 s, one of 10⁴ got it killed for memory. Now its cost is estimated
  before any work starts and the request refused (422, naming the setting),
  and every equilibrium is computed by a worker process: the server's own
  solvers are replaced here by ones that fail, and the answers are still right.
* A forged listing cursor (``seq:`` and twenty nines) gave 500 from SQLite;
  any cursor, id or query parameter now gets 4xx.

The storage faults and the orphaned workers need the real server and its
processes: ``test_service_faults.py`` and ``test_service_chaos.py``.
"""

from __future__ import annotations

import base64
import json
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import dispatch
import dispatch.market.equilibrium as solvers
from api.main import create_app
from api.settings import Settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient


@pytest.fixture
def no_solving_here(monkeypatch: pytest.MonkeyPatch) -> None:
    """The equilibrium solvers of this (the server's) process fail if called."""

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the server process computed an equilibrium")

    monkeypatch.setattr(solvers, "solve_vi", refuse)
    monkeypatch.setattr(solvers, "solve_dispatch", refuse)


def formation(dimension: int, values: str = "random") -> dict[str, Any]:
    body = json.loads(json.dumps(dispatch.load_scenario("formation").to_dict()))
    agents = len(body["formation"]["agents"])
    rng = np.random.default_rng(0)
    for key in ("landmarks", "offsets", "y0"):
        if values == "zeros":
            body["formation"][key] = [[0.0] * dimension for _ in range(agents)]
        else:
            body["formation"][key] = rng.uniform(-1, 1, (agents, dimension)).round(3).tolist()
    return body


@pytest.mark.parametrize("dimension", [500, 10_000])
def test_a_formation_of_high_dimension_is_refused_before_any_work(
    workers: TestClient, no_solving_here: None, dimension: int
) -> None:
    body = formation(dimension, values="zeros" if dimension > 1000 else "random")
    r = workers.post("/v1/equilibrium", json=body)
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["type"] == "too_large"
    assert f"dimension {dimension}" in error["msg"]
    assert "(raise DISPATCH_" in error["msg"]
    r = workers.post("/v1/simulations", json=body)
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "too_large"
    assert workers.get("/v1/simulations").json()["count"] == 0


@pytest.fixture(scope="module")
def references() -> dict[str, Any]:
    """Equilibria computed here before the solvers are replaced (module scope: first)."""
    small = formation(3)
    return {
        "formation": (small, dispatch.equilibrium(dispatch.load_scenario(small))),
        "seed": dispatch.equilibrium(dispatch.load_scenario("seed")),
    }


def test_equilibria_are_computed_by_a_worker_not_the_server(
    workers: TestClient, references: dict[str, Any], no_solving_here: None
) -> None:
    small, reference = references["formation"]
    r = workers.post("/v1/equilibrium", json=small)
    assert r.status_code == 200, r.text
    got = np.array([s["y"] for s in r.json()["strategies"]])
    assert got == pytest.approx(reference.dispatch.to_numpy(), abs=1e-9)
    seed = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
    r = workers.post("/v1/equilibrium", json=seed)
    assert r.status_code == 200
    got = {e["name"]: e["p_mw"] for e in r.json()["dispatch"]}
    assert got == pytest.approx(references["seed"].dispatch.to_dict(), abs=1e-12)


def test_forged_cursors_ids_and_parameters_are_4xx() -> None:
    data = Path(tempfile.mkdtemp(prefix="dispatch-forged-"))
    try:
        with TestClient(create_app(Settings(data_dir=data, executor="thread"))) as c:
            for text in ("seq:" + "9" * 20, "seq:-1", "seq:1e9", "seq:٣", "run:1", "seq:"):
                cursor = base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")
                r = c.get("/v1/simulations", params={"cursor": cursor})
                assert r.status_code == 422, (text, r.status_code, r.text)
                assert r.json()["detail"][0]["loc"] == ["query", "cursor"]
            for params in ({"offset": 10**30}, {"limit": 10**30}, {"status": "x" * 10_000}):
                r = c.get("/v1/simulations", params=params)
                assert r.status_code == 422, (params, r.status_code)
            long_id = "a" * 10_000
            for path in (long_id, f"{long_id}/trajectories", f"{long_id}/plots/price.png"):
                r = c.get(f"/v1/simulations/{path}")
                assert r.status_code == 404, (path[-20:], r.status_code)
                assert len(r.text) < 300
            assert c.delete(f"/v1/simulations/{long_id}").status_code == 404
            assert c.app.state.runtime.internal_errors == 0
    finally:
        shutil.rmtree(data, ignore_errors=True)
