"""The service's cost guard: a request's estimated cost against the settings.

The estimate is the run plan's (:func:`dispatch.plan_run`: arithmetic on the
loaded scenario, nothing computed; :mod:`dispatch.budget`); this module
compares it with the time and memory a worker may spend and words the
refusal, naming the setting that raises the limit. It also checks a fresh
run's event times against its horizon (:func:`check_events`), the other
check a run passes before it is stored.
"""

from __future__ import annotations

from typing import Any

from dispatch import DispatchError, plan_run
from dispatch.budget import Cost, equilibrium_cost
from dispatch.events import Conditions, schedule

from .inputs import ParsedScenario
from .problems import InputError, dispatch_error_item, item
from .settings import Settings, env_name

__all__ = [
    "check_equilibrium",
    "check_equilibrium_cost",
    "check_events",
    "check_simulation",
    "check_simulation_cost",
    "describe",
]


def _what(cost: Cost) -> str:
    size = f"{cost.units} players"
    if cost.dimension > 1:
        size += f" in dimension {cost.dimension} with {cost.rows} coupled rows"
    if cost.kind == "simulation":
        size += (
            f", a closed loop of {cost.states} states at rates up to {cost.rate_per_s:.3g} 1/s "
            f"over {cost.horizon_s:g} s ({cost.steps:.3g} {cost.method} steps, "
            f"{cost.samples} samples)"
        )
    return size


def _refusal(message: str) -> InputError:
    return InputError([item(["body"], message, "too_large")])


def _check(cost: Cost, seconds: float, setting: str, headroom: int | None) -> None:
    assumed = f"; assumed: {', '.join(cost.assumptions)}" if cost.assumptions else ""
    if headroom is not None and cost.bytes > headroom:
        raise _refusal(
            f"this {cost.kind} needs an estimated {cost.megabytes:,.0f} MiB ({_what(cost)}), "
            f"more than the {headroom / 2**20:,.0f} MiB a worker may use "
            f"(raise {env_name('worker_memory_mb')}){assumed}"
        )
    if cost.seconds > seconds:
        raise _refusal(
            f"this {cost.kind} would take an estimated {cost.seconds:.3g} s ({_what(cost)}), "
            f"more than the limit of {seconds:g} s (raise {setting}){assumed}"
        )


def check_equilibrium(parsed: ParsedScenario, settings: Settings, headroom: int | None) -> Cost:
    """The estimate of an equilibrium; :class:`InputError` (422) if it cannot finish."""
    cost = equilibrium_cost(parsed.scenario)
    check_equilibrium_cost(cost, settings, headroom)
    return cost


def check_equilibrium_cost(cost: Cost, settings: Settings, headroom: int | None) -> None:
    """:class:`InputError` (422) if an equilibrium of this estimate cannot finish (made
    again for an answer kept: a worker's headroom can change)."""
    _check(cost, settings.equilibrium_timeout_s, env_name("equilibrium_timeout_s"), headroom)


def check_simulation(
    parsed: ParsedScenario, settings: Settings, headroom: int | None, cost: Cost | None = None
) -> tuple[Cost, Cost]:
    """The estimates of a run's check (its equilibrium) and of the run itself (``cost``:
    the run's estimate made before for the same scenario, checked again)."""
    first = check_equilibrium(parsed, settings, headroom)
    if cost is None:
        plan = plan_run(
            parsed.scenario, estimator=parsed.estimator, max_horizon_s=settings.max_horizon_s
        )
        cost = plan.cost
    check_simulation_cost(cost, settings, headroom)
    return first, cost


def check_simulation_cost(cost: Cost, settings: Settings, headroom: int | None) -> None:
    """:class:`InputError` (422) if a run of this estimate cannot finish (made again for
    a check kept: a worker's headroom can change)."""
    _check(cost, settings.run_timeout_s, env_name("run_timeout_s"), headroom)


def check_events(parsed: ParsedScenario) -> None:
    """A fresh run's event times against its horizon (it starts at 0), so that a bad one
    is a 422 before the run is stored; :class:`InputError` naming the event's field.

    A run continued from another (``initial_run``) is checked against that run's end
    instead, where the route has it.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.result import jsonable
    >>> from api.inputs import RawInput, parse_scenario
    >>> from api.settings import Settings
    >>> body = jsonable(dispatch.load_scenario("seed").to_dict())
    >>> body |= {"simulation": {"horizon_s": 5},
    ...          "events": [{"time_s": 9, "unit": "G1", "demand_mw": 30}]}
    >>> parsed = parse_scenario(RawInput("json", json_body=body), Settings(), simulation=True)
    >>> check_events(parsed)
    Traceback (most recent call last):
    ...
    api.problems.InputError: generator 'G1', field 'events[0].time_s': event 0 at t = 9 s lies outside the run [0, 5) s
    """
    scenario = parsed.scenario
    horizon = scenario.simulation.horizon_s
    if parsed.initial_run is not None or not scenario.events or horizon is None:
        return
    try:
        schedule(scenario.names, Conditions.of_table(scenario.generators), scenario.events,
                 scenario.profile, 0.0, horizon)  # fmt: skip
    except DispatchError as exc:
        raise InputError(
            [dispatch_error_item(exc, source=parsed.source, names=parsed.names)]
        ) from None


def describe(cost: Cost) -> dict[str, Any]:
    """The estimate as stored with a run (its options)."""
    return {k: v for k, v in cost.to_dict().items() if k in ("seconds", "bytes", "steps",
                                                            "states", "method", "assumptions")}  # fmt: skip
