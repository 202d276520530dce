"""Benchmark of the equilibrium of 10^6 units end to end, against the dual bisection.

Run from the repository root::

    python -m benchmarks.equilibrium            # 10^6 units, 5 repeats
    python -m benchmarks.equilibrium --quick    # 10^6 units, 2 repeats

A DataFrame of 10^6 synthetic units (:func:`dispatch.batch.random_table`) is
loaded with ``dispatch.load_scenario(df, p0=80, a=1e-5)`` and solved with
``dispatch.equilibrium``; the baseline is the plain vectorised dual bisection
of :func:`benchmarks.baselines.dual_bisection` (``brentq`` on the clipped sum)
on the same arrays. Timed in turn in each round after a warm-up, medians
reported: the two calls together (the target is at most 1 s), the equilibrium
alone (at most 5× the bisection), its least-cost dispatch read on a fresh
result (computed on first use, not by ``equilibrium``) and the pieces of the
load. The dispatch of both is compared (largest difference in MW).
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

import dispatch
from benchmarks import baselines
from benchmarks.run import interleaved, row
from dispatch.batch import random_table
from dispatch.model.table import validate_table

#: The targets of the performance issue (seconds, and the ratio to the bisection).
TARGET_LOAD_PLUS_EQUILIBRIUM_S = 1.0
TARGET_EQUILIBRIUM_VS_BISECTION = 5.0


def _methods(n: int) -> tuple[dict[str, Callable[[], Any]], dict[str, float]]:
    """What is timed for an ``n``-unit table, and how far its dispatch is from the bisection's."""
    frame = pd.DataFrame(random_table(n, seed=1))
    loaded = dispatch.load_scenario(frame, p0=80.0, a=1e-5)
    table = loaded.generators
    arrays = [table[c].to_numpy(float) for c in ("beta", "xi", "p_min", "p_max", "d")]

    def both() -> Any:
        return dispatch.equilibrium(dispatch.load_scenario(frame, p0=80.0, a=1e-5))

    def least_cost() -> Any:
        return dispatch.equilibrium(loaded).least_cost

    y_dual, mu_dual = baselines.dual_bisection(*arrays, 80.0, 1e-5)
    result = dispatch.equilibrium(loaded)
    checks = {
        "dispatch_diff_mw": float(np.max(np.abs(result.dispatch.to_numpy() - y_dual))),
        "multiplier_diff": abs(float(result.multiplier) - mu_dual),
    }
    methods = {
        "dual bisection (brentq on the clipped sum)": lambda: baselines.dual_bisection(
            *arrays, 80.0, 1e-5
        ),
        "load_scenario(df, p0=80, a=1e-5) + equilibrium": both,
        "load_scenario(df, p0=80, a=1e-5)": lambda: dispatch.load_scenario(frame, p0=80.0, a=1e-5),
        "equilibrium(loaded)": lambda: dispatch.equilibrium(loaded),
        "equilibrium(loaded) + .least_cost": least_cost,
        "validate_table (inside load)": lambda: validate_table(frame),
    }
    return methods, checks


def bench_equilibrium(n: int = 10**6, repeats: int = 5) -> list[dict[str, Any]]:
    """Time the load and the equilibrium of an ``n``-unit table beside the bisection.

    Parameters
    ----------
    n : int, default 10**6
        Units in the synthetic table.
    repeats : int, default 5
        Timed rounds after the warm-up.

    Returns
    -------
    list of dict
        One row per method (:func:`benchmarks.run.row`), with ``vs_bisection``
        (the method's median over the bisection's).
    """
    methods, checks = _methods(n)
    times = interleaved(methods, repeats)
    base = statistics.median(times["dual bisection (brentq on the clipped sum)"])
    rows = []
    for method, t in times.items():
        rows.append(row(f"equilibrium-{n}", method, t, vs_bisection=statistics.median(t) / base,
                        **checks))  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two repeats")
    args = parser.parse_args(argv)
    rows = bench_equilibrium(repeats=2 if args.quick else 5)
    print("| case | method | median_s | min_s | × bisection | repeats |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['method']} | {r['median_s']:.3f} | {r['min_s']:.3f} "
              f"| {r['vs_bisection']:.1f} | {r['repeats']} |")  # fmt: skip
    med = {r["method"]: r for r in rows}
    both = med["load_scenario(df, p0=80, a=1e-5) + equilibrium"]["median_s"]
    ratio = med["equilibrium(loaded)"]["vs_bisection"]
    print(f"load + equilibrium {both:.3f} s (target ≤ {TARGET_LOAD_PLUS_EQUILIBRIUM_S:g} s): "
          f"{'met' if both <= TARGET_LOAD_PLUS_EQUILIBRIUM_S else 'missed'}; equilibrium "
          f"{ratio:.1f}× the bisection (target ≤ {TARGET_EQUILIBRIUM_VS_BISECTION:g}×): "
          f"{'met' if ratio <= TARGET_EQUILIBRIUM_VS_BISECTION else 'missed'}; same dispatch to "
          f"{rows[0]['dispatch_diff_mw']:.1e} MW, multiplier to {rows[0]['multiplier_diff']:.1e}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
