"""A run of bytes checked before is handed to a free runner thread, which stores and runs it.

``POST /v1/simulations`` of JSON bytes whose identical copy a request worker checked
before (:func:`api.routes.simulations._checked_before`) is checked against the limits
on the event loop and handed to a free runner thread (:meth:`api.runtime.Runtime.start_run`),
which stores the run as running and runs it: no other thread takes part. These tests
check that such a run is the one the other path stores, that the other path still
takes the run when no runner is free, and that a run its runner cannot store is
answered 503, stores nothing and gives its slot back.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from typing import Any

import pytest

import api.routes.simulations as simulations
import dispatch
from api.store import RunStore, StoreError

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient

SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
BODY = json.dumps({**SEED, "simulation": {"horizon_s": 60.0, "samples": 61}}).encode()
JSON = {"Content-Type": "application/json"}


class Handovers:
    """What ``POST /v1/simulations`` did: the runs handed to a runner (``start_run``'s
    answers) and the calls sent to the thread pool, by function name."""

    def __init__(self, client: TestClient, monkeypatch: pytest.MonkeyPatch):
        self.started: list[Any] = []
        self.threads: list[str] = []
        runtime = client.app.state.runtime
        start, to_thread = runtime.start_run, simulations.run_in_threadpool

        def started(new: Any) -> Any:
            self.started.append(start(new))
            return self.started[-1]

        async def threaded(fn: Callable[..., Any], *args: Any) -> Any:
            self.threads.append(getattr(fn, "__name__", repr(fn)))
            return await to_thread(fn, *args)

        monkeypatch.setattr(runtime, "start_run", started)
        monkeypatch.setattr(simulations, "run_in_threadpool", threaded)


def _post(client: TestClient) -> Any:
    return client.post("/v1/simulations", content=BODY, headers=JSON)


def _mine(run: dict[str, Any]) -> dict[str, Any]:
    """A run but for who it is, when it ran and the solver's counts of work that depend
    on what its process ran before (its cache of propagators)."""
    own = ("id", "created_at", "started_at", "finished_at", "links")
    out = {k: v for k, v in run.items() if k not in own}
    for work in ("wall_time_s", "reused_propagators", "matrix_exponentials"):
        out["diagnostics"]["solver"].pop(work)
    return out


def test_checked_bytes_are_stored_and_run_by_a_free_runner(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    seen = Handovers(client, monkeypatch)
    first = _post(client)
    assert first.status_code == 201, first.text
    assert seen.started == [] and seen.threads == ["_prepare"]  # checked by a request worker
    again = _post(client)
    assert again.status_code == 201, again.text
    assert len(seen.started) == 1 and seen.started[0] is not None
    assert seen.threads == ["_prepare"]  # nothing more went to the thread pool
    run = again.json()
    assert run["status"] == "succeeded" and again.headers["location"] == run["links"]["self"]
    assert _mine(run) == _mine(first.json())
    stored = client.app.state.runtime.store.get(run["id"])
    assert stored is not None and stored.status == "succeeded"
    assert stored.started_at == stored.created_at  # stored running, by the runner
    assert client.get(run["links"]["self"]).content == again.content


def test_with_no_free_runner_the_run_is_stored_queued_first(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    runtime = client.app.state.runtime
    assert _post(client).status_code == 201
    seen = Handovers(client, monkeypatch)
    # Every runner taken: the run is stored queued, from a thread, and marked running
    # when a runner takes it.
    monkeypatch.setattr(runtime, "_free_runner", lambda: False)
    r = _post(client)
    assert r.status_code == 201, r.text
    assert seen.started == [None] and seen.threads == ["submit_run"]
    stored = runtime.store.get(r.json()["id"])
    assert stored is not None and stored.status == "succeeded"
    assert stored.started_at is not None and stored.started_at > stored.created_at


def test_a_run_its_runner_cannot_store_is_503_and_gives_its_slot_back(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client(max_concurrent_runs=1)
    runtime = client.app.state.runtime
    assert _post(client).status_code == 201
    seen = Handovers(client, monkeypatch)

    def full(*args: Any, **kwargs: Any) -> Any:
        raise StoreError("database or disk is full")

    with monkeypatch.context() as m:
        m.setattr(RunStore, "create", full)
        r = _post(client)
    assert len(seen.started) == 1 and seen.started[0] is not None  # the runner's failure
    assert r.status_code == 503, r.text
    assert r.json()["detail"] == "the run store is unavailable: database or disk is full"
    assert "retry-after" in r.headers
    assert client.get("/v1/simulations").json()["count"] == 1  # nothing was stored
    assert runtime.active_runs == 0 and runtime.storage_errors == 1
    # The one slot is free again: the next run is not refused with 429.
    r = _post(client)
    assert r.status_code == 201, r.text
    assert client.get("/v1/simulations").json()["count"] == 2
