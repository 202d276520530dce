"""A JSON simulation body is checked by a request worker, not by the server.

``POST /v1/simulations`` of a JSON body without ``initial_run`` goes to
:func:`api.worker.prepare_simulation` (decode, validate, events, cost, the
equilibrium) and the run worker parses the body again; the server only reads
the bytes and stores the run. These tests hold that path to the one it
replaces (the server parsing the body itself, still taken by uploads and by
bodies that continue a run): the same stored run, the same 201 and 202, the
same 422 for every kind of bad input, nothing stored for a refusal. With
worker processes, the server's own JSON decoder and scenario parser are
replaced by ones that fail, and a run is still stored and simulated.
"""

from __future__ import annotations

import json
import pickle
import time
import warnings
from collections.abc import Callable
from typing import Any

import pytest

import api.inputs as inputs
import api.routes.simulations as simulations
import dispatch
from dispatch.result import jsonable

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient

FORBID_ERROR_LOGS = True
JSON = {"Content-Type": "application/json"}


def _seed_run(horizon_s: float = 60.0, samples: int = 101) -> dict[str, Any]:
    body = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
    return {**body, "simulation": {"horizon_s": horizon_s, "samples": samples}}


def _post(client: TestClient, body: dict[str, Any] | bytes) -> Any:
    content = body if isinstance(body, bytes) else json.dumps(body).encode()
    return client.post("/v1/simulations", content=content, headers=JSON)


class Jobs:
    """The request-worker jobs the server sent, and their kinds (wrapping the pool's
    ``call``; ``pool="runs"``: the run workers' jobs)."""

    def __init__(self, client: TestClient, monkeypatch: pytest.MonkeyPatch, pool: str = "requests"):
        self.kinds: list[str] = []
        self.jobs: list[dict[str, Any]] = []
        workers = getattr(client.app.state.runtime, pool)
        call = workers.call

        def counted(kind: str, job: dict[str, Any], **kw: Any) -> dict[str, Any]:
            self.kinds.append(kind)
            self.jobs.append(job)
            return call(kind, job, **kw)

        monkeypatch.setattr(workers, "call", counted)


def _old_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The server parses and checks the body itself, as before the request worker did."""
    monkeypatch.setattr(simulations, "_prepare_json", lambda *args: None)
    monkeypatch.setattr(simulations, "_checked_before", lambda *args: None)


def _market_holds(run: dict[str, Any], body: dict[str, Any]) -> None:
    """The stored equilibrium is the market's: outputs sum to the demand, within their
    limits, price p0 − a·Σp."""
    eq = run["equilibrium"]
    rows = {g["name"]: g for g in body["generators"]}
    total = sum(d["p_mw"] for d in eq["dispatch"])
    assert total == pytest.approx(sum(g["d"] for g in rows.values()), abs=1e-6)
    for d in eq["dispatch"]:
        assert rows[d["name"]]["p_min"] - 1e-9 <= d["p_mw"] <= rows[d["name"]]["p_max"] + 1e-9
    market = body["market"]
    assert eq["price"] == pytest.approx(market["p0"] - market["a"] * total, abs=1e-9)


#: What differs between two runs of the same body: who they are and when they ran.
_OWN = ("id", "created_at", "started_at", "finished_at", "links")


#: The solver's counts of work that depend on what the process ran before (its cache
#: of propagators), and its wall time.
_WORK = ("wall_time_s", "reused_propagators", "matrix_exponentials")


def _same_run(a: dict[str, Any], b: dict[str, Any]) -> None:
    """Two runs of one scenario alike, to the bit, but for their ids, times and the
    solver's work counts."""

    def kept(run: dict[str, Any]) -> dict[str, Any]:
        out = {k: v for k, v in run.items() if k not in _OWN}
        solver = {k: v for k, v in out["diagnostics"]["solver"].items() if k not in _WORK}
        return {**out, "diagnostics": {**out["diagnostics"], "solver": solver}}

    assert kept(a) == kept(b)


