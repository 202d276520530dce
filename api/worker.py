"""The jobs the workers run, and the worker process itself.

Jobs are plain module-level functions of a dict returning a dict: an
equilibrium, the check of a run before it is stored, a simulation and a plot. They never raise for bad input: an error
comes back as ``{"error": {...}}`` with the same items as a 422 response,
marked ``"kind": "input"`` when the input is to blame.

:func:`serve` is the main loop of a worker process (started by
:class:`api.workers.ProcessPool`): it reads ``(kind, job)`` pairs from its
socket and answers each with the job's dict. Before the first job it

* dies with the server: ``PR_SET_PDEATHSIG`` (Linux) sends it SIGKILL when the
  server thread that started it ends, and a watchdog thread checks every
  quarter second that its parent is still the server (any POSIX system);
* imports the numerical stack, so that the first job does not pay for it;
* caps its address space (``RLIMIT_AS``): an allocation beyond the cap fails
  with ``MemoryError`` inside the job, which answers with an error instead of
  growing the machine into swap;
* ignores SIGINT, so that a Ctrl-C at the server's terminal stops the server,
  which then stops its workers, rather than every process at once.

The worker imports no web framework.
"""

from __future__ import annotations

import ctypes
import logging
import os
import pickle
import resource
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from dispatch import DispatchError, equilibrium, load_scenario, simulate
from dispatch.batch import load_compiled_kernels
from dispatch.result import WarmStart, jsonable

from .inputs import decode_json, parse_scenario
from .limits import check_equilibrium, check_events, check_simulation
from .problems import (
    InputError,
    dispatch_error_item,
    is_numerical,
    item,
    numerical_item,
    strict_numerics,
)
from .results import encode_trajectories, equilibrium_payload, simulation_payload
from .schemas import FinishedRun, equilibrium_json
from .store import RunStore, StoreAddress, StoreError

__all__ = [
    "JOBS",
    "answer_equilibrium",
    "equilibrium_job",
    "prepare_simulation",
    "render_plot",
    "run_simulation",
    "serve",
]

log = logging.getLogger("api.worker")

# pyplot keeps global state: one figure at a time per process (thread pools share it).
_PLOT_LOCK = threading.Lock()
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class _Stop(Exception):
    def __init__(self, error: dict[str, Any]):
        super().__init__(error["message"])
        self.error = error


def _pyplot() -> None:
    import matplotlib  # noqa: PLC0415 (the backend is chosen before pyplot loads)

    matplotlib.use("Agg")  # the service only renders to PNG, often off the main thread


def _input_error(exc: DispatchError, job: dict[str, Any]) -> dict[str, Any]:
    detail = dispatch_error_item(exc, source=job.get("source", "json"), names=job.get("names"))
    return {"kind": "input", "message": str(exc), "detail": [detail]}


def _items_error(exc: InputError) -> dict[str, Any]:
    return {"kind": "input", "message": str(exc), "detail": exc.items}


def _unlocated_error(exc: DispatchError) -> dict[str, Any]:
    """A DispatchError's error as the server's handler words it (no source, no names)."""
    return {"kind": "input", "message": str(exc), "detail": [dispatch_error_item(exc)]}


def _refused(exc: Exception, what: str) -> dict[str, Any]:
    """The error of a job whose checks raised ``exc``: the 422 items of bad input, worded
    as the server's handlers word them, else an internal error of ``what``."""
    if isinstance(exc, InputError):
        return _items_error(exc)
    if isinstance(exc, DispatchError):
        return _unlocated_error(exc)
    if is_numerical(exc):
        return _numerical_error(exc)
    return _internal_error(exc, what)


def _numerical_error(exc: BaseException) -> dict[str, Any]:
    detail = numerical_item(exc)
    return {"kind": "input", "message": detail["msg"], "detail": [detail]}


def _internal_error(exc: BaseException, what: str) -> dict[str, Any]:
    log.error(
        "%s failed: %s: %s", what, type(exc).__name__, str(exc).splitlines()[0] if str(exc) else ""
    )
    return {"kind": "internal", "message": f"internal error: {type(exc).__name__}", "detail": []}


def _timeout(message: str, setting: str | None) -> dict[str, Any]:
    hint = f" (raise {setting})" if setting else ""
    return {"kind": "timeout", "message": message + hint, "detail": []}


