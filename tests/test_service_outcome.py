"""A run's outcome is written to the store by the worker that computed it.

The server process hands a run to a worker with the store's address
(:class:`api.store.StoreAddress`) and gets back only whether the outcome was
stored; it neither receives the trajectories nor encodes the result. These
tests check what the worker writes against the library's own simulation, that
a run deleted meanwhile stays deleted, that a replaced database file is
refused, and (against the real server) that a worker killed inside the
transaction of its outcome leaves the run failed for that cause, with nothing
half written.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from service_server import alive, held, serve, wait_for, wait_status
from sqlalchemy import insert

import dispatch
from api.results import TrajectoryLayout, decode_block
from api.schemas import run_json
from api.store import Run, RunStore, StoreError
from api.worker import run_simulation

SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
_RUNS = Run.__table__
SHORT = {**SEED, "simulation": {"horizon_s": 20.0, "samples": 201}}


def _job(scenario: Any) -> dict[str, Any]:
    return {"scenario": scenario, "initial": None, "estimator": None, "source": "json",
            "names": None, "max_horizon_s": 3600.0, "timeout_s": 600.0}  # fmt: skip


def _store(tmp_path: Path) -> RunStore:
    return RunStore(f"sqlite:///{tmp_path / 'runs.sqlite3'}")


def test_the_worker_writes_the_outcome_the_library_computes(tmp_path: Path) -> None:
    store = _store(tmp_path)
    scenario = dispatch.load_scenario(SHORT)
    record = store.create(SHORT, {}, scenario.name, scenario.n_players)
    assert store.mark_running(record.id)
    answer = run_simulation({**_job(scenario), "store": store.address(), "run_id": record.id})
    # Of the outcome only the run's public JSON goes back (for the POST that waits), as
    # stored beside the run and as encoded from the stored run; never the trajectories.
    assert set(answer) == {"stored", "finished"} and answer["stored"] is True
    stored = store.get(record.id)
    assert stored is not None and stored.status == "succeeded" and stored.error is None
    assert answer["finished"].public == store.get_public(record.id) == run_json(stored)
    assert answer["finished"].status == "succeeded" and answer["finished"].error_kind is None
    # The stored final dispatch and trajectories are the library's, unchanged.
    expected = dispatch.simulate(scenario)
    result = stored.result or {}
    final = {e["name"]: e["p_mw"] for e in result["dispatch"]}
    assert final == pytest.approx(expected.final_dispatch.to_dict(), rel=1e-12, abs=1e-12)
    assert result["converged"] == bool(expected.converged)
    seq, blob = store.trajectory_layout(record.id) or (0, b"")
    layout = TrajectoryLayout.from_bytes(blob)
    table = expected.trajectories
    assert len(layout.times) == table["time_s"].nunique()
    column = layout.columns.index("y_mw")
    rows = min(len(table), layout.block_rows)
    values = decode_block(store.trajectory_block(seq, 0, [column])[column])[:rows]
    np.testing.assert_allclose(values, table["y_mw"].to_numpy()[:rows], rtol=1e-12, atol=1e-12)
    store.close()


def test_a_run_deleted_meanwhile_stays_deleted(tmp_path: Path) -> None:
    store = _store(tmp_path)
    scenario = dispatch.load_scenario(SHORT)
    record = store.create(SHORT, {}, scenario.name, scenario.n_players)
    assert store.mark_running(record.id)
    assert store.delete(record.id)
    answer = run_simulation({**_job(scenario), "store": store.address(), "run_id": record.id})
    assert answer == {"stored": False}
    assert store.counts() == {"runs": 0, "trajectories": 0, "plots": 0}
    store.close()


def test_a_replaced_database_file_is_not_written(tmp_path: Path) -> None:
    store = _store(tmp_path)
    scenario = dispatch.load_scenario(SHORT)
    record = store.create(SHORT, {}, scenario.name, scenario.n_players)
    address = store.address()
    path = tmp_path / "runs.sqlite3"
    other = tmp_path / "other.sqlite3"
    RunStore(f"sqlite:///{other}").close()
    os.replace(other, path)  # another database now has the server's path
    answer = run_simulation({**_job(scenario), "store": address, "run_id": record.id})
    assert set(answer) == {"unstored"} and "was replaced" in answer["unstored"], answer
    with pytest.raises(StoreError, match="was replaced"):
        RunStore.attach(address)
    store.close()


def _holds_the_database(pid: int, path: Path) -> bool:
    """Whether process ``pid`` has the database file open (a transaction of its own)."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    found = False
    for fd in fds:
        try:
            found |= os.readlink(f"/proc/{pid}/fd/{fd}") == str(path)
        except OSError:
            continue
    return found


