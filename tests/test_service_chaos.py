"""Chaos: kill -9 a worker, then the server, during runs; restart; count the damage.

Held workers keep their runs "running" until the test moves on, so no step
depends on how long a run takes: the runs can be short.

The real server (``dispatch serve``, two run workers) on a free loopback port:

1. Two short runs finish (one on each run worker); their results and
   trajectories are checksummed (and two more before step 3).
2. Both run workers are held (SIGSTOP) and two runs start, one on each; one
   worker is killed with SIGKILL, the other released. Exactly the run the dead
   one held fails, with the worker's death as its reason; the other run, on
   the healthy worker, succeeds. The log says which worker died and the pid
   that replaced it, and that pid is a live worker.
3. With the run workers held again, two more runs start and the server itself
   is killed with SIGKILL. Every worker exits with it (none is left behind).
4. The server restarts on the same store: every accepted run is either
   succeeded with the checksums it had (the runs of step 1 and the survivor
   of step 2) or failed with a reason (the killed run, the interrupted ones).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_server import alive, children, cmdline, held, serve, wait_gone, wait_status

import dispatch

pytestmark = pytest.mark.slow  # real server or worker processes

SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
SHORT = {**SEED, "simulation": {"horizon_s": 5.0, "samples": 51}}
DONE = ("succeeded", "failed")


def checksum(http: httpx.Client, run: dict[str, Any]) -> str:
    """A digest of a succeeded run's stored results and trajectories."""
    body = http.get(run["links"]["self"]).json()
    trajectories = http.get(body["links"]["trajectories"], params={"format": "csv"})
    assert trajectories.status_code == 200
    stored = {k: body[k] for k in ("dispatch", "multiplier", "price", "gains", "equilibrium",
                                    "diagnostics", "time_to_converge_s")}  # fmt: skip
    digest = hashlib.sha256(json.dumps(stored, sort_keys=True).encode())
    digest.update(trajectories.content)
    return digest.hexdigest()


def finish_runs(http: httpx.Client, accepted: dict[str, str | None]) -> None:
    """Two runs one after the other, so one on each run worker; each succeeds."""
    for _ in range(2):
        r = http.post("/v1/simulations", json=SHORT)
        assert r.status_code == 202
        run = wait_status(http, r.headers["location"], DONE)
        assert run["status"] == "succeeded", run
        accepted[r.headers["location"]] = checksum(http, run)


def start_runs(http: httpx.Client, n: int) -> list[str]:
    """Start ``n`` runs (on held workers: they stay running) and wait until each is."""
    locations = []
    for _ in range(n):
        r = http.post("/v1/simulations", json=SHORT)
        assert r.status_code == 202, r.text
        locations.append(r.headers["location"])
    for location in locations:
        assert wait_status(http, location, ("running", *DONE))["status"] == "running"
    return locations


def test_kill_a_worker_then_the_server_during_runs(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    accepted: dict[str, str | None] = {}  # location -> checksum when it succeeded
    with serve(data, log, workers=2, wait_s=0, max_concurrent_runs=4) as server:
        with server.client() as http:
            # 1. Runs that finish, one on each run worker (the pool hands out its idle
            # workers in turn), so that both have started before any is held.
            finish_runs(http, accepted)
            # 2. One worker killed during two runs.
            victim = server.worker("runs-0")
            healthy = server.worker("runs-1")
            server_pid = server.pid
            with held([victim, healthy]):
                pair = start_runs(http, 2)
                os.kill(victim, signal.SIGKILL)
            runs = [wait_status(http, loc, DONE) for loc in pair]
            failed = [r for r in runs if r["status"] == "failed"]
            assert len(failed) == 1, runs
            (survivor,) = [r for r in runs if r["status"] == "succeeded"]
            assert failed[0]["error"]["kind"] == "worker"
            assert "killed by signal SIGKILL" in failed[0]["error"]["message"]
            for location, run in zip(pair, runs, strict=True):
                accepted[location] = checksum(http, run) if run is survivor else None
            assert alive(healthy) and not alive(victim)
            replacement = server.worker("runs-0")
            assert replacement != victim and alive(replacement)
            line = (f"worker runs-0 (pid {victim}) was killed by signal SIGKILL during run "
                    f"{failed[0]['id']}; restarted as pid {replacement}")  # fmt: skip
            assert line in server.text()
            # 3. The server killed during two more runs: no process is left behind.
            # A worker stopped while it boots would not die with the server (it asks
            # for that once booted): runs on both first, so the replacement is up.
            finish_runs(http, accepted)
            with held([replacement, healthy]):
                interrupted = start_runs(http, 2)
                family = children(server_pid)
                assert len([p for p in family if "api.worker" in cmdline(p)]) == 3
                server.proc.send_signal(signal.SIGKILL)
                server.proc.wait()
                assert wait_gone(family) == []
            for location in interrupted:
                accepted[location] = None
    # 4. Restart: every accepted run succeeded intact or failed with a reason.
    with serve(data, tmp_path / "restart.log", workers=2) as server:
        with server.client() as http:
            assert http.get("/v1/simulations").json()["count"] == len(accepted) == 8
            for location, digest in accepted.items():
                run = http.get(location).json()
                if digest is not None:
                    assert run["status"] == "succeeded" and checksum(http, run) == digest
                else:
                    assert run["status"] == "failed" and run["error"]["message"], run
            reasons = sorted(http.get(loc).json()["error"]["kind"]
                             for loc, d in accepted.items() if d is None)  # fmt: skip
            assert reasons == ["interrupted", "interrupted", "worker"]
    for text in (log.read_text(), (tmp_path / "restart.log").read_text()):
        assert "Traceback" not in text
