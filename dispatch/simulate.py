"""Simulating the physical plants under the wrapped strategy-updating rule.

The path of a run, each step one call downward: the scenario gives the game,
the wrapped plants and the graph; :mod:`dispatch.control.gains` chooses gains
where none are given; :mod:`dispatch.control.loop` assembles the closed loop;
:mod:`dispatch.integrate` integrates it (exact stepping for small affine loops,
explicit chain integration for large ones, ``solve_ivp`` otherwise); the result
carries the trajectory, the reference equilibrium and the stability report.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from dispatch.control.gains import GainChoice, search_gains
from dispatch.control.loop import closed_loop, convergence_check, typical_state
from dispatch.control.rule import ClosedLoop, Gains
from dispatch.control.stability import (
    DeferredStabilityReport,
    StabilityReport,
    stability_report_for_loop,
)
from dispatch.errors import DispatchError
from dispatch.integrate import METHODS, choose_method, integrate
from dispatch.market.equilibrium import EquilibriumResult, equilibrium_of_game
from dispatch.options import RUN_CACHE_MAX_STATES, TARGET_RATE
from dispatch.result import SimulationResult
from dispatch.scenario import Scenario, load_scenario

__all__ = ["build_closed_loop", "choose_gains", "resolve_gains", "simulate"]


def choose_gains(scenario: Scenario, target_rate: float = TARGET_RATE) -> GainChoice:
    """Automatic gains for a scenario (:func:`dispatch.control.gains.search_gains`).

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    target_rate : float
        Slowest decay rate asked of the linearized closed loop (1/s).

    Returns
    -------
    GainChoice

    Examples
    --------
    >>> import dispatch
    >>> choose_gains(dispatch.load_scenario("seed", controller=None)).report.converges
    True
    """
    return search_gains(
        scenario.game(), scenario.channels(), scenario.digraph().laplacian, target_rate
    )


def resolve_gains(
    scenario: Scenario, gains: Gains | dict[str, Any] | None = None
) -> tuple[Gains, str]:
    """The gains to use and where they came from (``"scenario"``, ``"given"``, ``"automatic"``).

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    gains : Gains or dict, optional
        Given gains; without them the scenario's controller, else the automatic choice.

    Returns
    -------
    (Gains, str)

    Examples
    --------
    >>> import dispatch
    >>> resolve_gains(dispatch.load_scenario())[1]
    'scenario'
    """
    if isinstance(gains, Gains):
        return gains, "given"
    if isinstance(gains, dict):
        return Gains.from_dict(gains, scenario.n_players), "given"
    if scenario.controller is not None:
        return Gains.from_dict(scenario.controller, scenario.n_players), "scenario"
    return choose_gains(scenario).gains, "automatic"


def build_closed_loop(
    scenario: Scenario | None = None, gains: Gains | None = None, plant: str = "physical"
) -> ClosedLoop:
    """The closed loop (plants, wrapping, rule) of a scenario.

    Parameters
    ----------
    scenario : Scenario or None
        A loaded scenario (None: the seed case).
    gains : Gains, optional
        Default: :func:`resolve_gains`.
    plant : {"physical", "chain"}
        The units' models, or bare integrator chains.

    Returns
    -------
    ClosedLoop

    Examples
    --------
    >>> import dispatch
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> loop.gains.order, loop.layout.n_channels
    (3, 6)
    """
    scenario = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    if gains is None:
        gains, _ = resolve_gains(scenario)
    channels = scenario.channels(gains.order, plant)
    return closed_loop(scenario.game(), channels, scenario.digraph().laplacian, gains)


#: Closed loops and reference equilibria of recent runs, by the content they were built
#: from: a run of a scenario simulated before skips the assembly and the reference.
_RUN_CACHE: OrderedDict[tuple[bytes, Gains, str], tuple[ClosedLoop, EquilibriumResult]] = OrderedDict()
_RUN_CACHE_MAX = 16
_RUN_CACHE_LOCK = threading.Lock()


def _content_key(scenario: Scenario) -> bytes:
    """A digest of everything in a scenario that its closed loop depends on."""
    h = hashlib.blake2b(digest_size=20)
    t = scenario.generators
    if t is not None:
        h.update(repr((tuple(t.index), tuple(t.columns))).encode())
        for column in t.columns:
            values = t[column].to_numpy()
            numeric = values.dtype.kind in "fiub"
            h.update(values.tobytes() if numeric else repr(values.tolist()).encode())
    f = scenario.formation
    if f is not None:
        h.update(repr((f.agents, f.beta, f.box)).encode())
        for arr in (f.landmarks, f.offsets, f.y0):
            h.update(np.ascontiguousarray(arr, dtype=float).tobytes())
    h.update(repr((scenario.kind, scenario.market, scenario.plant)).encode())
    h.update(json.dumps(scenario.graph, sort_keys=True, default=repr).encode())
    return h.digest()


def _loop_and_reference(
    scenario: Scenario, gains: Gains, plant: str
) -> tuple[ClosedLoop, EquilibriumResult]:
    """The closed loop and its reference equilibrium, shared by runs of equal content.

    Both are read-only for a run; a scenario whose table was changed in place
    has another digest.
    """
    key = (_content_key(scenario), gains, plant)
    with _RUN_CACHE_LOCK:
        hit = _RUN_CACHE.get(key)
        if hit is not None:
            _RUN_CACHE.move_to_end(key)
            return hit
    loop = build_closed_loop(scenario, gains, plant)
    built = (loop, equilibrium_of_game(loop.game))
    if loop.layout.size > RUN_CACHE_MAX_STATES:
        return built
    with _RUN_CACHE_LOCK:
        _RUN_CACHE[key] = built
        while len(_RUN_CACHE) > _RUN_CACHE_MAX:
            _RUN_CACHE.popitem(last=False)
    return built


def simulate(
    scenario: Any = None,
    *,
    horizon_s: float | None = None,
    samples: int | None = None,
    estimator: str | None = None,
    gains: Gains | dict[str, Any] | None = None,
    method: str = "auto",
    rtol: float | None = None,
    atol: float | None = None,
    max_step_s: float | None = 0.05,
    stop_early: bool = False,
    tolerance: float = 1e-4,
    plant: str = "physical",
    progress: Callable[[float, float], None] | None = None,
    **overrides: Any,
) -> SimulationResult:
    """Simulate the units under the distributed strategy-updating rule.

    Parameters
    ----------
    scenario : Scenario, str, path, DataFrame or None
        Anything :func:`dispatch.load_scenario` accepts (None: the seed case).
    horizon_s : float, optional
        Simulated time; default: the scenario's, else the stability report's
        :meth:`~dispatch.control.stability.StabilityReport.suggested_horizon_s`.
    samples : int, optional
        Output samples, evenly spaced from 0 to the horizon (default 1001).
    estimator : {"transpose", "paper"}, optional
        Overrides the controller's aggregate estimator.
    gains : Gains or dict, optional
        Overrides the scenario's controller; without either, gains are chosen
        automatically (:func:`choose_gains`).
    method : {"auto", "exact", "explicit", "Radau", "BDF", "LSODA", "RK45", "RK23", "DOP853"}
        ``"exact"``: piecewise matrix exponentials with located switches
        (affine games); ``"explicit"``: Bogacki–Shampine 3(2) on the exact
        chain coordinates of the wrapped plants (affine games; the large-system
        path); the others are ``scipy.integrate.solve_ivp`` methods. ``"auto"``
        takes ``"exact"`` for affine games of up to ``EXACT_MAX_STATES`` states,
        ``"explicit"`` for larger affine games and ``"BDF"`` otherwise.
    rtol, atol : float, optional
        Tolerances of the integrators (the exact method needs none). Defaults:
        1e-8 and 1e-10 for the ``solve_ivp`` methods; for ``"explicit"``
        ``rtol = 1e-5`` and per state ``atol = 10⁻³·rtol`` (w: 10⁻⁴·rtol) of the
        largest typical value (initial or equilibrium) of its block.
    max_step_s : float or None
        Exact method: the longest interval between two switch checks inside a
        step (None: only the spectral bound applies).
    stop_early : bool
        Stop once converged (see ``tolerance``).
    tolerance : float
        Convergence criterion: ``max|y(T) − y*|``, ``max|μ_i(T) − μ*|`` and
        ``|Σy − Σd|`` all at most this (MW, $/MWh, MW).
    plant : {"physical", "chain"}
        Simulate the physical plants (default) or bare integrator chains.
    progress : callable, optional
        Called as ``progress(t_s, horizon_s)`` after each output sample.
    **overrides
        Scenario overrides (``p0=``, ``a=``, …).

    Returns
    -------
    SimulationResult
        Its stability report is computed on first access (the run does not wait
        for it), unless the horizon is taken from it. Its closed loop and
        reference equilibrium are shared with other runs of equal content
        (assembled once): read them, do not change them in place.

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.simulate(horizon_s=60, samples=61)
    >>> r.converged
    True
    """
    if method != "auto" and method not in METHODS:
        raise DispatchError(
            f"unknown method {method!r}; use auto or one of {', '.join(METHODS)}", field="method"
        )
    if not isinstance(scenario, Scenario) or overrides:
        scenario = load_scenario(scenario, **overrides)
    choice_report: StabilityReport | None = None
    if gains is None and scenario.controller is None:
        choice = choose_gains(scenario)
        gains_used, source, choice_report = choice.gains, "automatic", choice.report
    else:
        gains_used, source = resolve_gains(scenario, gains)
    if estimator is not None and estimator != gains_used.estimator:
        gains_used = Gains(
            gains_used.order, gains_used.k, gains_used.alpha, gains_used.epsilon, estimator
        )
        choice_report = None
    loop, reference = _loop_and_reference(scenario, gains_used, plant)
    if choice_report is not None and plant == "physical":
        report: StabilityReport = choice_report
    else:
        report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    if horizon is None:
        horizon = report.suggested_horizon_s(tolerance=tolerance)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    for name, value in (("horizon_s", horizon), ("samples", n_samples)):
        if not np.isfinite(value) or value <= 0 or (name == "samples" and value < 2):
            raise DispatchError(f"{value!r} is not a valid {name}", field=f"simulation.{name}")
    t_eval = np.linspace(0.0, float(horizon), int(n_samples))
    mu_star = np.atleast_1d(reference.multiplier)
    chosen = choose_method(loop) if method == "auto" else method
    started = time.perf_counter()
    run = integrate(
        loop,
        loop.initial_state(),
        t_eval,
        chosen,
        rtol=rtol,
        atol=atol,
        max_step_s=max_step_s,
        x_ref=typical_state(loop, reference.y, mu_star) if chosen == "explicit" else None,
        stop=convergence_check(loop, reference.y, mu_star, tolerance) if stop_early else None,
        progress=None if progress is None else (lambda t: progress(t, float(horizon))),
    )
    stats = {**run.stats, "wall_time_s": time.perf_counter() - started, "states": loop.layout.size}
    return SimulationResult(
        scenario=scenario,
        loop=loop,
        time_s=run.time_s,
        states=run.states,
        equilibrium=reference,
        gains=gains_used,
        gains_source=source,
        stability=report,
        solver=stats,
        tolerance=tolerance,
    )
