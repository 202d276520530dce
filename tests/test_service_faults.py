"""Storage faults and slow clients against the real server (``dispatch serve``).

* A read-only data directory: ``/health`` says so (503, the reason, a log
  line); a new run is refused with 503, never answered 201; a run in progress
  whose outcome cannot be stored is reported with 503 and a log line, not
  left "running"; restarting on the broken store stops with one clear line
  (no traceback); once the directory is writable again the interrupted run is
  failed with its reason and the earlier run is intact.
* A database file deleted under the server: 503 with the reason and a log line.
* A client that sends its body a byte at a time is answered 408 before its
  body is complete; an idle keep-alive connection is closed by the server.

The run in progress is held there by stopping its worker (``held`` in
``service_server.py``) until the store is broken; every wait polls a condition.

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
from pathlib import Path

import pytest
from service_server import (
    HANG_GUARD_S,
    can_drop_privileges,
    held,
    serve,
    start,
    wait_for,
    wait_status,
)

import dispatch

pytestmark = pytest.mark.slow  # real server or worker processes

SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
SHORT = {**SEED, "simulation": {"horizon_s": 5.0, "samples": 51}}
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (INFO|WARNING|ERROR) [\w.]+: ")


def read_only(path: Path, on: bool) -> None:
    """chmod the data directory and its files read-only (or writable again)."""
    for p in [path, *path.iterdir()]:
        mode = p.stat().st_mode
        if on:
            p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
        else:
            p.chmod(mode | stat.S_IWUSR)


@pytest.mark.skipif(not can_drop_privileges(), reason="root without setpriv ignores chmod")
def test_a_read_only_data_directory(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    with serve(data, log, unprivileged=True, workers=1, wait_s=0) as server:
        with server.client() as http:
            first = http.post("/v1/simulations", json=SHORT)
            assert first.status_code == 202, first.text
            done = wait_status(http, first.headers["location"], ("succeeded", "failed"))
            assert done["status"] == "succeeded", done
            before = http.get(done["links"]["trajectories"], params={"format": "csv"}).text
            worker = server.worker("runs-0")
            try:
                with held([worker]):  # the next run stays in progress until released
                    pending = http.post("/v1/simulations", json=SHORT)
                    assert pending.status_code == 202, pending.text
                    location = pending.headers["location"]
                    assert wait_status(http, location, ("running",))["status"] == "running"
                    read_only(data, True)
                    r = http.get("/health")
                    assert r.status_code == 503 and "retry-after" in r.headers
                    assert "readonly" in r.json()["detail"], r.json()
                    r = http.post("/v1/simulations", json=SHORT)
                    assert r.status_code == 503 and "readonly" in r.json()["detail"], r.text
                # released: the run finishes, and its outcome cannot be stored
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
        assert proc.wait(timeout=HANG_GUARD_S) == 2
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
            again = http.get(done["links"]["trajectories"], params={"format": "csv"})
            assert again.text == before


def test_a_deleted_database_file(tmp_path: Path) -> None:
    data, log = tmp_path / "data", tmp_path / "server.log"
    with serve(data, log, workers=1, wait_s=0) as server:
        with server.client() as http:
            run = http.post("/v1/simulations", json=SHORT)
            assert run.status_code == 202
            assert wait_status(http, run.headers["location"], ("succeeded",))["status"] == "succeeded"
            (data / "runs.sqlite3").unlink()
            r = http.get("/health")
            assert r.status_code == 503
            # Without keys the caller is told the file's name, never where the store lives.
            assert r.json()["detail"].endswith("the database file runs.sqlite3 is missing")
            assert str(data) not in r.text
            assert http.post("/v1/simulations", json=SHORT).status_code == 503
            assert http.get(run.headers["location"]).status_code == 503
            assert http.post("/v1/equilibrium", json=SEED).status_code == 200
    text = server.text()
    assert "ERROR api: run store failure (health check): the database file" in text
    assert "ERROR api: run store failure (POST /v1/simulations)" in text
    assert "Traceback" not in text


def _raw(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=HANG_GUARD_S)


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
            answer = b""
            # A byte every 0.1 s, never the whole body: any answer before it is complete is
            # the server's cut (how soon it comes depends on the machine: not checked).
            for _ in range(990):
                try:
                    s.sendall(b" ")
                except OSError:  # cut: its answer may still be waiting to be read
                    s.settimeout(HANG_GUARD_S)
                    answer += s.recv(4096)
                    break
                s.settimeout(0.1)
                try:
                    answer += s.recv(4096)
                except TimeoutError:
                    continue
                if answer:
                    break
            assert answer.startswith(b"HTTP/1.1 408"), answer
        finally:
            s.close()
        s = _raw(port)
        try:
            s.sendall(b"GET /v1/scenarios HTTP/1.1\r\nHost: x\r\n\r\n")
            assert _read_response(s).startswith(b"HTTP/1.1 200")
            s.sendall(b"GET /v1/scenarios HTTP/1.1\r\nHost: x\r\n\r\n")  # kept alive
            assert _read_response(s).startswith(b"HTTP/1.1 200")
            s.settimeout(HANG_GUARD_S)  # idle, sending nothing: the server closes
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
    assert proc.wait(timeout=HANG_GUARD_S) == 2
    (line,) = log.read_text().splitlines()
    assert line.startswith(f"dispatch: error: cannot open the run store at {blocker}")
    # The same store under plain uvicorn: its one-line reason in the log, no traceback.
    env = {**os.environ, "DISPATCH_DATA_DIR": str(blocker), "DISPATCH_WORKERS": "1"}
    out = subprocess.run(
        [sys.executable, "-m", "uvicorn", "--factory", "api.main:create_app", "--port", "0"],
        env=env, capture_output=True, text=True, timeout=HANG_GUARD_S, check=False,
        cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert out.returncode != 0
    assert f"cannot open the run store at {blocker}" in out.stderr
    assert "Traceback" not in out.stderr
