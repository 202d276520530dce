"""Benchmarks of the simulation core's parts: BLAS threads, the step rule, the compiled kernels.

The benchmark table and its targets are ``python -m benchmarks``
(:mod:`benchmarks.run`: the seed against the lean baselines of
:mod:`benchmarks.baselines`, scale, the equilibrium, batches, the service);
this module holds the cases that look inside the core, each returning rows
(dicts with ``case``, ``method``, ``median_s``, ``cpu_s`` and notes); run alone::

    python -m benchmarks.simulation                    # every case
    python -m benchmarks.simulation --cases threads    # a subset: threads, rk23, compiled

``threads``: the exact stepper with one BLAS thread and with BLAS as found,
every core loaded (also a case of ``python -m benchmarks``). ``rk23``: the
hand-written Bogacki–Shampine step against ``solve_ivp(method="RK23")`` on
the same chain right-hand side. ``compiled``: the explicit path with and
without the numba kernels, at 10^3 and 10^4 units and on a batch.

Every timing is the median of several repeats after a warm-up run, the runs
compared timed alternately in the same rounds; scale runs are fresh
processes (peak memory: ``ru_maxrss``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------- #
# Timing
# --------------------------------------------------------------------------- #


#: CPU seconds of the last call to :func:`_time`, by function (process time: all threads).
CPU: dict[str, list[float]] = {}


def _time(fn: Callable[[], Any], name: str | None = None) -> float:
    t, c = time.perf_counter(), time.process_time()
    fn()
    if name is not None:
        CPU.setdefault(name, []).append(time.process_time() - c)
    return time.perf_counter() - t


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, list[float]]:
    """Warm every function up, then time them in turn ``repeats`` times (wall; CPU in ``CPU``)."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for k in fns:
        CPU.pop(k, None)
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(_time(fn, k))
    return times


def row(case: str, method: str, times: list[float], cpu: list[float] | None = None,
        **extra: Any) -> dict[str, Any]:  # fmt: skip
    """One table row: medians of wall and (where measured) CPU seconds."""
    out = {"case": case, "method": method, "median_s": statistics.median(times),
           "repeats": len(times), "min_s": min(times), **extra}  # fmt: skip
    if cpu:
        out["cpu_s"] = statistics.median(cpu)
    return out


def load_average() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _scale_child(units: int, compiled: bool) -> dict[str, Any]:
    """In a fresh process: one synthetic scale run, its timings and its peak memory."""
    import dispatch
    from dispatch import options
    from dispatch.batch import random_scenario

    options.COMPILED_KERNELS = compiled
    s = random_scenario(units, seed=1)
    dispatch.simulate(s, horizon_s=1.0, samples=3)  # warm-up: imports, kernels, caches
    out: dict[str, Any] = {"units": units, "compiled": compiled}
    t, c = time.perf_counter(), time.process_time()
    r = dispatch.simulate(s)
    out["simulate_s"] = time.perf_counter() - t
    out["simulate_cpu_s"] = time.process_time() - c
    out["core_s"] = r.solver["wall_time_s"]
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["solver"] = {k: v for k, v in r.solver.items() if isinstance(v, (int, float, str, bool))}
    out["converged"] = bool(r.converged)
    return out


def _child(spec: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "benchmarks.simulation", "--child", spec]
    proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def case_compiled(repeats: int = 3) -> list[dict[str, Any]]:
    """What the compiled kernels buy: 10^3 and 10^4 units end to end, with and without."""
    rows: list[dict[str, Any]] = []
    for units in (1000, 10_000):
        runs: dict[bool, list[dict[str, Any]]] = {True: [], False: []}
        for _ in range(repeats):
            for c in (True, False):
                runs[c].append(_child(f"scale:{units}:{int(c)}"))

        def wall(c: bool) -> list[float]:
            return [r["simulate_s"] for r in runs[c]]  # noqa: B023 (used at once)

        def cpu(c: bool) -> list[float]:
            return [r["simulate_cpu_s"] for r in runs[c]]  # noqa: B023 (used at once)

        on, off = statistics.median(cpu(True)), statistics.median(cpu(False))
        rows.append(row(f"compiled-{units}", "explicit path, numpy kernels", wall(False), cpu(False)))
        rows.append(row(f"compiled-{units}", "explicit path, compiled kernels (numba)", wall(True),
                        cpu(True), notes=f"{off / on:.2f}x the numpy kernels (CPU)"))  # fmt: skip
    import dispatch
    from dispatch import options

    base = dispatch.load_scenario("seed")
    times: dict[str, list[float]] = {}
    for c in (True, False):
        options.COMPILED_KERNELS = c
        dispatch.simulate_batch(base, variants=20, seed=3)
    CPU.pop("True", None)
    CPU.pop("False", None)
    for _ in range(repeats):
        for c in (True, False):
            options.COMPILED_KERNELS = c
            times.setdefault(str(c), []).append(
                _time(lambda: dispatch.simulate_batch(base, variants=1000, seed=3), str(c)))
    options.COMPILED_KERNELS = True
    on, off = statistics.median(CPU["True"]), statistics.median(CPU["False"])
    rows.append(row("compiled-batch", "simulate_batch 1000 seed variants, numpy kernels", times["False"],
                    CPU["False"]))
    rows.append(row("compiled-batch", "simulate_batch 1000 seed variants, compiled kernels", times["True"],
                    CPU["True"], notes=f"{off / on:.2f}x the numpy kernels (CPU)"))  # fmt: skip
    return rows


