"""The server's own CPU of two checkouts side by side, under the same load.

Two ``dispatch serve`` processes run at once, one from this checkout and one from
``OTHER`` (another checkout's root, e.g. main's worktree), each with its defaults.
Their loads alternate in rounds (the first of each round changes sides), so that
the rest of the machine's work falls on both alike: seed runs one at a time (``POST
/v1/simulations``, which waits for the run, then ``GET`` of the run) and 200
concurrent equilibria with the seed's bytes and with a new body each. Each
server's CPU is read from its CPU-time clock around each load, as
:mod:`benchmarks.service` does.

Run: ``python -m benchmarks.service_pair OTHER [--rounds N] [--runs M]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from benchmarks import service

__all__ = ["compare"]


@contextlib.contextmanager
def _serving_from(root: Path) -> Iterator[tuple[str, int]]:
    """:func:`benchmarks.service.serving` of the checkout at ``root``."""
    own = service.ROOT
    service.ROOT = root
    try:
        with service.serving() as served:
            yield served
    finally:
        service.ROOT = own


def _runs(client: httpx.Client, pid: int, body: dict[str, Any], n: int) -> float:
    """The server's CPU (s) over ``n`` seed runs, POST and GET of each."""
    spent = 0.0
    for _ in range(n):
        before = service._cpu_s(pid)
        r = client.post("/v1/simulations", json=body)
        if r.status_code != 201:
            raise RuntimeError(f"POST /v1/simulations: {r.status_code} {r.text[:200]}")
        if client.get(r.headers["location"]).status_code != 200:
            raise RuntimeError(f"GET {r.headers['location']} failed")
        spent += service._cpu_s(pid) - before
    return spent


def _equilibria(base: str, pid: int, fresh: bool) -> tuple[float, float, int]:
    """Server CPU per answer (s), p95 latency (s) and 5xx count of 200 concurrent equilibria."""
    before = service._cpu_s(pid)
    result = service.load_test(base, equilibria=200, simulations=0, distinct_bodies=fresh)
    ok = result.count(lambda e: e[0] == "equilibrium" and 200 <= e[1] < 300)
    return (
        (service._cpu_s(pid) - before) / max(ok, 1),
        result.p95("equilibrium"),
        result.server_errors,
    )


def compare(other: Path, rounds: int = 6, runs: int = 30) -> dict[str, dict[str, list[float]]]:
    """Per checkout (``"this"``, ``"other"``), per measure, one figure per round.

    Measures: ``run_ms`` (server CPU per seed run, over ``runs`` runs), ``eq_cpu_ms``
    and ``eq_p95_s`` (seed bytes), ``new_cpu_ms`` and ``new_p95_s`` (a new body each).
    """
    _, body = service.seed_bodies()
    out: dict[str, dict[str, list[float]]] = {"this": {}, "other": {}}
    with _serving_from(service.ROOT) as (base_a, pid_a), _serving_from(other) as (base_b, pid_b):
        sides = {"this": (base_a, pid_a), "other": (base_b, pid_b)}
        clients = {k: httpx.Client(base_url=b, timeout=120) for k, (b, _) in sides.items()}
        try:
            for name, (_, pid) in sides.items():
                _runs(clients[name], pid, body, 5)  # warm: the first runs compile and cache
            for k in range(rounds):
                for name in ("this", "other") if k % 2 == 0 else ("other", "this"):
                    base, pid = sides[name]
                    got = out[name]
                    got.setdefault("run_ms", []).append(
                        1e3 * _runs(clients[name], pid, body, runs) / runs
                    )
                    for label, fresh in (("eq", False), ("new", True)):
                        cpu, p95, errors = _equilibria(base, pid, fresh)
                        if errors:
                            raise RuntimeError(f"{name}: {errors} answers were 5xx")
                        got.setdefault(f"{label}_cpu_ms", []).append(1e3 * cpu)
                        got.setdefault(f"{label}_p95_s", []).append(p95)
        finally:
            for client in clients.values():
                client.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.service_pair", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("other", type=Path, help="the root of the other checkout")
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--runs", type=int, default=30, help="seed runs per round")
    args = p.parse_args(argv)
    load = os.getloadavg()[0]
    out = compare(args.other.resolve(), args.rounds, args.runs)
    names = {"this": str(service.ROOT), "other": str(args.other.resolve())}
    for name, got in out.items():
        medians = {k: statistics.median(v) for k, v in got.items()}
        print(
            f"{names[name]}: seed run {medians['run_ms']:.2f} ms of server CPU; 200 "
            f"equilibria, seed bytes: {medians['eq_cpu_ms']:.2f} ms each, p95 "
            f"{medians['eq_p95_s']:.2f} s; a new body each: {medians['new_cpu_ms']:.2f} ms "
            f"each, p95 {medians['new_p95_s']:.2f} s (medians of {args.rounds} rounds)"
        )
    print(f"load average (1 min) at the start {load:.1f}, at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
