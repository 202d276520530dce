"""Storage faults and slow clients against the real server (``dispatch serve``).

* A read-only data directory: ``/health`` says so (503, the reason, a log
  line); a new run is refused with 503, never answered 201; a run in progress
  whose outcome cannot be stored is reported with 503 and a log line, not
  left "running"; restarting on the broken store stops with one clear line
  (no traceback); once the directory is writable again the interrupted run is
  failed with its reason and the earlier run is intact.
* A database file deleted under the server: 503 with the reason and a log line.
* A client that sends its body a byte at a time is answered 408 within
  ``body_timeout_s``; an idle keep-alive connection is closed after
  ``keep_alive_s``.

As root, the server runs without the capabilities that bypass file
permissions (see ``service_server.py``), so ``chmod`` makes the directory
read-only for it.
"""

from __future__ import annotations

import json
import os
import re
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import make_random_table as random_table
from service_server import can_drop_privileges, serve, start, wait_status

import dispatch

SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
SHORT = {**SEED, "simulation": {"horizon_s": 5.0, "samples": 51}}
# Several seconds of explicit integration: 40 units (320 states) for 1200 s, converging.
LONG = json.loads(json.dumps(dispatch.load_scenario(
    random_table(40, 5),
    controller={"order": 3, "k": [3.0, 3.0], "consensus_gain": 300.0, "epsilon": 0.03},
    horizon_s=1200.0, samples=601,
).to_dict()))  # fmt: skip
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (INFO|WARNING|ERROR) [\w.]+: ")


def read_only(path: Path, on: bool) -> None:
    """chmod the data directory and its files read-only (or writable again)."""
    for p in [path, *path.iterdir()]:
        mode = p.stat().st_mode
        if on:
            p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
        else:
            p.chmod(mode | stat.S_IWUSR)


