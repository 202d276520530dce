"""Benchmark of ``dispatch.load_scenario`` on large generator tables.

Run from the repository root::

    python -m benchmarks.load            # 2·10^5 and 10^6 units, 3 repeats
    python -m benchmarks.load --quick    # 2·10^5 units, 1 repeat

``load_scenario(table, p0=80, a=1e-5)`` of a DataFrame from
:func:`dispatch.batch.random_table` is timed end to end, beside the pieces it is
made of: the table check (:func:`dispatch.model.table.validate_table`), the
default communication graph built and checked for the units
(:func:`dispatch.control.graph.from_spec`), and the keyword overrides applied to
a loaded scenario. Tables beyond ``LOAD_CHECK_MAX_UNITS`` units are not wrapped
at load time, so neither size here wraps plants. Every figure is the median of
the repeats after a warm-up run, the methods timed in turn in each round.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from typing import Any

from benchmarks.run import interleaved, row


def _methods(n: int) -> dict[str, Callable[[], Any]]:
    """What is timed for an ``n``-unit table."""
    import dispatch
    from dispatch.batch import random_table
    from dispatch.control.builders import from_spec
    from dispatch.model.table import validate_table
    from dispatch.scenario import _apply_overrides

    table = random_table(n)
    loaded = dispatch.load_scenario(table)
    names = loaded.names
    return {
        "load_scenario(table, p0, a)": lambda: dispatch.load_scenario(table, p0=80, a=1e-5),
        "load_scenario(table)": lambda: dispatch.load_scenario(table),
        "validate_table": lambda: validate_table(table),
        "default graph (from_spec)": lambda: from_spec(None, names),
        "overrides p0, a": lambda: _apply_overrides(loaded, {"p0": 80, "a": 1e-5}),
    }


def bench_load_scenario(
    sizes: tuple[int, ...] = (200_000, 1_000_000), repeats: int = 3
) -> list[dict[str, Any]]:
    """Time ``load_scenario(table, p0=80, a=1e-5)`` and its parts for each table size.

    Returns
    -------
    list of dict
        One row per (case, method) in the format of :func:`benchmarks.run.row`
        (``median_s``, ``min_s``, ``repeats``); the ``load_scenario`` rows add
        ``rest_s``, the median time not spent in the table check or the graph.
    """
    from dispatch.scenario import LOAD_CHECK_MAX_UNITS

    rows = []
    for n in sizes:
        times = interleaved(_methods(n), repeats)
        med = {k: statistics.median(v) for k, v in times.items()}
        parts = med["validate_table"] + med["default graph (from_spec)"]
        for method, t in times.items():
            extra: dict[str, Any] = {"units": n, "wraps_plants": n <= LOAD_CHECK_MAX_UNITS}
            if method.startswith("load_scenario"):
                extra["rest_s"] = med[method] - parts
            rows.append(row(f"load-{n}", method, t, **extra))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2·10^5 units, one repeat")
    args = parser.parse_args(argv)
    rows = bench_load_scenario((200_000,), 1) if args.quick else bench_load_scenario()
    print("| case | method | median_s | min_s | rest_s | repeats |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        rest = f"{r['rest_s']:.3f}" if "rest_s" in r else ""
        print(f"| {r['case']} | {r['method']} | {r['median_s']:.3f} | {r['min_s']:.3f} | {rest} "
              f"| {r['repeats']} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
