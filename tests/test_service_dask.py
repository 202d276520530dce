"""``executor=dask``: runs and plots on a Dask cluster (a local one started by the server)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from api.cluster import DaskPool
from api.main import create_app
from api.settings import Settings

pytest.importorskip("distributed")

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient


def test_runs_go_to_the_dask_cluster_with_their_limits(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, executor="dask", workers=1, request_workers=1,
                        worker_memory_mb=2048, wait_s=120)  # fmt: skip
    with TestClient(create_app(settings)) as client:
        runtime = client.app.state.runtime
        assert isinstance(runtime.runs, DaskPool)
        workers = runtime.runs._client.scheduler_info()["workers"]
        assert len(workers) == 1
        assert [w["memory_limit"] for w in workers.values()] == [2048 * 2**20]
        scenario = client.get("/v1/scenarios/seed").json()
        run = client.post("/v1/simulations",
                          json={**scenario, "simulation": {"horizon_s": 2.0, "samples": 21}})  # fmt: skip
        assert run.status_code == 201 and run.json()["status"] == "succeeded", run.text
        page = client.get(run.json()["links"]["trajectories"]).json()
        assert page["rows"] == 21 * 6
        # The hard deadline: a job past it is stopped and reported as a timeout.
        outcome = runtime.runs.call("simulation", {"scenario": None}, timeout_s=0.0, label="x")
        assert outcome["error"]["kind"] == "timeout"
