"""Load on the HTTP service: concurrent equilibria and simulations on loopback.

:func:`load_test` sends ``equilibria`` ``POST /v1/equilibrium`` and
``simulations`` ``POST /v1/simulations`` at once (one connection each) to a
running server, retries every 429 after its ``Retry-After`` (capped), polls
every accepted run until it is done, and stops by itself at ``deadline_s``.
It reports every exchange's status and latency: the service passes when no
answer is a 5xx, every 429 carries ``Retry-After`` and every accepted run
succeeded.

:func:`rows` starts ``dispatch serve`` on a free port of 127.0.0.1 with its
defaults (two run workers on this machine, one request worker), runs the load
(200 equilibria and 50 simulations of the seed case, 20 s simulated each)
and returns rows for the benchmark table: median and p95 latency per kind,
then each kind alone for its throughput (answers or finished runs per second).

Run alone: ``python -m benchmarks.service [--equilibria N] [--simulations M]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
SERVE = [sys.executable, "-c", "import sys; from api.cli import main; sys.exit(main())",
         "serve"]  # fmt: skip

__all__ = ["LoadResult", "load_test", "rows", "seed_bodies"]


def seed_bodies(
    horizon_s: float = 20.0, samples: int = 201
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The seed case as an equilibrium body and as a short simulation body."""
    import dispatch

    seed = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
    return seed, {**seed, "simulation": {"horizon_s": horizon_s, "samples": samples}}


@dataclass
class LoadResult:
    """What the load saw: one entry per HTTP exchange."""

    exchanges: list[tuple[str, int, float, bool]] = field(default_factory=list)
    # (kind, status, latency in s, Retry-After present); status 0: transport error
    runs: list[str] = field(default_factory=list)  # final status of each accepted run
    unfinished: int = 0  # requests still without an answer at the deadline
    wall_s: float = 0.0

    def latencies(self, kind: str) -> list[float]:
        return sorted(t for k, s, t, _ in self.exchanges if k == kind and s and s != 429)

    def p95(self, kind: str) -> float:
        values = self.latencies(kind)
        return values[min(len(values) - 1, int(0.95 * len(values)))] if values else float("nan")

    def count(self, predicate: Any) -> int:
        return sum(1 for e in self.exchanges if predicate(e))

    @property
    def server_errors(self) -> int:
        return self.count(lambda e: e[1] >= 500)

    @property
    def transport_errors(self) -> int:
        return self.count(lambda e: e[1] == 0)

    @property
    def refusals_without_retry_after(self) -> int:
        return self.count(lambda e: e[1] == 429 and not e[3])

    def summary(self) -> str:
        by_status: dict[int, int] = {}
        for _, status, _, _ in self.exchanges:
            by_status[status] = by_status.get(status, 0) + 1
        parts = [f"{n}×{s or 'error'}" for s, n in sorted(by_status.items())]
        return (
            f"{len(self.exchanges)} exchanges in {self.wall_s:.1f} s ({', '.join(parts)}); "
            f"p95 latency: equilibrium {self.p95('equilibrium'):.2f} s, "
            f"simulation {self.p95('simulation'):.2f} s; runs: "
            f"{self.runs.count('succeeded')}/{len(self.runs)} succeeded"
        )


async def _post(
    client: httpx.AsyncClient, kind: str, url: str, body: dict[str, Any], result: LoadResult,
    deadline: float, max_wait_s: float,
) -> str | None:  # fmt: skip
    """POST until accepted (retrying 429s); the Location of an accepted run."""
    while time.monotonic() < deadline:
        started = time.monotonic()
        try:
            r = await client.post(url, json=body, timeout=max(1.0, deadline - started))
        except httpx.HTTPError:
            result.exchanges.append((kind, 0, time.monotonic() - started, False))
            return None
        latency = time.monotonic() - started
        retry = r.headers.get("retry-after")
        result.exchanges.append((kind, r.status_code, latency, retry is not None))
        if r.status_code == 429 and retry is not None:
            await asyncio.sleep(min(float(retry), max_wait_s))
            continue
        if kind == "simulation" and r.status_code in (201, 202):
            run = r.json()
            if run["status"] in ("succeeded", "failed"):
                result.runs.append(run["status"])
                return None
            return r.headers["location"]
        return None
    result.unfinished += 1
    return None


