"""A new run is handed to a free runner thread, which checks, stores and runs it.

``POST /v1/simulations`` hands its run to a free runner thread
(:meth:`api.runtime.Runtime.start_run`), which checks it (by a request worker for a
new JSON body; bytes checked before have only their costs checked, on the event
loop), stores it as running and runs it: no other thread takes part. These tests
check that such runs are the ones the other path stores (a thread of the pool checks
and stores the run, queued, when no runner is free), that a check failing on the
runner is the same 422 and a store failing there 503, and that either gives back its
run slot and its place among the requests being checked.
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
    answers), the calls sent to the thread pool, by function name, and the kinds of the
    jobs sent to the request workers."""

    def __init__(self, client: TestClient, monkeypatch: pytest.MonkeyPatch):
        self.started: list[Any] = []
        self.threads: list[str] = []
        self.checks: list[str] = []
        runtime = client.app.state.runtime
        start, to_thread, call = (
            runtime.start_run,
            simulations.run_in_threadpool,
            runtime.requests.call,
        )

        def started(prepare: Any) -> Any:
            self.started.append(start(prepare))
            return self.started[-1]

        def checked(kind: str, job: dict[str, Any], **kw: Any) -> dict[str, Any]:
            self.checks.append(kind)
            return call(kind, job, **kw)

        async def threaded(fn: Callable[..., Any], *args: Any) -> Any:
            self.threads.append(getattr(fn, "__name__", repr(fn)))
            return await to_thread(fn, *args)

        monkeypatch.setattr(runtime, "start_run", started)
        monkeypatch.setattr(runtime.requests, "call", checked)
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


def test_a_free_runner_checks_stores_and_runs_the_run(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    seen = Handovers(client, monkeypatch)
    first = _post(client)
    assert first.status_code == 201, first.text
    # A new body: checked by a request worker, from the runner thread.
    assert len(seen.started) == 1 and seen.started[0] is not None and seen.threads == []
    assert seen.checks == ["prepare_simulation"]
    again = _post(client)
    assert again.status_code == 201, again.text
    # The same bytes: checked before, only their costs checked again.
    assert len(seen.started) == 2 and seen.started[1] is not None and seen.threads == []
    assert seen.checks == ["prepare_simulation"]
    run = again.json()
    assert run["status"] == "succeeded" and again.headers["location"] == run["links"]["self"]
    assert _mine(run) == _mine(first.json())
    for answer in (first, again):
        stored = client.app.state.runtime.store.get(answer.json()["id"])
        assert stored is not None and stored.status == "succeeded"
        assert stored.started_at == stored.created_at  # stored running, by the runner
        assert client.get(answer.headers["location"]).content == answer.content


def test_with_no_free_runner_the_run_is_stored_queued_first(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    runtime = client.app.state.runtime
    seen = Handovers(client, monkeypatch)
    # Every runner taken: the run is checked and stored queued in a thread of the pool,
    # and marked running when a runner takes it; a new body and the same bytes again.
    monkeypatch.setattr(runtime, "_free_runner", lambda: False)
    marked: list[str] = []
    mark_running = RunStore.mark_running

    def marking(store: RunStore, run_id: str) -> bool:
        marked.append(run_id)
        return mark_running(store, run_id)

    monkeypatch.setattr(RunStore, "mark_running", marking)
    answers = [_post(client), _post(client)]
    assert [r.status_code for r in answers] == [201, 201], [r.text for r in answers]
    assert seen.started == [None, None] and seen.threads == ["<lambda>", "submit_run"]
    assert seen.checks == ["prepare_simulation"]
    assert marked == [r.json()["id"] for r in answers]  # stored queued, then marked
    for r in answers:
        stored = runtime.store.get(r.json()["id"])
        assert stored is not None and stored.status == "succeeded"
        assert stored.started_at is not None and stored.started_at > stored.created_at
    assert _mine(answers[0].json()) == _mine(answers[1].json())


def test_a_check_that_fails_on_the_runner_is_422_and_gives_back_what_it_held(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    # One run slot, one place for a check and none to wait for one: a slot or a place
    # not given back would refuse what follows with 429.
    client = make_client(max_concurrent_runs=1, max_concurrent_requests=1, max_queued_requests=0)
    seen = Handovers(client, monkeypatch)
    rows = SEED["generators"]
    bad = {**SEED, "generators": [{**rows[0], "T_m": -1.0}, *rows[1:]]}
    r = client.post("/v1/simulations", json=bad)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][:3] == ["body", "generators", 0], r.json()
    assert len(seen.started) == 1 and seen.started[0] is not None  # checked on the runner
    assert client.get("/v1/simulations").json()["count"] == 0  # nothing was stored
    assert client.post("/v1/equilibrium", json=SEED).status_code == 200
    assert _post(client).status_code == 201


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
