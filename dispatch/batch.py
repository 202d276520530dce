"""Sweeps: many variants of a dispatch study simulated at once, locally or on Dask.

:func:`simulate_batch` runs variants of a base scenario that differ in demand
and cost coefficients (``d``, ``alpha``, ``beta``, ``xi``) and in the market's
``p0`` and ``a``. They share the plants' dynamics, the limits, the graph and the
gains, so the closed loops differ only in the coefficients of the rule, and a
chunk of variants is integrated as one vectorised system: the chain coordinates
of :mod:`dispatch.simulate` with a batch axis, Bogacki–Shampine 3(2) with one
step size for the chunk, chosen by the worst variant's error. Each variant's
reference equilibrium is the exact root of its demand balance.

Chunks are independent tasks: run in this process by default, or on a Dask
cluster given a ``dask.distributed.Client`` (``client=``) or a scheduler
address (``scheduler="tcp://…"``); the chunking is the same in both cases, so
are the results. Variants that do not share the base's structure (another
table size, graph or plant) are simulated one by one with
:func:`dispatch.simulate`.

The module also builds the synthetic tables of the scaling studies
(:func:`random_table`, :func:`random_scenario`).

Why one module: a sweep is one pipeline (draw or read the variants, chunk
them, run the chunks in threads or on Dask, merge them into one table) whose
stages pass the same arrays (``_Variants``, the per-chunk outcome arrays); the
synthetic tables stay beside the random variants, whose draws from the seed's
ranges they mirror.
"""

from __future__ import annotations

import concurrent.futures
import contextvars
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from dispatch.cache import BoundedCache
from dispatch.control.normalize import criterion_scales, curvature_reference
from dispatch.control.rule import Gains
from dispatch.control.stability import stability_report_for_loop
from dispatch.errors import DispatchError, ScenarioError
from dispatch.integrate.base import Diverged, blas_threads, compiled_kernels
from dispatch.integrate.explicit import ChainSystem, bs3, chain_function
from dispatch.market.cournot import CournotPrice
from dispatch.market.equilibrium import equilibrium_of_game, solve_dispatch_batch
from dispatch.model.table import validate_table
from dispatch.options import get as option
from dispatch.plan import RunPlan, plan_run
from dispatch.scenario import Scenario, SimulationOptions, load_scenario
from dispatch.schema import NetworkSection
from dispatch.simulate import build_closed_loop, choose_gains, simulate

__all__ = ["load_compiled_kernels", "random_scenario", "random_table", "simulate_batch"]

#: Table columns a variant may change without changing the closed loop's structure.
VARIANT_COLUMNS = ("d", "alpha", "beta", "xi")
#: Market parameters a variant may change.
VARIANT_MARKET = ("p0", "a")
BATCH_RTOL = 1e-5

# The seed's (Table 1) range of every column, for synthetic tables.
SEED_RANGES: dict[str, tuple[float, float]] = {
    "T_m": (0.28, 0.43),
    "T_e": (0.08, 0.90),
    "K_m": (0.8, 1.2),
    "D": (3.0, 5.0),
    "H": (2.8, 4.2),
    "R": (0.03, 0.06),
    "alpha": (5.0, 9.0),
    "beta": (10.0, 14.0),
    "xi": (0.5, 1.1),
    "P0": (20.0, 35.0),
    "d": (25.0, 45.0),
    "p_min": (20.0, 45.0),
    "p_max": (30.0, 50.0),
}