def test_a_new_body_is_checked_by_a_request_worker_and_stored_as_before(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    jobs = Jobs(client, monkeypatch)
    body = _seed_run()
    new = _post(client, body)
    assert new.status_code == 201, new.text
    assert jobs.kinds == ["prepare_simulation"]
    run = new.json()
    assert run["status"] == "succeeded" and run["converged"]
    _market_holds(run, body)
    # The final dispatch is the equilibrium's, recomputed from the outputs' sum.
    final = {d["name"]: d["p_mw"] for d in run["dispatch"]}
    assert sum(final.values()) == pytest.approx(sum(g["d"] for g in body["generators"]), abs=1e-3)
    with monkeypatch.context() as m:
        _old_path(m)
        old = _post(client, body)
    assert old.status_code == 201, old.text
    assert jobs.kinds == ["prepare_simulation", "equilibrium"]
    _same_run(new.json(), old.json())
    # As stored, read back: the scenario, the options and the trajectories alike.
    stored = [client.app.state.runtime.store.get(r.json()["id"]) for r in (new, old)]
    assert stored[0].scenario == stored[1].scenario
    assert stored[0].options == stored[1].options
    tables = [client.get(f"/v1/simulations/{r.json()['id']}/trajectories") for r in (new, old)]
    assert tables[0].status_code == 200 and tables[0].json()["rows"] == 6 * 101
    assert tables[0].json()["columns"] == tables[1].json()["columns"]
    assert client.get(f"/v1/simulations/{run['id']}").json() == run


def test_identical_bytes_are_checked_once(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client()
    jobs = Jobs(client, monkeypatch)
    body = _seed_run()
    runs = [_post(client, body) for _ in range(3)]
    assert [r.status_code for r in runs] == [201] * 3, [r.text for r in runs]
    assert jobs.kinds == ["prepare_simulation"]
    assert len({r.json()["id"] for r in runs}) == 3
    _same_run(runs[0].json(), runs[2].json())
    # Other bytes (one price intercept changed) are checked anew, and answered anew.
    dearer = {**body, "market": {**body["market"], "p0": body["market"]["p0"] + 1.0}}
    r = _post(client, dearer)
    assert r.status_code == 201 and jobs.kinds == ["prepare_simulation"] * 2
    _market_holds(r.json(), dearer)
    assert r.json()["equilibrium"]["price"] != runs[0].json()["equilibrium"]["price"]


def test_a_run_not_finished_within_wait_s_is_202_then_the_same_run(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client(wait_s=0.0)
    body = _seed_run(horizon_s=80.0, samples=201)
    answers = []
    for old in (False, True):
        with monkeypatch.context() as m:
            if old:
                _old_path(m)
            r = _post(client, body)
        assert r.status_code in (201, 202), r.text
        location = r.headers["location"]
        while r.json()["status"] not in ("succeeded", "failed"):
            time.sleep(0.05)  # a poll's pace, not a condition: the loop waits for the status
            r = client.get(location)
        assert r.json()["status"] == "succeeded", r.text
        answers.append(r.json())
    _same_run(*answers)


def _overloaded() -> bytes:
    """PGLib's 5-bus case with every branch rated 1 MW and its limits enforced: it loads,
    and its equilibrium is infeasible (a LineLimitError from the solver)."""
    case = dispatch.load_scenario("pglib_opf_case5_pjm", line_limits="enforce")
    body = json.loads(json.dumps(jsonable(case.to_dict())))
    for branch in body["grid"]["case"]["branch"]:
        branch[5:8] = [1.0, 1.0, 1.0]  # rate A, B, C in MW
    return json.dumps({**body, "simulation": {"horizon_s": 10.0, "samples": 11}}).encode()


def _variants(seed: dict[str, Any]) -> dict[str, bytes]:
    def body(**changes: Any) -> bytes:
        return json.dumps({**seed, **changes}).encode()

    rows = seed["generators"]
    # The key with an escape: only a JSON decoder sees it.
    escaped = body()[:-1] + b', "\\u0069nitial_run": "' + b"f" * 32 + b'"}'
    return {
        "json syntax": b'{"generators": [',
        "duplicate key": body()[:-1] + b', "name": "again"}',
        "lone surrogate": body(name="\ud800"),
        "not an object": b"[1, 2]",
        "table range": body(generators=[{**rows[0], "T_m": -1.0}, *rows[1:]]),
        "event outside the run": body(
            events=[{"time_s": 500, "unit": rows[0]["name"], "demand_mw": 30.0}]
        ),
        "event of no unit": body(events=[{"time_s": 5, "unit": "nobody", "demand_mw": 30.0}]),
        "horizon over the limit": body(simulation={"horizon_s": 1e9}),
        "demand beyond capacity": body(generators=[{**g, "p_max": g["p_min"] + 1.0} for g in rows]),
        "line ratings no dispatch meets": _overloaded(),
        "bad initial_run": body(initial_run=12),
        "no such initial_run": body(initial_run="f" * 32),
        "no such initial_run, escaped": escaped,
    }


@pytest.mark.parametrize(
    "settings", [{}, {"run_timeout_s": 0.001}, {"equilibrium_timeout_s": 1e-6}]
)
def test_every_refusal_is_the_same_422_and_nothing_is_stored(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch,
    settings: dict[str, Any],
) -> None:  # fmt: skip
    client = make_client(**settings)
    variants = _variants(_seed_run())
    if settings:  # a cost limit: the seed itself is refused
        variants = {"seed over a cost limit": json.dumps(_seed_run()).encode()}
    for what, content in variants.items():
        new = _post(client, content)
        with monkeypatch.context() as m:
            _old_path(m)
            old = _post(client, content)
        assert new.status_code == 422, (what, new.text)
        assert (new.status_code, new.json()) == (old.status_code, old.json()), what
        # Twice: a refusal is not kept.
        assert _post(client, content).json() == new.json(), what
    assert client.get("/v1/simulations").json()["count"] == 0


def test_a_body_that_continues_a_run_is_continued(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    first = _post(client, _seed_run())
    assert first.status_code == 201, first.text
    run_id = first.json()["id"]
    plain = _post(client, {**_seed_run(), "initial_run": run_id})
    # The key spelled with an escape: only a decoder sees it, the request worker's.
    escaped = _post(client, json.dumps(_seed_run()).encode()[:-1]
                    + f', "\\u0069nitial_run": "{run_id}"}}'.encode())  # fmt: skip
    for r in (plain, escaped):
        assert r.status_code == 201, r.text
        assert r.json()["status"] == "succeeded"
    assert plain.json()["dispatch"] == escaped.json()["dispatch"]
    stored = client.app.state.runtime.store.get(escaped.json()["id"])
    assert stored.options["initial_run"] == run_id


def test_jobs_carry_the_servers_limits_not_its_keys(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client(api_keys=["secret-key"], admin_keys=["admin-key"],
                         max_simulation_units=77, max_events=9)  # fmt: skip
    checks, runs = Jobs(client, monkeypatch), Jobs(client, monkeypatch, pool="runs")
    r = client.post("/v1/simulations", content=json.dumps(_seed_run()).encode(),
                    headers={**JSON, "X-API-Key": "secret-key"})  # fmt: skip
    assert r.status_code == 201, r.text
    assert checks.kinds == ["prepare_simulation"] and runs.kinds == ["simulation"]
    for job in (checks.jobs[0], runs.jobs[0]):
        sent = job["settings"]
        assert (sent.max_simulation_units, sent.max_events) == (77, 9)
        assert not sent.keys() and sent.api_key is None and sent.database_url is None
    # A run worker may be on another machine: nothing of the keys is in its job's bytes.
    assert b"secret-key" not in pickle.dumps(runs.jobs[0])
    assert b"admin-key" not in pickle.dumps(runs.jobs[0])


def test_with_worker_processes_the_server_neither_decodes_nor_parses(
    workers: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the server process decoded or parsed a JSON body")

    monkeypatch.setattr(inputs, "loads", refuse)
    monkeypatch.setattr(inputs, "_from_json", refuse)
    body = _seed_run()
    r = _post(workers, body)
    assert r.status_code == 201, r.text
    assert r.json()["status"] == "succeeded" and r.json()["converged"]
    _market_holds(r.json(), body)
    bad = _post(workers, _variants(body)["event outside the run"])
    assert bad.status_code == 422
    assert "lies outside the run" in bad.json()["detail"][0]["msg"]
