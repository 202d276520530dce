"""Benchmarks of dispatch's simulation core against python-control and SciPy.

Run from the repository root::

    python -m benchmarks            # the full table (a few minutes on 2 cores)
    python -m benchmarks --quick    # fewer repeats, no 10^4-unit SciPy baseline

It prints one table (case, method, median seconds, ratio to each baseline,
peak memory) and writes it to ``benchmarks/results/latest.csv``. Every timing
is the median of several repeats after a warm-up run; a baseline and the
method it is compared with are timed alternately in the same rounds, so that
the ratios see the same machine load. Cases at scale run in a fresh
subprocess each, which also gives their peak memory (``ru_maxrss``, the whole
process including the interpreter, and the tracemalloc peak of the run).

Cases
-----
seed
    The paper's six units, r = 3, 100 s, 1,001 samples. Baselines: the closed
    loop as a python-control user writes it (one ``control.nlsys`` whose
    update function is ``ClosedLoop.rhs``, ``control.input_output_response``
    with ``solve_ivp_kwargs={"rtol": 1e-6}``) and ``solve_ivp(rhs, "RK45",
    rtol=1e-6)``; dispatch end to end (``dispatch.simulate(scenario)``) and its
    integration core alone (``integrate_exact`` on a built loop).
scale-1000, scale-10000
    Synthetic units (:func:`dispatch.batch.random_scenario`: the seed's column
    ranges, three random Hamiltonian cycles, k = 3, α = 1, ε = 0.1), 100 s,
    201 samples. Baseline: ``solve_ivp(rhs, "RK45", rtol=1e-6)``.
equilibrium-1e6
    The reference equilibrium of 10^6 synthetic units: ``solve_dispatch`` on
    the arrays, ``validate_table`` of the table, the full
    ``dispatch.equilibrium(scenario)`` path.
batch-1000
    1,000 variants of the seed (demand, β and ξ ±10 %) through
    ``dispatch.simulate_batch``; baselines: 1,000 python-control runs and 1,000
    ``dispatch.simulate`` calls (both timed on a sample and scaled).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import baselines

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


# --------------------------------------------------------------------------- #
# Timing helpers
# --------------------------------------------------------------------------- #


def _time(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def interleaved(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, list[float]]:
    """Warm every function up, then time them in turn ``repeats`` times."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(_time(fn))
    return times


def row(case: str, method: str, times: list[float], **extra: Any) -> dict[str, Any]:
    return {"case": case, "method": method, "median_s": statistics.median(times), "repeats": len(times),
            "min_s": min(times), **extra}  # fmt: skip


# --------------------------------------------------------------------------- #
# Cases
# --------------------------------------------------------------------------- #


def _python_control(loop: Any, T: np.ndarray) -> Callable[[], Any]:
    import control

    x0 = loop.initial_state()
    sys_ = control.nlsys(lambda t, x, u, params: loop.rhs(t, x), None, states=x0.size, inputs=0,
                         outputs=x0.size, name="closed_loop")  # fmt: skip
    return lambda: control.input_output_response(sys_, T, 0, X0=x0, solve_ivp_kwargs={"rtol": 1e-6})


def _rk45(loop: Any, T: np.ndarray) -> Callable[[], Any]:
    from scipy.integrate import solve_ivp

    x0 = loop.initial_state()
    return lambda: solve_ivp(loop.rhs, (T[0], T[-1]), x0, method="RK45", t_eval=T, rtol=1e-6)


