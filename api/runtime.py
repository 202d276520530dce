"""The service's moving parts: the run store, the worker pools, the slots.

The server process parses and checks requests; it never computes a scenario.
Every computation runs in a worker of one of two pools (:mod:`api.workers`):

``runs``
    ``workers`` processes for simulation runs and plot renderings, each job
    under the run's time limit.
``requests``
    ``request_workers`` processes for the equilibria of ``POST
    /v1/equilibrium`` and the check of a run before it is stored, each under
    ``equilibrium_timeout_s``; runs never hold them up.

A simulation run is handed to a *runner* thread (one per run worker), which
marks it running (unless it was stored running: a runner was free when it was
created), hands the job to the ``runs`` pool and waits. A local worker writes
the outcome to the store itself (:func:`api.worker.run_simulation`), so that
the server never receives the trajectories; the runner stores only what the
worker could not (its death, a timeout) and, from a Dask worker, the whole
outcome. Storage faults are logged and remembered: a run whose outcome could
not be stored is reported as such (503), never as finished.

With ``executor="thread"`` the pools run jobs in the calling threads
(:class:`api.workers.InlinePool`): no memory limit and no hard deadline, for
tests and single-user embedding.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import threading
import uuid
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

from .cluster import DaskPool
from .schemas import FinishedRun
from .settings import Settings, env_name
from .store import INTERRUPTED, RunRecord, RunStore, StoreError
from .workers import InlinePool, PoolBusy, ProcessPool

__all__ = [
    "Busy",
    "ContentCache",
    "NewRun",
    "PoolBusy",
    "Render",
    "Runtime",
    "StartupError",
    "hard_deadline",
    "wait_future",
]

log = logging.getLogger("api")

#: Runs whose outcome could not be stored, remembered (at most this many) to answer 503.
_UNSTORED_MAX = 10_000


class ContentCache:
    """What was derived from a request body, kept by the digest of its bytes (LRU).

    Identical bytes give identical results: the parsed scenario, its cost estimate and
    its equilibrium are pure functions of the body (under one server's settings, and
    each cache belongs to one :class:`Runtime`). Only bodies of at most
    ``max_body_bytes`` are kept, at most ``size`` of them, so that what the cache holds
    stays small next to a worker's memory; failures are never kept (a bad body is
    refused again, with the same message, each time). Thread-safe.

    Examples
    --------
    >>> cache = ContentCache(size=2, max_body_bytes=100)
    >>> key = cache.key(b"json", b'{"p0": 80}')
    >>> cache.get(key, "parsed") is None
    True
    >>> cache.put(key, "parsed", {"p0": 80})
    >>> cache.get(key, "parsed"), cache.key(b"json", b"x" * 101)
    ({'p0': 80}, None)
    """

    def __init__(self, size: int = 128, max_body_bytes: int = 65_536):
        self.size = size
        self.max_body_bytes = max_body_bytes
        self._entries: OrderedDict[bytes, dict[str, Any]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def key(self, *parts: bytes) -> bytes | None:
        """The digest of a body's parts (None when they are too large to be kept)."""
        if self.size <= 0 or sum(len(p) for p in parts) > self.max_body_bytes:
            return None
        digest = hashlib.blake2b(digest_size=20)
        for part in parts:  # lengths first: the parts cannot run into each other
            digest.update(len(part).to_bytes(8, "little"))
            digest.update(part)
        return digest.digest()

    def get(self, key: bytes | None, what: str) -> Any:
        """The value ``what`` derived from the body ``key`` (None if not kept)."""
        if key is None:
            return None
        with self._lock:
            entry = self._entries.get(key)
            if entry is None or what not in entry:
                self.misses += 1
                return None
            self._entries.move_to_end(key)
            self.hits += 1
            return entry[what]

    def put(self, key: bytes | None, what: str, value: Any) -> None:
        """Keep ``value`` as ``what`` of the body ``key`` (nothing when ``key`` is None)."""
        if key is None:
            return
        with self._lock:
            self._entries.setdefault(key, {})[what] = value
            self._entries.move_to_end(key)
            while len(self._entries) > self.size:
                self._entries.popitem(last=False)


class StartupError(Exception):
    """The service cannot start (its store cannot be opened, read and written)."""