def case_rk23(repeats: int = 3) -> list[dict[str, Any]]:
    """The hand-written ``bs3`` against ``solve_ivp(method="RK23")`` (the same Bogacki–Shampine
    3(2) pair) on the same chain right-hand side, tolerances and outputs."""
    return _rk23_rows(1000, repeats) + _rk23_rows(10_000, repeats)


def _rk23_rows(units: int, repeats: int) -> list[dict[str, Any]]:
    from scipy.integrate import solve_ivp

    from dispatch.batch import random_scenario
    from dispatch.control.loop import typical_state
    from dispatch.integrate.explicit import ChainSystem, _block_atol, bs3, chain_function
    from dispatch.market.equilibrium import equilibrium_of_game
    from dispatch.simulate import build_closed_loop

    rows: list[dict[str, Any]] = []
    s = random_scenario(units, seed=1)
    loop = build_closed_loop(s)
    ref = equilibrium_of_game(loop.game)
    chain = ChainSystem(loop)
    fun, compiled = chain_function(chain)
    x0 = loop.initial_state()
    y0 = chain.from_loop_state(x0)
    yref = chain.from_loop_state(typical_state(loop, ref.y, np.atleast_1d(ref.multiplier)))
    T = np.linspace(0.0, 100.0, 201)
    rtol = 1e-5
    atol = _block_atol(y0, yref, rtol, np.repeat(np.arange(chain.nb), chain.B * chain.N))
    finals: dict[str, np.ndarray] = {}
    info: dict[str, Any] = {}

    def run_bs3() -> None:
        last: dict[str, np.ndarray] = {}

        def observe(i: int, y: np.ndarray) -> bool:
            if i == T.size - 1:
                last["y"] = y.copy()
            return False

        info["bs3"] = bs3(fun, y0, T, rtol, atol, observe)
        finals["bs3"] = chain.outputs(last["y"]).ravel()

    def run_rk23() -> None:
        buf = np.empty(y0.size)
        sol = solve_ivp(lambda t, y: fun(y, buf).copy(), (0.0, 100.0), y0, method="RK23",
                        t_eval=T, rtol=rtol, atol=atol)  # fmt: skip
        info["rk23"] = {"nfev": sol.nfev, "steps": sol.t.size}
        finals["rk23"] = chain.outputs(sol.y[:, -1]).ravel()

    from dispatch.integrate.base import blas_threads

    with blas_threads(1):  # both with the BLAS threads of dispatch's own runs
        times = interleaved({"bs3": run_bs3, "rk23": run_rk23}, repeats)
    diff = float(np.max(np.abs(finals["bs3"] - finals["rk23"])))
    b, r = statistics.median(CPU["bs3"]), statistics.median(CPU["rk23"])
    rows.append(row(f"rk23-{units}", "solve_ivp(method='RK23') on the chain rhs", times["rk23"],
                    CPU["rk23"], notes=f"{info['rk23']['nfev']} evaluations"))  # fmt: skip
    rows.append(row(f"rk23-{units}", "dispatch's bs3 on the chain rhs", times["bs3"], CPU["bs3"],
                    notes=f"{info['bs3']['nfev']} evaluations; {r / b:.2f}x RK23 (CPU); final "
                          f"dispatch {diff:.1e} MW apart (compiled kernels: {compiled})"))  # fmt: skip
    return rows


