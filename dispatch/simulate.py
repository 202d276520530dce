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
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dispatch.cache import BoundedCache
from dispatch.control.gains import GainChoice, search_gains
from dispatch.control.loop import (
    NetworkLoop,
    agent_channels,
    closed_loop,
    convergence_check,
    typical_state,
)
from dispatch.control.normalize import criterion_scales
from dispatch.control.rule import ClosedLoop, Gains
from dispatch.control.stability import (
    BASIS_SIMULATION,
    DeferredStabilityReport,
    StabilityReport,
    horizon_for,
    stability_report_for_loop,
    transient_estimate,
)
from dispatch.errors import DispatchError, ScenarioError
from dispatch.events import Conditions, Segment, largest_unit_mw, schedule
from dispatch.integrate import METHODS, choose_method, integrate, integrate_segments
from dispatch.market.equilibrium import EquilibriumResult, equilibrium_of_game
from dispatch.market.game import dispatch_game
from dispatch.model.network import NetworkBlock
from dispatch.options import get as option
from dispatch.result import SimulationResult, WarmStart
from dispatch.scenario import Scenario, load_scenario

__all__ = ["build_closed_loop", "choose_gains", "resolve_gains", "simulate"]


def choose_gains(scenario: Scenario, target_rate: float | None = None) -> GainChoice:
    """Automatic gains for a scenario (:func:`dispatch.control.gains.search_gains`).

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    target_rate : float, optional
        Slowest decay rate asked of the linearized closed loop (1/s); default
        :data:`~dispatch.options.TARGET_RATE`, read when called.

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
        return Gains.from_dict(gains), "given"
    if scenario.controller is not None:
        return Gains.from_dict(scenario.controller), "scenario"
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
    network = _network(scenario, plant)
    return closed_loop(scenario.game(), channels, scenario.digraph().laplacian, gains, network)


#: Scenario fields no closed loop reads (the others are in :func:`_loop_key`). A run takes
#: its gains (from ``controller`` or given) separately; events and profiles run through
#: their own segments.
LOOP_INDEPENDENT = ("name", "description", "controller", "simulation", "events", "profile")
# Closed loops, reference equilibria and stability reports of small loops by content:
# repeated runs of one scenario, and the service's requests of equal bodies, assemble
# them once. Runs in threads share them, hence the lock.
_BUILT: BoundedCache[tuple[ClosedLoop, EquilibriumResult, StabilityReport]] = BoundedCache(
    8, name="closed loops"
)


def _loop_key(scenario: Scenario, gains: Gains, plant: str) -> bytes:
    """A digest of everything :func:`build_closed_loop` reads of ``scenario`` (and the gains)."""
    h = hashlib.blake2b(digest_size=20)

    def frame(t: Any) -> None:
        h.update(repr((tuple(t.index), tuple(t.columns))).encode())
        for column in t.columns:
            values = t[column].to_numpy()
            h.update(values.tobytes() if values.dtype.kind in "fiub" else repr(values.tolist()).encode())

    def array(v: Any) -> None:
        a = np.asarray(v)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes() if a.dtype.kind in "fiub" else repr(a.tolist()).encode())

    h.update(repr((scenario.kind, scenario.price, gains, plant, scenario.network_model)).encode())
    h.update(scenario.plant.model_dump_json().encode())
    h.update(scenario.network.model_dump_json().encode())
    h.update(json.dumps(scenario.graph, sort_keys=True, default=lambda o: np.asarray(o).tolist()).encode())
    if scenario.generators is not None:
        frame(scenario.generators)
    if scenario.grid is not None:
        g = scenario.grid
        h.update(repr(float(g.base_mva)).encode())
        for t in (g.generators, g.buses, g.branches):
            frame(t)
        for key in sorted(g.matpower):
            h.update(key.encode())
            array(g.matpower[key])
    if scenario.formation is not None:
        f = scenario.formation
        h.update(repr((f.agents, f.beta, f.box)).encode())
        for v in (f.landmarks, f.offsets, f.y0):
            array(v)
    return h.digest()


def _built(
    scenario: Scenario, gains: Gains, plant: str
) -> tuple[ClosedLoop, EquilibriumResult, StabilityReport]:
    """The closed loop, its reference equilibrium and its (deferred) stability report.

    Shared by the runs of scenarios of equal content while the loop is small
    (at most ``EXACT_MAX_STATES`` states): all three are read-only for a run.
    """
    # Every player adds at least four states (its chain, μ, z, η, w): a larger table is
    # never kept, so its digest (a pass over the whole table) is not worth taking.
    small = option("exact_max_states")
    key = _loop_key(scenario, gains, plant) if 4 * scenario.n_players <= small else None
    if key is not None:
        hit = _BUILT.get(key)
        if hit is not None:
            return hit
    loop = build_closed_loop(scenario, gains, plant)
    reference = equilibrium_of_game(loop.game)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    built = (loop, reference, report)
    if key is not None and loop.layout.size <= small:
        return _BUILT.setdefault(key, built)  # a thread that built it first wins
    return built


def _network(scenario: Scenario, plant: str) -> NetworkBlock | None:
    """The scenario's network model; none for formation games and bare integrator chains
    (which have no speeds: their strategies are the same under every model)."""
    if scenario.kind != "dispatch" or plant != "physical":
        return None
    return scenario.network_block()


def simulate(
    scenario: Any = None,
    *,
    events: Any = None,
    profile: Any = None,
    initial: SimulationResult | WarmStart | dict[str, Any] | None = None,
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
    events : list of dict, optional
        Changes at given times, replacing the scenario's: each ``{"time_s",
        "unit"}`` and one or more of ``"demand_mw"``, ``"p_min"``, ``"p_max"``
        (MW; ``p_min = p_max = 0``: a forced outage, the unit staying in the
        graph), sorted by time, within the run (:mod:`dispatch.events`).
    profile : path, DataFrame or Profile, optional
        A demand profile replacing the scenario's (:func:`dispatch.events.read_profile`).
    initial : SimulationResult or WarmStart, optional
        Continue from the end of an earlier run with nothing reset: its state
        (plants, μ, z, η, w), its clock (this run covers ``[t0, t0 + horizon_s]``),
        its demand and limits at the end and, unless ``gains`` are given, its gains.
        The scenario must have the same units.
    horizon_s : float, optional
        Simulated time; default: the scenario's, else the stability report's
        :meth:`~dispatch.control.stability.StabilityReport.suggested_horizon_s`
        (with events: after the last of them).
    samples : int, optional
        Output samples, evenly spaced over the run (default 1001).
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
        Convergence criterion, relative: ``max|y(T) − y*|`` and ``|Σy − Σd|`` at
        most this times the largest unit's ``p_max`` (MW), ``max|μ_i(T) − μ*|`` at
        most this times ``c_ref·p_max`` ($/MWh, ``c_ref`` the harmonic mean cost
        curvature): :attr:`~dispatch.result.SimulationResult.criterion`. Free of
        units: a table in kW and cents converges at the same time.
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
        for it), unless the horizon is taken from it. The closed loop, the
        reference equilibrium and the report of a small loop are shared with
        runs of scenarios of equal content (assembled once): read them, do not
        change them in place. With events, a profile or
        an initial state it carries the segments, their equilibria and the
        tracking (:attr:`~dispatch.result.SimulationResult.tracking`);
        ``.equilibrium`` is the last segment's.

    Raises
    ------
    EventError
        An event names an unknown unit, lies outside the run or out of order;
        :class:`~dispatch.errors.InfeasibleEventError` when the demand after an
        event lies outside ``[Σ p_min, Σ p_max]``.

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.simulate(horizon_s=60, samples=61)
    >>> r.converged
    True
    >>> step = dispatch.simulate(events=[{"time_s": 30, "unit": "G5", "demand_mw": 23}],
    ...                          horizon_s=120, samples=121)
    >>> round(step.equilibrium.multiplier, 6), step.converged
    (-0.499179, True)
    >>> later = dispatch.simulate(initial=step, horizon_s=10, samples=11)
    >>> float(later.time_s[0]), float(later.time_s[-1])
    (120.0, 130.0)
    """
    if method != "auto" and method not in METHODS:
        raise DispatchError(
            f"unknown method {method!r}; use auto or one of {', '.join(METHODS)}", field="method"
        )
    if events is not None:
        overrides["events"] = events
    if profile is not None:
        overrides["profile"] = profile
    if not isinstance(scenario, Scenario) or overrides:
        scenario = load_scenario(scenario, **overrides)
    warm = _warm_start(initial)
    if warm is not None and gains is None:
        gains = warm.gains
    if scenario.varies or warm is not None:
        return _simulate_segments(
            scenario, warm, horizon_s=horizon_s, samples=samples, estimator=estimator,
            gains=gains, method=method, rtol=rtol, atol=atol, max_step_s=max_step_s,
            stop_early=stop_early, tolerance=tolerance, plant=plant, progress=progress,
        )  # fmt: skip
    run_options = {
        "horizon_s": horizon_s, "samples": samples, "method": method, "rtol": rtol,
        "atol": atol, "max_step_s": max_step_s, "stop_early": stop_early,
        "tolerance": tolerance, "plant": plant, "progress": progress,
    }  # fmt: skip
    if not (gains is None and scenario.controller is None):
        gains_used, source = resolve_gains(scenario, gains)
        if estimator is not None and estimator != gains_used.estimator:
            gains_used = gains_used.with_changes(estimator=estimator)
        return _run(scenario, gains_used, source, None, None, **run_options)
    # Automatic gains, confirmed by this run: a candidate whose run does not converge
    # gives way to the next one (at most GAIN_RETRIES times).
    started = time.perf_counter()
    choice = choose_gains(scenario)
    choice_s = time.perf_counter() - started
    candidates = list(choice.candidates)
    if estimator is not None:
        candidates = [g.with_changes(estimator=estimator) for g in candidates]
    rates = {json.dumps(t["gains"], sort_keys=True): t["rate_per_s"] for t in choice.tried}
    attempts: list[dict[str, Any]] = []
    result = None
    for i, cand in enumerate(candidates[: option("gain_retries") + 1]):
        rate = rates.get(json.dumps(cand.to_dict(), sort_keys=True))
        report = choice.report if (i == 0 and estimator is None) else None
        result = _run(scenario, cand, "automatic", report, rate, **run_options)
        attempts.append({
            "gains": cand.to_dict(), "rate_per_s": rate, "converged": result.converged,
            "time_to_converge_s": result.time_to_converge_s,
            "wall_time_s": result.solver["wall_time_s"],
        })  # fmt: skip
        if result.converged:
            break
    assert result is not None
    confirmed = bool(result.converged)
    result.solver["gain_choice"] = {
        "basis": list(choice.basis + ((BASIS_SIMULATION,) if confirmed else ())),
        "verdict": "converged in this run" if confirmed else "did not converge in this run",
        "search_wall_time_s": choice_s,
        "candidates_scored": sum(t["rate_per_s"] is not None for t in choice.tried),
        "attempts": attempts,
    }
    return result


