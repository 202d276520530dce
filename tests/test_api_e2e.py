"""End to end: the real server in a subprocess, a CSV upload, a restart.

The server runs with its defaults (process pool of workers) on 127.0.0.1 on a
free port, with its data directory in a temporary folder. It is first started
with ``python -m uvicorn --factory api.main:create_app``, then restarted with
``dispatch serve``; every subprocess is stopped in a ``finally``.
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pandas as pd
import pytest

import dispatch

ROOT = Path(__file__).resolve().parents[1]
SEED_CSV = ROOT / "data" / "seed_table.csv"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def server(command: list[str], data_dir: Path, log: Path) -> Iterator[str]:
    """Start the server, wait until /health answers, stop it on exit."""
    port = free_port()
    env = {
        **os.environ,
        "DISPATCH_DATA_DIR": str(data_dir),
        "DISPATCH_WORKERS": "1",
        "DISPATCH_WAIT_S": "1",
    }
    cmd = [c.replace("{port}", str(port)) for c in command]
    with log.open("ab") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise AssertionError(
                    f"the server exited with {proc.returncode}:\n{log.read_text()}"
                )
            try:
                if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"the server did not start:\n{log.read_text()}")
            time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


UVICORN = [sys.executable, "-m", "uvicorn", "--factory", "api.main:create_app",
           "--host", "127.0.0.1", "--port", "{port}"]  # fmt: skip
DISPATCH_SERVE = [sys.executable, "-c", "import sys; from api.cli import main; sys.exit(main())",
                  "serve", "--host", "127.0.0.1", "--port", "{port}"]  # fmt: skip


def test_csv_upload_run_converges_and_survives_a_restart(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    log = tmp_path / "server.log"
    table = SEED_CSV.read_bytes()
    reference = dispatch.equilibrium(dispatch.load_scenario(dispatch.read_table(table)))

    with server(UVICORN, data_dir, log) as base:
        with httpx.Client(base_url=base, timeout=30) as http:
            r = http.post("/v1/simulations", files={"table": ("seed_table.csv", table, "text/csv")})
            assert r.status_code in (201, 202), r.text
            location = r.headers["location"]
            deadline = time.monotonic() + 60
            run = r.json()
            while run["status"] in ("queued", "running") and time.monotonic() < deadline:
                time.sleep(0.2)
                run = http.get(location).json()
            assert run["status"] == "succeeded", run
            assert run["converged"] is True

            csv = http.get(f"{location}/trajectories", params={"format": "csv"})
            assert csv.status_code == 200
            frame = pd.read_csv(io.StringIO(csv.text))
            final = frame[frame["time_s"] == frame["time_s"].max()].set_index("unit")["y_mw"]
            assert final.to_dict() == pytest.approx(reference.dispatch.to_dict(), abs=1e-4)
            eq = {e["name"]: e["p_mw"] for e in run["equilibrium"]["dispatch"]}
            assert eq == pytest.approx(reference.dispatch.to_dict(), abs=1e-9)

    with server(DISPATCH_SERVE, data_dir, log) as base:
        with httpx.Client(base_url=base, timeout=30) as http:
            again = http.get(location)
            assert again.status_code == 200
            assert again.json()["status"] == "succeeded"
            assert again.json()["dispatch"] == run["dispatch"]
            listed = http.get("/v1/simulations").json()
            assert [r["id"] for r in listed["data"]] == [run["id"]]
            rows = http.get(f"{location}/trajectories", params={"variable": "y_mw"}).json()
            assert rows["rows"] == len(frame)

    text = log.read_text()
    assert "Traceback" not in text and "internal error" not in text