async def _poll(
    client: httpx.AsyncClient, location: str, result: LoadResult, deadline: float
) -> None:
    while time.monotonic() < deadline:
        started = time.monotonic()
        try:
            r = await client.get(location)
        except httpx.HTTPError:
            result.exchanges.append(("poll", 0, time.monotonic() - started, False))
            return
        result.exchanges.append(("poll", r.status_code, time.monotonic() - started, False))
        if r.status_code == 200 and r.json()["status"] in ("succeeded", "failed"):
            result.runs.append(r.json()["status"])
            return
        if r.status_code != 200:
            return
        await asyncio.sleep(0.2)
    result.unfinished += 1


def distinct(body: dict[str, Any], k: int) -> dict[str, Any]:
    """``body`` with its price intercept raised by k·0.001 $/MWh: other bytes, so that the
    server's content cache cannot answer it from an earlier request."""
    return {**body, "market": {**body["market"], "p0": body["market"]["p0"] + 1e-3 * k}}


async def _load(
    base: str, equilibria: int, simulations: int, deadline_s: float, max_wait_s: float,
    headers: dict[str, str] | None, distinct_bodies: bool = False,
) -> LoadResult:  # fmt: skip
    equilibrium_body, simulation_body = seed_bodies()
    bodies = iter(range(1, 10**9))

    def body(seed: dict[str, Any]) -> dict[str, Any]:
        return distinct(seed, next(bodies)) if distinct_bodies else seed

    result = LoadResult()
    deadline = time.monotonic() + deadline_s
    limits = httpx.Limits(max_connections=equilibria + simulations + 8, max_keepalive_connections=0)
    started = time.monotonic()
    async with httpx.AsyncClient(base_url=base, limits=limits, headers=headers,
                                 timeout=deadline_s) as client:  # fmt: skip

        async def simulation() -> None:
            location = await _post(client, "simulation", "/v1/simulations",
                                   body(simulation_body), result, deadline, max_wait_s)  # fmt: skip
            if location is not None:
                await _poll(client, location, result, deadline)

        def equilibrium() -> Any:
            return _post(client, "equilibrium", "/v1/equilibrium", body(equilibrium_body),
                         result, deadline, max_wait_s)  # fmt: skip

        tasks = [equilibrium() for _ in range(equilibria)]
        tasks += [simulation() for _ in range(simulations)]
        await asyncio.gather(*tasks)
    result.wall_s = time.monotonic() - started
    return result


def load_test(
    base: str,
    *,
    equilibria: int = 200,
    simulations: int = 50,
    deadline_s: float = 300.0,
    max_wait_s: float = 2.0,
    headers: dict[str, str] | None = None,
    distinct_bodies: bool = False,
) -> LoadResult:
    """Concurrent equilibria and simulations against the server at ``base``.

    Every request starts at once; a 429 is retried after its ``Retry-After``
    (at most ``max_wait_s``); accepted runs are polled until done. Nothing
    runs past ``deadline_s``: what has no answer by then is counted
    ``unfinished``. With ``distinct_bodies`` every request is a body the
    server has not seen (:func:`distinct`); else all are the seed's, byte for byte.
    """
    return asyncio.run(_load(base, equilibria, simulations, deadline_s, max_wait_s, headers,
                             distinct_bodies))  # fmt: skip


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until_serving(proc: subprocess.Popen[bytes], url: str, within_s: float = 120) -> None:
    """Return once ``GET url`` answers 200 from the server process ``proc``; RuntimeError
    if it exits or does not answer within ``within_s``."""
    deadline = time.monotonic() + within_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=5).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server did not start within {within_s:g} s")
        time.sleep(0.2)