def _run(
    scenario: Scenario, gains_used: Gains, source: str, choice_report: StabilityReport | None,
    rate: float | None, *, horizon_s: float | None, samples: int | None, method: str,
    rtol: float | None, atol: float | None, max_step_s: float | None, stop_early: bool,
    tolerance: float, plant: str, progress: Callable[[float, float], None] | None,
) -> SimulationResult:  # fmt: skip
    """One run of a scenario without events under given gains."""
    loop, reference, report = _built(scenario, gains_used, plant)
    # The search's loops hold the paper's swing equations: its report describes this
    # loop only without a network model (the strategies are the same under every
    # model, the speeds' modes are not).
    if choice_report is not None and plant == "physical" and not isinstance(loop, NetworkLoop):
        report = choice_report
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    if horizon is None:
        if rate is not None and rate > 0:
            # The candidate's local rate is known: no full report for the horizon.
            est = transient_estimate(loop, reference)
            horizon = horizon_for(rate, est["transient_s"], est["initial_error"], tolerance)
        else:
            horizon = report.suggested_horizon_s(tolerance=tolerance)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    _check_run(horizon, n_samples)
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
    # The verdict rests on this run too (StabilityReport.confirmed_by), computed on
    # first read like the report itself: a large loop's spectrum is not paid unasked.
    made: list[SimulationResult] = []
    confirmed = DeferredStabilityReport(lambda: report.confirmed_by(made[0]))
    result = SimulationResult(
        scenario=scenario,
        loop=loop,
        time_s=run.time_s,
        states=run.states,
        equilibrium=reference,
        gains=gains_used,
        gains_source=source,
        stability=confirmed if plant == "physical" else report,
        solver=stats,
        tolerance=tolerance,
    )
    made.append(result)
    return result