@dataclass(frozen=True)
class NewRun:
    """A checked run, to store and start (:meth:`Runtime.submit_run`,
    :meth:`Runtime.start_run`): its stored body (``scenario``) and ``options``, its name
    and number of units, what is known of its ``initial`` result, its worker ``job`` and
    its ``owner``."""

    scenario: dict[str, Any]
    options: dict[str, Any]
    name: str
    n_units: int
    initial: dict[str, Any] | None
    job: dict[str, Any]
    owner: str | None = None


@dataclass(eq=False)
class Render:
    """A plot being rendered: its future, its cancel event and how many callers wait."""

    key: tuple[str, str]
    cancel: threading.Event
    future: Future[Any] = field(default_factory=Future)
    waiters: int = 0


def _internal_error(message: str) -> dict[str, Any]:
    return {"error": {"kind": "internal", "message": message, "detail": []}}


class Busy(Exception):
    """Too many requests are waiting; answered with 429 and ``Retry-After``."""


async def wait_future(
    future: Future[Any], timeout: float | None, *also: asyncio.Future[Any]
) -> bool:
    """Wait (without blocking the event loop) until ``future`` is done, or one of the
    loop's futures ``also`` is, or ``timeout`` passed; whether ``future`` is done.

    One loop future woken from the thread that finishes ``future``: no task is made
    for the wait (three tasks per wait were a visible part of the event loop's time).
    """
    if future.done():
        return True
    loop = asyncio.get_running_loop()
    waiter: asyncio.Future[None] = loop.create_future()

    def done(_: Any) -> None:
        if not waiter.done():
            waiter.set_result(None)

    def wake(_: Future[Any]) -> None:
        try:
            loop.call_soon_threadsafe(done, None)
        except RuntimeError:  # the loop has closed meanwhile: nobody is waiting
            pass

    future.add_done_callback(wake)
    try:
        await asyncio.wait([waiter, *also], timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    finally:
        waiter.cancel()  # a wake after the timeout finds it done
    return future.done()


def hard_deadline(timeout_s: float) -> float:
    """The wall-clock deadline after which a worker is killed: the job's own limit
    (checked by the job) plus a grace of 10 s and 10 %."""
    return 1.1 * timeout_s + 10.0


class Runtime:
    """Store, pools and bookkeeping of one server process."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.store: RunStore | None = None
        self.recovered = 0
        self.internal_errors = 0
        self.storage_errors = 0
        self.startup_error: str | None = None
        self._lock = threading.Lock()
        self._runner: ThreadPoolExecutor | None = None
        self.runs: ProcessPool | DaskPool | InlinePool | None = None
        self.requests: ProcessPool | InlinePool | None = None
        self._active: dict[str, Future[Any]] = {}
        self._renders: dict[tuple[str, str], Render] = {}
        self._unstored: OrderedDict[str, str] = OrderedDict()
        self._reserved = 0
        self._starting = 0  # runs being stored as running (a runner is free for each)
        self._stopping = False
        self._admission: asyncio.Semaphore | None = None
        self._waiting = 0
        self.closing = asyncio.Event()  # set on SIGTERM: waiting requests answer 503
        self._closed: asyncio.Future[None] | None = None  # done with it, for every request
        self._beating = threading.Event()
        self._heartbeat: threading.Thread | None = None
        #: Parsed bodies, their estimates and equilibria, by the digest of the body.
        self.cache = ContentCache()
        #: Decoded trajectory layouts, by the digest of the stored layout.
        self.layouts = ContentCache(size=32, max_body_bytes=4 << 20)
        #: The settings a worker parses a body with: the server's without its keys and its
        #: database URL, which a job (on a Dask cluster: another machine) has no use for.
        self.job_settings = settings.model_copy(
            update={"api_keys": [], "admin_keys": [], "api_key": None, "database_url": None}
        )

    # -- life cycle -------------------------------------------------------------------
    def open_store(self) -> RunStore:
        """Open the store and check that it can be written and read back.

        Raises :class:`StartupError` with one line naming the store and the reason.
        """
        s = self.settings
        where = s.database_url or str(s.data_dir / "runs.sqlite3")
        hint = env_name("database_url") if s.database_url else env_name("data_dir")
        try:
            if not s.database_url:
                s.data_dir.mkdir(parents=True, exist_ok=True)
            store = RunStore(s.resolved_database_url())
        except (StoreError, OSError) as exc:
            reason = exc.reason if isinstance(exc, StoreError) else str(exc)
            raise StartupError(f"cannot open the run store at {where}: {reason} "
                               f"(check {hint})") from None  # fmt: skip
        try:
            store.check()
        except StoreError as exc:
            store.close()
            raise StartupError(f"cannot write to the run store at {where}: {exc.reason} "
                               f"(check {hint})") from None  # fmt: skip
        return store

    def start(self) -> Runtime:
        """Open the store, fail runs a stopped server left behind, start the pools."""
        with self._lock:
            if self.store is not None:
                return self
            s = self.settings
            try:
                store = self.open_store()
                store.register(str(s.data_dir.resolve()), s.lease_s)
                self.recovered = store.recover_orphans()
            except StoreError as exc:
                self.startup_error = f"cannot use the run store: {exc.reason}"
                raise StartupError(self.startup_error) from None
            except StartupError as exc:
                self.startup_error = str(exc)
                raise
            if self.recovered:
                log.warning("marked %d interrupted run(s) as failed", self.recovered)
            if s.executor in ("process", "dask"):
                # The server serves once every worker is warm (the numerical stack imported,
                # the kernels compiled): no first request waits for that, and workers that
                # cannot start stop the server with one line.
                try:
                    self.runs = (
                        DaskPool("runs", s.workers, s.worker_memory_mb, s.dask_scheduler)
                        if s.executor == "dask"
                        else ProcessPool("runs", s.workers, s.worker_memory_mb)
                    ).start(True)
                    self.requests = ProcessPool(
                        "requests", s.request_workers, s.worker_memory_mb
                    ).start(True)
                except (RuntimeError, OSError) as exc:
                    if self.runs is not None:
                        self.runs.stop()
                    self.runs = None
                    store.close()
                    self.startup_error = f"cannot start the worker processes: {exc}"
                    raise StartupError(self.startup_error) from None
            else:
                self.runs = InlinePool("runs", s.workers)
                self.requests = InlinePool("requests", s.request_workers)
            self._runner = ThreadPoolExecutor(s.workers, thread_name_prefix="dispatch-run")
            self._admission = asyncio.Semaphore(s.max_concurrent_requests)
            self._waiting = 0
            self._stopping = False
            self.closing = asyncio.Event()
            self._closed = None
            self.store = store
            self._beating = threading.Event()
            self._heartbeat = threading.Thread(
                target=self._beat, args=(store, self._beating), name="dispatch-lease", daemon=True
            )
            self._heartbeat.start()
            return self

    def _beat(self, store: RunStore, stop: threading.Event) -> None:
        """Renew this server's lease and fail the runs of servers whose lease expired."""
        failing = False
        while not stop.wait(self.settings.heartbeat_s):
            try:
                if not store.renew():
                    log.warning("this server's lease had expired (it was taken for stopped); "
                                "renewed")  # fmt: skip
                recovered = store.recover_orphans()
            except StoreError as exc:
                # A warning once per outage: requests and /health report the fault itself.
                if not failing:
                    log.warning("the lease on the run store cannot be renewed: %s", exc.reason)
                failing = True
                continue
            if failing:
                log.warning("the lease on the run store is renewed again")
            failing = False
            if recovered:
                log.warning("marked %d run(s) of stopped servers as failed", recovered)

    def begin_stop(self) -> None:
        """The server was told to stop: requests waiting for a run answer 503 now (their
        runs will be marked interrupted), new ones too. Call on the event loop."""
        self.closing.set()
        closed = self._closed
        if closed is not None and not closed.done() and not closed.get_loop().is_closed():
            closed.set_result(None)

    def closed(self) -> asyncio.Future[None]:
        """A future of the running event loop, done once :attr:`closing` is set (shared by
        every waiting request, so that none makes a task of its own). Call on the loop."""
        loop = asyncio.get_running_loop()
        closed = self._closed
        if closed is None or closed.get_loop() is not loop:
            closed = self._closed = loop.create_future()
            if self.closing.is_set():
                closed.set_result(None)
        return closed

    def stopping_message(self, run_id: str | None = None) -> str:
        what = f"; run {run_id} will be marked failed (interrupted)" if run_id else ""
        return f"the server is stopping{what}; retry later"

    def stop(self) -> None:
        """Stop the pools; runs still in progress are marked failed."""
        with self._lock:
            if self.store is None:
                return
            self._stopping = True
            active = list(self._active)
            store, self.store = self.store, None
            runner, self._runner = self._runner, None
            pools = [p for p in (self.runs, self.requests) if p is not None]
            self.runs = self.requests = None
            heartbeat, self._heartbeat = self._heartbeat, None
        self._beating.set()
        if heartbeat is not None:
            heartbeat.join()
        for run_id in active:
            try:
                store.finish(
                    run_id, error={"kind": "interrupted", "message": INTERRUPTED, "detail": []},
                    public=FinishedRun(),
                )  # fmt: skip
            except StoreError as exc:
                log.error("run %s: could not be marked interrupted: %s", run_id, exc.reason)
        for pool in pools:
            pool.stop()
        if runner is not None:
            runner.shutdown(wait=False, cancel_futures=True)
        try:
            store.retire()
        except StoreError as exc:
            # Nothing is lost: its lease expires, and its runs were finished above.
            log.warning("could not leave the store's servers: %s", exc.reason)
        store.close()

    def require_store(self) -> RunStore:
        store = self.store
        if store is None:
            self.start()
            store = self.store
        assert store is not None
        return store

    @property
    def worker_pids(self) -> list[int]:
        return [pid for p in (self.runs, self.requests) if p is not None for pid in p.pids]

    def memory_headroom_bytes(self) -> int | None:
        """What a job may allocate in a worker (None: no limit)."""
        limit = self.settings.worker_memory_mb
        if self.settings.executor == "thread" or limit <= 0:
            return None
        baseline = max(
            [p.baseline_bytes for p in (self.runs, self.requests) if p is not None] + [0]
        )
        # Before any worker has reported its size, assume the measured 0.4 GiB of a
        # worker with the numerical stack loaded.
        return limit * 2**20 - (baseline or 400 * 2**20)

    # -- admission of expensive requests ---------------------------------------------
    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """Hold one of ``max_concurrent_requests`` places while a request is parsed and
        computed; at most ``max_queued_requests`` wait for one (else :class:`Busy`)."""
        give_back = await self.take_place()
        try:
            yield
        finally:
            give_back()

    async def take_place(self) -> Callable[[], None]:
        """Take a place as :meth:`admit` does, for work that another thread finishes: the
        function that gives it back (once; from any thread)."""
        if self._admission is None:
            self._admission = asyncio.Semaphore(self.settings.max_concurrent_requests)
        places = self._admission
        if places.locked() and self._waiting >= self.settings.max_queued_requests:
            raise Busy(
                f"{self._waiting} requests are waiting for the workers; retry later "
                f"(raise {env_name('max_queued_requests')})"
            )
        self._waiting += 1
        try:
            await places.acquire()
        finally:
            self._waiting -= 1
        loop, given = asyncio.get_running_loop(), threading.Lock()

        def give_back() -> None:
            if not given.acquire(blocking=False):
                return  # given back already
            try:
                running = asyncio.get_running_loop()
            except RuntimeError:
                running = None
            if running is loop:
                places.release()
                return
            try:  # an asyncio semaphore is released on its loop
                loop.call_soon_threadsafe(places.release)
            except RuntimeError:  # the loop has closed: nobody waits for a place
                pass

        return give_back

    # -- run slots --------------------------------------------------------------------
    @property
    def active_runs(self) -> int:
        with self._lock:
            return len(self._active)

    def _taken(self) -> int:
        """Run slots in use: runs queued or running, slots reserved, plots rendering."""
        return len(self._active) + self._reserved + len(self._renders)

    def reserve(self) -> bool:
        """Take a run slot (False when ``max_concurrent_runs`` are queued or running)."""
        with self._lock:
            if self._taken() >= self.settings.max_concurrent_runs:
                return False
            self._reserved += 1
            return True

    def release(self) -> None:
        with self._lock:
            self._reserved = max(0, self._reserved - 1)

    def future(self, run_id: str) -> Future[Any] | None:
        with self._lock:
            return self._active.get(run_id)

    def unstored(self, run_id: str) -> str | None:
        """Why the outcome of ``run_id`` could not be stored (None if it was, or is pending)."""
        with self._lock:
            return self._unstored.get(run_id)

    def storage_failure(self, what: str, exc: StoreError) -> None:
        """Log a storage fault (one line) and count it."""
        with self._lock:
            self.storage_errors += 1
        log.error("run store failure (%s): %s", what, exc.reason)

    def _lost(self, run_id: str, exc: StoreError) -> None:
        self.storage_failure(f"run {run_id}: its outcome could not be stored", exc)
        # The outcome (its trajectories above all) did not fit; a failure of the right cause
        # is a small write that may still succeed, so that the run is not left "running".
        error = {"kind": "storage", "message": f"the run finished but its outcome could not "
                 f"be stored: {exc.reason}", "detail": []}  # fmt: skip
        store = self.store
        try:
            if store is not None and store.finish(run_id, error=error, public=FinishedRun()):
                return
        except StoreError:
            pass
        with self._lock:
            self._unstored[run_id] = exc.reason
            while len(self._unstored) > _UNSTORED_MAX:
                self._unstored.popitem(last=False)

    # -- execution --------------------------------------------------------------------
    def compute(self, kind: str, job: dict[str, Any], label: str) -> dict[str, Any]:
        """Run an equilibrium-sized job on the ``requests`` pool (blocking).

        Raises :class:`api.workers.PoolBusy` when no worker is free within the
        equilibrium time limit.
        """
        self.require_store()
        pool = self.requests
        assert pool is not None
        limit = self.settings.equilibrium_timeout_s
        return pool.call(kind, job, timeout_s=limit, wait_s=limit, label=label,
                         setting=env_name("equilibrium_timeout_s"))  # fmt: skip

    def submit_run(self, new: NewRun) -> tuple[Future[RunRecord], Future[Any]]:
        """Store a new run and start it (uses the slot taken by :meth:`reserve`); the
        future of its record (done) and the future of the run.

        A run that a free runner thread takes at once is stored running (one write
        instead of two); the others are stored queued and marked running when a runner
        takes them. Raises :class:`StoreError` when the run cannot be stored (nothing
        runs then). The store may make the caller wait: not for an event loop (see
        :meth:`start_run`).
        """
        store = self.require_store()
        with self._lock:  # runner threads run runs and plots; count those about to start too
            now = self._free_runner()
            self._starting += now
        try:
            record = store.create(new.scenario, new.options, new.name, new.n_units,
                                  result=new.initial, owner=new.owner, running=now)  # fmt: skip
        except BaseException:
            with self._lock:
                self._starting -= now
            raise
        assert self._runner is not None
        with self._lock:
            self._starting -= now
            self._reserved = max(0, self._reserved - 1)
            future = self._runner.submit(self._execute, record.id, new.job, now)
            self._active[record.id] = future
        future.add_done_callback(lambda _f, run_id=record.id: self._forget(run_id))
        stored: Future[RunRecord] = Future()
        stored.set_result(record)
        return stored, future

    def start_run(
        self, prepare: Callable[[], NewRun]
    ) -> tuple[Future[RunRecord], Future[Any]] | None:
        """Hand a new run to a free runner thread, which checks it (``prepare``), stores
        it running and runs it (uses the slot taken by :meth:`reserve`); None when no
        runner is free, or the store is closed (then :meth:`submit_run` it from a thread
        that may wait).

        The caller does not wait: an event loop hands the run over, and the run then
        wakes one thread besides the loop instead of two. Returns the future of the
        run's record, done once it is stored (``prepare``'s exception, or the store's, is
        its exception and the run's), and the future of the run, as :meth:`submit_run`.
        """
        stored: Future[RunRecord] = Future()
        run_id = uuid.uuid4().hex
        with self._lock:
            store = self.store  # None while stopped: the other way starts it again
            if store is None or not self._free_runner():
                return None
            assert self._runner is not None
            self._reserved = max(0, self._reserved - 1)
            future = self._runner.submit(self._store_and_execute, store, prepare, run_id, stored)
            self._active[run_id] = future
        future.add_done_callback(lambda _f: self._forget(run_id))
        return stored, future

    def _free_runner(self) -> bool:
        """Whether a runner thread is free (call with the lock held): runner threads run
        runs and plots, and runs about to start count too."""
        return len(self._active) + len(self._renders) + self._starting < self.settings.workers

    def _store_and_execute(
        self, store: RunStore, prepare: Callable[[], NewRun], run_id: str,
        stored: Future[RunRecord],
    ) -> FinishedRun | None:  # fmt: skip
        """:meth:`start_run`'s work on the runner thread: check the run, store it, run it."""
        try:
            new = prepare()
            record = store.create(new.scenario, new.options, new.name, new.n_units,
                                  result=new.initial, owner=new.owner, running=True,
                                  run_id=run_id)  # fmt: skip
        except BaseException as exc:
            stored.set_exception(exc)
            raise
        stored.set_result(record)
        return self._execute(run_id, new.job, running=True)

    def _forget(self, run_id: str) -> None:
        with self._lock:
            self._active.pop(run_id, None)

    def _execute(
        self, run_id: str, job: dict[str, Any], running: bool = False
    ) -> FinishedRun | None:
        """Run a stored run to its end; the outcome as stored (None when it was not: the
        run was deleted, the server stops, or the store failed)."""
        store = self.store
        pool = self.runs
        if store is None or pool is None:
            return None
        try:
            if not running and not store.mark_running(run_id):
                return None  # deleted before it started
        except StoreError as exc:
            self._lost(run_id, exc)
            return None
        # A local worker stores the outcome itself (the server would otherwise receive,
        # decode and encode it again: most of its own time per run); a Dask worker may be
        # on another machine, without the SQLite file, and hands it back.
        address = None if isinstance(pool, DaskPool) else store.address()
        if address is not None:
            job = {**job, "store": address, "run_id": run_id}
        try:
            outcome = pool.call(
                "simulation", job, timeout_s=hard_deadline(float(job["timeout_s"])),
                label=f"run {run_id}", setting=env_name("run_timeout_s"),
            )  # fmt: skip
        except Exception as exc:  # the pool itself failed
            log.error("run %s: %s: %s", run_id, type(exc).__name__, exc)
            outcome = {"error": {"kind": "internal", "message": "internal error", "detail": []}}
        if self._stopping:
            return None
        if "stored" in outcome:
            return outcome.get("finished")
        if "unstored" in outcome:
            self._lost(run_id, StoreError(outcome["unstored"]))
            return None
        finished = FinishedRun()
        try:
            if "error" in outcome:
                stored = store.finish(run_id, error=outcome["error"], public=finished)
            else:
                stored = store.finish(run_id, result=outcome["result"],
                                      trajectories=outcome["trajectories"], public=finished)  # fmt: skip
        except StoreError as exc:
            self._lost(run_id, exc)
            return None
        return finished if stored else None

    def render(self, run_id: str, kind: str, job: dict[str, Any]) -> Render | None:
        """The rendering of plot ``kind`` of a run, joined by this caller (call :meth:`leave`).

        One rendering per run and kind is in progress at a time: a second caller joins the
        first's. A new one takes a run slot (None when ``max_concurrent_runs`` are queued or
        running); it runs on the ``runs`` pool, stores its PNG when done, and is cancelled
        once every caller has left.
        """
        self.require_store()
        key = (run_id, kind)
        with self._lock:
            render = self._renders.get(key)
            if render is None:
                if self._taken() >= self.settings.max_concurrent_runs:
                    return None
                assert self._runner is not None
                render = Render(key, threading.Event())
                self._renders[key] = render
                render.future = self._runner.submit(self._render, render, job)
            render.waiters += 1
            return render

    def leave(self, render: Render) -> None:
        """A caller of :meth:`render` no longer waits; the last one cancels the rendering."""
        with self._lock:
            render.waiters -= 1
            if render.waiters > 0 or render.future.done():
                return
            render.cancel.set()
            if render.future.cancel():  # had not started: it gives its slot back now
                self._renders.pop(render.key, None)

    def _render(self, render: Render, job: dict[str, Any]) -> dict[str, Any]:
        run_id, kind = render.key
        try:
            pool, store = self.runs, self.store
            if pool is None or store is None:
                return _internal_error("the server stopped before the plot was rendered")
            outcome = pool.call(
                "plot", job, timeout_s=hard_deadline(self.settings.run_timeout_s),
                label=f"plot {kind} of run {run_id}", setting=env_name("run_timeout_s"),
                cancel=render.cancel,
            )  # fmt: skip
            if "png" in outcome:
                try:
                    store.save_plot(run_id, kind, outcome["png"])
                except StoreError as exc:
                    self.storage_failure(f"plot {kind} of run {run_id}", exc)
            return outcome
        finally:
            with self._lock:
                self._renders.pop(render.key, None)