def random_table(n: int, seed: int | None = 0, load: float = 0.5) -> pd.DataFrame:
    """A generator table of ``n`` units drawn uniformly from the seed's column ranges.

    ``K_e = K_m`` (one printed column in the paper); ``p_max`` lies 5 to 17 MW
    above ``p_min`` (the seed's spans) and at most 50 MW; the demand is rescaled
    so that ``Σd = Σp_min + load·(Σp_max − Σp_min)``: feasible, with some units on
    their limits at the equilibrium.

    Parameters
    ----------
    n : int
        Number of units (≥ 1), named ``G1 … Gn`` (zero-padded).
    seed : int or None, default 0
        Seed of :func:`numpy.random.default_rng`; None draws a fresh table each call.
    load : float, default 0.5
        Where the total demand sits between ``Σp_min`` and ``Σp_max``, in (0, 1).

    Returns
    -------
    pandas.DataFrame
        The table's columns (``name, T_m, …, p_min, p_max``), not yet validated.

    Raises
    ------
    ScenarioError
        ``n < 1`` or ``load`` outside (0, 1).

    Examples
    --------
    >>> t = random_table(100, seed=1)
    >>> len(t), bool((t.p_min < t.p_max).all())
    (100, True)
    """
    if n < 1:
        raise ScenarioError(f"{n!r} units: need at least one", field="generators")
    if not 0.0 < load < 1.0:
        raise ScenarioError(f"load {load!r} must lie in (0, 1)", field="load")
    rng = np.random.default_rng(seed)

    def draw(col: str) -> np.ndarray:
        lo, hi = SEED_RANGES[col]
        return rng.uniform(lo, hi, n)

    cols = {
        c: draw(c) for c in ("T_m", "T_e", "K_m", "D", "H", "R", "alpha", "beta", "xi", "P0", "d")
    }
    p_min = draw("p_min")
    p_max = np.minimum(p_min + rng.uniform(5.0, 17.0, n), SEED_RANGES["p_max"][1])
    d = cols.pop("d")
    d *= (p_min.sum() + load * (p_max.sum() - p_min.sum())) / d.sum()
    width = len(str(n))
    return pd.DataFrame(
        {
            "name": [f"G{i + 1:0{width}d}" for i in range(n)],
            "T_m": cols["T_m"],
            "T_e": cols["T_e"],
            "K_m": cols["K_m"],
            "K_e": cols["K_m"],
            "D": cols["D"],
            "H": cols["H"],
            "R": cols["R"],
            "alpha": cols["alpha"],
            "beta": cols["beta"],
            "xi": cols["xi"],
            "P0": cols["P0"],
            "d": d,
            "p_min": p_min,
            "p_max": p_max,
        }
    )


def random_scenario(
    n: int, seed: int | None = 0, *, cycles: int = 3, gains: Gains | Mapping[str, Any] | None = "default",
    horizon_s: float = 100.0, samples: int = 201, load: float = 0.5, network: str = "paper",
) -> Scenario:  # fmt: skip
    """A synthetic study: :func:`random_table`, a union of random Hamiltonian cycles.

    The market keeps the seed's depth: ``p0 = 80`` $/MWh and ``a = 0.6/n``, so
    that ``a·n`` (the aggregate's weight in every unit's price response) is the
    seed's 0.1·6. ``gains="default"``: k = 3, α = 1, ε = 0.1, transposed
    estimator (the seed's); None: chosen automatically.

    Parameters
    ----------
    n : int
        Number of units.
    seed : int or None, default 0
        Seed of the table (:func:`random_table`) and of the graph's cycles.
    cycles : int, default 3
        Number of random Hamiltonian cycles whose union is the communication digraph.
    gains : "default", Gains, mapping or None
        The controller: ``"default"`` (the seed's gains), given gains (a
        :class:`~dispatch.control.rule.Gains` or its dict), or None (automatic).
    horizon_s : float, default 100.0
        Simulated time in seconds.
    samples : int, default 201
        Output samples over the horizon.
    load : float, default 0.5
        Position of the total demand between ``Σp_min`` and ``Σp_max`` (see :func:`random_table`).
    network : {"paper", "single-area", "dc"}, default "paper"
        The swing model (:class:`~dispatch.schema.NetworkSection`). The paper's
        own swing equations keep the scalar chain form of the large-system
        integrator; the network models couple the speeds and run in the split form.

    Returns
    -------
    Scenario

    Examples
    --------
    >>> s = random_scenario(50, seed=2)
    >>> s.n_players, s.price.a == 0.6 / 50
    (50, True)
    """

    if isinstance(gains, str) and gains == "default":
        controller: dict[str, Any] | None = Gains().to_dict()
    elif isinstance(gains, Gains):
        controller = gains.to_dict()
    else:
        controller = None if gains is None else dict(gains)

    return Scenario(
        name=f"random-{n}-{seed}",
        description=f"{n} synthetic units drawn from the seed's column ranges (seed {seed})",
        generators=validate_table(random_table(n, seed, load)),
        price=CournotPrice(80.0, 0.6 / n),
        graph={"builder": "random-hamiltonian-cycles", "cycles": cycles, "seed": seed},
        controller=controller,
        simulation=SimulationOptions(horizon_s=horizon_s, samples=samples),
        network=NetworkSection(model=network),
    )


