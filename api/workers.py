"""Worker pools: where every computation of the service runs.

:class:`ProcessPool` keeps a fixed number of worker processes (``python -c
"… api.worker.serve(…)"``), each connected to the server by its own socket
pair and running one job at a time. A job is sent to an idle worker and its
answer awaited with a deadline (when callers wait for a worker, the caller that
frees one sends the first waiting caller's job itself: the worker would otherwise
stay idle until the woken caller's thread gets the interpreter); so

* a worker that dies (killed, crashed, out of memory) fails only the job it
  held: that worker is replaced, the others carry on;
* a job that passes its deadline is stopped by killing its worker, which is
  then replaced;
* workers cap their own memory (``RLIMIT_AS``) and exit when the server dies
  (see :func:`api.worker.serve`); no other process (no resource tracker, no
  manager) is involved.

Workers are started (and restarted) by one long-lived thread of the pool, the
thread their parent-death signal is tied to. :class:`InlinePool` runs jobs in
the calling thread instead: no isolation and no hard deadline, for tests and
single-user embedding (``executor="thread"``).
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from . import worker

__all__ = ["InlinePool", "PoolBusy", "ProcessPool"]

log = logging.getLogger("api")

#: How long a new worker may take to import the numerical stack, in s.
STARTUP_TIMEOUT_S = 120.0
#: Threads of the numerical libraries per worker: one, so that workers share the cores.
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
_BOOT = "import sys; from api.worker import serve; serve(sys.argv[1:])"


class PoolBusy(Exception):
    """No worker became free in time."""


def _busy(name: str, wait_s: float | None) -> str:
    setting = "DISPATCH_WORKERS" if name == "runs" else "DISPATCH_REQUEST_WORKERS"
    return f"no {name} worker became free within {wait_s:g} s (raise {setting})"


def _died(returncode: int | None) -> str:
    if returncode is None:
        return "stopped answering"
    if returncode < 0:
        try:
            return f"was killed by signal {signal.Signals(-returncode).name}"
        except ValueError:
            return f"was killed by signal {-returncode}"
    return f"exited with status {returncode}"


def _internal(message: str, kind: str = "internal") -> dict[str, Any]:
    return {"error": {"kind": kind, "message": message, "detail": []}}


@dataclass(eq=False)
class _Turn:
    """A caller waiting for a worker, with its message: the caller that frees a worker
    sends the message of the first waiting caller itself and hands it the worker (the
    worker would otherwise wait for the woken caller's thread to get the interpreter)."""

    message: tuple[Any, ...]
    handed: threading.Event = field(default_factory=threading.Event)
    worker: _Worker | None = None  # None once handed: the pool stopped
    sent: bool = False
    error: OSError | None = None  # the message could not be sent


@dataclass(eq=False)
class _Worker:
    slot: int
    proc: subprocess.Popen[bytes]
    conn: Connection
    ready: bool = False
    baseline_bytes: int = 0
    started: float = field(default_factory=time.monotonic)

    @property
    def pid(self) -> int:
        return int(self.proc.pid)


class ProcessPool:
    """A fixed set of worker processes, one job each at a time.

    Parameters
    ----------
    name : str
        For log lines (``"runs"``, ``"requests"``).
    size : int
        Number of worker processes.
    memory_mb : int
        Address-space limit of each worker, in MiB (0: none).
    """

    def __init__(self, name: str, size: int, memory_mb: int):
        self.name = name
        self.size = size
        self.memory_mb = memory_mb
        self._idle: deque[_Worker] = deque()  # under _lock, as _turns
        self._turns: deque[_Turn] = deque()  # callers waiting for a worker, first first
        self._workers: dict[int, _Worker] = {}
        self._lock = threading.Lock()
        self._stopping = False
        self._spawner = ThreadPoolExecutor(1, thread_name_prefix=f"dispatch-{name}-spawn")
        self.baseline_bytes = 0
        self.restarts = 0
        self._settings: tuple[Any, bytes] | None = None  # the last job's, pickled (_message)

    # -- life cycle -------------------------------------------------------------------
    def start(self, wait: bool = False) -> ProcessPool:
        """Start the workers; with ``wait``, return once each has said it is ready.

        Raises ``RuntimeError`` with one line when a worker cannot start (it exited, or
        did not answer within :data:`STARTUP_TIMEOUT_S`); the pool is stopped then.
        """
        workers = [self._spawn(slot) for slot in range(self.size)]
        if wait:
            for w in workers:
                try:
                    self._await_ready(w)
                except (EOFError, OSError, TimeoutError, RuntimeError) as exc:
                    code = w.proc.poll()
                    why = _died(code if code is not None else _wait(w)) if isinstance(
                        exc, (EOFError, OSError)) else str(exc)  # fmt: skip
                    self.stop()
                    raise RuntimeError(
                        f"worker {self.name}-{w.slot} (pid {w.pid}) {why} before it was ready"
                    ) from None
        for w in workers:
            self._release(w)
        return self

    def _spawn(self, slot: int) -> _Worker:
        """Start the worker of ``slot`` from the pool's own long-lived thread."""
        return self._spawner.submit(self._start_process, slot).result()

    def _start_process(self, slot: int) -> _Worker:
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        for key in _THREAD_ENV:
            env.setdefault(key, "1")
        label = f"{self.name}-{slot}"
        try:
            proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, str(theirs.fileno()), str(os.getpid()),
                 str(self.memory_mb), label],
                pass_fds=(theirs.fileno(),),
                env=env,
                stdin=subprocess.DEVNULL,
            )  # fmt: skip
        finally:
            theirs.close()
        conn = Connection(ours.detach())
        w = _Worker(slot, proc, conn)
        with self._lock:
            self._workers[slot] = w
        return w

    def stop(self) -> None:
        """Stop every worker (a job in progress is abandoned)."""
        with self._lock:
            self._stopping = True
            workers = list(self._workers.values())
            self._workers.clear()
        for w in workers:
            try:
                w.conn.close()
            except OSError:
                pass
            if w.proc.poll() is None:
                w.proc.terminate()
        deadline = time.monotonic() + 5.0
        for w in workers:
            try:
                w.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait(timeout=5.0)
        self._spawner.shutdown(wait=True)
        with self._lock:
            waiting = list(self._turns)
            self._turns.clear()
            self._idle.clear()
        for turn in waiting:  # every caller still waiting for a worker: none comes
            turn.handed.set()

    @property
    def pids(self) -> list[int]:
        with self._lock:
            return [w.pid for w in self._workers.values()]

    # -- jobs -------------------------------------------------------------------------
    def _acquire(self, message: tuple[Any, ...], wait_s: float | None) -> _Turn:
        """A free worker for ``message`` (in the turn; None once the pool stopped),
        perhaps with the message sent already. Raises :class:`PoolBusy` when none is
        free within ``wait_s``."""
        turn = _Turn(message)
        with self._lock:
            if self._stopping:
                return turn
            if self._idle:
                turn.worker = self._idle.popleft()
                return turn
            self._turns.append(turn)
        if not turn.handed.wait(wait_s):
            with self._lock:
                if turn in self._turns:
                    self._turns.remove(turn)
                    raise PoolBusy(_busy(self.name, wait_s))
            turn.handed.wait()  # handed over meanwhile
        return turn

    def _release(self, w: _Worker) -> None:
        """``w`` is free: the first waiting caller's (its message sent here), else idle."""
        with self._lock:
            if self._stopping:
                return
            if not self._turns:
                self._idle.append(w)
                return
            turn = self._turns.popleft()
        if w.ready:  # else the caller waits for it to start, then sends
            try:
                w.conn.send(turn.message)
                turn.sent = True
            except OSError as exc:
                turn.error = exc
        turn.worker = w
        turn.handed.set()

    def _await_ready(self, w: _Worker) -> None:
        remaining = STARTUP_TIMEOUT_S - (time.monotonic() - w.started)
        if not w.conn.poll(max(0.0, remaining)):
            raise TimeoutError(f"the worker did not start within {STARTUP_TIMEOUT_S:g} s")
        hello = w.conn.recv()
        if not (isinstance(hello, tuple) and hello and hello[0] == "ready"):
            raise RuntimeError(f"unexpected first message from the worker: {hello!r:.80}")
        w.ready = True
        w.baseline_bytes = int(hello[2])
        self.baseline_bytes = max(self.baseline_bytes, w.baseline_bytes)

    def _replace(self, w: _Worker, why: str, label: str) -> _Worker | None:
        """Kill ``w`` (if still running), log why, and start its successor."""
        if w.proc.poll() is None:
            w.proc.kill()
        try:
            w.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            pass
        try:
            w.conn.close()
        except OSError:
            pass
        with self._lock:
            stopping = self._stopping
            if self._workers.get(w.slot) is w:
                del self._workers[w.slot]
        if stopping:
            return None
        try:
            successor = self._spawn(w.slot)
        except Exception as exc:
            log.error(
                "worker %s-%d (pid %d) %s during %s; it could not be restarted: %s: %s",
                self.name, w.slot, w.pid, why, label, type(exc).__name__, exc,
            )  # fmt: skip
            return None
        self.restarts += 1
        log.error(
            "worker %s-%d (pid %d) %s during %s; restarted as pid %d",
            self.name, w.slot, w.pid, why, label, successor.pid,
        )  # fmt: skip
        return successor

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
        """Run one job on a free worker; its answer, or ``{"error"}`` for a timeout or a death.

        ``setting`` names what raises ``timeout_s``, for the message. Setting ``cancel``
        stops the job (its worker is replaced). Raises :class:`PoolBusy` when no worker
        is free within ``wait_s``.
        """
        message, self._settings = _message(kind, job, self._settings)
        turn = self._acquire(message, wait_s)
        w = turn.worker
        if w is None or self._stopping:
            return _internal("the server stopped before the job started")
        back: _Worker | None = w
        try:
            try:
                if turn.error is not None:
                    raise turn.error
                if not turn.sent:
                    if not w.ready:
                        self._await_ready(w)
                    w.conn.send(message)
                finished = _answer(w.conn, timeout_s, cancel)
                if finished:
                    return dict(w.conn.recv())
                if cancel is not None and cancel.is_set() and not self._stopping:
                    back = self._replace(w, "was stopped: nobody waits for its job", label)
                    return _internal("the job was cancelled: nobody waits for it", "cancelled")
            except (EOFError, OSError, TimeoutError, RuntimeError) as exc:
                if self._stopping:
                    back = None
                    return _internal("the server stopped during the job")
                code = w.proc.poll()
                detail = _died(code if code is not None else _wait(w))
                if isinstance(exc, (TimeoutError, RuntimeError)):
                    detail = f"failed to start ({exc})"
                back = self._replace(w, detail, label)
                return _internal(f"the worker process running this job {detail}", "worker")
            if self._stopping:
                back = None
                return _internal("the server stopped during the job")
            back = self._replace(w, f"exceeded the time limit of {timeout_s:g} s", label)
            hint = f" (raise {setting})" if setting else ""
            return {
                "error": {
                    "kind": "timeout",
                    "message": f"the job exceeded the time limit of {timeout_s:g} s and was "
                    f"stopped{hint}",
                    "detail": [],
                }
            }
        finally:
            if back is not None and not self._stopping:
                self._release(back)


