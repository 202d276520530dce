"""``python -m benchmarks.gain_choice``: the automatic gain choice as a share of a run.

For every shipped case (with its default graph and with random Hamiltonian
cycles) and for bare random tables of 300 and 1000 units: the wall time of the
gain search, of the whole ``dispatch.simulate`` call with automatic gains (the
search, the confirming run and any retries), the search's share of it, and the
simulated time to converge (1e-4 relative to the largest unit).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

CASES = ("case14", "case30", "case39", "case57", "case118", "case300")
GRAPHS = {"default": None,
          "random-hamiltonian-cycles": {"builder": "random-hamiltonian-cycles", "seed": 0}}


def bench_case(source: Any, label: str, graph: dict[str, Any] | None) -> dict[str, Any]:
    import dispatch

    overrides = {"controller": None} if graph is None else {"controller": None, "graph": graph}
    scenario = dispatch.load_scenario(source, **overrides)
    started = time.perf_counter()
    result = dispatch.simulate(scenario, samples=601)  # tolerance: 1e-4 of the largest unit
    total = time.perf_counter() - started
    info = result.solver.get("gain_choice", {})
    search = float(info.get("search_wall_time_s", float("nan")))
    return {
        "case": label, "units": scenario.n_players, "graph": "default" if graph is None else graph["builder"],
        "search_s": search, "total_s": total, "share": search / total,
        "converged": result.converged, "ttc_s": result.time_to_converge_s,
        "attempts": len(info.get("attempts", [])), "basis": info.get("basis"),
        "gains": result.gains.to_dict(),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the cases with their default graph only")
    args = parser.parse_args(argv)
    from dispatch.batch import random_table

    rows = []
    for name in CASES:
        for key, graph in GRAPHS.items():
            if args.quick and key != "default":
                continue
            rows.append(bench_case(name, name, graph))
    if not args.quick:
        for n in (300, 1000):
            rows.append(bench_case(random_table(n, 0), f"random-{n}", None))
    print("| case | units | graph | search_s | run_total_s | share | converged | ttc_s | attempts |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['units']} | {r['graph']} | {r['search_s']:.3f} | {r['total_s']:.3f} "
              f"| {100 * r['share']:.1f} % | {r['converged']} | {r['ttc_s']} | {r['attempts']} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
