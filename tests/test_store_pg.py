"""The run store on PostgreSQL: a throwaway server started for these tests.

The server is PostgreSQL's own binaries (``initdb``, ``pg_ctl``; Debian's
``postgresql`` package, which ``.ci/run`` installs) in a temporary folder,
listening on a Unix socket only, run as an unprivileged user when the tests run
as root (PostgreSQL refuses root). The tests skip only when the binaries or the
driver are absent.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from api.main import create_app
from api.results import decode_trajectories, encode_trajectories
from api.settings import Settings
from api.store import RunStore

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

psycopg = pytest.importorskip("psycopg")


def _binary(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return candidates[-1] if candidates else None


def _as_user(user: str | None, argv: list[str]) -> list[str]:
    return argv if user is None else ["runuser", "-u", user, "--", *argv]


@pytest.fixture(scope="module")
def pg_url() -> Iterator[str]:
    initdb, pg_ctl = _binary("initdb"), _binary("pg_ctl")
    if initdb is None or pg_ctl is None:
        pytest.skip("PostgreSQL's initdb and pg_ctl are not installed")
    user = None
    if os.geteuid() == 0:
        user = "postgres" if _has_user("postgres") else "nobody"
    root = Path(tempfile.mkdtemp(prefix="dispatch-pg-"))
    data, sock = root / "data", root / "sock"
    sock.mkdir()
    if user is not None:
        entry = pwd.getpwnam(user)
        for path in (root, sock):
            os.chown(path, entry.pw_uid, entry.pw_gid)
    subprocess.run(_as_user(user, [initdb, "-D", str(data), "-U", "dispatch", "--auth=trust",
                                   "-E", "UTF8"]), check=True, capture_output=True, timeout=120)  # fmt: skip
    options = f"-c listen_addresses='' -k {sock} -c fsync=off"
    subprocess.run(_as_user(user, [pg_ctl, "-D", str(data), "-o", options, "-l",
                                   str(root / "log"), "-w", "-t", "60", "start"]),
                   check=True, capture_output=True, timeout=120)  # fmt: skip
    try:
        with psycopg.connect(host=str(sock), user="dispatch", dbname="postgres",
                             autocommit=True) as conn:  # fmt: skip
            conn.execute("CREATE DATABASE runs")
        yield f"postgresql+psycopg://dispatch@/runs?host={sock}"
    finally:
        subprocess.run(_as_user(user, [pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"]),
                       capture_output=True, timeout=120)  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


def test_the_store_round_trips_on_postgresql(pg_url: str) -> None:
    store = RunStore(pg_url)
    try:
        store.check()
        assert store.where.startswith("postgresql+psycopg://dispatch@/runs")
        assert store.free_bytes() is None
        frame = pd.DataFrame({"time_s": np.repeat([0.0, 1.0, 2.0], 2), "unit": ["G1", "G2"] * 3,
                              "P_mw": np.arange(6.0)})  # fmt: skip
        first = store.create({"name": "a"}, {"k": 1}, "a", 2, owner="o1")
        second = store.create({"name": "b"}, {}, "b", 2, owner="o2")
        assert store.mark_running(first.id)
        stored = encode_trajectories(frame, block_rows=4)
        assert store.finish(first.id, result={"converged": True}, trajectories=stored)
        got = store.get(first.id, owner="o1")
        assert got is not None and got.status == "succeeded" and got.result == {"converged": True}
        assert store.get(first.id, owner="o2") is None
        seq, layout = store.trajectory_layout(first.id)  # type: ignore[misc]
        assert layout == stored.layout
        blocks = {(k, b): store.trajectory_block(seq, b, [k])[k] for k, b in stored.blocks}
        back = decode_trajectories(type(stored)(layout, blocks))
        pd.testing.assert_frame_equal(back, frame)
        rows, total, more = store.page(limit=1)
        assert [r.id for r in rows] == [second.id] and total == 2 and more
        assert store.recover_interrupted() == 1  # the second, still queued
        store.save_plot(first.id, "price", b"\x89PNG")
        assert store.plot(first.id, "price") == b"\x89PNG"
        assert store.delete(first.id)
        assert store.counts() == {"runs": 1, "trajectories": 0, "plots": 0}
    finally:
        store.close()


def test_the_service_runs_on_a_postgresql_store(pg_url: str, tmp_path: Path) -> None:
    settings = Settings(database_url=pg_url, data_dir=tmp_path, executor="thread", workers=1)
    with TestClient(create_app(settings)) as client:
        assert client.get("/health").status_code == 200
        scenario = client.get("/v1/scenarios/seed").json()
        run = client.post("/v1/simulations",
                          json={**scenario, "simulation": {"horizon_s": 2.0, "samples": 21}})  # fmt: skip
        assert run.status_code == 201 and run.json()["status"] == "succeeded", run.text
        page = client.get(run.json()["links"]["trajectories"]).json()
        assert page["rows"] == 21 * 6 and page["samples"] == 21
        listed = client.get("/v1/simulations").json()
        assert listed["data"][0]["id"] == run.json()["id"]