def _check_run(horizon: float, n_samples: int) -> None:
    for name, value in (("horizon_s", horizon), ("samples", n_samples)):
        if not np.isfinite(value) or value <= 0 or (name == "samples" and value < 2):
            raise DispatchError(f"{value!r} is not a valid {name}", field=f"simulation.{name}")


def _warm_start(initial: Any) -> WarmStart | None:
    """The warm start of ``initial``: a result, a warm start or its dict (None: none)."""
    if initial is None or isinstance(initial, WarmStart):
        return initial
    if isinstance(initial, SimulationResult):
        return initial.final_state
    if isinstance(initial, dict):
        try:
            return WarmStart.from_dict(initial)
        except (KeyError, TypeError, ValueError) as exc:
            raise ScenarioError(f"not the final state of a run: {exc}", field="initial") from None
    raise ScenarioError(
        f"initial must be an earlier result or its final state, not {type(initial).__name__}",
        field="initial",
    )


def _segment_loops(
    scenario: Scenario, segments: tuple[Segment, ...], gains: Gains, plant: str
) -> tuple[list[ClosedLoop], list[EquilibriumResult]]:
    """Each segment's closed loop and reference equilibrium (equal conditions share both)."""
    market = scenario.market_model()
    agents = scenario.agents()
    laplacian = scenario.digraph().laplacian
    made: dict[bytes, tuple[ClosedLoop, EquilibriumResult]] = {}
    loops, eqs = [], []
    base = _network(scenario, plant)  # built once (a Kron reduction on dc), moved per segment
    for seg in segments:
        key = np.concatenate([seg.demand_mw, seg.p_min, seg.p_max]).tobytes()
        if key not in made:
            game = dispatch_game(market, seg.p_min, seg.p_max, seg.demand_mw)
            channels = agent_channels(agents, seg.demand_mw, plant)
            network = None if base is None else base.with_demand(seg.demand_mw)
            loop = closed_loop(game, channels, laplacian, gains, network)
            made[key] = (loop, equilibrium_of_game(game))
        loops.append(made[key][0])
        eqs.append(made[key][1])
    return loops, eqs