def case_seed(repeats: int) -> list[dict[str, Any]]:
    import dispatch
    from dispatch.integrate.exact import integrate_exact
    from dispatch.simulate import build_closed_loop

    s = dispatch.load_scenario("seed")
    loop = build_closed_loop(s)
    lean = baselines.seed_closed_loop()
    T = np.linspace(0.0, 100.0, 1001)
    x0 = loop.initial_state()
    wrapped = _python_control(loop, T)
    # A new closed loop every call (p0 moves only μ*, the price and b_S): nothing cached
    # but the wrapped plants.
    fresh = iter(
        [
            s.replace(price=type(s.price)(s.price.p0 + 1e-6 * k, s.price.a))
            for k in range(1, 200)
        ]
    )
    times = interleaved(
        {
            "pc": lambda: baselines.python_control_run(lean, T),
            "rk45": lambda: baselines.solve_ivp_run(lean, T),
            "pc_wrapped": wrapped,
            "simulate": lambda: dispatch.simulate(s),
            "simulate_cold": lambda: dispatch.simulate(next(fresh)),
            "simulate_load": lambda: dispatch.simulate(),
            "core": lambda: integrate_exact(loop, x0, T),
        },
        repeats,
    )
    # The baselines must solve the same problem: final dispatch against dispatch's
    # and against the exact equilibrium, trajectories against dispatch's.
    exact = dispatch.simulate(s)
    y_sim = exact.final_dispatch.to_numpy()
    y_eq = dispatch.equilibrium(s).dispatch.to_numpy()
    X_pc = baselines.python_control_run(lean, T)
    X_rk = baselines.solve_ivp_run(lean, T)
    checks = {}
    for name, X in (("pc", X_pc), ("rk45", X_rk)):
        checks[name] = {
            "final_vs_simulate": float(np.max(np.abs(lean.dispatch(X[-1]) - y_sim))),
            "final_vs_equilibrium": float(np.max(np.abs(lean.dispatch(X[-1]) - y_eq))),
            "trajectory": float(np.max(np.abs(lean.dispatch(X) - exact.y[:, :, 0]))),
        }
    r_wrapped = wrapped()
    err_wrapped = float(np.max(np.abs(loop.output(r_wrapped.states.T[-1]).ravel() - y_sim)))
    base_pc, base_rk = statistics.median(times["pc"]), statistics.median(times["rk45"])

    def ratios(name: str) -> dict[str, float]:
        m = statistics.median(times[name])
        return {"vs_python_control": base_pc / m, "vs_scipy_rk45": base_rk / m}

    def note(name: str) -> str:
        c = checks[name]
        return (f"lean rhs (42 states); final dispatch vs dispatch.simulate {c['final_vs_simulate']:.1e} MW, "
                f"vs the equilibrium {c['final_vs_equilibrium']:.1e} MW; trajectory {c['trajectory']:.1e} MW")  # fmt: skip

    solver = exact.solver
    sim_err = float(np.max(np.abs(y_sim - y_eq)))
    return [
        row("seed", "python-control nlsys + input_output_response (rtol 1e-6)", times["pc"],
            vs_python_control=1.0, vs_scipy_rk45=base_rk / base_pc, notes=note("pc"),
            final_vs_simulate_mw=checks["pc"]["final_vs_simulate"],
            final_vs_equilibrium_mw=checks["pc"]["final_vs_equilibrium"]),
        row("seed", "scipy solve_ivp RK45 (rtol 1e-6)", times["rk45"],
            vs_python_control=base_pc / base_rk, vs_scipy_rk45=1.0, notes=note("rk45"),
            final_vs_simulate_mw=checks["rk45"]["final_vs_simulate"],
            final_vs_equilibrium_mw=checks["rk45"]["final_vs_equilibrium"]),
        row("seed", "extra: python-control on dispatch's own ClosedLoop.rhs (the earlier baseline)",
            times["pc_wrapped"], **ratios("pc_wrapped"),
            notes=f"48 states, the project's right-hand side; final |y - y_sim| {err_wrapped:.1e} MW"),
        row("seed", "dispatch.simulate(scenario), end to end", times["simulate"], **ratios("simulate"),
            final_vs_equilibrium_mw=sim_err,
            notes=f"exact, compiled checks={solver.get('compiled')}; {solver['switches']} switches, "
                  f"{solver['active_sets']} active sets; the loop, reference and propagators shared "
                  f"with the previous run of the equal scenario; final |y - y*| {sim_err:.1e} MW"),
        row("seed", "dispatch.simulate(scenario), end to end, new loop each run", times["simulate_cold"],
            **ratios("simulate_cold"),
            notes=f"loop assembled and {solver['matrix_exponentials']} exponentials computed per run"),
        row("seed", "dispatch.simulate() from the shipped files", times["simulate_load"],
            **ratios("simulate_load"), notes="includes load_scenario (CSV and JSON)"),
        row("seed", "integration core alone (integrate_exact)", times["core"], **ratios("core"),
            notes="loop built once, propagators reused"),
    ]  # fmt: skip


