"""Runs on a Dask cluster: :class:`DaskPool`, the ``runs`` pool of ``executor="dask"``.

With ``DISPATCH_EXECUTOR=dask`` simulation runs and plot renderings go to a Dask
cluster instead of the local worker processes: the scheduler at
``DISPATCH_DASK_SCHEDULER`` (``tcp://host:8786``), or, when that is unset, a
local cluster of ``workers`` worker processes started with the server. The
limits are the local pool's: each job checks its own wall-clock limit (as in a
local worker), a job past its hard deadline is cancelled and reported as a
timeout, and a local cluster's workers have the memory limit
``worker_memory_mb`` (Dask's nanny restarts a worker that passes it; its job
fails as a dead worker's does, and is not retried). Equilibria and the checks
before a run stay on the local ``requests`` pool.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

try:
    import dask
    from distributed import Client, LocalCluster
    from distributed.client import FutureCancelledError
    from distributed.scheduler import KilledWorker
except ImportError:  # the dask extra is not installed: executor="dask" says so at start
    dask = Client = LocalCluster = None  # type: ignore[assignment,misc]
    FutureCancelledError = KilledWorker = RuntimeError  # type: ignore[assignment,misc]

from . import worker

__all__ = ["DaskPool"]

log = logging.getLogger("api")

#: How often a job's wait looks at its cancel event, in s.
_POLL_S = 0.25


def _internal(message: str, kind: str = "internal") -> dict[str, Any]:
    return {"error": {"kind": kind, "message": message, "detail": []}}


def warm_worker() -> None:
    """Load the numerical stack and the compiled kernels on a Dask worker, as a local
    worker does before it says it is ready."""
    worker._warm()


def run_job(kind: str, job: dict[str, Any]) -> dict[str, Any]:
    """A job of :data:`api.worker.JOBS`, on a Dask worker."""
    return worker.JOBS[kind](job)


class DaskPool:
    """Jobs on a Dask cluster, with the interface of :class:`api.workers.ProcessPool`.

    Parameters
    ----------
    name : str
        For log lines.
    size : int
        Worker processes of a local cluster (an external cluster has its own).
    memory_mb : int
        Memory limit of each local worker, in MiB (0: none).
    scheduler : str, optional
        Address of an external scheduler; None starts a local cluster.
    """

    def __init__(self, name: str, size: int, memory_mb: int, scheduler: str | None = None):
        self.name = name
        self.size = size
        self.memory_mb = memory_mb
        self.scheduler = scheduler
        self.baseline_bytes = 0
        self.restarts = 0
        self._cluster: Any = None
        self._client: Any = None
        self._stopping = False

    def start(self, wait: bool = False) -> DaskPool:
        """Connect to the cluster (or start the local one); ``RuntimeError`` if it cannot."""
        if Client is None:
            raise RuntimeError("executor=dask needs the dask extra (pip install 'dispatch[dask]')")
        # A job a dead worker held fails, as on the local pool: no retry on another.
        with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
            try:
                if self.scheduler is None:
                    self._cluster = LocalCluster(
                        n_workers=self.size, threads_per_worker=1, processes=True,
                        memory_limit=f"{self.memory_mb}MiB" if self.memory_mb > 0 else None,
                        dashboard_address=None,
                    )  # fmt: skip
                    self._client = Client(self._cluster)
                else:
                    self._client = Client(self.scheduler, timeout=30)
            except (OSError, TimeoutError) as exc:
                self.stop()
                where = self.scheduler or "a local cluster"
                raise RuntimeError(f"cannot reach the Dask scheduler at {where}: {exc}") from None
        if wait:
            self._client.wait_for_workers(1, timeout=120)
            self._client.run(warm_worker)  # the workers connected now; later ones warm on use
        return self

    def stop(self) -> None:
        self._stopping = True
        for thing in (self._client, self._cluster):
            if thing is not None:
                try:
                    thing.close()
                except Exception as exc:  # closing a cluster that failed to start
                    log.warning("closing the Dask %s: %s", type(thing).__name__, exc)
        self._client = self._cluster = None

    @property
    def pids(self) -> list[int]:
        return []

    def call(
        self,
        kind: str,
        job: dict[str, Any],
        *,
        timeout_s: float,
        label: str,
        wait_s: float | None = None,
        setting: str | None = None,
        cancel: threading.Event | None = None,
    ) -> dict[str, Any]:
        """Run one job on the cluster; its answer, or ``{"error"}`` (timeout, dead worker)."""
        client = self._client
        if client is None or self._stopping:
            return _internal("the server stopped before the job started")
        future = client.submit(run_job, kind, job, pure=False)
        waited = 0.0
        try:
            while waited < timeout_s:
                if cancel is not None and cancel.is_set():
                    future.cancel()
                    return _internal("the job was cancelled: nobody waits for it", "cancelled")
                step = min(_POLL_S, timeout_s - waited)
                try:
                    return dict(future.result(timeout=step))
                except TimeoutError:
                    waited += step
        except KilledWorker:
            self.restarts += 1
            log.error("the Dask worker running %s died", label)
            return _internal("the worker process running this job died", "worker")
        except FutureCancelledError:
            return _internal("the server stopped during the job")
        future.cancel()
        hint = f" (raise {setting})" if setting else ""
        return {"error": {"kind": "timeout", "message": f"the job exceeded the time limit of "
                          f"{timeout_s:g} s and was stopped{hint}", "detail": []}}  # fmt: skip
