"""Servers sharing one run store: leases, and the runs of a server that is gone.

The store tests (SQLite, no server) make a lease lapse by moving its renewal
time back, and a previous process by a pid that has exited. The service test
runs two real ``dispatch serve`` processes on one PostgreSQL database (the
throwaway server of ``test_store_pg``), kills one with SIGKILL while its run is
held in progress, and checks that the survivor goes on serving, fails exactly
the dead server's run once its lease has expired (and not while it was
renewed), that a restarted process leaves the survivor's run alone, and that
every stored run reads back whole.
"""

from __future__ import annotations

import datetime as dt
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import psycopg
import pytest
from service_server import held, serve, wait_for, wait_gone, wait_status
from sqlalchemy import create_engine, inspect, select, text, update
from sqlalchemy.engine import make_url
from test_service_chaos import DONE, SHORT, checksum
from test_store_pg import pg_url  # noqa: F401 (the PostgreSQL server, a fixture)

from api.settings import Settings
from api.store import ACTIVE, INTERRUPTED, LAPSED, RunStore, ServerLease

LEASE = {"lease_s": 2.0, "heartbeat_s": 0.25}


def _store(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'runs.sqlite3'}"


def _running(store: RunStore) -> str:
    run = store.create({"name": "x"}, {}, "x", 1)
    assert store.mark_running(run.id)
    return run.id


def _exited_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    return int(proc.stdout)


def test_a_live_lease_keeps_its_runs_and_a_lapsed_one_fails_them(tmp_path: Path) -> None:
    url = _store(tmp_path)
    a, b = RunStore(url), RunStore(url)
    try:
        a.register("/srv/a", lease_s=30)
        b.register("/srv/b", lease_s=30)
        mine, theirs = _running(b), _running(a)
        assert b.recover_orphans() == 0 and a.recover_orphans() == 0
        assert b.get(theirs).status == "running"  # type: ignore[union-attr]
        # a stops renewing: its lease lapses
        with a.engine.begin() as conn:
            conn.execute(update(ServerLease).where(ServerLease.id == a.server_id)
                         .values(renewed_at=dt.datetime.now(dt.UTC) - dt.timedelta(seconds=31)))  # fmt: skip
        assert b.recover_orphans() == 1
        failed = b.get(theirs)
        assert failed is not None and failed.status == "failed"
        assert failed.error == {"kind": "interrupted", "message": LAPSED, "detail": []}
        assert b.get(mine).status == "running"  # type: ignore[union-attr]
        # a comes back: its late outcome does not overwrite the failure, its lease is new
        assert not a.finish(theirs, result={"converged": True})
        assert b.get(theirs).status == "failed"  # type: ignore[union-attr]
        assert a.renew() is False and a.renew() is True
        assert b.recover_orphans() == 0
        assert b.finish(mine, result={"converged": True})
    finally:
        a.close()
        b.close()


def test_a_previous_process_of_the_same_home_is_gone_at_once(tmp_path: Path) -> None:
    url = _store(tmp_path)
    old, other, new = RunStore(url), RunStore(url), RunStore(url)
    try:
        old.register("/srv/a", lease_s=3600)
        other.register("/srv/b", lease_s=3600)
        left, alive = _running(old), _running(other)
        with old.engine.begin() as conn:  # the process that held this lease has exited
            conn.execute(update(ServerLease).where(ServerLease.id == old.server_id)
                         .values(pid=_exited_pid()))  # fmt: skip
        new.register("/srv/a", lease_s=3600)
        assert new.recover_orphans() == 1
        got = new.get(left)
        assert got is not None and got.error["message"] == INTERRUPTED  # type: ignore[index]
        assert new.get(alive).status == "running"  # type: ignore[union-attr]
        # Another home's process is never taken for gone by its pid (it may be elsewhere).
        with other.engine.begin() as conn:
            conn.execute(update(ServerLease).where(ServerLease.id == other.server_id)
                         .values(pid=_exited_pid()))  # fmt: skip
        assert new.recover_orphans() == 0
    finally:
        for store in (old, other, new):
            store.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def legacy_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """An empty store of each kind (PostgreSQL: a database of its own on the test server)."""
    if request.param == "sqlite":
        return _store(tmp_path)
    url = make_url(request.getfixturevalue("pg_url"))
    name = f"legacy_{tmp_path.name.lower().replace('-', '_')}"[:60]
    with psycopg.connect(host=url.query["host"], user=url.username, dbname="postgres",
                         autocommit=True) as conn:  # fmt: skip
        conn.execute(f'CREATE DATABASE "{name}"')
    return url.set(database=name).render_as_string(hide_password=False)


def test_runs_of_a_store_without_leases_are_failed_once_migrated(legacy_url: str) -> None:
    RunStore(legacy_url).close()
    engine = create_engine(legacy_url)
    with engine.begin() as conn:  # the layout before leases, with a run left running
        conn.execute(text("DROP TABLE servers"))
        conn.execute(text("ALTER TABLE runs DROP COLUMN server"))
        conn.execute(text(
            "INSERT INTO runs (id, status, created_at, scenario_name, n_units, scenario, "
            "options) VALUES ('a', 'running', '2026-01-01 00:00:00', 'old', 1, '{}', '{}')"
        ))  # fmt: skip
    assert "server" not in {c["name"] for c in inspect(engine).get_columns("runs")}
    store = RunStore(legacy_url)
    try:
        assert "server" in {c["name"] for c in inspect(engine).get_columns("runs")}
        assert inspect(engine).has_table("servers")
        store.register("/srv/a", lease_s=30)
        assert store.recover_orphans() == 1
        assert store.get("a").error["message"] == INTERRUPTED  # type: ignore[index,union-attr]
        assert store.create({}, {}, "new", 1).server == store.server_id
    finally:
        store.close()
        engine.dispose()