def _scale_child(units: int, baseline: bool, trace: bool) -> dict[str, Any]:
    """Run in a fresh process: one scale case, its timings and peak memory."""
    import dispatch
    from dispatch.batch import random_scenario
    from dispatch.simulate import build_closed_loop

    s = random_scenario(units, seed=1)
    dispatch.simulate(s, horizon_s=1.0, samples=3)  # warm-up (imports, caches)
    out: dict[str, Any] = {"units": units}
    t = time.perf_counter()
    r = dispatch.simulate(s)
    out["simulate_s"] = time.perf_counter() - t
    out["core_s"] = r.solver["wall_time_s"]
    out["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if trace:  # a second, untimed run: tracing every allocation slows numpy down
        del r
        tracemalloc.start()
        r = dispatch.simulate(s)
        out["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    out["solver"] = {k: v for k, v in r.solver.items() if isinstance(v, (int, float, str))}
    out["converged"] = bool(r.converged)
    y_fast = r.y[-1].ravel()
    if baseline:
        loop = build_closed_loop(s)
        T = r.time_s
        t = time.perf_counter()
        sol = _rk45(loop, T)()
        out["rk45_s"] = time.perf_counter() - t
        out["rk45_nfev"] = int(sol.nfev)
        y_rk = loop.output(sol.y.T[-1]).ravel()
        out["rk45_final_diff_mw"] = float(np.max(np.abs(y_rk - y_fast)))
    return out


def case_scale(units: int, repeats: int, baseline: bool) -> list[dict[str, Any]]:
    runs = []
    for k in range(repeats):
        first = int(k == 0)
        cmd = [
            sys.executable,
            "-m",
            "benchmarks.run",
            "--child",
            f"scale:{units}:{int(baseline) * first}:{first}",
        ]
        proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True, check=True)
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    sim = [r["simulate_s"] for r in runs]
    core = [r["core_s"] for r in runs]
    peak = max(r["maxrss_mb"] for r in runs)
    traced = max(r.get("tracemalloc_peak_mb", 0.0) for r in runs)
    solver = runs[0]["solver"]
    rows = []
    extra: dict[str, Any] = {}
    base = [r for r in runs if "rk45_s" in r]
    if base:
        b = base[0]
        rows.append(row(f"scale-{units}", "scipy solve_ivp RK45 (rtol 1e-6)", [b["rk45_s"]],
                        vs_scipy_rk45=1.0, peak_mem_mb=None,
                        notes=f"{b['rk45_nfev']} evaluations; final dispatch differs from dispatch's "
                              f"by {b['rk45_final_diff_mw']:.1e} MW"))  # fmt: skip
        extra = {"vs_scipy_rk45": b["rk45_s"] / statistics.median(sim)}
    rows.append(row(f"scale-{units}", "dispatch.simulate(scenario), end to end", sim, **extra,
                    peak_mem_mb=peak, tracemalloc_peak_mb=traced,
                    per_unit_ms=1e3 * statistics.median(sim) / units,
                    notes=f"{solver['method']} ({solver.get('form', '')}), {solver.get('nfev')} "
                          f"evaluations, {solver.get('steps')} steps, converged={runs[0]['converged']}"))  # fmt: skip
    extra_core = {"vs_scipy_rk45": base[0]["rk45_s"] / statistics.median(core)} if base else {}
    rows.append(row(f"scale-{units}", "integration core alone (explicit)", core, **extra_core,
                    per_unit_ms=1e3 * statistics.median(core) / units))  # fmt: skip
    return rows


def case_equilibrium(repeats: int, load: bool = True) -> list[dict[str, Any]]:
    import pandas as pd

    import dispatch
    from dispatch.batch import random_table
    from dispatch.market.cournot import CournotPrice, market_from_table
    from dispatch.market.equilibrium import equilibrium_of_game, solve_dispatch
    from dispatch.model.table import validate_table
    from dispatch.scenario import Scenario

    n = 10**6
    raw = random_table(n, seed=1)
    table = validate_table(raw)
    p0, a = 80.0, 0.6 / n
    market = market_from_table(table, p0, a)
    lo, hi, d, beta, xi = (table[c].to_numpy(float) for c in ("p_min", "p_max", "d", "beta", "xi"))
    scenario = Scenario(name="1e6", generators=table, price=CournotPrice(p0, a),
                        graph={"builder": "random-hamiltonian-cycles", "seed": 1})  # fmt: skip

    def with_extras() -> Any:
        r = dispatch.equilibrium(scenario)
        return r, r.least_cost, r.accounts

    times = interleaved(
        {
            "dual": lambda: baselines.dual_bisection(beta, xi, lo, hi, d, p0, a),
            "solve": lambda: solve_dispatch(market, lo, hi, d),
            "full": lambda: dispatch.equilibrium(scenario),
            "extras": with_extras,
            "game": scenario.game,
            "validate": lambda: validate_table(raw),
        },
        repeats,
    )
    res = dispatch.equilibrium(scenario)
    y_dual, mu_dual = baselines.dual_bisection(beta, xi, lo, hi, d, p0, a)
    diff = float(np.max(np.abs(res.dispatch.to_numpy() - y_dual)))
    base = statistics.median(times["dual"])

    def vs(name: str) -> dict[str, float]:
        return {"vs_dual_bisection": base / statistics.median(times[name])}

    rows = [
        row("equilibrium-1e6", "dual bisection: brentq on the clipped sum (numpy)", times["dual"],
            vs_dual_bisection=1.0,
            notes=f"same dispatch as dispatch.equilibrium to {diff:.1e} MW, μ to {abs(mu_dual - res.multiplier):.1e}"),
        row("equilibrium-1e6", "solve_dispatch on the arrays", times["solve"], **vs("solve"),
            notes="O(N): sample estimate, gallop, selection; μ from the active set"),
        row("equilibrium-1e6", "dispatch.equilibrium(scenario), full path", times["full"], **vs("full"),
            equilibrium_s=statistics.median(times["full"]),
            notes=f"game, solve, KKT residual {res.kkt_residual:.1e}, at_limit; accounts and "
                  "least-cost dispatch on first use"),
        row("equilibrium-1e6", "dispatch.equilibrium(scenario) + .least_cost + .accounts", times["extras"],
            **vs("extras"), notes="the least-cost dispatch (a second O(N) solve) and the accounts read"),
        row("equilibrium-1e6", "scenario.game() alone (inside the full path)", times["game"], **vs("game"),
            notes="market_from_table: a tuple of 10^6 names"),
        row("equilibrium-1e6", "validate_table (10^6 rows)", times["validate"]),
    ]  # fmt: skip
    if load:
        # load_scenario of a 10^6-row DataFrame is slow on this branch: timed once.
        frame = pd.DataFrame(raw)
        t_load = [_time(lambda: dispatch.load_scenario(frame, p0=80.0, a=1e-5))]
        loaded = dispatch.load_scenario(frame, p0=80.0, a=1e-5)
        t_eq = interleaved({"eq": lambda: dispatch.equilibrium(loaded)}, min(repeats, 3))["eq"]
        game = loaded.game()
        t_game_eq = interleaved({"g": lambda: equilibrium_of_game(game)}, min(repeats, 3))["g"]
        total = t_load[0] + statistics.median(t_eq)
        rows += [
            row("equilibrium-1e6", "load_scenario(df, p0=80, a=1e-5), once", t_load,
                notes="validation, defaults, graph spec"),
            row("equilibrium-1e6", "dispatch.equilibrium(loaded scenario)", t_eq,
                notes=f"load_scenario + equilibrium {total:.2f} s together"),
            row("equilibrium-1e6", "equilibrium_of_game(loaded scenario's game)", t_game_eq),
        ]  # fmt: skip
        rows[-2]["load_plus_equilibrium_s"] = total
    return rows


def case_batch(repeats: int, dask: bool) -> list[dict[str, Any]]:
    import dispatch
    from dispatch.batch import _random_variants

    base = dispatch.load_scenario("seed")
    threads = min(2, os.cpu_count() or 1)
    times = interleaved(
        {
            "batch": lambda: dispatch.simulate_batch(base, variants=1000, seed=3),
            "one": lambda: dispatch.simulate_batch(base, variants=1000, seed=3, workers=1),
        },
        repeats,
    )
    df = dispatch.simulate_batch(base, variants=1000, seed=3)
    # baselines on a sample of 10 variants, scaled to 1000
    var = _random_variants(base, 1000, 0.1, 3)
    sample = []
    for k in range(10):
        t = base.generators.copy()
        t["d"], t["beta"], t["xi"] = var.d[k], var.beta[k], var.xi[k]
        sample.append(base.replace(generators=t))
    T = np.linspace(0.0, 100.0, 1001)
    leans = [baselines.seed_closed_loop(s.generators, s.price.p0, s.price.a) for s in sample]
    t_pc = [1000 / len(leans) * _time(lambda: [baselines.python_control_run(m, T) for m in leans])]
    dispatch.simulate(sample[0])
    t_sim = [
        1000 / len(sample) * _time(lambda: [dispatch.simulate(s) for s in sample])
        for _ in range(repeats)
    ]
    m = statistics.median(times["batch"])
    rows = [
        row("batch-1000", "1000 x python-control, lean rhs (10 timed, scaled)", t_pc, vs_python_control=1.0),
        row("batch-1000", "1000 x dispatch.simulate (10 timed, scaled)", t_sim,
            vs_python_control=t_pc[0] / statistics.median(t_sim)),
        row("batch-1000", "dispatch.simulate_batch, local", times["batch"], vs_python_control=t_pc[0] / m,
            notes=f"2 chunks of 500 in {threads} threads (the default); all converged="
                  f"{bool(df.converged.all())}, max error vs own reference {df.error_mw.max():.1e} MW"),
        row("batch-1000", "dispatch.simulate_batch, local, workers=1", times["one"],
            vs_python_control=t_pc[0] / statistics.median(times["one"]),
            notes="the same chunks one after the other"),
    ]  # fmt: skip
    if dask:
        from dask.distributed import Client, LocalCluster

        with LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cl:
            with Client(cl) as client:
                dispatch.simulate_batch(
                    base, variants=4, client=client, chunk_size=2
                )  # workers warm
                t_dask = [_time(lambda: dispatch.simulate_batch(base, variants=1000, seed=3, client=client,
                                                                chunk_size=250))
                          for _ in range(repeats)]  # fmt: skip
        rows.append(row("batch-1000", "dispatch.simulate_batch, Dask LocalCluster (2 processes)", t_dask,
                        vs_python_control=t_pc[0] / statistics.median(t_dask),
                        notes="4 chunks of 250; cluster started beforehand"))  # fmt: skip
    return rows


# --------------------------------------------------------------------------- #
# Report
# --------------------------------------------------------------------------- #


def machine() -> dict[str, str]:
    import control
    import numpy
    import pandas
    import scipy

    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor()
    return {
        "nproc": str(os.cpu_count()),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "control": control.__version__,
        "pandas": pandas.__version__,
        "load_average": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "(unset)"),
    }


