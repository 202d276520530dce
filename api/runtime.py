"""The service's moving parts: the run store, the worker pool and the run slots.

Simulations never run on the event loop. Each run is handed to a *runner*
thread, which marks it running, executes the job and stores the outcome. With
``executor="process"`` (the default) the runner hands the job on to a process
pool of the same size and waits for it: the numerical work (Python-level
stepping around numpy/scipy calls, largely GIL-bound) then competes neither
with the server nor with other runs for the GIL. Jobs and results are plain
dicts and bytes (see :mod:`api.worker`), so pickling is trivial, and workers
are started with ``spawn`` so that no server thread or database connection is
forked. ``executor="thread"`` runs jobs in the runner threads themselves:
cheaper to start, suitable for tests and single-user use.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from . import worker
from .settings import Settings
from .store import INTERRUPTED, RunRecord, RunStore

__all__ = ["Runtime", "wait_future"]

log = logging.getLogger("api")


async def wait_future(future: Future[Any], timeout: float | None) -> bool:
    """Wait (without blocking the event loop) until ``future`` is done; False on timeout."""
    if future.done():
        return True
    loop = asyncio.get_running_loop()
    event = asyncio.Event()

    def wake(_: Future[Any]) -> None:
        try:
            loop.call_soon_threadsafe(event.set)
        except RuntimeError:  # the loop has closed meanwhile: nobody is waiting
            pass

    future.add_done_callback(wake)
    try:
        await asyncio.wait_for(event.wait(), timeout)
    except TimeoutError:
        return future.done()
    return True


class Runtime:
    """Store, pools and bookkeeping of one server process."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.store: RunStore | None = None
        self.recovered = 0
        self.internal_errors = 0
        self._lock = threading.Lock()
        self._runner: ThreadPoolExecutor | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._active: dict[str, Future[Any]] = {}
        self._reserved = 0
        self._stopping = False

    # -- life cycle -------------------------------------------------------------------
    def start(self) -> Runtime:
        """Open the store, fail runs a stopped server left behind, start the pools."""
        with self._lock:
            if self.store is not None:
                return self
            s = self.settings
            if not s.database_url:
                s.data_dir.mkdir(parents=True, exist_ok=True)
            store = RunStore(s.resolved_database_url())
            self.recovered = store.recover_interrupted()
            if self.recovered:
                log.warning("marked %d interrupted run(s) as failed", self.recovered)
            self._runner = ThreadPoolExecutor(s.workers, thread_name_prefix="dispatch-run")
            if s.executor == "process":
                self._pool = self._new_pool()
            self._stopping = False
            self.store = store
            return self

    def _new_pool(self) -> ProcessPoolExecutor:
        pool = ProcessPoolExecutor(
            self.settings.workers, mp_context=multiprocessing.get_context("spawn")
        )
        for _ in range(self.settings.workers):
            pool.submit(worker.warm)
        return pool

    def stop(self) -> None:
        """Stop the pools; runs still in progress are marked failed."""
        with self._lock:
            if self.store is None:
                return
            self._stopping = True
            active = list(self._active)
            store, self.store = self.store, None
            runner, self._runner = self._runner, None
            pool, self._pool = self._pool, None
        for run_id in active:
            store.finish(
                run_id, error={"kind": "interrupted", "message": INTERRUPTED, "detail": []}
            )
        if runner is not None:
            runner.shutdown(wait=False, cancel_futures=True)
        if pool is not None:
            # Neither a long run (already marked failed) nor a worker still importing
            # the numerical stack may hold the shutdown.
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                if process.is_alive():
                    process.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
        store.close()

    def require_store(self) -> RunStore:
        if self.store is None:
            self.start()
        assert self.store is not None
        return self.store

    # -- run slots --------------------------------------------------------------------
    @property
    def active_runs(self) -> int:
        with self._lock:
            return len(self._active)

    def reserve(self) -> bool:
        """Take a run slot (False when ``max_concurrent_runs`` are queued or running)."""
        with self._lock:
            if len(self._active) + self._reserved >= self.settings.max_concurrent_runs:
                return False
            self._reserved += 1
            return True

    def release(self) -> None:
        with self._lock:
            self._reserved = max(0, self._reserved - 1)

    def future(self, run_id: str) -> Future[Any] | None:
        with self._lock:
            return self._active.get(run_id)

    # -- execution --------------------------------------------------------------------
    def submit_run(
        self,
        scenario: dict[str, Any],
        options: dict[str, Any],
        name: str,
        n_units: int,
        initial: dict[str, Any] | None,
        job: dict[str, Any],
    ) -> tuple[RunRecord, Future[Any]]:
        """Store a new queued run and start it (uses the slot taken by :meth:`reserve`)."""
        store = self.require_store()
        record = store.create(scenario, options, name, n_units, result=initial)
        assert self._runner is not None
        with self._lock:
            self._reserved = max(0, self._reserved - 1)
            future = self._runner.submit(self._execute, record.id, job)
            self._active[record.id] = future
        future.add_done_callback(lambda _f, run_id=record.id: self._forget(run_id))
        return record, future

    def _forget(self, run_id: str) -> None:
        with self._lock:
            self._active.pop(run_id, None)

    def _call(
        self, fn: Callable[[dict[str, Any]], dict[str, Any]], job: dict[str, Any]
    ) -> dict[str, Any]:
        pool = self._pool
        if pool is None:
            return fn(job)
        try:
            return pool.submit(fn, job).result()
        except BrokenProcessPool:
            with self._lock:
                if self._pool is pool and not self._stopping:
                    self._pool = self._new_pool()
            log.error("a worker process stopped unexpectedly; the pool was restarted")
            return {
                "error": {
                    "kind": "internal",
                    "message": "the worker process stopped unexpectedly",
                    "detail": [],
                }
            }

    def _execute(self, run_id: str, job: dict[str, Any]) -> None:
        store = self.store
        if store is None or not store.mark_running(run_id):
            return  # stopped, or deleted before it started
        try:
            outcome = self._call(worker.run_simulation, job)
        except Exception as exc:  # the pool itself failed
            log.error("run %s: %s: %s", run_id, type(exc).__name__, exc)
            outcome = {"error": {"kind": "internal", "message": "internal error", "detail": []}}
        if self._stopping:
            return
        if "error" in outcome:
            store.finish(run_id, error=outcome["error"])
        else:
            store.finish(run_id, result=outcome["result"], trajectories=outcome["trajectories"])

    def render(self, job: dict[str, Any]) -> Future[Any]:
        """Render a plot in the pool; the future gives ``{"png"}`` or ``{"error"}``."""
        self.require_store()
        assert self._runner is not None
        return self._runner.submit(self._call, worker.render_plot, job)
