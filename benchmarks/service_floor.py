"""What one request to any FastAPI route costs a server process on this machine.

The floor under :mod:`benchmarks.service`'s figures: a FastAPI app with one ``async``
route that answers a small JSON object, served by uvicorn as ``dispatch serve`` serves
its app (httptools, uvloop when it is installed, no access log). Its CPU per ``GET``
is read from its CPU-time clock (:func:`benchmarks.service._cpu_s`) around each
request, sent back to back and with a pause before each: a seed run's ``POST`` and
the read after it come when the server has been idle for the worker's 30-40 ms of
simulation, and a process woken after a pause finds its caches cold.

Run: ``python -m benchmarks.service_floor [--requests N] [--pause-ms P ...]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

import httpx

from benchmarks import service

__all__ = ["floor"]

_APP = """
import sys
import uvicorn
from fastapi import FastAPI

app = FastAPI()


@app.get("/ping")
async def ping() -> dict:
    return {"status": "ok"}


uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), http="httptools",
            log_level="warning", access_log=False)
"""


def floor(
    requests: int = 300, pauses_ms: tuple[float, ...] = (0.0, 2.0, 30.0)
) -> dict[float, float]:
    """The server's CPU per request (ms, the median over ``requests``) for each pause
    before a request (ms)."""
    port = service._free_port()
    proc = subprocess.Popen([sys.executable, "-c", _APP, str(port)])
    try:
        service.wait_until_serving(proc, f"http://127.0.0.1:{port}/ping", within_s=60)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            for _ in range(100):
                client.get("/ping")
            out = {}
            for pause in pauses_ms:
                spent = []
                for _ in range(requests):
                    time.sleep(pause / 1e3)
                    before = service._cpu_s(proc.pid)
                    client.get("/ping")
                    spent.append(1e3 * (service._cpu_s(proc.pid) - before))
                out[pause] = statistics.median(spent)
            return out
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.service_floor", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--requests", type=int, default=300)
    p.add_argument("--pause-ms", type=float, nargs="+", default=[0.0, 2.0, 30.0])
    args = p.parse_args(argv)
    load = os.getloadavg()[0]
    for pause, ms in floor(args.requests, tuple(args.pause_ms)).items():
        print(f"a bare FastAPI route, {pause:g} ms between requests: {ms:.2f} ms of server CPU")
    print(f"load average (1 min) at the start {load:.1f}, at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
