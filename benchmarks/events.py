"""Benchmark of a day of dispatch: 288 five-minute demand segments, stepped exactly.

Run from the repository root::

    python -m benchmarks.events            # seed and case39, 1441 samples, 2 repeats
    python -m benchmarks.events --quick    # seed only, one repeat

``dispatch.simulate(scenario, profile=shipped_profile(case), horizon_s=86_400,
samples=1441)`` is timed end to end: the shipped BDEW H0 day profile
(``data/profiles/``), one segment per profile row, every segment a switch of
the exact stepper's affine term and boxes (its propagators reused, see
``term_stacks``). The output is down-sampled to one sample a minute.

case39 runs with explicit gains (k = (30, 0.3), α = 10, ε = 0.1): the
automatic search finds none for it under the printed rule, and these converge
(slowest linearized decay rate 2.6·10⁻⁴ 1/s), too slowly to re-converge within
a five-minute segment; the figure is the cost of stepping the day. The rows
also give the warm-start check: the day as two halves, the second continuing
from the first, against the day in one run (largest state difference).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from benchmarks.run import row

#: Explicit gains for case39 (see the module docstring).
CASE39_GAINS = {"order": 3, "k": [30.0, 0.3], "consensus_gain": 10.0, "epsilon": 0.1}
DAY_S = 86_400.0
SAMPLES = 1441  # one a minute


def _scenario(case: str) -> Any:
    import dispatch

    return dispatch.load_scenario(case, controller=CASE39_GAINS if case == "case39" else None)


def _day(case: str, samples: int = SAMPLES) -> Any:
    import dispatch
    from dispatch.events import shipped_profile

    return dispatch.simulate(_scenario(case), profile=shipped_profile(case), horizon_s=DAY_S,
                             samples=samples)  # fmt: skip


def _halves(case: str) -> float:
    """Largest difference between the day in one run and in two warm-started halves."""
    import dispatch
    from dispatch.events import shipped_profile

    s, day = _scenario(case), shipped_profile(case)
    half = (SAMPLES + 1) // 2
    whole = dispatch.simulate(s, profile=day, horizon_s=DAY_S, samples=SAMPLES)
    first = dispatch.simulate(s, profile=day, horizon_s=DAY_S / 2, samples=half)
    second = dispatch.simulate(s, profile=day, initial=first, horizon_s=DAY_S / 2, samples=half)
    joined = np.vstack([first.states, second.states[1:]])
    return float(np.max(np.abs(joined - whole.states)))


def bench_day(cases: tuple[str, ...] = ("seed", "case39"), repeats: int = 2,
              halves: bool = True) -> list[dict[str, Any]]:  # fmt: skip
    """Time a day of the shipped profile on each case.

    Returns
    -------
    list of dict
        One row per case in the format of :func:`benchmarks.run.row`, with
        ``segments``, ``switches``, ``matrix_exponentials``, ``term_stacks``,
        ``reconverged`` (segments re-converged within the tolerance),
        ``reconverge_max_s`` and, with ``halves``, ``halves_max_diff``.
    """
    rows = []
    for case in cases:
        times, result = [], None
        for _ in range(repeats):
            started = time.perf_counter()
            result = _day(case)
            times.append(time.perf_counter() - started)
        assert result is not None
        tr = result.tracking
        done = tr["reconverge_s"].notna()
        extra: dict[str, Any] = {
            "segments": len(result.segments),
            "samples": int(result.time_s.size),
            "switches": result.solver.get("switches"),
            "matrix_exponentials": result.solver.get("matrix_exponentials"),
            "term_stacks": result.solver.get("term_stacks"),
            "reconverged": int(done.sum()),
            "reconverge_max_s": float(tr.loc[done, "reconverge_s"].max()) if done.any() else None,
            "final_error_mw": float(result.criterion["output_error"]),
        }
        if halves:
            extra["halves_max_diff"] = _halves(case)
        rows.append(row(f"day-{case}", "simulate(profile=288 segments, 86400 s, 1441 samples)",
                        times, **extra))  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the seed only, one repeat")
    args = parser.parse_args(argv)
    rows = bench_day(("seed",), 1) if args.quick else bench_day()
    keys = ["case", "median_s", "min_s", "repeats", "segments", "switches", "matrix_exponentials",
            "term_stacks", "reconverged", "reconverge_max_s", "halves_max_diff"]  # fmt: skip
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k)
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        print("| " + " | ".join(cells) + " |")
    print(f"median over cases: {statistics.median(r['median_s'] for r in rows):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