def wait_for(predicate: Any, timeout: float = 120.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


@pytest.mark.skipif(not can_drop_privileges(), reason="root without setpriv ignores chmod")
def test_a_read_only_data_directory(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    with serve(data, log, unprivileged=True, workers=1, wait_s=3) as server:
        with server.client() as http:
            done = http.post("/v1/simulations", json=SHORT)
            assert done.status_code == 201 and done.json()["status"] == "succeeded"
            before = http.get(done.json()["links"]["trajectories"], params={"format": "csv"}).text
            long = http.post("/v1/simulations", json=LONG)
            assert long.status_code == 202, long.text
            location = long.headers["location"]
            assert wait_status(http, location, ("running",))["status"] == "running"
            read_only(data, True)
            try:
                r = http.get("/health")
                assert r.status_code == 503 and "retry-after" in r.headers
                assert "readonly" in r.json()["detail"], r.json()
                r = http.post("/v1/simulations", json=SHORT)
                assert r.status_code == 503 and "readonly" in r.json()["detail"], r.text
                marker = "its outcome could not be stored"
                assert wait_for(lambda: marker in server.text()), server.text()
                r = http.get(location)  # SQLite cannot even read a read-only WAL database
                assert r.status_code == 503 and "readonly" in r.text, r.text
            finally:
                read_only(data, False)
        read_only(data, True)
    try:
        lines = server.text().splitlines()
        assert any(
            LOG_LINE.match(x) and "ERROR api: run store failure (health check): attempt to "
            "write a readonly database" in x for x in lines
        ), lines
        assert any(marker in x and LOG_LINE.match(x) for x in lines)
        # A restart on the read-only store stops at once, with one line.
        restart = tmp_path / "restart.log"
        proc = start(data, restart, unprivileged=True, workers=1)
        assert proc.wait(timeout=120) == 2
        (line,) = restart.read_text().splitlines()
        assert re.match(rf"dispatch: error: cannot (open|write to) the run store at {data}", line)
        assert line.endswith("(check DISPATCH_DATA_DIR)") and "readonly" in line
    finally:
        read_only(data, False)
    assert "Traceback" not in server.text()
    with serve(data, tmp_path / "again.log", workers=1) as server:
        with server.client() as http:
            run = http.get(location).json()
            assert run["status"] == "failed"
            assert run["error"]["message"] == "the server stopped while the run was in progress"
            again = http.get(done.json()["links"]["trajectories"], params={"format": "csv"})
            assert again.text == before


def test_a_deleted_database_file(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    with serve(data, log, workers=1, wait_s=5) as server:
        with server.client() as http:
            run = http.post("/v1/simulations", json=SHORT)
            assert run.status_code == 201
            (data / "runs.sqlite3").unlink()
            r = http.get("/health")
            assert r.status_code == 503
            assert r.json()["detail"].endswith(f"the database file {data / 'runs.sqlite3'} is missing")
            assert http.post("/v1/simulations", json=SHORT).status_code == 503
            assert http.get(run.json()["links"]["self"]).status_code == 503
            assert http.post("/v1/equilibrium", json=SEED).status_code == 200
    text = server.text()
    assert "ERROR api: run store failure (health check): the database file" in text
    assert "ERROR api: run store failure (POST /v1/simulations)" in text
    assert "Traceback" not in text


def _raw(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=10)


def _read_response(s: socket.socket) -> bytes:
    """One whole response (headers and a Content-Length body) from a raw socket."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(4096)
        assert chunk, data
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = int(re.search(rb"(?i)content-length: *(\d+)", head).group(1))  # type: ignore[union-attr]
    while len(rest) < length:
        chunk = s.recv(65536)
        assert chunk
        rest += chunk
    return head


def test_slow_bodies_and_idle_connections_are_cut(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    with serve(data, log, workers=1, body_timeout_s=1, keep_alive_s=1) as server:
        port = int(server.base.rsplit(":", 1)[1])
        s = _raw(port)
        try:
            s.sendall(b"POST /v1/equilibrium HTTP/1.1\r\nHost: x\r\nContent-Type: "
                      b"application/json\r\nContent-Length: 1000\r\n\r\n{")  # fmt: skip
            started = time.monotonic()
            answer = b""
            for _ in range(40):  # a byte every 0.1 s, for at most 4 s
                try:
                    s.sendall(b" ")
                except OSError:
                    break
                s.settimeout(0.1)
                try:
                    answer += s.recv(4096)
                except TimeoutError:
                    continue
                if answer:
                    break
            assert answer.startswith(b"HTTP/1.1 408"), answer
            assert time.monotonic() - started < 4
        finally:
            s.close()
        s = _raw(port)
        try:
            s.sendall(b"GET /v1/scenarios HTTP/1.1\r\nHost: x\r\n\r\n")
            assert _read_response(s).startswith(b"HTTP/1.1 200")
            s.sendall(b"GET /v1/scenarios HTTP/1.1\r\nHost: x\r\n\r\n")  # kept alive
            assert _read_response(s).startswith(b"HTTP/1.1 200")
            time.sleep(3.0)  # idle for longer than keep_alive_s: the server closes
            s.settimeout(5)
            try:
                assert s.recv(1) == b""
            except ConnectionResetError:
                pass
        finally:
            s.close()
    assert "Traceback" not in server.text()


def test_startup_on_an_unusable_store_is_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("x")
    log = tmp_path / "serve.log"
    proc = start(blocker, log, workers=1)
    assert proc.wait(timeout=60) == 2
    (line,) = log.read_text().splitlines()
    assert line.startswith(f"dispatch: error: cannot open the run store at {blocker}")
    # The same store under plain uvicorn: its one-line reason in the log, no traceback.
    env = {**os.environ, "DISPATCH_DATA_DIR": str(blocker), "DISPATCH_WORKERS": "1"}
    out = subprocess.run(
        [sys.executable, "-m", "uvicorn", "--factory", "api.main:create_app", "--port", "0"],
        env=env, capture_output=True, text=True, timeout=60, check=False,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert out.returncode != 0
    assert f"cannot open the run store at {blocker}" in out.stderr
    assert "Traceback" not in out.stderr