@contextmanager
def serving(**settings: Any) -> Iterator[tuple[str, int]]:
    """``dispatch serve`` on a free port of 127.0.0.1 (defaults plus ``settings``), warm:
    its base URL and pid; stopped (SIGTERM) and its data removed afterwards."""
    data = Path(tempfile.mkdtemp(prefix="dispatch-load-"))
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("DISPATCH_")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update({"DISPATCH_DATA_DIR": str(data / "data"), "DISPATCH_PORT": str(port),
                "DISPATCH_LOG_LEVEL": "warning"})  # fmt: skip
    env.update({f"DISPATCH_{k.upper()}": str(v) for k, v in settings.items()})
    log = (data / "server.log").open("wb")
    proc = subprocess.Popen(SERVE, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_serving(proc, f"{base}/health")
        # One request of each kind first, so that the workers have started.
        load_test(base, equilibria=1, simulations=1)
        yield base, proc.pid
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
        shutil.rmtree(data, ignore_errors=True)


def rows(
    equilibria: int = 200,
    simulations: int = 50,
    mixed: bool = True,
    distinct_bodies: bool = True,
    sequential: int = 30,
    heavy_posts: int = 8,
    **settings: Any,
) -> list[dict[str, Any]]:
    """Start ``dispatch serve`` (defaults plus ``settings``), load it, stop it: table rows.

    ``mixed``: the two kinds at once first (latency rows), then each alone
    (throughput rows, with the server's own CPU per answer); False: the
    throughput rows only. ``distinct_bodies``: each kind alone again with a body
    the server has not seen in every request (its content cache cannot answer).
    ``sequential``: that many seed runs one after another (POST, poll, result,
    trajectories), with the server's CPU for each step (0: none). ``heavy_posts``:
    that many 10,000-unit equilibria at once, and ``/health``'s latency meanwhile.
    """
    alone: dict[tuple[str, bool], LoadResult] = {}
    server_cpu_s: dict[tuple[str, bool], float] = {}
    client_cpu_s: dict[tuple[str, bool], float] = {}
    steps: dict[bool, dict[str, float]] = {}
    result = None
    with serving(**settings) as (base, pid):
        result = load_test(base, equilibria=equilibria, simulations=simulations) if mixed else None
        # Throughput: each kind alone, everything sent at once, until the last answer.
        # The server process's own CPU (parse, store, encode; its workers are children
        # it has not waited for, so they are not counted) over each kind alone.
        for fresh in (False, True) if distinct_bodies else (False,):
            for kind, (n_eq, n_sim) in (("equilibrium", (equilibria, 0)),
                                        ("simulation", (0, simulations))):  # fmt: skip
                before, own = _cpu_s(pid), _own_cpu_s()
                alone[kind, fresh] = load_test(base, equilibria=n_eq, simulations=n_sim,
                                               distinct_bodies=fresh)  # fmt: skip
                server_cpu_s[kind, fresh] = _cpu_s(pid) - before
                client_cpu_s[kind, fresh] = _own_cpu_s() - own
        for fresh in (False, True) if sequential else ():
            steps[fresh] = sequential_cpu(base, pid, sequential, fresh)
        health = health_under_parsing(base, heavy_posts) if heavy_posts else None
    label = "".join(f", {k}={v}" for k, v in settings.items())
    out = []
    for kind, n in (("equilibrium", equilibria), ("simulation", simulations)) if result else ():
        latencies = result.latencies(kind)
        refused = result.count(lambda e, k=kind: e[0] == k and e[1] == 429)
        out.append(
            {
                "case": "service-load",
                "method": f"{n} concurrent POST /v1/{kind}{'s' if kind == 'simulation' else ''}"
                f" (seed, loopback{label})",
                "median_s": statistics.median(latencies) if latencies else float("nan"),
                "p95_s": result.p95(kind),
                "repeats": len(latencies),
                "min_s": min(latencies) if latencies else float("nan"),
                "notes": f"p95 {result.p95(kind):.2f} s; {refused}×429 (all with Retry-After: "
                f"{result.refusals_without_retry_after == 0}); 5xx: {result.server_errors}; "
                f"runs succeeded: {result.runs.count('succeeded')}/{len(result.runs)}; "
                f"wall {result.wall_s:.1f} s",
            }
        )
    for (kind, fresh), r in alone.items():
        ok = (
            r.count(lambda e, k=kind: e[0] == k and 200 <= e[1] < 300)
            if kind == "equilibrium"
            else r.runs.count("succeeded")
        )
        bodies = "a new body each" if fresh else "seed"
        cpu_ms = 1e3 * server_cpu_s[kind, fresh] / max(ok, 1)
        client_ms = 1e3 * client_cpu_s[kind, fresh] / max(ok, 1)
        out.append(
            {
                "case": "service-throughput-distinct" if fresh else "service-throughput",
                "method": f"{kind} {'runs' if kind == 'simulation' else 'answers'} per second "
                f"({bodies}, loopback, that kind alone{label})",
                "median_s": r.wall_s,
                "per_second": ok / r.wall_s,
                "repeats": 1,
                "p95_s": r.p95(kind),
                "server_cpu_ms_each": cpu_ms,
                "client_cpu_ms_each": client_ms,
                "notes": f"{ok / r.wall_s:.1f}/s: {ok} answered in {r.wall_s:.1f} s; "
                f"p95 {r.p95(kind):.2f} s; server CPU {cpu_ms:.1f} ms each (with the polls "
                f"and 429s of the load), the load generator's own {client_ms:.1f} ms; "
                f"5xx: {r.server_errors}; 429s retried: "
                f"{r.count(lambda e, k=kind: e[0] == k and e[1] == 429)}",
            }
        )
    for fresh, cpu in steps.items():
        bodies = "a new body each" if fresh else "seed"
        out.append(
            {
                "case": "service-cpu-per-run",
                "method": f"server CPU per seed run, one at a time ({bodies}{label})",
                "median_s": cpu["run_ms"] / 1e3,
                "repeats": sequential,
                **{f"server_cpu_ms_{k}": v for k, v in cpu.items()},
                "notes": ", ".join(
                    f"{k.removesuffix('_ms')} {v:.1f} ms" for k, v in cpu.items() if k != "polls"
                )
                + f"; {cpu['polls']:.1f} polls per run",
            }
        )
    if health is not None:
        lat = health["health_s"]
        p95 = lat[min(len(lat) - 1, int(0.95 * len(lat)))] if lat else float("nan")
        out.append(
            {
                "case": "service-health-under-parsing",
                "method": f"GET /health while {heavy_posts} POST /v1/equilibrium of 10,000 units "
                f"each ({health['body_bytes'] / 1e6:.1f} MB of JSON, a new body each) are "
                f"parsed and solved{label}",
                "median_s": statistics.median(lat) if lat else float("nan"),
                "p95_s": p95,
                "max_s": max(lat) if lat else float("nan"),
                "repeats": len(lat),
                "notes": f"/health p95 {p95:.3f} s, max {max(lat) if lat else float('nan'):.3f} s "
                f"over {len(lat)} asks ({sum(1 for x in health['health_status'] if x != 200)} not "
                f"200); the POSTs took {health['wall_s']:.1f} s, answers "
                f"{sorted(set(health['posts']))}",
            }
        )
    return out


def heavy_body(units: int = 10_000) -> dict[str, Any]:
    """An equilibrium body of ``units`` generators (the seed's six, repeated and renamed):
    about 2 MB of JSON at 10,000 units, the most an equilibrium may have by default."""
    seed, _ = seed_bodies()
    rows = seed["generators"]
    generators = [{**rows[k % len(rows)], "name": f"U{k}"} for k in range(units)]
    return {"name": "heavy", "generators": generators, "market": seed["market"]}


async def _health_during(
    base: str, body: dict[str, Any], posts: int, every_s: float
) -> dict[str, Any]:
    limits = httpx.Limits(max_connections=posts + 4, max_keepalive_connections=0)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=600) as client:
        texts = [json.dumps(distinct(body, k)).encode() for k in range(1, posts + 1)]
        headers = {"Content-Type": "application/json"}
        started = time.monotonic()
        sent = [asyncio.ensure_future(client.post("/v1/equilibrium", content=t, headers=headers))
                for t in texts]  # fmt: skip
        latencies: list[float] = []
        statuses: list[int] = []
        while not all(f.done() for f in sent):
            t0 = time.monotonic()
            r = await client.get("/health")
            latencies.append(time.monotonic() - t0)
            statuses.append(r.status_code)
            await asyncio.sleep(every_s)
        answers = [f.result().status_code for f in sent]
        return {"wall_s": time.monotonic() - started, "health_s": sorted(latencies),
                "health_status": statuses, "posts": answers,
                "body_bytes": len(texts[0])}  # fmt: skip