def _limits(job: dict[str, Any]) -> Any:
    """A progress callback enforcing the horizon and the wall-clock limit.

    Besides stopping at the limit, it stops early a run whose pace says that
    it cannot finish: after a twentieth of the limit has passed, a run whose
    projected duration (elapsed time over the fraction simulated) is more
    than twice the limit is refused then, not at the limit.
    """
    max_horizon = float(job["max_horizon_s"])
    timeout = float(job["timeout_s"])
    setting = job.get("timeout_setting")
    horizon_setting = job.get("horizon_setting")
    started = time.perf_counter()
    source = job.get("source", "json")
    loc = ["body", "horizon_s"] if source == "form" else ["body", "simulation", "horizon_s"]

    def progress(t: float, horizon: float) -> None:
        if horizon > max_horizon:
            hint = f" (raise {horizon_setting})" if horizon_setting else ""
            msg = (
                f"the automatic horizon of {horizon:g} s exceeds the limit of {max_horizon:g} s"
                f"{hint}; give a shorter simulation.horizon_s"
            )
            raise _Stop(
                {
                    "kind": "input",
                    "message": msg,
                    "detail": [item(loc, msg, "too_large", field="simulation.horizon_s")],
                }
            )
        elapsed = time.perf_counter() - started
        if elapsed > timeout:
            raise _Stop(
                _timeout(f"the run exceeded the time limit of {timeout:g} s (at t = {t:g} s)",
                         setting)
            )  # fmt: skip
        if elapsed > 0.05 * timeout and t > 0:
            projected = elapsed * horizon / t
            if projected > 2.0 * timeout:
                raise _Stop(
                    _timeout(
                        f"the run would take about {projected:.3g} s at its pace so far "
                        f"({t:g} of {horizon:g} s simulated in {elapsed:.3g} s), beyond the "
                        f"time limit of {timeout:g} s",
                        setting,
                    )
                )

    return progress


def equilibrium_job(job: dict[str, Any]) -> dict[str, Any]:
    """The reference equilibrium of ``job["scenario"]`` (a loaded Scenario).

    Returns ``{"result": payload}`` or ``{"error": {...}}``.
    """
    try:
        with strict_numerics():
            result = equilibrium(job["scenario"])
            return {"result": equilibrium_payload(result)}
    except DispatchError as exc:
        return {"error": _input_error(exc, job)}
    except Exception as exc:
        if is_numerical(exc):
            return {"error": _numerical_error(exc)}
        return {"error": _internal_error(exc, "equilibrium")}


def answer_equilibrium(job: dict[str, Any]) -> dict[str, Any]:
    """``POST /v1/equilibrium`` of a JSON body, from its bytes to its answer: decoded,
    validated, checked against the cost limits and solved here, so that the server
    only reads the body and writes the answer.

    ``job``: ``body`` (the bytes), ``settings`` (the server's) and ``headroom`` (what a
    job may allocate, or None). Returns ``{"answer": JSON bytes, "cost": Cost}`` or
    ``{"error": {...}}`` (kind ``input`` with the 422 items for bad input).
    """
    settings = job["settings"]
    try:
        with strict_numerics():
            parsed = parse_scenario(decode_json(job["body"], simulation=False), settings,
                                    simulation=False)  # fmt: skip
            cost = check_equilibrium(parsed, settings, job["headroom"])
    except Exception as exc:
        return {"error": _refused(exc, "equilibrium")}
    scenario = parsed.scenario
    outcome = equilibrium_job({"scenario": scenario, "source": "json", "names": parsed.names})
    if "error" in outcome:
        return outcome
    answer = equilibrium_json(outcome["result"], scenario.name, scenario.n_players,
                              parsed.warnings)  # fmt: skip
    return {"answer": answer, "cost": cost}