# --------------------------------------------------------------------------- #
# Variants
# --------------------------------------------------------------------------- #


@dataclass(frozen=True)
class _Variants:
    """Per-variant coefficients of a base scenario, arrays (B, N) and (B,)."""

    d: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    xi: np.ndarray
    p0: np.ndarray
    a: np.ndarray

    @property
    def size(self) -> int:
        return self.d.shape[0]

    def take(self, rows: slice | np.ndarray) -> _Variants:
        return _Variants(*(getattr(self, f)[rows] for f in ("d", "alpha", "beta", "xi", "p0", "a")))


def _per_unit(value: Any, base: np.ndarray, names: Sequence[str], field: str) -> np.ndarray:
    if isinstance(value, Mapping):
        out = base.copy()
        index = {n: i for i, n in enumerate(names)}
        for unit, v in value.items():
            if unit not in index:
                raise ScenarioError("no such generator", field=field, generator=str(unit))
            out[index[unit]] = float(v)
        return out
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(base.shape, float(arr))
    if arr.shape != base.shape:
        raise ScenarioError(f"needs {base.size} values, got {arr.size}", field=field)
    return arr.copy()


def _random_variants(base: Scenario, count: int, spread: float, seed: int | None) -> _Variants:
    """``count`` variants: demand and cost coefficients scaled by factors in [1 − spread, 1 + spread]."""
    t = base.generators
    assert t is not None
    if not 0.0 <= spread < 1.0:
        raise DispatchError(f"spread {spread!r} must lie in [0, 1)", field="spread")
    rng = np.random.default_rng(seed)
    N = len(t)

    def factors() -> np.ndarray:
        return rng.uniform(1.0 - spread, 1.0 + spread, (count, N))

    d = t["d"].to_numpy(float) * factors()
    beta = t["beta"].to_numpy(float) * factors()
    xi = t["xi"].to_numpy(float) * factors()
    # Keep every variant's demand feasible (strictly inside the limits' span).
    lo, hi = float(t["p_min"].sum()), float(t["p_max"].sum())
    total = d.sum(axis=1)
    target = np.clip(total, lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo))
    d *= (target / total)[:, None]
    alpha = np.broadcast_to(t["alpha"].to_numpy(float), (count, N)).copy()
    return _Variants(
        d, alpha, beta, xi, np.full(count, base.price.p0), np.full(count, base.price.a)
    )


def _listed_variants(base: Scenario, variants: Sequence[Mapping[str, Any]]) -> _Variants:
    t = base.generators
    assert t is not None
    names = tuple(t.index)
    allowed = set(VARIANT_COLUMNS) | set(VARIANT_MARKET) | {"demand_mw"}
    cols: dict[str, list[np.ndarray]] = {c: [] for c in VARIANT_COLUMNS}
    market: dict[str, list[float]] = {c: [] for c in VARIANT_MARKET}
    for k, body in enumerate(variants):
        if not isinstance(body, Mapping):
            raise DispatchError(
                "each variant must be a mapping of overrides", field=f"variants[{k}]"
            )
        extra = sorted(set(body) - allowed)
        if extra:
            raise DispatchError(
                f"unknown key {extra[0]!r}; a variant may set {', '.join(sorted(allowed))}",
                field=f"variants[{k}].{extra[0]}",
            )
        for c in VARIANT_COLUMNS:
            value = body.get("demand_mw", body.get("d")) if c == "d" else body.get(c)
            basecol = t[c].to_numpy(float)
            cols[c].append(
                basecol if value is None else _per_unit(value, basecol, names, f"variants[{k}].{c}")
            )
        for c in VARIANT_MARKET:
            market[c].append(float(body.get(c, getattr(base.price, c))))
    return _Variants(
        *(np.array(cols[c]).reshape(len(variants), len(names)) for c in VARIANT_COLUMNS),
        *(np.array(market[c]) for c in VARIANT_MARKET),
    )


def _structure_key(s: Scenario) -> Any:
    """What must agree for two scenarios to be variants of one another."""
    if s.kind != "dispatch" or s.generators is None:
        return None
    t = s.generators
    fixed = [c for c in t.columns if c not in VARIANT_COLUMNS and c != "name"]
    return (
        tuple(t.index),
        t[fixed].to_numpy(float).tobytes(),
        repr(s.plant),
        repr(s.graph),
        repr(s.controller),
        repr(s.simulation),
    )


# --------------------------------------------------------------------------- #
# One chunk: the work of a task
# --------------------------------------------------------------------------- #