def test_the_heartbeat_must_be_shorter_than_the_lease() -> None:
    with pytest.raises(
        ValueError, match=r"DISPATCH_HEARTBEAT_S .* must be less than DISPATCH_LEASE_S"
    ):
        Settings(lease_s=5, heartbeat_s=5)


# ------------------------------------------------------------------ two real servers
def _beats(store: RunStore, pid: int) -> int:
    with store.engine.connect() as conn:
        found = conn.execute(select(ServerLease.beats).where(ServerLease.pid == pid)).scalar()
    return -1 if found is None else int(found)


def _beaten(store: RunStore, pid: int, n: int) -> None:
    """Wait until the server ``pid`` has renewed its lease (and swept) ``n`` more times."""
    start = _beats(store, pid)
    assert wait_for(lambda: _beats(store, pid) >= start + n + 1), (pid, start)


def _post(http: httpx.Client) -> str:
    r = http.post("/v1/simulations", json=SHORT)
    assert r.status_code == 202, r.text
    return str(r.headers["location"])


def _finished(http: httpx.Client, location: str) -> dict[str, Any]:
    run = wait_status(http, location, DONE)
    assert run["status"] == "succeeded", run
    return run


@pytest.mark.slow
def test_two_servers_on_one_postgresql_store_and_one_killed(
    pg_url: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    store = RunStore(pg_url)
    settings = {"database_url": pg_url, "workers": 1, "wait_s": 0, **LEASE}
    # Enough beats of a live server to span more than a lease (each beat waits heartbeat_s).
    span = int(LEASE["lease_s"] / LEASE["heartbeat_s"]) + 2
    digests: dict[str, str] = {}  # run id -> checksum of a succeeded run, read where it ran
    failed: list[str] = []
    try:
        with (
            serve(tmp_path / "a", tmp_path / "a.log", **settings) as a,
            serve(tmp_path / "b", tmp_path / "b.log", **settings) as b,
            a.client() as http_a,
            b.client() as http_b,
        ):
            # Each run worker answers a job first (a worker held while it boots would not die
            # with its server).
            for http in (http_a, http_b):
                run = _finished(http, _post(http))
                digests[run["id"]] = checksum(http, run)
            victim = a.worker("runs-0")
            family = [a.pid, *a.workers()]
            with held([victim]):
                doomed = _post(http_a)
                assert wait_status(http_a, doomed, ("running", *DONE))["status"] == "running"
                doomed_id = doomed.rsplit("/", 1)[1]
                # b renews and sweeps for more than a lease: a's live lease keeps its run.
                _beaten(store, b.pid, span)
                assert http_b.get(doomed).json()["status"] == "running"
                # b writes runs while a is killed.
                during = [_post(http_b) for _ in range(2)]
                a.proc.send_signal(signal.SIGKILL)
                a.proc.wait()
                assert wait_gone(family) == []
            after = _post(http_b)
            for location in [*during, after]:
                run = _finished(http_b, location)
                digests[run["id"]] = checksum(http_b, run)
            # Once a's lease has expired, b fails its run, for that reason.
            lost = wait_status(http_b, doomed, DONE)
            assert lost["status"] == "failed", lost
            assert lost["error"] == {"kind": "interrupted", "message": LAPSED, "detail": []}
            failed.append(doomed_id)
            assert "marked 1 run(s) of stopped servers as failed" in b.text()
            # a restarts while b has a run in progress: b's run is left alone.
            worker_b = b.worker("runs-0")
            with held([worker_b]):
                busy = _post(http_b)
                assert wait_status(http_b, busy, ("running", *DONE))["status"] == "running"
                with serve(tmp_path / "a", tmp_path / "a2.log", **settings) as again:
                    _beaten(store, again.pid, 2)
                    with again.client() as http:
                        assert http.get(busy).json()["status"] == "running"
                        assert http.get(doomed).json()["error"]["message"] == LAPSED
                        run = _finished(http, _post(http))
                        digests[run["id"]] = checksum(http, run)
                    assert "interrupted run" not in again.text()
            run = _finished(http_b, busy)
            digests[run["id"]] = checksum(http_b, run)
            # Every stored run reads back whole, the same through b as where it ran; the
            # runs of one scenario have the same trajectories.
            rows, total, _ = store.page(limit=100)
            assert total == len(digests) + len(failed) == 8
            assert {r.id for r in rows} == {*digests, *failed}
            assert not [r.id for r in rows if r.status in ACTIVE]
            for run_id, digest in digests.items():
                body = http_b.get(f"/v1/simulations/{run_id}").json()
                assert body["status"] == "succeeded" and checksum(http_b, body) == digest
            links = [http_b.get(f"/v1/simulations/{run_id}").json()["links"] for run_id in digests]
            csv = {http_b.get(x["trajectories"], params={"format": "csv"}).text for x in links}
            assert len(csv) == 1
            (table,) = csv
            assert len(table.strip().splitlines()) == 1 + SHORT["simulation"]["samples"] * 6
        for log in ("a.log", "a2.log", "b.log"):
            assert "Traceback" not in (tmp_path / log).read_text()
        # Both servers stopped cleanly: they left the store's servers.
        with store.engine.connect() as conn:
            assert conn.execute(select(ServerLease.id)).all() == []
    finally:
        store.close()