def prepare_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """``POST /v1/simulations`` of a JSON body, up to the run to store: decoded,
    validated, its events and its cost checked and its equilibrium solved here, so that
    the server only reads the body, stores the run and hands the body to a run worker
    (which parses it again: :func:`run_simulation`).

    ``job``: ``body`` (the bytes), ``settings`` (the server's) and ``headroom`` (what a
    job may allocate, or None). Returns plain data: ``equilibrium`` (the check's
    payload), ``costs`` (the estimates of the check and of the run), ``scenario`` (the
    body stored with the run), ``name``, ``n_units``, ``names`` and ``warnings``; or
    ``{"initial_run": id}`` for a body that continues a run (checked by the server,
    which has the store); or ``{"error": {...}}`` (kind ``input`` with the 422 items).
    """
    settings = job["settings"]
    try:
        with strict_numerics():
            raw = decode_json(job["body"], simulation=True)
            if raw.initial_run is not None:
                return {"initial_run": raw.initial_run}
            parsed = parse_scenario(raw, settings, simulation=True)
    except Exception as exc:
        return {"error": _refused(exc, "check of a run")}
    try:  # as the server checks a run it parsed itself: outside the strict numerics
        check_events(parsed)
        costs = check_simulation(parsed, settings, job["headroom"])
        scenario = parsed.scenario
        stored = jsonable(scenario.to_dict())
    except Exception as exc:  # the run's plan can find the input infeasible (DispatchError)
        return {"error": _refused(exc, "check of a run")}
    outcome = equilibrium_job({"scenario": scenario, "source": "json", "names": parsed.names})
    if "error" in outcome:
        return outcome
    return {"equilibrium": outcome["result"], "costs": costs, "scenario": stored,
            "name": scenario.name, "n_units": scenario.n_players, "names": parsed.names,
            "warnings": parsed.warnings}  # fmt: skip


#: Stores this process opened for the runs it stored, by address (few: one per server).
_STORES: dict[StoreAddress, RunStore] = {}
_STORES_MAX = 8
_STORES_LOCK = threading.Lock()


def _attached(address: StoreAddress) -> RunStore:
    with _STORES_LOCK:
        store = _STORES.get(address)
        if store is None:
            if len(_STORES) >= _STORES_MAX:  # a test process makes many servers' stores
                for old in _STORES.values():
                    old.close()
                _STORES.clear()
            store = _STORES[address] = RunStore.attach(address)
        return store


def run_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """Simulate one run, and store its outcome when the job says where.

    ``job``: ``scenario`` (a loaded Scenario) or ``body`` (a JSON body's bytes, checked
    by :func:`prepare_simulation`) with ``settings``, ``estimator`` (or None),
    ``source`` and ``names`` (for error locations), ``max_horizon_s``,
    ``timeout_s``, the settings that raise them (for messages), and
    ``initial`` (the final state of the run to continue, or None).
    Returns ``{"result": {...}, "trajectories": EncodedTrajectories}`` or ``{"error": {...}}``.

    With ``store`` (a :class:`api.store.StoreAddress`) and ``run_id``, the outcome
    (result and trajectories, or the error) is written to the run's row here, so that
    the server neither receives nor encodes it; the answer is then ``{"stored": bool}``
    (False: the run was deleted, or failed by another server, meanwhile) with, when
    stored, ``"finished"``: the run's public JSON as stored (:class:`api.schemas.FinishedRun`),
    or ``{"unstored": reason}`` when the store could not be written.
    """
    address = job.get("store")
    outcome = _simulate(job)
    if address is None:
        return outcome
    finished = FinishedRun()
    try:
        store = _attached(address)
        if "error" in outcome:
            stored = store.finish(job["run_id"], error=outcome["error"], public=finished)
        else:
            stored = store.finish(job["run_id"], result=outcome["result"],
                                  trajectories=outcome["trajectories"], public=finished)  # fmt: skip
    except StoreError as exc:
        return {"unstored": exc.reason}
    return {"stored": stored, "finished": finished} if stored else {"stored": False}


def _scenario(job: dict[str, Any]) -> Any:
    """The job's scenario: given, or parsed from its JSON body (strict numerics on)."""
    if "scenario" in job:
        return job["scenario"]
    raw = decode_json(job["body"], simulation=True)
    return parse_scenario(raw, job["settings"], simulation=True).scenario


def _simulate(job: dict[str, Any]) -> dict[str, Any]:
    try:
        with strict_numerics():
            initial = job.get("initial")
            result = simulate(_scenario(job), estimator=job.get("estimator"), progress=_limits(job),
                              initial=None if initial is None else WarmStart.from_dict(initial))  # fmt: skip
            payload = simulation_payload(result)
            payload["final_state"] = result.final_state.to_dict()
            payload["tracking"] = result.tracking_records() or None
            stored = encode_trajectories(result.trajectories)
        return {"result": payload, "trajectories": stored}
    except _Stop as stop:
        return {"error": stop.error}
    except InputError as exc:  # not for a body its check passed; if so, the run fails with it
        return {"error": _items_error(exc)}
    except DispatchError as exc:
        return {"error": _input_error(exc, job)}
    except Exception as exc:
        if is_numerical(exc):
            return {"error": _numerical_error(exc)}
        return {"error": _internal_error(exc, "simulation")}