def _simulate_segments(
    scenario: Scenario, warm: WarmStart | None, *, horizon_s: float | None, samples: int | None,
    estimator: str | None, gains: Gains | dict[str, Any] | None, method: str,
    rtol: float | None, atol: float | None, max_step_s: float | None, stop_early: bool,
    tolerance: float, plant: str, progress: Callable[[float, float], None] | None,
) -> SimulationResult:  # fmt: skip
    """A run whose demand and limits move (events, a profile) or that continues another."""
    gains_used, source = resolve_gains(scenario, gains)
    if warm is not None and gains is not None and not isinstance(gains, Gains):
        source = "initial" if gains == warm.gains else source
    if estimator is not None and estimator != gains_used.estimator:
        gains_used = gains_used.with_changes(estimator=estimator)
    t0 = 0.0 if warm is None else warm.time_s
    if warm is not None and tuple(warm.names) != tuple(scenario.names):
        raise ScenarioError(
            f"the earlier run has units {', '.join(warm.names)}; this scenario "
            f"{', '.join(scenario.names)}",
            field="initial",
        )
    if scenario.kind != "dispatch":
        return _continue_formation(scenario, warm, gains_used, source, horizon_s, samples,
                                   method, rtol, atol, max_step_s, tolerance, progress, plant)  # fmt: skip
    assert scenario.generators is not None
    table = Conditions.of_table(scenario.generators)
    base = warm.conditions if (warm is not None and warm.conditions is not None) else table
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    # Without a horizon the run lasts until the last change plus the time to settle.
    changes = [ev.time_s for ev in scenario.events]
    if scenario.profile is not None:
        changes += [float(t) for t in scenario.profile.time_s if t >= t0]
    first = schedule(scenario.names, base, scenario.events, scenario.profile, t0,
                     None if horizon is None else t0 + float(horizon), table.demand_mw)  # fmt: skip
    loops, eqs = _segment_loops(scenario, first, gains_used, plant)
    last_loop, last_eq = loops[-1], eqs[-1]
    report: StabilityReport = DeferredStabilityReport(
        lambda: stability_report_for_loop(last_loop, last_eq)
    )
    if horizon is None:
        settle = report.suggested_horizon_s(tolerance=tolerance)
        horizon = max([c - t0 for c in changes if c >= t0] + [0.0]) + settle
        first = schedule(scenario.names, base, scenario.events, scenario.profile, t0,
                         t0 + float(horizon), table.demand_mw)  # fmt: skip
        loops, eqs = _segment_loops(scenario, first, gains_used, plant)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    _check_run(horizon, n_samples)
    segments = first
    if warm is not None and warm.state.size != loops[0].layout.size:
        raise ScenarioError(
            f"the earlier run's state has {warm.state.size} entries, this closed loop "
            f"{loops[0].layout.size} (other plants or gains)",
            field="initial",
        )
    t_end = t0 + float(horizon)
    t_eval = np.linspace(t0, t_end, int(n_samples))
    x0 = loops[0].initial_state() if warm is None else warm.state
    chosen = choose_method(loops[0]) if method == "auto" else method
    mu_last = np.atleast_1d(eqs[-1].multiplier)
    scales = criterion_scales(loops[-1].game, largest_unit_mw(segments))
    tracker = _Tracker(loops, eqs, segments, tolerance, scales)
    started = time.perf_counter()
    run = integrate_segments(
        loops,
        np.array([seg.start_s for seg in segments]),
        x0,
        t_eval,
        chosen,
        rtol=rtol,
        atol=atol,
        max_step_s=max_step_s,
        x_ref=typical_state(loops[-1], eqs[-1].y, mu_last) if chosen == "explicit" else None,
        stop=convergence_check(loops[-1], eqs[-1].y, mu_last, tolerance, scales)
        if stop_early
        else None,
        progress=None if progress is None else (lambda t: progress(t - t0, float(horizon))),
        watch=tracker,
    )
    stats = {**run.stats, "wall_time_s": time.perf_counter() - started, "states": loops[0].layout.size}
    reached = run.time_s[-1] if run.time_s.size else t0
    kept = tuple(seg for seg in segments if seg.start_s <= reached)
    return SimulationResult(
        scenario=scenario,
        loop=loops[len(kept) - 1],
        time_s=run.time_s,
        states=run.states,
        equilibrium=eqs[len(kept) - 1],
        gains=gains_used,
        gains_source=source,
        stability=DeferredStabilityReport(
            lambda: stability_report_for_loop(loops[len(kept) - 1], eqs[len(kept) - 1])
        ),
        solver=stats,
        tolerance=tolerance,
        segments=kept,
        segment_equilibria=tuple(eqs[: len(kept)]),
        tracking_detail=tracker.detail(len(kept)) if tracker.seen else None,
    )