def health_under_parsing(
    base: str, posts: int = 8, units: int = 10_000, every_s: float = 0.05
) -> dict[str, Any]:
    """``/health`` latencies while ``posts`` equilibria of ``units`` units each (a new
    body each) are decoded, parsed and solved: asked every ``every_s`` until the last
    POST is answered."""
    return asyncio.run(_health_during(base, heavy_body(units), posts, every_s))


def sequential_cpu(
    base: str, pid: int, n: int = 30, distinct_bodies: bool = False
) -> dict[str, float]:
    """The server's own CPU per step of ``n`` seed runs made one after another, in ms.

    Each run: ``POST /v1/simulations`` (which waits for the run: its store writes are
    counted here), polls every 0.1 s until it is done (none when the POST answered 201),
    ``GET`` of the finished run, and ``GET .../trajectories`` (JSON, every sample).
    ``run_ms`` is the POST, the polls and the result: what a run costs the server;
    ``trajectories_ms`` the read after it. CPU is read from the process's CPU-time clock
    (:func:`_cpu_s`) around each request; each step's figure is the mean over the ``n`` runs.
    """
    _, body = seed_bodies()
    spent = {"post_ms": 0.0, "polls_ms": 0.0, "result_ms": 0.0, "trajectories_ms": 0.0}
    polls = 0
    with httpx.Client(base_url=base, timeout=120) as client:

        def timed(step: str, method: str, url: str, **kw: Any) -> httpx.Response:
            before = _cpu_s(pid)
            r = client.request(method, url, **kw)
            spent[step] += 1e3 * (_cpu_s(pid) - before)
            if r.status_code >= 400:
                raise RuntimeError(f"{method} {url}: {r.status_code} {r.text[:200]}")
            return r

        for k in range(n):
            sent = distinct(body, 10**6 + k) if distinct_bodies else body
            r = timed("post_ms", "POST", "/v1/simulations", json=sent)
            location, status = r.headers["location"], r.json()["status"]
            while status not in ("succeeded", "failed"):
                time.sleep(0.1)
                polls += 1
                status = timed("polls_ms", "GET", location).json()["status"]
            if status != "succeeded":
                raise RuntimeError(f"run {location} {status}")
            timed("result_ms", "GET", location)
            timed("trajectories_ms", "GET", f"{location}/trajectories")
    out = {k: v / n for k, v in spent.items()}
    out["run_ms"] = out["post_ms"] + out["polls_ms"] + out["result_ms"]
    out["polls"] = polls / n
    return out