def render_plot(job: dict[str, Any]) -> dict[str, Any]:
    """Render one plot of a stored run by simulating it again, exactly as it ran.

    ``job``: ``scenario`` (body), ``gains`` (those used), ``horizon_s``,
    ``samples``, ``kind``. Returns ``{"png": bytes}`` or ``{"error": {...}}``.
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


JOBS = {"equilibrium": equilibrium_job, "answer_equilibrium": answer_equilibrium,
        "prepare_simulation": prepare_simulation, "simulation": run_simulation,
        "plot": render_plot}  # fmt: skip


# ------------------------------------------------------------------ worker process
PR_SET_PDEATHSIG = 1


def _die_with_parent(parent: int) -> None:
    """Exit when ``parent`` does: the kernel's parent-death signal and a watchdog."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watchdog alone
            pass
    if os.getppid() != parent:  # the server died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.25)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _address_space() -> int:
    """The process's virtual memory size, in bytes (0 where /proc is missing)."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _warm() -> None:
    """Import what the jobs need, ahead of the first job (in the worker only: the server
    never needs matplotlib)."""
    # Function-level on purpose: heavy imports for the worker processes alone.
    import dispatch.control.stability  # noqa: PLC0415
    import dispatch.plots  # noqa: F401, PLC0415 - heavy, workers only

    _pyplot()
    import matplotlib.pyplot  # noqa: F401, PLC0415

    load_compiled_kernels()  # before the first job: no job's time limit counts a compilation


def _limit_memory(megabytes: int) -> None:
    if megabytes <= 0:
        return
    limit = int(megabytes) * 2**20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def serve(argv: list[str]) -> None:
    """Main loop of a worker process: ``serve([fd, parent_pid, memory_mb, name])``.

    ``fd`` is this end of a socket pair to the server; each message is
    ``(kind, job)`` with ``kind`` a key of :data:`JOBS`, or ``(kind, job,
    settings_pickle)`` for a job whose ``settings`` travel apart (loaded when they
    differ from the last job's); each answer is the job's dict. The first message
    sent is ``("ready", pid, address_space_bytes)``.
    The loop ends when the server closes the socket.
    """
    fd, parent, memory_mb = int(argv[0]), int(argv[1]), int(argv[2])
    name = argv[3] if len(argv) > 3 else "worker"
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format=LOG_FORMAT, stream=sys.stderr)
    conn = Connection(fd)
    try:
        _warm()
        baseline = _address_space()
        _limit_memory(memory_mb)
        conn.send(("ready", os.getpid(), baseline))
    except BaseException as exc:  # one line for the server's log, which stops the server
        reason = str(exc).splitlines()[0] if str(exc) else ""
        sys.stderr.write(f"worker {name} could not start: {type(exc).__name__}: {reason}\n")
        os._exit(1)
    settings: Any = None
    settings_pickle = None
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            os._exit(0)
        except MemoryError:
            outcome: dict[str, Any] = {
                "error": {"kind": "input", "message": "the job does not fit in the worker's "
                          "memory", "detail": []}
            }  # fmt: skip
            conn.send(outcome)
            continue
        kind, job = message[0], message[1]
        try:
            if len(message) > 2:  # the job's settings, loaded again only when they change
                if message[2] != settings_pickle:
                    settings, settings_pickle = pickle.loads(message[2]), message[2]
                job["settings"] = settings
            outcome = JOBS[kind](job)
        except MemoryError as exc:
            outcome = {"error": _numerical_error(exc)}
        except BaseException as exc:  # a job never raises; if it does, the worker lives on
            outcome = {"error": _internal_error(exc, f"{name} {kind}")}
        del job, message
        try:
            conn.send(outcome)
        except MemoryError as exc:
            conn.send({"error": _numerical_error(exc)})
        except (OSError, EOFError):
            os._exit(0)
