"""Benchmark of one equilibrium answer in a request worker, in process.

Run from the repository root::

    python -m benchmarks.answer                        # this checkout
    python -m benchmarks.answer --against ../main      # and another checkout, in turn

:func:`api.worker.answer_equilibrium` turns the bytes of a JSON body into the
bytes of its answer (decode, validation, cost limits, equilibrium, encoding):
the work a request worker does for each ``POST /v1/equilibrium`` whose body the
server has not answered before. Each body is distinct (the seed's price
intercept raised by k·0.001 $/MWh, :func:`benchmarks.service.distinct`), so no
cache of answers or parses can serve it; the seed (6 units), case14 (5) and
case118 (54) are timed. Each checkout runs in a process of its own, fed the
same bodies; with ``--against``, the two take turns round by round, so that both
see the same machine load. Reported: milliseconds per body, the median and the
smallest of the rounds' means.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

#: The bodies timed: the seed scenario and two grid cases, as /v1/scenarios serves them.
SOURCES = ("seed", "case14", "case118")


def _bodies(source: str, count: int) -> list[bytes]:
    """``count`` distinct equilibrium bodies of ``source`` (no simulation section)."""
    import dispatch
    from benchmarks.service import distinct
    from dispatch.result import jsonable

    body = jsonable(dispatch.load_scenario(source).to_dict())
    body.pop("simulation", None)
    return [json.dumps(distinct(body, k)).encode() for k in range(count)]


def _serve() -> None:
    """A child's loop: read ``file start count`` lines (a file of one body per line),
    answer the milliseconds per body of that slice."""
    from api.settings import Settings
    from api.worker import answer_equilibrium

    settings = Settings()
    for line in sys.stdin:
        path, start, count = line.split()
        lines = Path(path).read_bytes().splitlines()[int(start) : int(start) + int(count)]
        started = time.perf_counter()
        for body in lines:
            out = answer_equilibrium({"body": body, "settings": settings, "headroom": None})
            assert "answer" in out, out
        elapsed = time.perf_counter() - started
        print(json.dumps(elapsed / len(lines) * 1e3), flush=True)


class _Child:
    """A process answering bodies with the code of one checkout."""

    def __init__(self, checkout: Path):
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        self.proc = subprocess.Popen(
            # this file as a script: the checkout's own dispatch and api, imported first
            [sys.executable, str(Path(__file__).resolve()), "--serve"], cwd=checkout, env=env,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip

    def time(self, bodies: Path, start: int, count: int) -> float:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{bodies} {start} {count}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def bench_answer(
    checkouts: dict[str, Path], rounds: int = 7, per_round: int = 100
) -> list[dict[str, Any]]:
    """Milliseconds per distinct body of each source, for each checkout (in turn).

    Returns one row per source and checkout: ``source``, ``checkout``, ``median_ms``,
    ``min_ms`` (over the rounds' means) and ``bodies`` (timed in all).
    """
    children = {name: _Child(path) for name, path in checkouts.items()}
    try:
        rows = []
        with tempfile.TemporaryDirectory(prefix="answer-bench-") as folder:
            for source in SOURCES:
                count = per_round if source != "case118" else max(per_round // 5, 1)
                warm = max(count // 4, 1)
                bodies = Path(folder) / f"{source}.jsonl"  # the same bytes for every checkout
                bodies.write_bytes(b"\n".join(_bodies(source, warm + rounds * count)))
                for child in children.values():  # warm-up: imports, caches of the case
                    child.time(bodies, 0, warm)
                times: dict[str, list[float]] = {name: [] for name in children}
                for r in range(rounds):
                    for name, child in children.items():
                        times[name].append(child.time(bodies, warm + r * count, count))
                for name, values in times.items():
                    rows.append({"source": source, "checkout": name,
                                 "median_ms": statistics.median(values), "min_ms": min(values),
                                 "bodies": rounds * count})  # fmt: skip
        return rows
    finally:
        for child in children.values():
            child.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", type=Path, help="another checkout, timed in turn")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--per-round", type=int, default=100, help="seed bodies per round")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        _serve()
        return 0
    here = Path(__file__).resolve().parents[1]
    checkouts = {"this": here}
    if args.against is not None:
        checkouts["against"] = args.against.resolve()
    rows = bench_answer(checkouts, args.rounds, args.per_round)
    print(f"{'source':10s} {'checkout':10s} {'median ms':>10s} {'min ms':>8s} {'bodies':>7s}")
    for r in rows:
        print(f"{r['source']:10s} {r['checkout']:10s} {r['median_ms']:10.3f} {r['min_ms']:8.3f} "
              f"{r['bodies']:7d}")  # fmt: skip
    if args.against is not None:
        for source in SOURCES:
            this, other = (next(r for r in rows if r["source"] == source and r["checkout"] == c)
                           for c in ("this", "against"))  # fmt: skip
            print(f"{source}: this/against = {this['median_ms'] / other['median_ms']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