class _Tracker:
    """Tracking error and re-convergence per segment, on the exact stepper's grid.

    Called with the states of segment ``k`` as the stepper reaches them (a grid
    of :data:`dispatch.options.EVENT_STEP_S` or finer, whatever the output
    sampling): the largest output error and the first grid time from which
    output, multiplier and balance errors stay within the tolerance (relative to
    ``scales``, as in :attr:`~dispatch.result.SimulationResult.criterion`).
    """

    def __init__(self, loops: list[ClosedLoop], eqs: list[EquilibriumResult],
                 segments: tuple[Segment, ...], tolerance: float,
                 scales: tuple[float, float]):  # fmt: skip
        self.loops, self.eqs, self.segments, self.tol = loops, eqs, segments, tolerance
        self.power, self.price = scales
        n = len(segments)
        self.max_error = np.zeros(n)
        self.after = np.full(n, np.nan)  # first grid time after the last one outside
        self.pending = np.zeros(n, dtype=bool)  # outside at the last grid time seen
        self.outside_ever = np.zeros(n, dtype=bool)
        self.seen = False

    def __call__(self, k: int, times: np.ndarray, states: np.ndarray) -> None:
        if times.size == 0:
            return
        self.seen = True
        loop, eq = self.loops[k], self.eqs[k]
        y = loop.output(states)
        out = np.max(np.abs(y - eq.y), axis=(1, 2))
        mu = states[:, loop.layout.mu]
        balance = np.abs(y.sum(axis=(1, 2)) - self.segments[k].demand_mw.sum())
        worst = np.maximum(
            np.maximum(out, balance) / self.power,
            np.max(np.abs(mu - np.mean(eq.multiplier)), axis=1) / self.price,
        )
        self.max_error[k] = max(self.max_error[k], float(out.max()))
        outside = np.flatnonzero(~(worst <= self.tol))
        if outside.size:
            self.outside_ever[k] = True
            j = int(outside[-1])
            self.pending[k] = j == times.size - 1
            self.after[k] = np.nan if self.pending[k] else float(times[j + 1])
        elif self.pending[k]:
            self.pending[k] = False
            self.after[k] = float(times[0])

    def detail(self, n: int) -> dict[str, np.ndarray]:
        starts = np.array([seg.start_s for seg in self.segments[:n]])
        reconverge = np.where(self.outside_ever[:n], self.after[:n] - starts, 0.0)
        return {"max_error_mw": self.max_error[:n], "reconverge_s": reconverge}


