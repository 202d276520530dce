"""Simulation benchmarks: the seed case, scale, batch and BLAS threads, against lean baselines.

Each ``case_*`` function returns rows (dicts with ``case``, ``method``,
``median_s``, the ratios and notes) for the benchmark table; run alone::

    python -m benchmarks.simulation                 # every case
    python -m benchmarks.simulation --cases seed    # a subset: seed, scale, batch, threads, rk23

The baselines are the closed loop as a user of python-control or SciPy would
write it, not the project's own right-hand side: the seed's six units in chain
coordinates (paper eqs. 8-10 and 17 with the transposed estimator: r = 3,
k = [3, 3], consensus gain 1, epsilon = 0.1, the ring-plus-skip digraph, the
projections by ``np.clip``), one vectorised numpy function of 42 states, from
the published table alone. It is integrated by ``control.nlsys`` +
``control.input_output_response`` (rtol 1e-6) and by ``scipy.integrate.solve_ivp``
(RK45, rtol 1e-6); both must reach the final dispatch of ``dispatch.simulate``
to 1e-6 MW (the notes say how close they came).

Every timing is the median of several repeats after a warm-up run, the
baseline and the method compared with it timed alternately in the same
rounds, so that their ratio sees the same machine load (the load average is
printed with the table). Scale cases run in a fresh subprocess each, which also
gives their peak memory.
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


# --------------------------------------------------------------------------- #
# The lean baseline: the seed's closed loop as a user writes it
# --------------------------------------------------------------------------- #


def lean_seed_system(
    table_csv: Path | None = None, p0: float = 80.0, a: float = 0.1
) -> tuple[Callable[[float, np.ndarray], np.ndarray], np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The seed's closed loop in chain coordinates: ``(rhs(t, x), x0, dispatch(x))``.

    Written from the published table and the paper's equations only (no
    ``dispatch`` code): states ``ξ`` (N × 3), ``μ``, ``z``, ``η``, ``w`` (N each).
    """
    import pandas as pd

    if table_csv is None:
        table_csv = HERE.parent / "data" / "seed_table.csv"
    t = pd.read_csv(table_csv, comment="#")
    N = len(t)
    beta, xi_c, d = (t[c].to_numpy(float) for c in ("beta", "xi", "d"))
    p_min, p_max, P0 = (t[c].to_numpy(float) for c in ("p_min", "p_max", "P0"))
    # ring plus skip: node i receives from i+1 (weight 1) and i+2 (weight 0.5)
    W = np.zeros((N, N))
    for i in range(N):
        W[i, (i + 1) % N] += 1.0
        W[i, (i + 2) % N] += 0.5
    L = np.diag(W.sum(axis=1)) - W
    LT = L.T.copy()
    K = np.array([1.0, 3.0, 3.0])
    alpha_c, eps = 1.0, 0.1

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        xi = x[: 3 * N].reshape(N, 3)
        mu, z, eta, w = x[3 * N : 4 * N], x[4 * N : 5 * N], x[5 * N : 6 * N], x[6 * N :]
        y = np.clip(xi[:, 0], p_min, p_max)
        grad = beta + 2.0 * xi_c * y - (p0 - a * eta) + a * y
        nu = -(xi @ K) + y - grad - mu
        Lmu = L @ mu
        out = np.empty_like(x)
        dxi = out[: 3 * N].reshape(N, 3)
        dxi[:, 0] = xi[:, 1]
        dxi[:, 1] = xi[:, 2]
        dxi[:, 2] = nu
        out[3 * N : 4 * N] = -alpha_c * Lmu - z + y - d
        out[4 * N : 5 * N] = alpha_c * Lmu
        out[5 * N : 6 * N] = (-eta - L @ eta - L @ w + N * y) / eps
        out[6 * N :] = (LT @ eta) / eps
        return out

    x0 = np.zeros(7 * N)
    x0[: 3 * N : 3] = P0  # units at rest: ξ = (P0, 0, 0)

    def dispatch_mw(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return np.clip(x[..., : 3 * N : 3], p_min, p_max)

    return rhs, x0, dispatch_mw


def lean_python_control(T: np.ndarray) -> tuple[Callable[[], Any], Callable[[Any], np.ndarray]]:
    """``control.nlsys`` + ``input_output_response`` on the lean system (rtol 1e-6)."""
    import control

    rhs, x0, out = lean_seed_system()
    sys_ = control.nlsys(lambda t, x, u, params: rhs(t, x), None, states=x0.size, inputs=0,
                         outputs=x0.size, name="seed_closed_loop")  # fmt: skip

    def run() -> Any:
        return control.input_output_response(sys_, T, 0, X0=x0, solve_ivp_kwargs={"rtol": 1e-6})

    return run, lambda r: out(r.states[:, -1])


def lean_rk45(T: np.ndarray) -> tuple[Callable[[], Any], Callable[[Any], np.ndarray]]:
    """``solve_ivp(RK45, rtol=1e-6)`` on the lean system."""
    from scipy.integrate import solve_ivp

    rhs, x0, out = lean_seed_system()

    def run() -> Any:
        return solve_ivp(rhs, (T[0], T[-1]), x0, method="RK45", t_eval=T, rtol=1e-6)

    return run, lambda r: out(r.y[:, -1])


def tight_final_dispatch(loop: Any, T: np.ndarray) -> np.ndarray:
    """Final dispatch of DOP853 at rtol 1e-10 on the assembled closed loop (the reference)."""
    from scipy.integrate import solve_ivp

    split = loop.affine_split
    x0 = loop.initial_state()
    sol = solve_ivp(lambda t, x: split.rhs(x), (T[0], T[-1]), x0, method="DOP853",
                    t_eval=T[-1:], rtol=1e-10, atol=1e-10 * np.maximum(np.abs(x0), 1.0))  # fmt: skip
    return loop.output(sol.y[:, -1]).ravel()


# --------------------------------------------------------------------------- #
# Cases
# --------------------------------------------------------------------------- #


def case_seed(repeats: int = 7) -> list[dict[str, Any]]:
    """The seed end to end against the lean python-control and SciPy baselines."""
    import dispatch
    from dispatch.integrate.exact import integrate_exact
    from dispatch.simulate import build_closed_loop

    s = dispatch.load_scenario("seed")
    T = np.linspace(0.0, 100.0, 1001)
    pc, pc_final = lean_python_control(T)
    rk, rk_final = lean_rk45(T)
    loop = build_closed_loop(s)
    x0 = loop.initial_state()
    # A new closed loop every call (p0 moves only μ*, the price and b_S): nothing is
    # reused but the wrapped plants.
    fresh = iter([s.replace(market=type(s.market)(s.market.p0 + 1e-6 * k, s.market.a))
                  for k in range(1, 10 * repeats + 10)])  # fmt: skip
    times = interleaved(
        {
            "pc": pc,
            "rk45": rk,
            "simulate": lambda: dispatch.simulate(s),
            "simulate_new_loop": lambda: dispatch.simulate(next(fresh)),
            "core": lambda: integrate_exact(loop, x0, T),
        },
        repeats,
    )
    r = dispatch.simulate(s)
    y = r.y[-1].ravel()
    ref = tight_final_dispatch(loop, T)
    d_pc = float(np.max(np.abs(pc_final(pc()) - y)))
    d_rk = float(np.max(np.abs(rk_final(rk()) - y)))
    d_ref = float(np.max(np.abs(ref - y)))
    base_pc, base_rk = statistics.median(times["pc"]), statistics.median(times["rk45"])

    def ratios(name: str) -> dict[str, float]:
        m = statistics.median(times[name])
        return {"vs_python_control": base_pc / m, "vs_scipy_rk45": base_rk / m}

    sv = r.solver
    target = base_pc / statistics.median(times["simulate"])
    return [
        row("seed", "lean python-control: nlsys + input_output_response (rtol 1e-6)", times["pc"], CPU["pc"],
            vs_python_control=1.0, vs_scipy_rk45=base_rk / base_pc,
            notes=f"42-state numpy rhs from the table; final dispatch {d_pc:.1e} MW from dispatch's"),
        row("seed", "lean solve_ivp RK45 (rtol 1e-6)", times["rk45"], CPU["rk45"],
            vs_python_control=base_pc / base_rk, vs_scipy_rk45=1.0,
            notes=f"same rhs; final dispatch {d_rk:.1e} MW from dispatch's"),
        row("seed", "dispatch.simulate(scenario), end to end", times["simulate"], CPU["simulate"],
            **ratios("simulate"),
            notes=f"exact, {sv['switches']} switches, {sv['active_sets']} active sets; final dispatch "
                  f"{d_ref:.1e} MW from DOP853 rtol 1e-10; target >= 100x: "
                  f"{'met' if target >= 100 else 'missed'} ({target:.0f}x)"),
        row("seed", "dispatch.simulate, a new closed loop each run", times["simulate_new_loop"],
            CPU["simulate_new_loop"],
            **ratios("simulate_new_loop"),
            notes=f"assembly, reference and {sv['matrix_exponentials']} exponentials every run"),
        row("seed", "integration core alone (integrate_exact)", times["core"], CPU["core"],
            **ratios("core")),
    ]  # fmt: skip


def _scale_child(units: int, rk45: bool, compiled: bool) -> dict[str, Any]:
    """In a fresh process: one scale case, its timings and its peak memory."""
    import dispatch
    from dispatch import options
    from dispatch.batch import random_scenario
    from dispatch.simulate import build_closed_loop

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
    if rk45:
        from scipy.integrate import solve_ivp

        from dispatch.integrate.base import blas_threads

        loop = build_closed_loop(s)
        x0 = loop.initial_state()
        t, c = time.perf_counter(), time.process_time()
        with blas_threads(1):  # the same BLAS threads as dispatch's run
            sol = solve_ivp(loop.rhs, (0.0, float(r.time_s[-1])), x0, method="RK45",
                            t_eval=r.time_s, rtol=1e-6)  # fmt: skip
        out["rk45_s"] = time.perf_counter() - t
        out["rk45_cpu_s"] = time.process_time() - c
        out["rk45_nfev"] = int(sol.nfev)
        out["rk45_final_diff_mw"] = float(
            np.max(np.abs(loop.output(sol.y[:, -1]).ravel() - r.y[-1].ravel()))
        )
    return out


def _child(spec: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "benchmarks.simulation", "--child", spec]
    proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def case_scale(repeats: int = 3) -> list[dict[str, Any]]:
    """10^3 and 10^4 units, 100 s, 201 samples; plain RK45 on the assembled system at 10^3.

    Each run is a fresh process (peak memory: ``ru_maxrss``); at 10^3 the RK45
    baseline runs in the same process right after, so that both see the same load.
    """
    rows: list[dict[str, Any]] = []
    per_unit: dict[int, float] = {}
    for units in (1000, 10_000):
        runs = [_child(f"scale:{units}:{int(units == 1000)}:1") for _ in range(repeats)]
        sim = [r["simulate_s"] for r in runs]
        med = statistics.median(sim)
        per_unit[units] = med / units
        sv = runs[0]["solver"]
        extra: dict[str, Any] = {}
        if units == 1000:
            rk = [r["rk45_s"] for r in runs]
            ratio = statistics.median([r["rk45_s"] / r["simulate_s"] for r in runs])
            rows.append(row("scale-1000", "solve_ivp RK45 (rtol 1e-6) on the assembled system", rk,
                            [r["rk45_cpu_s"] for r in runs], vs_scipy_rk45=1.0,
                            notes=f"{runs[0]['rk45_nfev']} evaluations; final dispatch "
                                  f"{runs[0]['rk45_final_diff_mw']:.1e} MW from dispatch's"))  # fmt: skip
            extra = {"vs_scipy_rk45": ratio}
            verdict = f"target >= 5x RK45: {'met' if ratio >= 5 else 'missed'} ({ratio:.1f}x)"
        else:
            ratio_unit = per_unit[10_000] / per_unit[1000]
            peak = max(r["maxrss_mb"] for r in runs)
            cpu = statistics.median([r["simulate_cpu_s"] for r in runs])
            verdict = (f"target <= 5 s: {'met' if med <= 5 else 'missed'} (wall; CPU {cpu:.1f} s); cost per unit "
                       f"{ratio_unit:.2f}x that at 10^3 (target <= 1.5x: "
                       f"{'met' if ratio_unit <= 1.5 else 'missed'}); peak {peak:.0f} MB "
                       f"(target <= 1024: {'met' if peak <= 1024 else 'missed'})")  # fmt: skip
        rows.append(row(f"scale-{units}", "dispatch.simulate(scenario), end to end", sim,
                        [r["simulate_cpu_s"] for r in runs], **extra,
                        peak_mem_mb=max(r["maxrss_mb"] for r in runs), per_unit_ms=1e3 * med / units,
                        notes=f"{sv['method']} ({sv.get('form')}, compiled={sv.get('compiled')}), "
                              f"{sv.get('nfev')} evaluations, {sv.get('steps')} steps, "
                              f"converged={runs[0]['converged']}; {verdict}"))  # fmt: skip
    return rows


def case_compiled(repeats: int = 3) -> list[dict[str, Any]]:
    """What the compiled kernels buy: 10^3 and 10^4 units end to end, with and without."""
    rows: list[dict[str, Any]] = []
    for units in (1000, 10_000):
        runs: dict[bool, list[dict[str, Any]]] = {True: [], False: []}
        for _ in range(repeats):
            for c in (True, False):
                runs[c].append(_child(f"scale:{units}:0:{int(c)}"))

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


def case_batch(repeats: int = 3) -> list[dict[str, Any]]:
    """1,000 seed variants (demand, β and ξ ±10 %) through ``dispatch.simulate_batch``."""
    import dispatch

    base = dispatch.load_scenario("seed")
    times = interleaved({"batch": lambda: dispatch.simulate_batch(base, variants=1000, seed=3)},
                        repeats)  # fmt: skip
    df = dispatch.simulate_batch(base, variants=1000, seed=3)
    med, cpu = statistics.median(times["batch"]), statistics.median(CPU["batch"])
    return [row("batch-1000", "dispatch.simulate_batch, local", times["batch"], CPU["batch"],
                notes=f"all converged={bool(df.converged.all())}, largest error against each "
                      f"variant's reference {df.error_mw.max():.1e} MW; target <= 3 s: "
                      f"{'met' if med <= 3 else 'missed'} (wall; CPU {cpu:.2f} s)")]  # fmt: skip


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
    "seed": case_seed,
    "scale": case_scale,
    "batch": case_batch,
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
        _, units, rk45, compiled = args.child.split(":")
        print(json.dumps(_scale_child(int(units), bool(int(rk45)), bool(int(compiled)))))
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