@pytest.mark.slow
def test_a_worker_killed_inside_its_outcome_transaction(tmp_path: Path) -> None:
    data = tmp_path / "data"
    with serve(data, tmp_path / "server.log", workers=1, wait_s=0) as server:
        database = (data / "runs.sqlite3").resolve()
        with server.client() as http:
            # A run first, so that the worker has answered a job before it is held.
            first = http.post("/v1/simulations", json=SHORT)
            assert wait_status(http, first.headers["location"], ("succeeded",))["status"] == (
                "succeeded"
            )
            worker = server.worker("runs-0")
            lock = sqlite3.connect(database, timeout=60, isolation_level=None)
            try:
                with held([worker]):
                    r = http.post("/v1/simulations", json=SHORT)
                    assert r.status_code == 202, r.text
                    location = r.headers["location"]
                    assert wait_status(http, location, ("running",))["status"] == "running"
                    # The store's write lock, taken while the worker is stopped: its outcome's
                    # transaction, once it begins, waits for it.
                    lock.execute("BEGIN IMMEDIATE")
                # The worker simulates, opens the database for its outcome and waits.
                assert wait_for(lambda: _holds_the_database(worker, database))
                os.kill(worker, signal.SIGKILL)
                assert wait_for(lambda: not alive(worker))  # gone before the lock is let go
            finally:
                if lock.in_transaction:
                    lock.rollback()
                lock.close()
            run = wait_status(http, location, ("succeeded", "failed"))
            assert run["status"] == "failed", run
            assert run["error"]["kind"] == "worker"
            assert "killed by signal SIGKILL" in run["error"]["message"]
            # Nothing of its outcome was written: no result, no trajectories.
            assert run.get("dispatch") == [] and run["links"]["trajectories"] is None
            assert http.get(f"{location}/trajectories").status_code == 409
            # The replacement worker stores the next run whole.
            again = http.post("/v1/simulations", json=SHORT)
            done = wait_status(http, again.headers["location"], ("succeeded", "failed"))
            assert done["status"] == "succeeded", done
            rows = http.get(done["links"]["trajectories"], params={"format": "csv"}).text
            assert len(rows.strip().splitlines()) == 1 + 201 * 6
    assert "Traceback" not in server.text()


def test_a_run_started_at_once_is_stored_running(tmp_path: Path) -> None:
    store = _store(tmp_path)
    started = store.create(SHORT, {}, "seed", 6, running=True)
    waiting = store.create(SHORT, {}, "seed", 6)
    got = store.get(started.id)
    assert got is not None and got.status == "running" and got.started_at == got.created_at
    assert not store.mark_running(started.id)  # it is not queued: nothing to mark
    assert (store.get(waiting.id) or started).status == "queued"
    assert store.mark_running(waiting.id)
    assert store.finish(started.id, result={"converged": True})
    assert (store.get(started.id) or waiting).status == "succeeded"
    store.close()


@pytest.mark.parametrize("running", [True, False])
def test_a_run_inserted_on_the_driver_is_the_row_a_core_insert_writes(
    tmp_path: Path, running: bool
) -> None:
    """A SQLite store inserts a run with SQLAlchemy's compiled SQL and conversions on the
    driver's connection: the row is the one Core's insert of the same values writes,
    type for type and byte for byte."""
    store = _store(tmp_path)
    result = {"equilibrium": {"price": 11.25, "dispatch": [{"name": "G1", "p_mw": 1e-17}]}}
    record = store.create(SHORT, {"warnings": [], "initial": None, "estimate": {"s": 1.5}},
                          "seed ü", 6, result=result if running else None,
                          owner="key-1" if running else None, running=running)  # fmt: skip
    twin = {c.name: getattr(record, c.name) for c in _RUNS.c if c.name not in ("seq", "public")}
    with store.engine.begin() as conn:
        conn.execute(insert(_RUNS), {**twin, "id": "twin"})
    columns = [c.name for c in _RUNS.c if c.name not in ("seq", "id")]
    picked = ", ".join(f"{c}, typeof({c})" for c in columns)
    raw = sqlite3.connect(tmp_path / "runs.sqlite3")
    rows = [raw.execute(f"SELECT {picked} FROM runs WHERE id = ?", (run_id,)).fetchone()
            for run_id in (record.id, "twin")]  # fmt: skip
    raw.close()
    assert rows[0] is not None and rows[0] == rows[1]
    assert store.get(record.id) == record
    store.close()