COLUMNS = ["case", "method", "median_s", "vs_python_control", "vs_scipy_rk45", "vs_dual_bisection",
           "peak_mem_mb", "per_unit_ms", "per_second", "repeats", "notes"]  # fmt: skip


def table_text(rows: list[dict[str, Any]]) -> str:
    def fmt(v: Any, col: str) -> str:
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return ""
        if col == "median_s":
            return f"{v:.4f}" if v < 1 else f"{v:.2f}"
        if col in ("vs_python_control", "vs_scipy_rk45", "vs_dual_bisection"):
            return f"{v:.1f}x"
        if col in ("peak_mem_mb",):
            return f"{v:.0f}"
        if col == "per_unit_ms":
            return f"{v:.3f}"
        if col == "per_second":
            return f"{v:.1f}"
        return str(v)

    head = "| " + " | ".join(COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(fmt(r.get(c), c) for c in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def _find(rows: list[dict[str, Any]], case: str, method: str) -> dict[str, Any] | None:
    return next((r for r in rows if r["case"] == case and r["method"].startswith(method)), None)


def targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The targets of the performance issue, each ``met`` or ``missed`` (or not measured)."""
    out: list[dict[str, Any]] = []

    def add(target: str, goal: str, measured: float | None, ok: bool | None, fmt: str) -> None:
        out.append({"target": target, "goal": goal,
                    "measured": "" if measured is None else format(measured, fmt),
                    "status": "not measured" if ok is None else ("met" if ok else "missed")})  # fmt: skip

    pc, rk = _find(rows, "seed", "python-control nlsys"), _find(rows, "seed", "scipy solve_ivp")
    sim = _find(rows, "seed", "dispatch.simulate(scenario), end to end")
    if pc and rk:
        worst = max(r[k] for r in (pc, rk) for k in ("final_vs_simulate_mw", "final_vs_equilibrium_mw"))
        add("1. fair baselines: lean python-control and solve_ivp end at dispatch's final dispatch "
            "and the equilibrium", "<= 1e-6 MW", worst, worst <= 1e-6, ".1e")
    if sim:
        add("2. seed: dispatch.simulate vs lean python-control", ">= 100x",
            sim["vs_python_control"], sim["vs_python_control"] >= 100, ".1f")
        err = max(sim["final_vs_equilibrium_mw"], pc["final_vs_simulate_mw"] if pc else 0.0)
        add("2. seed: same final dispatch (simulate vs equilibrium and vs the lean baseline)",
            "<= 1e-8 MW", err, err <= 1e-8, ".1e")
    full = _find(rows, "equilibrium-1e6", "dispatch.equilibrium(scenario), full path")
    extras = _find(rows, "equilibrium-1e6", "dispatch.equilibrium(scenario) + .least_cost")
    for r, label in ((full, "least-cost on first use"), (extras, "least-cost and accounts read")):
        if r:
            ratio = 1.0 / r["vs_dual_bisection"]
            add(f"3. equilibrium of 10^6 units / dual bisection ({label})", "<= 5x", ratio,
                ratio <= 5.0, ".1f")
    loaded = _find(rows, "equilibrium-1e6", "dispatch.equilibrium(loaded scenario)")
    add("3. load_scenario + equilibrium, 10^6 units", "<= 1 s",
        None if loaded is None else loaded["load_plus_equilibrium_s"],
        None if loaded is None else loaded["load_plus_equilibrium_s"] <= 1.0, ".2f")
    s4 = _find(rows, "scale-10000", "dispatch.simulate")
    s3 = _find(rows, "scale-1000", "dispatch.simulate")
    add("4. scale: 10^4 units, 100 s", "<= 5 s", None if s4 is None else s4["median_s"],
        None if s4 is None else s4["median_s"] <= 5.0, ".2f")
    ok3 = None if s3 is None or s3.get("vs_scipy_rk45") is None else s3["vs_scipy_rk45"] >= 5.0
    add("4. scale: 10^3 units vs plain RK45", ">= 5x",
        None if ok3 is None else s3["vs_scipy_rk45"], ok3, ".1f")
    if s3 and s4:
        per = s4["per_unit_ms"] / s3["per_unit_ms"]
        add("4. scale: cost per unit at 10^4 / at 10^3", "<= 1.5x", per, per <= 1.5, ".2f")
        peak = max(s3["peak_mem_mb"], s4["peak_mem_mb"])
        add("4. scale: peak memory (ru_maxrss)", "<= 1024 MB", peak, peak <= 1024, ".0f")
    else:
        add("4. scale: cost per unit, peak memory", "<= 1.5x, <= 1 GiB", None, None, "")
    b = _find(rows, "batch-1000", "dispatch.simulate_batch, local")
    add("5. batch: 1,000 seed variants, local", "<= 3 s", None if b is None else b["median_s"],
        None if b is None else b["median_s"] <= 3.0, ".2f")
    thr = [r["vs_unlimited"] for r in rows if "one BLAS thread" in r["method"]]
    add("6. threads: small kernels with one BLAS thread (speed-up over BLAS as found, every core "
        "loaded; the smallest)", "a row", min(thr) if thr else None, True if thr else None, ".2f")
    rates = {r["method"].split()[0]: r["per_second"] for r in rows
             if r["case"] == "service-throughput" and "max_concurrent_runs" not in r["method"]}  # fmt: skip
    add("7. service: equilibria per second (alone)", "a row", rates.get("equilibrium"),
        None if "equilibrium" not in rates else True, ".1f")
    add("7. service: simulation runs per second (alone)", "a row", rates.get("simulation"),
        None if "simulation" not in rates else True, ".1f")
    return out


def targets_text(items: list[dict[str, Any]]) -> str:
    lines = ["| target | goal | measured | status |", "|---|---|---|---|"]
    lines += [f"| {t['target']} | {t['goal']} | {t['measured']} | {t['status']} |" for t in items]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--quick", action="store_true", help="3 repeats, no 10^4-unit SciPy baseline, no Dask"
    )
    p.add_argument(
        "--repeats", type=int, default=None, help="repeats per timing (default 7, quick 3)"
    )
    p.add_argument("--cases", default="seed,scale,equilibrium,batch,load,day,threads,service",
                   help="comma-separated subset of seed, scale, equilibrium, batch, load "
                   "(load_scenario at 10^6 units), day (a day of 5-minute events), threads "
                   "(the exact stepper with one BLAS thread and with the default, every "
                   "core loaded), service (a running server under load); "
                   "benchmarks/simulation.py has the cases that look inside the core (rk23, "
                   "compiled)")  # fmt: skip
    p.add_argument("--out", default=str(RESULTS / "latest.csv"), help="CSV file to write")
    p.add_argument("--no-load", action="store_true",
                   help="leave out load_scenario of the 10^6-unit table (slow on this branch)")  # fmt: skip
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _, units, baseline, trace = args.child.split(":")
        print(json.dumps(_scale_child(int(units), bool(int(baseline)), bool(int(trace)))))
        return 0
    repeats = args.repeats or (3 if args.quick else 7)
    cases = {c.strip() for c in args.cases.split(",")}
    info = machine()
    print("machine: " + ", ".join(f"{k} {v}" for k, v in info.items()), flush=True)
    rows: list[dict[str, Any]] = []
    if "seed" in cases:
        rows += case_seed(repeats)
        print(table_text(rows), flush=True)
    if "scale" in cases:
        rows += case_scale(1000, min(repeats, 5), baseline=True)
        rows += case_scale(10_000, min(repeats, 3), baseline=not args.quick)
        per = {r["case"]: r["per_unit_ms"] for r in rows if r["method"].startswith("dispatch.simulate")
               and r["case"].startswith("scale")}  # fmt: skip
        if {"scale-1000", "scale-10000"} <= set(per):
            rows[-2]["notes"] += (
                f"; cost per unit {per['scale-10000'] / per['scale-1000']:.2f}x that at 1000"
            )
    if "equilibrium" in cases:
        rows += case_equilibrium(repeats, load=not args.no_load)
    if "batch" in cases:
        rows += case_batch(min(repeats, 5), dask=not args.quick)
    if "load" in cases:
        from benchmarks.load import bench_load_scenario

        rows += bench_load_scenario(repeats=min(repeats, 3))
    if "day" in cases:
        from benchmarks.events import bench_day

        rows += bench_day(repeats=min(repeats, 2))
    if "threads" in cases:
        from benchmarks.simulation import case_threads

        rows += case_threads(repeats)
    if "service" in cases:
        from benchmarks.service import rows as service_rows

        rows += service_rows()
        # The default bound (8 runs in flight) makes clients wait out Retry-After; with a
        # bound above the load, the rate is the server's own.
        rows += service_rows(mixed=False, max_concurrent_runs=64)
    info["load_average_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    text = table_text(rows)
    print()
    print(text)
    goals = targets(rows)
    print()
    print(targets_text(goals))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    import pandas as pd

    frame = pd.DataFrame(rows)
    for k, v in info.items():
        frame.attrs[k] = v
    with out.open("w") as fh:
        for k, v in info.items():
            fh.write(f"# {k}: {v}\n")
        frame.to_csv(fh, index=False)
    pd.DataFrame(goals).to_csv(out.with_name(out.stem + "-targets.csv"), index=False)
    print(f"\nwritten to {out} and {out.stem}-targets.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
