"""Simulating the physical plants under the wrapped strategy-updating rule.

The path of a run, each step one call downward: :func:`dispatch.plan.plan_run`
resolves the run's settings once (horizon, samples, method and its options,
gains, segments); :mod:`dispatch.control.gains` chooses gains where the plan
leaves them automatic; :mod:`dispatch.control.loop` assembles the closed loop;
:mod:`dispatch.integrate` integrates it with the plan's method (exact stepping
for small affine loops, explicit chain integration for large ones,
``solve_ivp`` otherwise); the result carries the trajectory, the reference
equilibrium and the stability report. This module reads the plan; it resolves
no setting itself.

Why one module: every run path (plain, with segments, a formation's, under sampled
communication) shares the loop cache, the watch options and the confirmation of
automatic gains by the run; apart, each path would import the others' helpers.
"""

from __future__ import annotations

import inspect
import json
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from dispatch.control.gains import (
    GainChoice,
    search_gains,
    search_gains_for_segments,
    segment_certificate,
)
from dispatch.control.loop import (
    NetworkLoop,
    agent_channels,
    closed_loop,
    convergence_check,
    typical_state,
    under_frequency_check,
    under_frequency_threshold_hz,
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
from dispatch.control.start import start_state
from dispatch.control.watch import either, oscillation_stop
from dispatch.errors import EventError
from dispatch.estimate import given_gains
from dispatch.events import Segment, largest_unit_mw
from dispatch.integrate import integrate, integrate_segments
from dispatch.integrate.base import Integration, blas_threads
from dispatch.integrate.sampled import certified, gains_for_period, integrate_sampled
from dispatch.loops import loop_parts, network_of, shared_loop
from dispatch.market.equilibrium import EquilibriumResult, equilibrium_of_game
from dispatch.market.game import dispatch_game
from dispatch.options import get as option
from dispatch.plan import RunPlan, plan_run
from dispatch.result import SimulationResult
from dispatch.scenario import Scenario, load_scenario

__all__ = ["build_closed_loop", "choose_gains", "choose_gains_for_segments", "resolve_gains",
           "simulate", "simulate_plan"]  # fmt: skip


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
    laplacian = scenario.digraph().laplacian
    with blas_threads():  # its eigensolvers' BLAS kernels are small, as the integrators'
        if scenario.wrapping == "paper":
            return search_gains(scenario.rule_game(), scenario.channels(), laplacian, target_rate)
        # Under the set-point wrapping each candidate is scored on that loop with its
        # network, as build_closed_loop makes it for a run without events: the droop
        # plants and swing modes must decay too, not only the rule's part.
        game, channels = scenario.rule_game(), scenario.channels(wrapping=scenario.wrapping)
        network = network_of(scenario)

        def build(_k: int, gains: Gains) -> ClosedLoop:
            wrapped = gains.with_changes(wrapping=scenario.wrapping)
            return closed_loop(game, channels, laplacian, wrapped, network)

        return search_gains_for_segments([game], [channels], laplacian, target_rate, build=build)


def choose_gains_for_segments(
    scenario: Scenario, segments: tuple[Segment, ...], target_rate: float | None = None,
    steady_start: bool = False,
) -> GainChoice:  # fmt: skip
    """Automatic gains certified at every segment's equilibrium (:func:`search_gains_for_segments`).

    Parameters
    ----------
    scenario : Scenario
        A loaded dispatch scenario.
    segments : tuple of Segment
        The run's segments (:func:`dispatch.events.schedule`); equal conditions count once.
    target_rate : float
        Slowest decay rate asked at every segment's equilibrium (1/s).
    steady_start : bool
        The run starts at rest at the first segment's equilibrium: its rate need
        only be positive, unless its conditions recur later.

    Returns
    -------
    GainChoice

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.events import Conditions, schedule
    >>> s = dispatch.load_scenario("case14", events=[{"time_s": 20, "unit": "G1@bus1",
    ...                            "p_min": 0, "p_max": 0}])
    >>> table = Conditions.of_table(s.generators)
    >>> segs = schedule(s.names, table, s.events, None, 0.0, 100.0, table.demand_mw)
    >>> choice = choose_gains_for_segments(s, segs)
    >>> len(choice.tried[-1]["segment_rates_per_s"]), choice.report.converges
    (2, True)
    """
    market, agents = scenario.market_model(), scenario.agents(scenario.wrapping)
    laplacian = scenario.digraph().laplacian
    games, channels, seen = [], [], set()
    networks: list[Any] = []  # under the set-point wrapping: each segment's network
    base = None if scenario.wrapping == "paper" else network_of(scenario)
    recurs, first_key = False, None
    for seg in segments:
        key = np.concatenate([seg.demand_mw, seg.p_min, seg.p_max]).tobytes()
        if base is not None:  # a trip takes the unit's inertia out of the swing model
            key += seg.tripped.tobytes() + bytes([seg.announced])
        if key in seen:
            recurs = recurs or key == first_key
            continue
        seen.add(key)
        first_key = key if first_key is None else first_key
        games.append(dispatch_game(market, seg.p_min, seg.p_max, seg.demand_mw))
        channels.append(agent_channels(agents, seg.demand_mw, "physical"))
        if base is not None:
            networks.append((base.with_demand(seg.demand_mw).without(seg.tripped), seg.announced))

    def build(k: int, gains: Gains) -> ClosedLoop:
        network, announced = networks[k]
        wrapped = gains.with_changes(wrapping=scenario.wrapping)
        return closed_loop(games[k], channels[k], laplacian, wrapped, network, announced)

    # BLAS at the integrators' one thread: on a loaded machine a second thread only waits
    # (GBnetwork's search, two segments, first in a fresh process at a load average of 12-13:
    # 7.1 s against 41.8 s with two threads)
    with blas_threads():
        return search_gains_for_segments(games, channels, laplacian, target_rate,
                                         first_at_rest=steady_start and not recurs,
                                         build=None if base is None else build)  # fmt: skip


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
    chosen = given_gains(scenario, gains)
    if chosen is None:
        return choose_gains(scenario).gains, "automatic"
    return chosen, "scenario" if gains is None else "given"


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
    channels, laplacian, network = loop_parts(scenario, gains, plant)
    return closed_loop(scenario.rule_game(), channels, laplacian, gains, network)


def _with_protection(
    loop: ClosedLoop, scenario: Scenario, plant: str, stop: Callable[..., int | None] | None
) -> Callable[..., int | None] | None:
    """``stop``, or the first sample below the under-frequency threshold if that is earlier."""
    w0 = scenario.plant.w0_rad_s
    threshold = under_frequency_threshold_hz(
        w0, scenario.simulation.under_frequency_hz, loop.gains.wrapping
    )
    if threshold is None:  # (no network block built for nothing: the paper's wrapping)
        return stop
    network = getattr(loop, "network", None)
    network = network_of(scenario, plant) if network is None else network
    if network is None:
        return stop
    low = under_frequency_check(loop, network.h_s, w0, threshold)
    if low is None or stop is None:
        return stop if low is None else low

    def either(t: np.ndarray, X: np.ndarray) -> int | None:
        hits = [i for i in (stop(t, X), low(t, X)) if i is not None]
        return min(hits) if hits else None

    return either


def simulate(
    scenario: Any = None,
    *,
    progress: Callable[[float, float], None] | None = None,
    **options: Any,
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
    method : {"auto", "exact", "explicit", "implicit", "Radau", "BDF", "LSODA", "RK45", "RK23", "DOP853"}
        ``"exact"``: piecewise matrix exponentials with located switches
        (affine games); ``"explicit"``: Bogacki–Shampine 3(2) on the exact
        chain coordinates of the wrapped plants (affine games; the large-system
        path); ``"implicit"``: an L-stable rational approximation of the
        exponential with one sparse LU per step length (large stiff affine
        loops, :mod:`dispatch.integrate.implicit`); the others are
        ``scipy.integrate.solve_ivp`` methods. ``"auto"`` takes ``"exact"`` for
        affine games of up to ``EXACT_MAX_STATES`` states, ``"implicit"`` for
        larger ones whose spectral-radius bound reaches
        ``IMPLICIT_MIN_RATE_PER_S``, ``"explicit"`` for the other large affine
        games and ``"BDF"`` otherwise.
    rtol, atol : float, optional
        Tolerances of the integrators (the exact method needs none). Defaults:
        1e-8 and 1e-10 for the ``solve_ivp`` methods; for ``"explicit"``
        ``rtol = 1e-5`` and per state ``atol = 10⁻³·rtol`` (w: 10⁻⁴·rtol) of the
        largest typical value (initial or equilibrium) of its block.
    max_step_s : float or None
        Exact method: the longest interval between two switch checks inside a
        step (None: only the spectral bound applies); implicit method: the
        longest step (default 0.5 s).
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
    start : {"auto", "steady", "table", "paper"}
        The initial state when no ``initial`` is given
        (:mod:`dispatch.control.start`): ``"steady"``, the closed loop at rest at
        the first segment's equilibrium; ``"table"``, the table's outputs with each
        multiplier set from its unit's own marginal cost; ``"paper"``, the table's
        outputs and zero multipliers. ``"auto"``: steady for a grid case, as
        printed for the paper's cases, ``"table"`` otherwise.
    max_horizon_s : float
        The horizon the cost estimate assumes when the run chooses it (s).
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
    OptionError
        An option that is neither a run's nor a scenario override, named with the
        valid ones (:func:`dispatch.plan_run`, which resolves every option here
        once; an integrator option the chosen method does not read gives an
        :class:`~dispatch.errors.OptionWarning`).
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
    return simulate_plan(plan_run(scenario, **options), progress=progress)


def _run_signature() -> inspect.Signature:
    """:func:`plan_run`'s options (declared there once, with their defaults) and ``progress``:
    the signature of :func:`simulate` that ``help`` and the docs show."""
    planned = list(inspect.signature(plan_run).parameters.values())
    progress = inspect.signature(simulate).parameters["progress"]
    return inspect.signature(simulate).replace(parameters=[*planned[:-1], progress, planned[-1]])


simulate.__signature__ = _run_signature()  # type: ignore[attr-defined]


def simulate_plan(
    plan: RunPlan, progress: Callable[[float, float], None] | None = None
) -> SimulationResult:
    """Run a plan (:func:`dispatch.plan_run`): what :func:`simulate` does with its options.

    Parameters
    ----------
    plan : RunPlan
        The resolved run. Automatic gains are chosen here (and confirmed by the
        run: a candidate whose run does not converge gives way to the next, at
        most ``GAIN_RETRIES`` times); an automatic horizon is taken from the
        stability report of the assembled loop.
    progress : callable, optional
        Called as ``progress(t_s, horizon_s)`` after each output sample.

    Returns
    -------
    SimulationResult

    Examples
    --------
    >>> import dispatch
    >>> plan = dispatch.plan_run("seed", horizon_s=60, samples=61)
    >>> r = simulate_plan(plan)
    >>> r.converged, r.solver["states"] == plan.states
    (True, True)
    """
    if plan.gains is not None:
        return _run_plan(plan, progress)
    if plan.communication.mode == "periodic" and not plan.varies:  # gains for the period
        gains, choice = gains_for_period(lambda g: build_closed_loop(plan.scenario, g),
                                         resolve_gains(plan.scenario)[0], plan.communication)  # fmt: skip
        if gains is not None:
            result = _run_plan(plan.with_gains(gains, "automatic"), progress)
            result.solver["gain_choice"] = choice
            return result
    if plan.varies and plan.scenario.kind == "dispatch":
        # Gains certified at every segment's equilibrium (a trip or a step changes the
        # active set); the run itself is watched for an oscillation after the last change.
        started = time.perf_counter()
        choice = choose_gains_for_segments(
            plan.scenario, plan.segments, steady_start=plan.start == "steady"
        )
        gains = choice.gains
        if plan.estimator is not None and plan.estimator != gains.estimator:
            gains = gains.with_changes(estimator=plan.estimator)
        certificate = segment_certificate(choice, time.perf_counter() - started)
        result = _run_plan(plan.with_gains(gains, "automatic"), progress, certificate=certificate)
        result.solver["gain_choice"] = certificate
        return result
    if plan.varies:
        # A run that moves takes the first choice, unconfirmed (no run of its own decides).
        return _run_plan(plan.with_gains(choose_gains(plan.scenario).gains, "automatic"), progress)
    return _automatic_gains(plan, progress)


def _automatic_gains(
    plan: RunPlan, progress: Callable[[float, float], None] | None
) -> SimulationResult:
    """A run without events under automatic gains, confirmed by the run itself."""
    started = time.perf_counter()
    choice = choose_gains(plan.scenario)
    choice_s = time.perf_counter() - started
    rates = {json.dumps(t["gains"], sort_keys=True): t["rate_per_s"] for t in choice.tried}
    attempts: list[dict[str, Any]] = []
    result = None
    for i, cand in enumerate(choice.candidates[: option("gain_retries") + 1]):
        tried = plan.with_gains(cand, "automatic")
        assert tried.gains is not None
        rate = rates.get(json.dumps(tried.gains.to_dict(), sort_keys=True))
        report = choice.report if (i == 0 and plan.estimator is None) else None
        result = _run_plan(tried, progress, report, rate)
        attempts.append({
            "gains": tried.gains.to_dict(), "rate_per_s": rate, "converged": result.converged,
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


def _run_plan(
    plan: RunPlan,
    progress: Callable[[float, float], None] | None,
    choice_report: StabilityReport | None = None,
    rate: float | None = None,
    certificate: dict[str, Any] | None = None,
) -> SimulationResult:
    """One run of a plan whose gains are known."""
    if not plan.varies:
        return _run(plan, progress, choice_report, rate)
    if plan.scenario.kind != "dispatch":
        return _continue_formation(plan, progress)
    return _run_segments(plan, progress, certificate)


def _timed(
    plan: RunPlan, run: Callable[..., Integration], *args: Any, **options: Any
) -> tuple[Integration, dict[str, Any]]:
    """An integration with the plan's method and options, and its solver record."""
    started = time.perf_counter()
    out = run(*args, plan.method, **plan.options, **options)
    stats = {**out.stats, "wall_time_s": time.perf_counter() - started, "states": plan.states}
    return out, stats


def _result(
    plan: RunPlan, run: Integration, stats: dict[str, Any], loop: ClosedLoop,
    reference: EquilibriumResult, stability: Any, **more: Any,
) -> SimulationResult:  # fmt: skip
    """A run's result: the plan's scenario, gains and tolerance, the integration, its loop."""
    return SimulationResult(
        scenario=plan.scenario, loop=loop, time_s=run.time_s, states=run.states,
        equilibrium=reference, gains=plan.gains, gains_source=plan.gains_source,
        stability=stability, solver=stats, tolerance=plan.tolerance, **more,
    )  # fmt: skip


def _progress(
    plan: RunPlan, progress: Callable[[float, float], None] | None
) -> Callable[[float], None] | None:
    """``progress(t − t0, horizon)`` as the integrators call it (with the time alone)."""
    if progress is None:
        return None
    t0, horizon = plan.t0_s, float(plan.horizon_s or 0.0)
    return lambda t: progress(t - t0, horizon)


def _watch_options(
    plan: RunPlan, loop: ClosedLoop, reference: EquilibriumResult,
    scales: tuple[float, float] | None = None, watch_from_s: float | None = None,
    rate: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """The run's own integrator options: typical state (explicit), early stop, and (a run
    with events, from its last change ``watch_from_s``) a stop for an oscillation
    (:func:`dispatch.control.watch.oscillation_stop`)."""
    mu_star = reference.rule_multipliers
    options: dict[str, Any] = {}
    if plan.method in ("explicit", "implicit"):
        options["x_ref"] = typical_state(loop, reference.y, mu_star)
    stop = (
        convergence_check(loop, reference.y, mu_star, plan.tolerance, scales)
        if plan.stop_early
        else None
    )
    if watch_from_s is not None and not loop.saturates:  # a rate limit is no exponential
        stop = either(
            stop,
            oscillation_stop(loop, reference.y, mu_star, plan.tolerance, scales, watch_from_s,
                             rate),
        )  # fmt: skip
    stop = _with_protection(loop, plan.scenario, plan.plant, stop)
    if stop is not None:
        options["stop"] = stop
    return options


def _run(
    plan: RunPlan,
    progress: Callable[[float, float], None] | None,
    choice_report: StabilityReport | None,
    rate: float | None,
) -> SimulationResult:
    """One run of a scenario without events under the plan's gains."""
    assert plan.gains is not None
    loop, reference, report = shared_loop(plan.scenario, plan.gains, plan.plant)
    # The search's loops hold the paper's swing equations: its report describes this
    # loop only without a network model (the strategies are the same under every
    # model, the speeds' modes are not).
    if choice_report is not None and plan.plant == "physical" and not isinstance(loop, NetworkLoop):
        report = choice_report
    if plan.horizon_s is None:
        if rate is not None and rate > 0:
            # The candidate's local rate is known: no full report for the horizon.
            est = transient_estimate(loop, reference)
            plan = plan.with_horizon(
                horizon_for(rate, est["transient_s"], est["initial_error"], plan.tolerance)
            )
        else:
            plan = plan.with_horizon(report.suggested_horizon_s(tolerance=plan.tolerance))
    sampled = plan.communication.sampled  # its instants are events of the exact stepper
    run, stats = _timed(
        plan, integrate_sampled if sampled else integrate, loop,
        start_state(loop, reference, plan.start), plan.t_eval, progress=_progress(plan, progress),
        **_watch_options(plan, loop, reference), **({"scheme": plan.communication} if sampled else {}),
    )  # fmt: skip
    # The verdict rests on this run too (StabilityReport.confirmed_by), computed on
    # first read like the report itself: a large loop's spectrum is not paid unasked.
    made: list[SimulationResult] = []
    confirmed = DeferredStabilityReport(
        lambda: certified(report.confirmed_by(made[0]), loop, reference, plan.communication))
    result = _result(
        plan, run, stats, loop, reference, confirmed if plan.plant == "physical" else report,
        communication=stats.pop("communication", None),
    )  # fmt: skip
    made.append(result)
    # a branch the rule did not constrain that ends over its rating is said, not hidden
    if loop.game.lines is not None and (over := (result._lines_summary() or {}).get("unmonitored_over_rating")):
        warnings.warn(f"branches {over} are not rows of the rule and end over their rating", stacklevel=2)
    return result


def _segment_loops(
    plan: RunPlan,
) -> tuple[list[ClosedLoop], list[EquilibriumResult]]:
    """Each segment's closed loop and reference equilibrium (equal conditions share both)."""
    assert plan.gains is not None
    scenario = plan.scenario
    market = scenario.market_model()
    agents = scenario.agents(plan.gains.wrapping)
    laplacian = scenario.digraph().laplacian
    made: dict[bytes, tuple[ClosedLoop, EquilibriumResult]] = {}
    loops, eqs = [], []
    base = network_of(
        scenario, plan.plant
    )  # built once (a Kron reduction on dc), moved per segment
    for seg in plan.segments:
        key = np.concatenate([seg.demand_mw, seg.p_min, seg.p_max]).tobytes()
        key += seg.tripped.tobytes() + bytes([seg.announced])
        if key not in made:
            game = dispatch_game(market, seg.p_min, seg.p_max, seg.demand_mw)
            channels = agent_channels(agents, seg.demand_mw, plan.plant)
            network = None if base is None else base.with_demand(seg.demand_mw)
            if seg.tripped.size and network is None:  # bare chains: no swing model to leave
                raise EventError("a trip needs plant 'physical'", field="events")
            network = network if network is None else network.without(seg.tripped)
            loop = closed_loop(game, channels, laplacian, plan.gains, network, seg.announced)
            made[key] = (loop, equilibrium_of_game(game))
        loops.append(made[key][0])
        eqs.append(made[key][1])
    return loops, eqs


def _with_settling(
    plan: RunPlan, loops: list[ClosedLoop], eqs: list[EquilibriumResult]
) -> tuple[RunPlan, list[ClosedLoop], list[EquilibriumResult]]:
    """Without a horizon the run lasts until the last change plus the time to settle
    (from the stability report of the last segment's loop); the segments closed there."""
    if plan.horizon_s is not None:
        return plan, loops, eqs
    settle = stability_report_for_loop(loops[-1], eqs[-1]).suggested_horizon_s(
        tolerance=plan.tolerance
    )
    plan = plan.with_horizon(plan.last_change_s + settle)
    return (plan, *_segment_loops(plan))


def _run_segments(
    plan: RunPlan,
    progress: Callable[[float, float], None] | None,
    certificate: dict[str, Any] | None = None,
) -> SimulationResult:
    """A run whose demand and limits move (events, a profile) or that continues another.

    ``certificate``: the per-segment gain choice (its last segment's rate sets how long
    the watch for an oscillation after the last change waits)."""
    plan, loops, eqs = _with_settling(plan, *_segment_loops(plan))
    segments = plan.segments
    x0 = start_state(loops[0], eqs[0], plan.start) if plan.warm is None else plan.warm.state
    scales = criterion_scales(loops[-1].game, largest_unit_mw(segments))
    tracker = _Tracker(loops, eqs, segments, plan.tolerance, scales)
    last_rate = (certificate or {}).get("segment_rates_per_s", [None])[-1]
    run, stats = _timed(
        plan, integrate_segments, loops, np.array([seg.start_s for seg in segments]), x0,
        plan.t_eval, progress=_progress(plan, progress), watch=tracker,
        **_watch_options(plan, loops[-1], eqs[-1], scales, segments[-1].start_s, last_rate),
    )  # fmt: skip
    reached = run.time_s[-1] if run.time_s.size else plan.t0_s
    kept = tuple(seg for seg in segments if seg.start_s <= reached)
    last_loop, last_eq = loops[len(kept) - 1], eqs[len(kept) - 1]
    return _result(
        plan, run, stats, last_loop, last_eq,
        DeferredStabilityReport(lambda: stability_report_for_loop(last_loop, last_eq)),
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
    plan: RunPlan, progress: Callable[[float, float], None] | None
) -> SimulationResult:
    """A formation run continued from an earlier one (formations have no events)."""
    assert plan.warm is not None and plan.gains is not None
    loop = build_closed_loop(plan.scenario, plan.gains, plan.plant)
    reference = equilibrium_of_game(loop.game)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    if plan.horizon_s is None:
        plan = plan.with_horizon(report.suggested_horizon_s(tolerance=plan.tolerance))
    run, stats = _timed(plan, integrate, loop, plan.warm.state, plan.t_eval,
                        progress=_progress(plan, progress))  # fmt: skip
    return _result(plan, run, stats, loop, reference, report)
