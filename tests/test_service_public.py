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
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import api.routes.simulations as simulations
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


def test_a_finished_run_is_read_on_the_event_loop_unless_that_would_wait(
    make_client: Callable[..., TestClient], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    posted = client.post("/v1/simulations", json=_short(client))
    assert posted.status_code == 201, posted.text
    location = posted.headers["location"]
    threads: list[str] = []
    to_thread = simulations.run_in_threadpool

    async def threaded(fn: Callable[..., Any], *args: Any) -> Any:
        threads.append(fn.__name__)
        return await to_thread(fn, *args)

    monkeypatch.setattr(simulations, "run_in_threadpool", threaded)
    got = client.get(location)
    assert got.status_code == 200 and got.content == posted.content and threads == []
    # A run not finished, and a read that would wait for a lock, go to a thread.
    store = _store(tmp_path)
    queued = store.create(_short(client), {"warnings": []}, "seed", 6)
    assert json.loads(client.get(f"/v1/simulations/{queued.id}").content)["status"] == "queued"
    assert threads == ["_simulation"]
    with monkeypatch.context() as m:
        m.setattr(RunStore, "public_at_once", lambda *args: None)
        again = client.get(location)
    assert again.status_code == 200 and again.content == posted.content
    assert threads == ["_simulation"] * 2
    store.close()


def test_a_read_at_once_does_not_wait_for_a_lock(tmp_path: Path) -> None:
    path = tmp_path / "runs.sqlite3"
    store = RunStore(f"sqlite:///{path}")
    record = store.create({}, {}, "seed", 6, running=True)
    assert store.public_at_once(record.id) is None  # not finished
    assert store.finish(record.id, result={}, public=lambda run: b'{"status": "succeeded"}')
    assert store.public_at_once(record.id) == b'{"status": "succeeded"}'
    assert store.public_at_once(record.id, owner="another key") is None
    assert store.public_at_once("0123456789abcdef") is None
    address = store.address()
    assert address is not None
    store.close()
    # Another connection holds the database's lock (exclusive locking mode, which a
    # WAL reader cannot read beside): a read at once answers None while it is held,
    # where get_public would wait up to the busy timeout.
    locker = sqlite3.connect(path, isolation_level=None, timeout=0)
    locker.execute("PRAGMA locking_mode=EXCLUSIVE")
    locker.execute("BEGIN EXCLUSIVE")
    locker.execute("UPDATE runs SET n_units = n_units")
    locker.execute("COMMIT")
    reader = RunStore.attach(address)
    try:
        assert reader.public_at_once(record.id) is None
    finally:
        locker.close()
    assert reader.public_at_once(record.id) == b'{"status": "succeeded"}'
    reader.close()