def _own_cpu_s() -> float:
    """User plus system CPU time of this process (the load generator) so far (s)."""
    used = os.times()
    return used.user + used.system


def _cpu_s(pid: int) -> float:
    """CPU time of one process so far (s): its CPU-time clock (Linux: every thread's, the
    ended ones' too, in ns), else user plus system time from /proc in clock ticks (10 ms,
    too coarse for a request of about a millisecond unless averaged over many)."""
    try:  # the kernel's clock id of process pid's CPU time: MAKE_PROCESS_CPUCLOCK(pid, SCHED)
        return time.clock_gettime_ns(((~pid) << 3) | 2) / 1e9
    except OSError:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.service", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--equilibria", type=int, default=200)
    p.add_argument("--simulations", type=int, default=50)
    p.add_argument("--sequential", type=int, default=30, help="seed runs one at a time (0: none)")
    p.add_argument("--no-mixed", action="store_true", help="skip the two kinds at once")
    p.add_argument("--no-distinct", action="store_true", help="skip the rows with new bodies")
    p.add_argument("--heavy-posts", type=int, default=8,
                   help="10,000-unit equilibria at once for the /health row (0: none)")  # fmt: skip
    p.add_argument("--request-workers", type=int, default=None,
                   help="the server's request workers (default: its own default)")  # fmt: skip
    args = p.parse_args(argv)
    settings = {} if args.request_workers is None else {"request_workers": args.request_workers}
    load = os.getloadavg()
    out = rows(args.equilibria, args.simulations, mixed=not args.no_mixed,
               distinct_bodies=not args.no_distinct, sequential=args.sequential,
               heavy_posts=args.heavy_posts, **settings)  # fmt: skip
    for r in out:
        print(f"{r['method']}: {r['median_s']:.3f} s, {r['notes']}")
    # The two targets, as the rows above give them (the machine's load beside them: other
    # processes take the same cores and inflate every figure).
    print(f"load average (1 min) at the start {load[0]:.1f}, at the end {os.getloadavg()[0]:.1f}")
    for r in out:
        if r["case"].startswith("service-throughput") and "equilibrium" in r["method"]:
            bodies = "a new body each" if r["case"].endswith("distinct") else "seed bytes"
            print(f"target p95 <= 1 s, {args.equilibria} concurrent equilibria ({bodies}): "
                  f"p95 {r['p95_s']:.2f} s, server CPU {r['server_cpu_ms_each']:.1f} ms each "
                  f"(the load generator, on the same cores: {r['client_cpu_ms_each']:.1f} ms)")  # fmt: skip
        if r["case"] == "service-cpu-per-run":
            bodies = "a new body each" if "new body" in r["method"] else "seed bytes"
            print(f"target <= 5 ms, server CPU per seed run ({bodies}): "
                  f"{r['server_cpu_ms_run_ms']:.1f} ms (POST {r['server_cpu_ms_post_ms']:.1f}, "
                  f"result {r['server_cpu_ms_result_ms']:.1f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