def _row_max_abs(a: np.ndarray) -> np.ndarray:
    """``max(|a|, axis=1)`` of a (B, N) array; column by column when N is small.

    (Reducing a short last axis row by row costs numpy far more than N
    element-wise maxima over whole columns.)
    """
    if a.shape[1] > 32:
        return np.abs(a).max(axis=1)
    out = np.abs(a[:, 0])
    for j in range(1, a.shape[1]):
        np.maximum(out, np.abs(a[:, j]), out=out)
    return out


def _references(var: _Variants, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact variational GNE of every variant: ``(y* (B, N), μ* (B,))``."""
    return solve_dispatch_batch(var.beta, var.xi, lo, hi, var.d, var.p0, var.a)


# One base per process at a time is the use case; threads of a sweep share it.
_LOOPS: BoundedCache[Any] = BoundedCache(1, name="sweep base loops")


def _base_loop(base: Scenario, gains: Gains) -> Any:

    key = (_structure_key(base), gains, base.price.p0, base.price.a)
    loop = _LOOPS.get(key)
    if loop is None:
        # A sweep reports strategies and convergence only, which no network model
        # changes; ChainSystem holds the paper's swing equations, so build that loop.
        paper = base.replace(network=base.network.model_copy(update={"model": "paper"}))
        loop = _LOOPS.setdefault(key, build_closed_loop(paper, gains))
    return loop


def _run_chunk(
    base: Scenario, gains: Gains, var: _Variants, t_eval: np.ndarray, tolerance: float, rtol: float,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Simulate one chunk of variants together; per-variant outcome arrays."""

    loop = _base_loop(base, gains)
    game = loop.game
    lo, hi = game.box.lower[:, 0], game.box.upper[:, 0]
    y_ref, mu_ref = _references(var, lo, hi)
    B, N = var.d.shape
    a = var.a[:, None]
    # ∇_y J_i = β_i + 2ξ_i y − (p0 − a η) + a y  (QuadraticCost, CournotPrice)
    chain = ChainSystem(
        loop, demand=var.d, g0=var.beta - var.p0[:, None], gy=2.0 * var.xi + a,
        ge=np.broadcast_to(a, (B, N)), row_d=var.d,
    )  # fmt: skip
    x0 = loop.initial_state()
    X0 = chain.from_loop_state(x0)
    typ = np.abs(X0).reshape(chain.nb, B, N)
    top = np.maximum(typ.max(axis=(1, 2)), 1.0)
    top[chain.nx] = max(top[chain.nx], float(np.max(np.abs(mu_ref))))
    top[chain.nx + 2 :] = np.maximum(top[chain.nx + 2 :], float(np.max(np.abs(var.d.sum(axis=1)))))
    atol = np.repeat(rtol * 1e-3 * top, B * N)
    T = t_eval.size
    out_err = np.full((B, T), np.inf)
    mu_err = np.full((B, T), np.inf)
    bal_err = np.full((B, T), np.inf)
    final = np.full((B, N), np.nan)
    final_mu = np.full((B, N), np.nan)
    demand_total = var.d.sum(axis=1)
    limit = option("blow_up") * (1.0 + float(np.max(np.abs(x0))))
    status = {"done": 0, "diverged": ""}

    ones = np.ones(N)

    def observe(i: int, X: np.ndarray) -> bool:
        y = chain.outputs(X)
        mu = chain.block(X, "mu")
        np.subtract(y, y_ref, out=final)
        out_err[:, i] = _row_max_abs(final)
        np.subtract(mu, mu_ref[:, None], out=final_mu)
        mu_err[:, i] = _row_max_abs(final_mu)
        bal_err[:, i] = np.abs(y @ ones - demand_total)
        final[:] = y
        final_mu[:] = mu
        status["done"] = i + 1
        if not np.abs(X).max() < limit:
            status["diverged"] = (
                f"the state exceeded {limit:.3g} in magnitude at t = {t_eval[i]:.6g} s"
            )
            return True
        return False

    fun, _ = chain_function(chain)
    started = time.perf_counter()
    try:
        with blas_threads():
            info = bs3(fun, X0, t_eval, rtol, atol, observe, groups=(B, N))
    except Diverged as exc:
        info = {"nfev": -1}
        status["diverged"] = str(exc)
    elapsed = time.perf_counter() - started
    done = status["done"]
    # relative, as SimulationResult.criterion: each variant's own c_ref (its xi, a)
    power, _ = criterion_scales(game)
    price = curvature_reference(2.0 * var.xi + a) * power
    worst = np.maximum(np.maximum(out_err, bal_err) / power, mu_err / price[:, None])[:, :done]
    converged = np.isfinite(final).all(axis=1) & (worst[:, -1] <= tolerance) & (done == T)
    outside = worst > tolerance
    # first sample from which every later sample is within the tolerance
    last_out = np.where(outside.any(axis=1), done - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
    ttc = np.where(last_out < done - 1, t_eval[np.minimum(last_out + 1, done - 1)], np.nan)
    return {
        "final": final,
        "mu": final_mu.mean(axis=1),
        "price": var.p0 - var.a * final.sum(axis=1),
        "converged": converged,
        "time_to_converge_s": ttc,
        "output_error": out_err[:, done - 1] if done else np.full(B, np.inf),
        "multiplier_error": mu_err[:, done - 1] if done else np.full(B, np.inf),
        "balance_error": bal_err[:, done - 1] if done else np.full(B, np.inf),
        "y_ref": y_ref,
        "mu_ref": mu_ref,
        "price_ref": var.p0 - var.a * demand_total,
        "nfev": np.full(B, info.get("nfev", -1)),
        "wall_time_s": np.full(B, elapsed / B),
        "diverged": np.array([status["diverged"]] * B, dtype=object),
    }


# --------------------------------------------------------------------------- #
# The sweep
# --------------------------------------------------------------------------- #


def _progress_printer(stream: Any = None) -> Callable[[int, int], None]:
    started = time.perf_counter()
    out = sys.stderr if stream is None else stream

    def report(done: int, total: int) -> None:
        pct = 100.0 * done / total if total else 100.0
        out.write(f"simulate_batch: {done}/{total} variants ({pct:.0f}%), "
                  f"{time.perf_counter() - started:.1f} s\n")  # fmt: skip
        out.flush()

    return report


def simulate_batch(
    scenarios_or_base: Any = None,
    variants: int | Sequence[Mapping[str, Any]] | None = None,
    *,
    spread: float = 0.1,
    seed: int | None = 0,
    horizon_s: float | None = None,
    samples: int | None = None,
    gains: Gains | dict[str, Any] | None = None,
    tolerance: float = 1e-4,
    rtol: float = BATCH_RTOL,
    chunk_size: int = 500,
    workers: int | None = None,
    client: Any = None,
    scheduler: str | None = None,
    progress: bool | Callable[[int, int], None] | None = None,
    wide: bool = True,
) -> pd.DataFrame:
    """Simulate many variants of a dispatch study; one result row per variant.

    Parameters
    ----------
    scenarios_or_base : Scenario, str, path, DataFrame, None, or a sequence of scenarios
        The base case (anything :func:`dispatch.load_scenario` accepts; None:
        the seed), or the variants themselves as a list of scenarios.
    variants : int or sequence of mappings, optional
        With a base: an int n draws n variants whose demand ``d`` and cost
        coefficients ``beta`` and ``xi`` are the base's times independent
        factors uniform in ``[1 − spread, 1 + spread]`` (seeded by ``seed``;
        the demand rescaled into the feasible range if needed); a sequence of
        mappings gives each variant's overrides: ``d`` (or ``demand_mw``),
        ``alpha``, ``beta``, ``xi`` as per-unit arrays, scalars or
        ``{name: value}``, and ``p0``, ``a``. None with a list of scenarios.
    spread : float, default 0.1
        Half-width of the random factors of a variant count, in [0, 1).
    seed : int or None, default 0
        Seed of the random factors (None: fresh ones each call).
    horizon_s, samples : optional
        Simulated time (s) and output samples. Default: the base's, else the
        base's suggested horizon (:meth:`~dispatch.control.stability.StabilityReport.suggested_horizon_s`)
        and 1001 samples.
    gains : Gains or dict, optional
        Default: the base's controller, else chosen automatically for the base
        (and used for every variant).
    tolerance : float
        Convergence criterion, as in :func:`dispatch.simulate` (relative to the largest unit).
    rtol : float
        Relative tolerance of the integration (one step size per chunk, set by
        its least accurate variant).
    chunk_size : int
        Variants per chunk (one task each).
    workers : int, optional
        Without a cluster: chunks run at once in this many threads (default:
        one per CPU, at most one per chunk). The compiled kernels release the
        GIL, so threads use the cores; the results do not depend on the count.
    client : dask.distributed.Client, optional
        Run the chunks on this cluster.
    scheduler : str, optional
        Address of a Dask scheduler (``"tcp://host:8786"``) to connect to instead.
    progress : bool or callable, optional
        True: one line per finished chunk on stderr; a callable is called as
        ``progress(variants_done, variants_total)``.
    wide : bool
        One column per unit with its final dispatch (``p_mw[<unit>]``); False:
        no per-unit columns (see ``DataFrame.attrs["dispatch"]``, a long table).

    Returns
    -------
    pandas.DataFrame
        One row per variant: ``variant``, ``converged``, ``time_to_converge_s``,
        ``multiplier``, ``price``, ``error_mw`` (``max|y(T) − y*|`` against the
        variant's own reference), ``multiplier_error``, ``balance_error_mw``,
        ``reference_multiplier``, ``reference_price``, ``total_demand_mw``,
        ``method``, and the final dispatch per unit. ``attrs["dispatch"]`` holds
        the long table ``(variant, unit, p_mw, reference_p_mw)``.

    Examples
    --------
    >>> import dispatch
    >>> df = dispatch.simulate_batch("seed", variants=4, horizon_s=100, samples=101)
    >>> len(df), bool(df.converged.all())
    (4, True)
    """
    if isinstance(progress, bool):
        report = _progress_printer() if progress else None
    else:
        report = progress
    if chunk_size < 1:
        raise DispatchError(f"chunk_size {chunk_size!r} must be at least 1", field="chunk_size")
    whole = isinstance(workers, (int, np.integer)) and not isinstance(workers, bool)
    if workers is not None and not (whole and workers >= 1):
        raise DispatchError(
            f"workers {workers!r}: give a whole number, at least 1", field="workers"
        )
    listed = isinstance(scenarios_or_base, (list, tuple))
    if listed:
        if variants is not None:
            raise DispatchError(
                "give either a list of scenarios or a base with variants", field="variants"
            )
        scenarios = [s if isinstance(s, Scenario) else load_scenario(s) for s in scenarios_or_base]
        if not scenarios:
            raise DispatchError("no scenarios given", field="scenarios")
        return _simulate_listed(scenarios, horizon_s, samples, gains, tolerance, rtol, chunk_size,
                                workers, client, scheduler, report, wide)  # fmt: skip
    base = (
        scenarios_or_base
        if isinstance(scenarios_or_base, Scenario)
        else load_scenario(scenarios_or_base)
    )
    if base.kind != "dispatch" or base.generators is None:
        raise DispatchError("batches vary dispatch studies (a generator table)", field="scenario")
    if variants is None:
        variants = 1
    if isinstance(variants, (int, np.integer)) and not isinstance(variants, bool):
        if variants < 1:
            raise DispatchError(f"{variants!r} variants: need at least one", field="variants")
        var = _random_variants(base, int(variants), spread, seed)
    elif isinstance(variants, Iterable) and not isinstance(variants, (str, bytes, Mapping)):
        var = _listed_variants(base, list(variants))
    else:
        raise DispatchError("variants must be a count or a list of overrides", field="variants")
    return _simulate_variants(base, var, np.arange(var.size), horizon_s, samples, gains, tolerance,
                              rtol, chunk_size, workers, client, scheduler, report, wide)  # fmt: skip


def _plan(base: Scenario, horizon_s: float | None, samples: int | None, gains: Any,
          tolerance: float, rtol: float) -> RunPlan:  # fmt: skip
    """The batch's run plan (explicit chain integration), its gains and horizon fixed."""
    plan = plan_run(base, horizon_s=horizon_s, samples=samples, gains=gains, method="explicit",
                    rtol=rtol, tolerance=tolerance)  # fmt: skip
    if plan.gains is None:
        plan = plan.with_gains(choose_gains(base).gains, "automatic")
    assert plan.gains is not None
    if plan.horizon_s is None:
        loop = _base_loop(base, plan.gains)
        report = stability_report_for_loop(loop, equilibrium_of_game(loop.game))
        plan = plan.with_horizon(report.suggested_horizon_s())
    return plan


def _simulate_variants(
    base: Scenario, var: _Variants, ids: np.ndarray, horizon_s: float | None, samples: int | None,
    gains: Any, tolerance: float, rtol: float, chunk_size: int, workers: int | None, client: Any,
    scheduler: str | None, report: Callable[[int, int], None] | None, wide: bool,
) -> pd.DataFrame:  # fmt: skip
    plan = _plan(base, horizon_s, samples, gains, tolerance, rtol)
    used, t_eval, rtol = plan.gains, plan.t_eval, plan.options["rtol"]
    assert used is not None
    B = var.size
    bounds = [(i, min(i + chunk_size, B)) for i in range(0, B, chunk_size)]
    parts: list[dict[str, np.ndarray] | None] = [None] * len(bounds)
    done = 0
    own_client = None
    if client is None and scheduler is not None:
        from dask.distributed import Client  # noqa: PLC0415 (dask is an optional extra)

        client = own_client = Client(scheduler)
    try:
        if client is None:
            threads = min(len(bounds), workers or os.cpu_count() or 1)
            _base_loop(base, used)  # built once, before any thread asks for it

            def chunk(k: int) -> dict[str, np.ndarray]:
                i, j = bounds[k]
                return _run_chunk(base, used, var.take(slice(i, j)), t_eval, tolerance, rtol)

            with concurrent.futures.ThreadPoolExecutor(max_workers=threads) as pool:
                # collected in order, so that progress counts the same chunks whatever the threads
                # each chunk in a copy of the caller's context: its dispatch.options.set()
                runs = [contextvars.copy_context().run for _ in bounds]
                futs = [pool.submit(run, chunk, k) for k, run in enumerate(runs)]
                for k, fut in enumerate(futs):
                    parts[k] = fut.result()
                    i, j = bounds[k]
                    done += j - i
                    if report is not None:
                        report(done, B)
        else:
            from dask.distributed import as_completed  # noqa: PLC0415 (optional extra)

            # hash=False: a key of its own, not shared with an earlier sweep of the same base
            # (whose release would take this one's data along)
            base_f = client.scatter(base, broadcast=True, hash=False)
            futures = {
                client.submit(_run_chunk, base_f, used, var.take(slice(i, j)), t_eval, tolerance, rtol,
                              pure=False): k
                for k, (i, j) in enumerate(bounds)
            }  # fmt: skip
            for fut in as_completed(futures):
                k = futures[fut]
                parts[k] = fut.result()
                i, j = bounds[k]
                done += j - i
                if report is not None:
                    report(done, B)
    finally:
        if own_client is not None:
            own_client.close()
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}  # type: ignore[index]
    names = tuple(base.generators.index)  # type: ignore[union-attr]
    return _frame(ids, merged, names, var.d.sum(axis=1), wide)


def _frame(ids: np.ndarray, r: dict[str, np.ndarray], names: Sequence[str], demand: np.ndarray,
           wide: bool) -> pd.DataFrame:  # fmt: skip
    frame = pd.DataFrame(
        {
            "variant": ids,
            "converged": r["converged"].astype(bool),
            "time_to_converge_s": r["time_to_converge_s"],
            "multiplier": r["mu"],
            "price": r["price"],
            "error_mw": np.max(np.abs(r["final"] - r["y_ref"]), axis=1),
            "multiplier_error": r["multiplier_error"],
            "balance_error_mw": r["balance_error"],
            "reference_multiplier": r["mu_ref"],
            "reference_price": r["price_ref"],
            "total_demand_mw": demand,
            "method": "batch-explicit",
        }
    )
    if wide:
        per_unit = pd.DataFrame(r["final"], columns=[f"p_mw[{n}]" for n in names])
        frame = pd.concat([frame, per_unit], axis=1)
    B, N = r["final"].shape
    frame.attrs["dispatch"] = pd.DataFrame(
        {
            "variant": np.repeat(ids, N),
            "unit": np.tile(np.asarray(names, dtype=object), B),
            "p_mw": r["final"].ravel(),
            "reference_p_mw": r["y_ref"].ravel(),
        }
    )
    if np.any(r["diverged"] != ""):
        frame.attrs["diverged"] = sorted({str(m) for m in r["diverged"] if m})
    return frame


def _simulate_listed(
    scenarios: list[Scenario], horizon_s: float | None, samples: int | None, gains: Any,
    tolerance: float, rtol: float, chunk_size: int, workers: int | None, client: Any,
    scheduler: str | None, report: Callable[[int, int], None] | None, wide: bool,
) -> pd.DataFrame:  # fmt: skip
    """Variants given as scenarios: grouped by structure, each group as a batch."""
    groups: dict[Any, list[int]] = {}
    for k, s in enumerate(scenarios):
        key = _structure_key(s)
        groups.setdefault(("single", k) if key is None else key, []).append(k)
    total = len(scenarios)
    offset = 0

    def sub_report(done: int, _total: int) -> None:
        if report is not None:
            report(offset + done, total)

    frames = []
    for members in groups.values():
        first = scenarios[members[0]]
        if _structure_key(first) is None:  # not a dispatch study: one simulate() call
            frames.append(_single(members[0], first, horizon_s, samples, gains, tolerance, wide))
            offset += 1
            sub_report(0, total)
            continue
        t0 = first.generators
        assert t0 is not None
        var = _Variants(
            *(np.array([s.generators[c].to_numpy(float) for s in (scenarios[m] for m in members)])  # type: ignore[index]
              for c in VARIANT_COLUMNS),
            np.array([scenarios[m].price.p0 for m in members]),
            np.array([scenarios[m].price.a for m in members]),
        )  # fmt: skip
        frames.append(
            _simulate_variants(
                first,
                var,
                np.array(members),
                horizon_s,
                samples,
                gains,
                tolerance,
                rtol,
                chunk_size,
                workers,
                client,
                scheduler,
                sub_report,
                wide,
            )
        )
        offset += len(members)
    long = [f.attrs.pop("dispatch") for f in frames]  # (pandas compares attrs when concatenating)
    diverged = sorted({m for f in frames for m in f.attrs.pop("diverged", [])})
    out = (
        pd.concat(frames, ignore_index=True)
        .sort_values("variant", kind="stable")
        .reset_index(drop=True)
    )
    out.attrs["dispatch"] = (
        pd.concat(long, ignore_index=True)
        .sort_values("variant", kind="stable")
        .reset_index(drop=True)
    )
    if diverged:
        out.attrs["diverged"] = diverged
    return out


def _single(k: int, s: Scenario, horizon_s: float | None, samples: int | None, gains: Any,
            tolerance: float, wide: bool) -> pd.DataFrame:  # fmt: skip

    r = simulate(s, horizon_s=horizon_s, samples=samples, gains=gains, tolerance=tolerance)
    e = r.criterion
    y = r.y[-1]
    frame = pd.DataFrame(
        {
            "variant": [k],
            "converged": [r.converged],
            "time_to_converge_s": [
                math.nan if r.time_to_converge_s is None else r.time_to_converge_s
            ],
            "multiplier": [float(np.mean(r.mu[-1]))],
            "price": [float(r.price[-1]) if r.price is not None else math.nan],
            "error_mw": [e["output_error"]],
            "multiplier_error": [e["multiplier_error"]],
            "balance_error_mw": [e["balance_error"]],
            "reference_multiplier": [float(np.mean(r.equilibrium.multiplier))],
            "reference_price": [math.nan if r.equilibrium.price is None else r.equilibrium.price],
            "total_demand_mw": [float(np.sum(r.loop.game.rows.d))],
            "method": [r.solver.get("method", "")],
        }
    )
    names = r.names
    frame.attrs["dispatch"] = pd.DataFrame(
        {
            "variant": k,
            "unit": list(names),
            "p_mw": y[:, 0],
            "reference_p_mw": r.equilibrium.y[:, 0],
        }
    )
    if wide and y.shape[1] == 1:
        frame = pd.concat(
            [frame, pd.DataFrame([y[:, 0]], columns=[f"p_mw[{n}]" for n in names])], axis=1
        )
    return frame


def load_compiled_kernels() -> bool:
    """Load the integrators' compiled kernels now (on a fresh install: compile them, once).

    A short run of the seed touches every kernel of the exact stepper, a small
    synthetic system every kernel of the explicit path, each with the types of
    a real run. Done ahead of time (a test session, a service worker), no run's
    time limit or pace counts the compilation.

    Returns
    -------
    bool
        False without compiled kernels (no numba, or
        :data:`~dispatch.options.COMPILED_KERNELS` off): nothing to load.

    Examples
    --------
    >>> load_compiled_kernels() in (True, False)
    True
    """
    if compiled_kernels() is None:
        return False
    simulate("seed", horizon_s=5.0, samples=6)
    simulate(random_scenario(40, seed=2), method="explicit", horizon_s=1.0, samples=3)
    return True