def _continue_formation(
    scenario: Scenario, warm: WarmStart | None, gains: Gains, source: str,
    horizon_s: float | None, samples: int | None, method: str, rtol: float | None,
    atol: float | None, max_step_s: float | None, tolerance: float,
    progress: Callable[[float, float], None] | None, plant: str,
) -> SimulationResult:  # fmt: skip
    """A formation run continued from an earlier one (formations have no events)."""
    assert warm is not None
    loop = build_closed_loop(scenario, gains, plant)
    reference = equilibrium_of_game(loop.game)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    if horizon is None:
        horizon = report.suggested_horizon_s(tolerance=tolerance)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    _check_run(horizon, n_samples)
    if warm.state.size != loop.layout.size:
        raise ScenarioError(
            f"the earlier run's state has {warm.state.size} entries, this closed loop "
            f"{loop.layout.size}", field="initial",
        )  # fmt: skip
    t0 = warm.time_s
    t_eval = np.linspace(t0, t0 + float(horizon), int(n_samples))
    chosen = choose_method(loop) if method == "auto" else method
    started = time.perf_counter()
    run = integrate(loop, warm.state, t_eval, chosen, rtol=rtol, atol=atol, max_step_s=max_step_s,
                    progress=None if progress is None else (lambda t: progress(t - t0, float(horizon))))  # fmt: skip
    stats = {**run.stats, "wall_time_s": time.perf_counter() - started, "states": loop.layout.size}
    return SimulationResult(scenario, loop, run.time_s, run.states, reference, gains, source,
                            report, stats, tolerance)  # fmt: skip