_SPIN = "import time\nt = time.time()\nwhile time.time() - t < {seconds}:\n    sum(range(1000))\n"


def case_threads(repeats: int = 7) -> list[dict[str, Any]]:
    """The exact stepper with one BLAS thread and with the default, every core loaded.

    One process per core spins for the whole case, as other jobs on a shared
    machine would; the runs with and without the limit alternate. Two runs of
    the seed: with its propagators cached (matrix-vector products of 49
    states) and with a new loop each time (49 × 49 exponentials and products).
    """
    from threadpoolctl import threadpool_info

    import dispatch
    from dispatch import options
    from dispatch.integrate.exact import integrate_exact
    from dispatch.simulate import build_closed_loop

    s = dispatch.load_scenario("seed")
    loop = build_closed_loop(s)
    x0 = loop.initial_state()
    T = np.linspace(0.0, 100.0, 1001)
    fresh = iter([s.replace(price=type(s.price)(s.price.p0 + 1e-6 * k, s.price.a))
                  for k in range(1, 8 * repeats + 8)])  # fmt: skip
    default = max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=1)
    kernels = {
        "cached": ("exact stepper, propagators cached", lambda: integrate_exact(loop, x0, T)),
        "new": ("dispatch.simulate, new loop each run", lambda: dispatch.simulate(next(fresh))),
    }

    def with_limit(limit: int | None, fn: Callable[[], Any]) -> Callable[[], Any]:
        def run() -> Any:
            options.INTEGRATOR_BLAS_THREADS = limit
            try:
                return fn()
            finally:
                options.INTEGRATOR_BLAS_THREADS = 1

        return run

    spinners = [subprocess.Popen([sys.executable, "-c", _SPIN.format(seconds=600)])
                for _ in range(os.cpu_count() or 1)]  # fmt: skip
    try:
        time.sleep(0.5)
        fns = {f"{k}:{lim}": with_limit(lim, fn) for k, (_, fn) in kernels.items() for lim in (1, None)}
        times = interleaved(fns, repeats)
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
    out = []
    for k, (label, _) in kernels.items():
        one, dflt = statistics.median(times[f"{k}:1"]), statistics.median(times[f"{k}:None"])
        out += [
            row("threads", f"{label}, BLAS threads as found ({default}), every core loaded",
                times[f"{k}:None"], CPU[f"{k}:None"]),
            row("threads", f"{label}, one BLAS thread (threadpoolctl), every core loaded",
                times[f"{k}:1"], CPU[f"{k}:1"], vs_unlimited=dflt / one,
                notes=f"{dflt / one:.2f}x the run without the limit"),
        ]  # fmt: skip
    return out


CASES: dict[str, Callable[[int], list[dict[str, Any]]]] = {
    "threads": case_threads,
    "rk23": case_rk23,
    "compiled": case_compiled,
}

COLUMNS = ["case", "method", "median_s", "cpu_s", "vs_python_control", "vs_scipy_rk45",
           "peak_mem_mb", "per_unit_ms", "repeats", "notes"]  # fmt: skip


def table_text(rows: list[dict[str, Any]]) -> str:
    def fmt(v: Any, col: str) -> str:
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return ""
        if col in ("median_s", "cpu_s"):
            return f"{v:.4f}" if v < 1 else f"{v:.2f}"
        if col in ("vs_python_control", "vs_scipy_rk45"):
            return f"{v:.1f}x"
        if col == "peak_mem_mb":
            return f"{v:.0f}"
        if col == "per_unit_ms":
            return f"{v:.3f}"
        return str(v)

    head = "| " + " | ".join(COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(fmt(r.get(c), c) for c in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.simulation",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of " + ", ".join(CASES))
    p.add_argument("--repeats", type=int, default=None, help="repeats per timing (default per case)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _, units, compiled = args.child.split(":")
        print(json.dumps(_scale_child(int(units), bool(int(compiled)))))
        return 0
    print(f"load average at start: {load_average()} ({os.cpu_count()} cores)", flush=True)
    rows: list[dict[str, Any]] = []
    for name in (c.strip() for c in args.cases.split(",")):
        new = CASES[name](args.repeats) if args.repeats else CASES[name]()
        print(table_text(new), flush=True)
        rows += new
    print(f"load average at end: {load_average()}\n")
    print(table_text(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