def _message(
    kind: str, job: dict[str, Any], known: tuple[Any, bytes] | None = None
) -> tuple[tuple[Any, ...], tuple[Any, bytes] | None]:
    """``(kind, job)`` as a worker receives it (:func:`api.worker.serve`), and the
    settings pickled for it.

    A job's ``settings``, the same object for every job of a server, travel apart as
    their pickle, which the worker loads only when it differs from the last one
    (loading them was most of the cost of receiving a small job). ``known`` is the
    ``(settings, pickle)`` of an earlier message: its pickle is sent again when the job
    carries that very object (settings are not changed once made), else they are
    pickled anew.
    """
    settings = job.get("settings")
    if settings is None:
        return (kind, job), known
    if known is None or known[0] is not settings:
        known = (settings, pickle.dumps(settings, protocol=pickle.HIGHEST_PROTOCOL))
    rest = {key: value for key, value in job.items() if key != "settings"}
    return (kind, rest, known[1]), known


#: How often a job's wait looks at its cancel event, in s.
_CANCEL_POLL_S = 0.25


def _answer(conn: Connection, timeout_s: float, cancel: threading.Event | None) -> bool:
    """Whether the worker answered within ``timeout_s`` (False early once ``cancel`` is set)."""
    if cancel is None:
        return bool(conn.poll(timeout_s))
    deadline = time.monotonic() + timeout_s
    while not cancel.is_set():
        left = deadline - time.monotonic()
        if left <= 0:
            return bool(conn.poll(0))
        if conn.poll(min(left, _CANCEL_POLL_S)):
            return True
    return False


def _wait(w: _Worker) -> int | None:
    try:
        return w.proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        return None


class InlinePool:
    """Jobs run in the calling thread: no isolation, deadlines only where the job checks them."""

    def __init__(self, name: str, size: int):
        self.name = name
        self.size = size
        self.baseline_bytes = 0
        self.restarts = 0
        self._slots = threading.BoundedSemaphore(size)

    def start(self) -> InlinePool:
        return self

    def stop(self) -> None:
        return None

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
        if not self._slots.acquire(timeout=wait_s):
            raise PoolBusy(_busy(self.name, wait_s))
        try:
            if cancel is not None and cancel.is_set():  # a job in progress runs to its end
                return _internal("the job was cancelled: nobody waits for it", "cancelled")
            fn: Callable[[dict[str, Any]], dict[str, Any]] = worker.JOBS[kind]
            return fn(job)
        finally:
            self._slots.release()
