"""The jobs that run in the worker pool: a simulation and a plot.

They are plain module-level functions of JSON-able arguments returning
JSON-able dicts and bytes, so that a process pool can pickle them. They never
raise for bad input: an error comes back as ``{"error": {...}}`` with the same
items as a 422 response, marked ``"kind": "input"`` when the input is to blame.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

from dispatch import DispatchError, load_scenario, simulate
from dispatch.result import WarmStart

from .problems import dispatch_error_item, is_numerical, item, numerical_item, strict_numerics
from .results import encode_trajectories, simulation_payload

__all__ = ["render_plot", "run_simulation", "warm"]

log = logging.getLogger("api.worker")

# pyplot keeps global state: one figure at a time per process (thread pools share it).
_PLOT_LOCK = threading.Lock()


class _Stop(Exception):
    def __init__(self, error: dict[str, Any]):
        super().__init__(error["message"])
        self.error = error


def _pyplot() -> None:
    import matplotlib  # noqa: PLC0415 (the backend is chosen before pyplot loads)

    matplotlib.use("Agg")  # the service only renders to PNG, often off the main thread


def warm() -> int:
    """Import the simulation stack ahead of the first run; returns the process id."""

    return os.getpid()


def _input_error(exc: DispatchError, job: dict[str, Any]) -> dict[str, Any]:
    detail = dispatch_error_item(exc, source=job.get("source", "json"), names=job.get("names"))
    return {"kind": "input", "message": str(exc), "detail": [detail]}


def _numerical_error(exc: BaseException) -> dict[str, Any]:
    detail = numerical_item(exc)
    return {"kind": "input", "message": detail["msg"], "detail": [detail]}


def _internal_error(exc: BaseException, what: str) -> dict[str, Any]:
    log.error(
        "%s failed: %s: %s", what, type(exc).__name__, str(exc).splitlines()[0] if str(exc) else ""
    )
    return {"kind": "internal", "message": f"internal error: {type(exc).__name__}", "detail": []}


def _limits(job: dict[str, Any]) -> Any:
    """A progress callback enforcing the horizon and wall-clock limits."""
    max_horizon = float(job["max_horizon_s"])
    timeout = float(job["timeout_s"])
    started = time.perf_counter()
    source = job.get("source", "json")
    loc = ["body", "horizon_s"] if source == "form" else ["body", "simulation", "horizon_s"]

    def progress(t: float, horizon: float) -> None:
        if horizon > max_horizon:
            msg = (
                f"the automatic horizon of {horizon:g} s exceeds the limit of {max_horizon:g} s;"
                " give a shorter simulation.horizon_s"
            )
            raise _Stop(
                {
                    "kind": "input",
                    "message": msg,
                    "detail": [item(loc, msg, "too_large", field="simulation.horizon_s")],
                }
            )
        if time.perf_counter() - started > timeout:
            msg = f"the run exceeded the time limit of {timeout:g} s (at t = {t:g} s)"
            raise _Stop({"kind": "timeout", "message": msg, "detail": []})

    return progress


def run_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """Simulate one run.

    ``job``: ``scenario`` (body), ``estimator`` (or None), ``source`` and
    ``names`` (for error locations), ``max_horizon_s``, ``timeout_s``, and
    ``initial`` (the final state of the run to continue, or None).
    Returns ``{"result": {...}, "trajectories": bytes}`` or ``{"error": {...}}``.
    """
    try:
        with strict_numerics():
            scenario = load_scenario(job["scenario"])
            initial = job.get("initial")
            result = simulate(scenario, estimator=job.get("estimator"), progress=_limits(job),
                              initial=None if initial is None else WarmStart.from_dict(initial))  # fmt: skip
            payload = simulation_payload(result)
            payload["final_state"] = result.final_state.to_dict()
            payload["tracking"] = result.tracking_records() or None
            blob = encode_trajectories(result.trajectories)
        return {"result": payload, "trajectories": blob}
    except _Stop as stop:
        return {"error": stop.error}
    except DispatchError as exc:
        return {"error": _input_error(exc, job)}
    except Exception as exc:
        if is_numerical(exc):
            return {"error": _numerical_error(exc)}
        return {"error": _internal_error(exc, "simulation")}


def render_plot(job: dict[str, Any]) -> dict[str, Any]:
    """Render one plot of a stored run by simulating it again, exactly as it ran.

    ``job``: ``scenario``, ``gains`` (those used), ``horizon_s``, ``samples``,
    ``kind``. Returns ``{"png": bytes}`` or ``{"error": {...}}``.
    """
    try:
        _pyplot()
        from dispatch.plots import render_png  # noqa: PLC0415 (after the Agg backend is set)

        with strict_numerics():
            initial = job.get("initial")
            result = simulate(
                load_scenario(job["scenario"]),
                gains=job["gains"],
                horizon_s=job["horizon_s"],
                samples=job["samples"],
                initial=None if initial is None else WarmStart.from_dict(initial),
            )
        with _PLOT_LOCK:
            return {"png": render_png(result, job["kind"])}
    except DispatchError as exc:
        return {"error": _input_error(exc, job)}
    except Exception as exc:
        if is_numerical(exc):
            return {"error": _numerical_error(exc)}
        return {"error": _internal_error(exc, "plot")}
