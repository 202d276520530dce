"""A finished run is answered with the JSON stored when it finished, unchanged.

Whoever stores a run's outcome (its worker, or the runner) also stores the run's public
JSON (:func:`api.schemas.run_json` of the run as stored); the POST that waited for the
run answers it without reading the run back, and ``GET`` of a finished run answers the
stored bytes without decoding them. These tests check that those bytes are what
decoding the stored run gives (the answer before they were stored), before and after
a restart of the server on the same store, that another root path still gets its own
links, and that runs without stored JSON (failed in bulk as orphaned, or stored by an
older server) are answered by decoding them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from api.main import create_app
from api.schemas import run_json
from api.settings import Settings
from api.store import RunStore

FORBID_ERROR_LOGS = True


def _short(client: TestClient) -> dict[str, Any]:
    seed = client.get("/v1/scenarios/seed").json()
    return {**seed, "simulation": {"horizon_s": 2.0, "samples": 21}}


def _store(tmp_path: Path) -> RunStore:
    return RunStore(f"sqlite:///{tmp_path / 'data' / 'runs.sqlite3'}")


def test_the_stored_json_is_the_decoded_run_before_and_after_a_restart(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    client = make_client()
    posted = client.post("/v1/simulations", json=_short(client))
    assert posted.status_code == 201, posted.text
    run_id = posted.json()["id"]
    assert posted.headers["location"] == f"/v1/simulations/{run_id}"
    got = client.get(f"/v1/simulations/{run_id}")
    assert got.status_code == 200 and got.headers["content-type"] == "application/json"
    assert got.content == posted.content  # the POST's answer, byte for byte
    answer = got.json()
    assert answer["status"] == "succeeded" and answer["links"]["self"] == posted.headers["location"]
    # The same as decoding the stored run and encoding it (what GET answered before).
    store = _store(tmp_path)
    record = store.get(run_id)
    assert record is not None
    assert store.get_public(run_id) == got.content == run_json(record)
    store.close()
    client.__exit__(None, None, None)
    # Another server process on the same store answers the same bytes.
    with TestClient(create_app(Settings(data_dir=tmp_path / "data", executor="thread"))) as again:
        restarted = again.get(f"/v1/simulations/{run_id}")
        assert restarted.status_code == 200 and restarted.content == got.content
        # A root path is part of the links: encoded anew for it, the rest the same.
    with TestClient(
        create_app(Settings(data_dir=tmp_path / "data", executor="thread")), root_path="/api"
    ) as proxied:
        below = proxied.get(f"/v1/simulations/{run_id}").json()
        assert below["links"]["self"] == f"/api/v1/simulations/{run_id}"
        assert below["links"]["trajectories"] == f"/api/v1/simulations/{run_id}/trajectories"
        assert {k: v for k, v in below.items() if k != "links"} == {
            k: v for k, v in answer.items() if k != "links"
        }


def test_a_run_failed_without_stored_json_is_decoded(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    client = make_client()
    store = _store(tmp_path)
    # As an older server stored an outcome, and as orphans are failed: no public JSON.
    record = store.create(_short(client), {"warnings": []}, "seed", 6, running=True)
    assert store.finish(record.id, error={"kind": "timeout", "message": "too slow", "detail": []})
    assert store.get_public(record.id) == store.get(record.id)  # the record: nothing stored
    got = client.get(f"/v1/simulations/{record.id}")
    assert got.status_code == 200
    stored = store.get(record.id)
    assert stored is not None and got.content == run_json(stored)
    assert got.json()["error"]["message"] == "too slow"
    store.close()


def test_a_run_in_progress_and_a_missing_one(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    client = make_client()
    store = _store(tmp_path)
    record = store.create(_short(client), {"warnings": []}, "seed", 6)
    got = client.get(f"/v1/simulations/{record.id}")
    assert got.status_code == 200 and json.loads(got.content)["status"] == "queued"
    assert got.json()["links"]["trajectories"] is None
    missing = client.get("/v1/simulations/0123456789abcdef")
    assert missing.status_code == 404 and "no simulation run" in missing.json()["detail"]
    store.close()
