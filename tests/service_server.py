"""The real server in a subprocess, for the service's end-to-end tests.

:class:`Server` starts ``dispatch serve`` on 127.0.0.1 on a free port with its
data directory in a temporary folder and its log in a file, waits (bounded)
until ``/health`` answers, and stops it (SIGTERM, then SIGKILL) on exit. The
worker processes are found as the server's children in ``/proc``.

Tests synchronise on events, never on how fast the machine is: a run is held
"running" for as long as a test needs by stopping its worker (:func:`held`,
SIGSTOP until released with SIGCONT), and every wait polls a condition. The
bounds on those waits (:data:`HANG_GUARD_S`) only stop a test that would hang;
no test asserts how long anything took.

When the tests run as root, ``unprivileged=True`` starts the server without
the capabilities that let root ignore file permissions (``setpriv``), so that a
directory made read-only with ``chmod`` is read-only for the server too, as it
is for any other user.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
SERVE = [sys.executable, "-c", "import sys; from api.cli import main; sys.exit(main())",
         "serve"]  # fmt: skip
#: How long a wait may poll before the test gives up as hung (s): far beyond any
#: honest wait on a loaded machine, and never a claim about speed.
HANG_GUARD_S = 900.0
UNPRIVILEGED = ["setpriv", "--inh-caps=-all",
                "--bounding-set=-dac_override,-dac_read_search,-fowner"]  # fmt: skip


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def can_drop_privileges() -> bool:
    """Whether a read-only directory can be made read-only for the server."""
    return os.geteuid() != 0 or shutil.which("setpriv") is not None


def children(pid: int) -> list[int]:
    """Direct children of a process (Linux ``/proc``)."""
    out: list[int] = []
    task_dir = Path(f"/proc/{pid}/task")
    try:
        tasks = list(task_dir.iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            continue
    return sorted(set(out))


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids: list[int], timeout: float = HANG_GUARD_S) -> list[int]:
    """Wait (bounded) until none of ``pids`` is alive; those still alive."""
    deadline = time.monotonic() + timeout
    while True:
        left = [p for p in pids if alive(p)]
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.1)


def settings_env(data_dir: Path, **settings: Any) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DISPATCH_")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["DISPATCH_DATA_DIR"] = str(data_dir)
    # One request worker unless a test asks for more: each worker process costs a few
    # seconds of CPU to start, and the tests start many servers.
    settings = {"request_workers": 1, **settings}
    for key, value in settings.items():
        env[f"DISPATCH_{key.upper()}"] = str(value)
    return env


class Server:
    """One ``dispatch serve`` subprocess (use :func:`serve`)."""

    def __init__(self, proc: subprocess.Popen[bytes], base: str, log: Path):
        self.proc = proc
        self.base = base
        self.log = log

    @property
    def pid(self) -> int:
        return int(self.proc.pid)

    def workers(self) -> list[int]:
        """The worker processes (the server's children running ``api.worker``)."""
        return [p for p in children(self.pid) if "api.worker" in cmdline(p)]

    def worker(self, label: str) -> int:
        """The pid of the worker ``label`` (``"runs-0"``, ``"requests-0"``)."""
        found = [p for p in self.workers() if cmdline(p).split()[-1] == label]
        assert len(found) == 1, (label, [cmdline(p) for p in self.workers()])
        return found[0]

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=kwargs.pop("timeout", 60), **kwargs)

    def text(self) -> str:
        return self.log.read_text(errors="replace")


def start(
    data_dir: Path, log: Path, *, unprivileged: bool = False, extra: list[str] | None = None,
    **settings: Any,
) -> subprocess.Popen[bytes]:  # fmt: skip
    """Start ``dispatch serve`` (not waiting for it); its output is appended to ``log``."""
    port = settings.pop("port", None) or free_port()
    env = settings_env(data_dir, **settings)
    prefix = UNPRIVILEGED if unprivileged and os.geteuid() == 0 else []
    address = ["--host", "127.0.0.1", "--port", str(port)]
    with log.open("ab") as out:
        return subprocess.Popen(
            [*prefix, *SERVE, *address, *(extra or [])], cwd=ROOT, env=env, stdout=out,
            stderr=subprocess.STDOUT,
        )  # fmt: skip


@contextmanager
def serve(
    data_dir: Path, log: Path, *, unprivileged: bool = False, startup_s: float = HANG_GUARD_S,
    **settings: Any,
) -> Iterator[Server]:  # fmt: skip
    """The server, started and healthy; stopped (and its workers checked gone) on exit."""
    port = free_port()
    proc = start(data_dir, log, unprivileged=unprivileged, port=port, **settings)
    base = f"http://127.0.0.1:{port}"
    server = Server(proc, base, log)
    try:
        deadline = time.monotonic() + startup_s
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"the server exited with {proc.returncode}:\n{server.text()}")
            try:
                if httpx.get(f"{base}/health", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"the server did not start:\n{server.text()}")
            time.sleep(0.1)
        yield server
    finally:
        workers = children(proc.pid)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=HANG_GUARD_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        left = wait_gone(workers)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        assert not left, f"processes left behind: {[cmdline(p) for p in left]}"


def wait_status(
    http: httpx.Client, location: str, statuses: tuple[str, ...], timeout: float = HANG_GUARD_S
) -> dict[str, Any]:
    """Poll a run (bounded) until its status is one of ``statuses``."""
    deadline = time.monotonic() + timeout
    while True:
        r = http.get(location)
        run = r.json() if r.status_code == 200 else {"status": f"http {r.status_code}"}
        if run.get("status") in statuses or time.monotonic() > deadline:
            return run
        time.sleep(0.1)


def wait_for(predicate: Callable[[], bool], timeout: float = HANG_GUARD_S) -> bool:
    """Poll ``predicate`` until it holds (True), or give up as hung after ``timeout`` (False)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def stopped(pid: int) -> bool:
    """Whether a process is stopped by a signal (state T in ``/proc``)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"
    except OSError:
        return False


@contextmanager
def held(pids: list[int]) -> Iterator[list[int]]:
    """Stop processes (SIGSTOP) until the block ends, then let the living go on (SIGCONT).

    A worker held this way keeps the job it was sent, unfinished, however fast
    the machine: the run stays "running" until the test releases it. Hold only
    workers that have answered a job: one stopped while it boots has not yet
    asked to die with the server, and would outlive it.
    """
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    assert wait_for(lambda: all(stopped(p) or not alive(p) for p in pids)), pids
    try:
        yield pids
    finally:
        for pid in pids:
            if alive(pid):
                os.kill(pid, signal.SIGCONT)
