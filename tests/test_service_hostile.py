"""The service against a hostile client: each finding of the service review, reproduced.

Every test here failed on the code before its fix. Runs are stored directly
(synthetic trajectories of the size the limits allow) where the finding is
about reading them, so that no test waits for a long simulation.
"""

from __future__ import annotations

import asyncio
import csv
import io
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import tracemalloc
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from service_server import ROOT, held, serve, settings_env, wait_for, wait_status

import dispatch
from api import inputs, worker
from api.main import create_app
from api.results import encode_trajectories
from api.runtime import Runtime
from api.settings import Settings
from api.store import RunStore, StoreError
from api.workers import ProcessPool

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient


def table(
    units: int, samples: int, variables: tuple[str, ...] = ("P_mw", "y_mw", "mu")
) -> pd.DataFrame:
    """Tidy trajectories (time-major, one row per sample and unit) of made-up values
    (multiples of 1/64, so that they compress quickly)."""
    rng = np.random.default_rng(7)
    n = units * samples
    data: dict[str, Any] = {
        "time_s": np.repeat(np.linspace(0.0, 100.0, samples), units),
        "unit": np.tile(np.array([f"G{k}" for k in range(units)], dtype=object), samples),
    }
    for name in variables:
        data[name] = np.round(rng.standard_normal(n) * 64.0) / 64.0
    return pd.DataFrame(data)


def stored_run(client: TestClient, frame: pd.DataFrame) -> str:
    store = client.app.state.runtime.store
    units = frame["unit"].nunique()
    record = store.create({}, {}, "stored", units)
    store.finish(record.id, result={"converged": True}, trajectories=encode_trajectories(frame))
    return record.id


# -- 1. trajectory reads: pages from storage, bounded memory, stopped with the client ----
@pytest.fixture(scope="module")
def big() -> pd.DataFrame:
    return table(100, 20_001)


def test_a_page_of_a_long_run_reads_a_few_blocks_not_the_table(
    make_client: Callable[..., TestClient], big: pd.DataFrame
) -> None:
    client = make_client()
    run_id = stored_run(client, big)
    url = f"/v1/simulations/{run_id}/trajectories"
    full_bytes = int(big.memory_usage(deep=False).sum())
    answers: list[dict[str, Any]] = []

    def read(k: int) -> None:
        answers.append(client.get(url, params={"offset": 2_000 * k, "limit": 100}).json())

    threads = [threading.Thread(target=read, args=(k,)) for k in range(8)]
    tracemalloc.start()
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Before, each read decoded the whole table: 8 x 80 MB here (7 GB with every column).
    # Now each holds a block or two of its columns (about 2.5 MB measured).
    assert peak < full_bytes / 2, (peak, full_bytes)
    assert len(answers) == 8
    for page in answers:
        start = page["offset"]
        expected = big.iloc[start * 100 : (start + 100) * 100].reset_index(drop=True)
        assert page["rows"] == 10_000 and page["samples"] == 100
        assert page["next_offset"] == start + 100 and page["total_samples"] == 20_001
        got = pd.DataFrame(page["columns"])
        pd.testing.assert_frame_equal(got, expected, check_dtype=False)


def test_filters_pages_and_csv_equal_the_table(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    frame = table(7, 30_001)  # several blocks, samples straddling them
    url = f"/v1/simulations/{stored_run(client, frame)}/trajectories"
    params = {"unit": ["G5", "G2"], "variable": ["mu"], "every": 3, "offset": 4_000, "limit": 6_000}
    page = client.get(url, params=params).json()
    times = np.linspace(0.0, 100.0, 30_001)
    chosen = np.union1d(np.arange(30_001)[::3], [30_000])[4_000:10_000]
    expected = frame[frame["time_s"].isin(times[chosen]) & frame["unit"].isin(["G2", "G5"])]
    expected = expected[["time_s", "unit", "mu"]].reset_index(drop=True)
    assert page["units"] == ["G2", "G5"] and page["rows"] == len(expected) == 12_000
    pd.testing.assert_frame_equal(pd.DataFrame(page["columns"]), expected, check_dtype=False)
    csv = client.get(url, params={**params, "format": "csv"})
    assert csv.headers["x-next-offset"] == str(page["next_offset"])
    pd.testing.assert_frame_equal(pd.read_csv(io.StringIO(csv.text)), expected, check_dtype=False)
    everything = pd.read_csv(io.StringIO(client.get(url, params={"format": "csv"}).text))
    pd.testing.assert_frame_equal(everything, frame, check_dtype=False)


def test_a_stream_stops_when_its_client_leaves(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    frame = table(100, 5_001)  # 16 blocks of each column
    run_id = stored_run(client, frame)
    store = client.app.state.runtime.store
    fetched: list[int] = []
    read_block = store.trajectory_block

    def counting(seq: int, block: int, columns: list[int]) -> dict[int, bytes]:
        fetched.append(block)
        return read_block(seq, block, columns)

    store.trajectory_block = counting  # type: ignore[method-assign]
    path = f"/v1/simulations/{run_id}/trajectories"
    bodies = 0
    gone = asyncio.Event()

    async def receive() -> dict[str, Any]:
        await gone.wait()
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        nonlocal bodies
        if message["type"] == "http.response.body" and message.get("body"):
            bodies += 1
            if bodies == 2:  # the header and the first block: the client leaves
                gone.set()

    scope = {
        "type": "http", "asgi": {"version": "3.0", "spec_version": "2.3"}, "http_version": "1.1",
        "method": "GET", "scheme": "http", "path": path, "raw_path": path.encode(),
        "query_string": b"format=csv", "root_path": "", "headers": [(b"host", b"test")],
        "client": ("127.0.0.1", 1), "server": ("test", 80),
    }  # fmt: skip

    async def call() -> None:
        await client.app(scope, receive, send)

    client.portal.call(call)
    assert bodies == 2
    # The block being read when the client left is the last (before: the whole table).
    assert len(fetched) <= 2, fetched


def test_stores_of_the_single_blob_layout_are_converted(tmp_path: Path) -> None:
    frame = table(6, 201)
    url = f"sqlite:///{tmp_path / 'runs.sqlite3'}"
    store = RunStore(url)
    record = store.create({}, {}, "old", 6)
    store.finish(record.id, result={"converged": True})
    store.close()
    # The earlier layout: one compressed .npz of every column, encoding "npz".
    arrays: dict[str, np.ndarray] = {"__columns__": np.asarray(list(frame.columns), dtype=str)}
    for k, column in enumerate(frame.columns):
        values = frame[column].to_numpy()
        arrays[f"c{k}"] = values.astype(str) if values.dtype == object else values
    blob = io.BytesIO()
    np.savez_compressed(blob, **arrays)
    with sqlite3.connect(tmp_path / "runs.sqlite3") as conn:
        conn.execute("INSERT INTO trajectories (run_seq, encoding, data) VALUES (?, 'npz', ?)",
                     (record.seq, blob.getvalue()))  # fmt: skip
    settings = Settings(data_dir=tmp_path, executor="thread", workers=1)
    with TestClient(create_app(settings)) as client:
        answer = client.get(f"/v1/simulations/{record.id}/trajectories").json()
    pd.testing.assert_frame_equal(pd.DataFrame(answer["columns"]), frame, check_dtype=False)
    with sqlite3.connect(tmp_path / "runs.sqlite3") as conn:
        assert conn.execute("SELECT encoding FROM trajectories").fetchall() == [("blocks-v1",)]


# -- 4 and 9. text that is no text, duplicate keys, NUL bytes: 422, never 500 --------------
@pytest.fixture(scope="module")
def seed_body() -> dict[str, Any]:
    return json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))


def _places(seed: dict[str, Any], text: str) -> dict[str, dict[str, Any]]:
    """A body for each place a name or a key can hold ``text``."""
    named = json.loads(json.dumps(seed))
    named["generators"][2]["name"] = text
    demand = {**seed, "demand_mw": {text: 20.0}}
    profile = {**seed, "profile": {"time_s": [0.0, 5.0], "demand_mw": {text: [20.0, 21.0]}}}
    return {
        "name": named,
        "demand": demand,
        "profile": profile,
        "initial_run": {**seed, "initial_run": text},
    }


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    surrogate=st.characters(min_codepoint=0xD800, max_codepoint=0xDFFF),
    around=st.text(alphabet=st.characters(codec="utf-8"), max_size=5),
    place=st.sampled_from(["name", "demand", "profile", "initial_run"]),
)
def test_lone_surrogates_are_422_with_an_encodable_message(
    client_once: TestClient, seed_body: dict[str, Any], surrogate: str, around: str, place: str
) -> None:
    body = _places(seed_body, f"{around}{surrogate}{around}")[place]
    raw = json.dumps(body, ensure_ascii=True).encode("ascii")  # "\udxxx" as JSON escapes
    for path in ("/v1/simulations", "/v1/equilibrium"):
        r = client_once.post(path, content=raw, headers={"Content-Type": "application/json"})
        assert r.status_code == 422, r.text  # before: 500 (the answer could not be encoded)
        (error,) = r.json()["detail"]
        assert f"U+{ord(surrogate):04X}" in error["msg"]
        r.content.decode("utf-8")
    assert client_once.app.state.runtime.internal_errors == 0


@pytest.fixture(scope="module")
def client_once(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings_ = Settings(data_dir=tmp_path_factory.mktemp("once"), executor="thread", workers=1)
    with TestClient(create_app(settings_)) as client:
        yield client
        assert client.app.state.runtime.internal_errors == 0


def test_duplicate_keys_are_refused_naming_the_key(
    client_once: TestClient, seed_body: dict[str, Any]
) -> None:
    text = json.dumps(seed_body)
    twice = text[:-1] + ', "market": {"p0": 1, "a": 2}}'
    r = client_once.post(
        "/v1/equilibrium", content=twice, headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422  # before: 200 with the last "market"
    (error,) = r.json()["detail"]
    assert error["field"] == "market" and "duplicate key 'market'" in error["msg"]
    row = json.dumps(seed_body["generators"][0])
    inner = text.replace(row, row[:-1] + ', "p_max": 1.0}', 1)
    r = client_once.post(
        "/v1/equilibrium", content=inner, headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "p_max"


SEED_CSV = (Path(__file__).resolve().parents[1] / "data" / "seed_table.csv").read_bytes()


def test_a_nul_inside_an_uploaded_number_is_refused(client_once: TestClient) -> None:
    profile = b"time_s,G1\n0,30\n5,2\x008\n"
    r = client_once.post(
        "/v1/simulations",
        files={"table": ("seed.csv", SEED_CSV), "profile": ("p.csv", profile)},
        data={"horizon_s": "10", "samples": "101"},
    )
    assert r.status_code == 422  # before: the profile read 2 MW (the cell cut at the NUL)
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "profile"] and "NUL byte on line 3" in error["msg"]
    r = client_once.post(
        "/v1/equilibrium", files={"table": ("t.csv", SEED_CSV.replace(b"30", b"3\x000", 1))}
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "table"]
    r = client_once.post(
        "/v1/equilibrium", files={"table": ("t.csv", SEED_CSV)}, data={"p0": "8\x000"}
    )
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "p0"


# -- 8. CSV formula injection ----------------------------------------------------------
def test_csv_cells_that_start_a_formula_are_escaped(make_client: Callable[..., TestClient]) -> None:
    client = make_client()
    names = ["=HYPERLINK(1)", "+1", "-2", "@SUM(A1)", "\tTAB", "\rCR", "G7"]
    frame = table(len(names), 3)
    frame["unit"] = np.tile(np.array(names, dtype=object), 3)
    frame.loc[0, "P_mw"] = -1.5  # numbers stay numbers, negative ones too
    run_id = stored_run(client, frame)
    text = client.get(f"/v1/simulations/{run_id}/trajectories", params={"format": "csv"}).text
    rows = list(csv.reader(io.StringIO(text, newline="")))
    assert rows[0] == ["time_s", "unit", "P_mw", "y_mw", "mu"]
    assert [r[1] for r in rows[1:8]] == [
        "'=HYPERLINK(1)",
        "'+1",
        "'-2",
        "'@SUM(A1)",
        "'\tTAB",
        "'\rCR",
        "G7",
    ]
    assert rows[1][2] == "-1.5"
    # The JSON keeps the names as they are.
    page = client.get(f"/v1/simulations/{run_id}/trajectories").json()
    assert page["units"] == names


# -- 5 and 6. outcomes that cannot be stored, full disks, and what /health tells -------
def test_a_run_whose_outcome_cannot_be_stored_is_failed_with_that_cause(
    make_client: Callable[..., TestClient],
    seed_body: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    client = make_client()
    finish = RunStore.finish

    def full(store: RunStore, run_id: str, **outcome: Any) -> bool:
        if outcome.get("trajectories") is not None:  # the large write: the disk is full
            raise StoreError("database or disk is full")
        return finish(store, run_id, **outcome)

    # Every store of the process: the run worker (a thread here) writes the outcome with
    # a store of its own.
    monkeypatch.setattr(RunStore, "finish", full)
    body = {**seed_body, "simulation": {"horizon_s": 2.0, "samples": 21}}
    run = client.post("/v1/simulations", json=body).json()
    assert run["status"] == "failed"  # before: "running" until a restart, then "interrupted"
    assert run["error"]["kind"] == "storage" and "disk is full" in run["error"]["message"]
    listed = client.get("/v1/simulations").json()["data"]
    assert [(r["id"], r["status"]) for r in listed] == [(run["id"], "failed")]


def test_health_fails_on_a_full_disk(
    make_client: Callable[..., TestClient], monkeypatch: pytest.MonkeyPatch
) -> None:
    client = make_client(min_free_mb=100)
    assert client.get("/health").status_code == 200
    real = os.statvfs

    def nearly_full(path: Any) -> Any:
        st = real(path)
        return os.statvfs_result((st.f_bsize, 4096, st.f_blocks, 10, 10, *tuple(st)[5:]))

    monkeypatch.setattr(os, "statvfs", nearly_full)
    r = client.get("/health")
    assert r.status_code == 503  # before: ok
    assert "0 MiB free" in r.json()["detail"] and "DISPATCH_MIN_FREE_MB" in r.json()["detail"]


def test_health_shows_the_store_path_only_to_a_caller_with_a_key(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    for keys in ([], ["user-key"]):
        client = make_client(
            data_dir=tmp_path / f"data{len(keys)}", api_keys=keys, admin_keys=["admin-key"]
        )
        path = client.app.state.runtime.store.path
        os.unlink(path)
        hidden = client.get("/health")
        assert hidden.status_code == 503 and "is missing" in hidden.json()["detail"]
        assert str(tmp_path) not in hidden.text  # before: the absolute path
        for key in [*keys, "admin-key"]:
            shown = client.get("/health", headers={"X-API-Key": key})
            assert shown.status_code == 503 and path in shown.json()["detail"]


# -- 2. slow request heads -------------------------------------------------------------
def _closed_by_server(sock: socket.socket, limit_s: float) -> bool:
    """Whether the server closes ``sock`` (reads until EOF) within ``limit_s``."""
    sock.settimeout(limit_s)
    try:
        while sock.recv(4096):
            pass
    except TimeoutError:
        return False
    except OSError:  # reset: closed as well
        return True
    return True


def test_connections_whose_headers_are_too_slow_are_closed(tmp_path: Path) -> None:
    limit = 8
    with serve(tmp_path / "data", tmp_path / "log.txt", executor="thread", workers=1,
               header_timeout_s=1.0, max_connections=limit) as server:  # fmt: skip
        host, port = server.base.removeprefix("http://").split(":")
        silent = [socket.create_connection((host, int(port))) for _ in range(limit // 2)]
        partial = [socket.create_connection((host, int(port))) for _ in range(limit // 2)]
        for sock in partial:
            sock.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        dribbler = socket.create_connection((host, int(port)))
        dribbler.sendall(b"GET /health HTTP/1.1\r\n")
        stop = threading.Event()

        def dribble() -> None:  # one header byte at a time: each arrives long before 1 s
            while not stop.wait(0.2):
                try:
                    dribbler.sendall(b"X")
                except OSError:
                    return

        thread = threading.Thread(target=dribble)
        thread.start()
        try:
            # Before: none of them was ever closed, and the limit of connections was full.
            assert all(_closed_by_server(s, 60.0) for s in silent + partial)
            assert _closed_by_server(dribbler, 60.0)
        finally:
            stop.set()
            thread.join()
            for sock in [*silent, *partial, dribbler]:
                sock.close()
        with server.client() as http:
            assert http.get("/health").status_code == 200
        # A kept-alive connection: the second request's head has the same deadline.
        with socket.create_connection((host, int(port))) as sock:
            sock.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
            assert sock.recv(4096).startswith(b"HTTP/1.1 200")
            sock.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n")
            assert _closed_by_server(sock, 60.0)


# -- 3. plots: one rendering per run and kind, counted, cancelled, cached ----------------
def test_plot_requests_share_one_rendering_counted_as_a_run(
    make_client: Callable[..., TestClient],
    seed_body: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    client = make_client(max_concurrent_runs=1)
    run = client.post(
        "/v1/simulations", json={**seed_body, "simulation": {"horizon_s": 2.0, "samples": 21}}
    ).json()
    runtime = client.app.state.runtime
    release = threading.Event()
    calls: list[str] = []

    def slow_plot(job: dict[str, Any]) -> dict[str, Any]:
        calls.append(job["kind"])
        release.wait(60)
        return {"png": b"\x89PNG-" + job["kind"].encode()}

    monkeypatch.setitem(worker.JOBS, "plot", slow_plot)
    url = run["links"]["plots"]["price"]
    answers: list[Any] = []
    readers = [threading.Thread(target=lambda: answers.append(client.get(url))) for _ in range(4)]
    other = next(k for k in run["links"]["plots"] if k != "price")
    for t in readers:
        t.start()
    try:
        assert wait_for(lambda: sum(r.waiters for r in runtime._renders.values()) == 4)
        # While it renders, it holds the one run slot: no new run, no second plot.
        assert client.post("/v1/simulations", json=seed_body).status_code == 429
        assert client.get(run["links"]["plots"][other]).status_code == 429
    finally:
        release.set()
        for t in readers:
            t.join()
    assert calls == ["price"]  # before: one re-simulation per request
    assert [a.status_code for a in answers] == [200] * 4
    assert {a.content for a in answers} == {b"\x89PNG-price"}
    assert client.get(url).content == b"\x89PNG-price" and calls == ["price"]  # cached
    assert runtime._taken() == 0


def test_a_plot_nobody_waits_for_is_cancelled(
    make_client: Callable[..., TestClient],
    seed_body: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    client = make_client(workers=1)
    run = client.post(
        "/v1/simulations", json={**seed_body, "simulation": {"horizon_s": 2.0, "samples": 21}}
    ).json()
    runtime = client.app.state.runtime
    started, release = threading.Event(), threading.Event()

    def slow_plot(job: dict[str, Any]) -> dict[str, Any]:
        started.set()
        release.wait(60)
        return {"png": b"\x89PNG"}

    monkeypatch.setitem(worker.JOBS, "plot", slow_plot)
    path = run["links"]["plots"]["price"]
    gone = asyncio.Event()

    async def receive() -> dict[str, Any]:
        if not gone.is_set():
            gone.set()
            return {"type": "http.request", "body": b"", "more_body": False}
        await asyncio.to_thread(started.wait, 60)  # the client leaves once rendering began
        return {"type": "http.disconnect"}

    sent: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0", "spec_version": "2.3"}, "http_version": "1.1",
        "method": "GET", "scheme": "http", "path": path, "raw_path": path.encode(),
        "query_string": b"", "root_path": "", "headers": [(b"host", b"test")],
        "client": ("127.0.0.1", 1), "server": ("test", 80),
    }  # fmt: skip

    async def call() -> None:
        await client.app(scope, receive, send)

    client.portal.call(call)
    (render,) = runtime._renders.values()
    assert render.cancel.is_set() and render.waiters == 0  # before: rendered on regardless
    release.set()
    render.future.result(timeout=60)
    assert runtime._taken() == 0


# -- 7. validation cost bounded before parsing ------------------------------------------
def test_counts_are_checked_before_the_body_is_validated(
    client_once: TestClient, seed_body: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    def never(*args: Any) -> None:
        raise AssertionError("the body was validated")

    monkeypatch.setattr(inputs, "_validate", never)
    monkeypatch.setattr(inputs, "read_table", never)
    events = [{"time_s": 1.0 + k * 1e-3, "unit": "G1", "demand_mw": 20.0} for k in range(60_000)]
    r = client_once.post("/v1/simulations", json={**seed_body, "events": events})
    assert r.status_code == 422  # before: validated, 15 s of the server's CPU
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "events"] and "DISPATCH_MAX_EVENTS" in error["msg"]
    wide = json.loads(json.dumps(seed_body))
    wide["generators"][1].update({f"extra{k}": 1.0 for k in range(100_000)})
    r = client_once.post("/v1/equilibrium", json=wide)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "generators", 1]
    assert "DISPATCH_MAX_COLUMNS" in r.json()["detail"][0]["msg"] and len(r.content) < 2_000
    lines = SEED_CSV.decode().splitlines()
    header = next(k for k, line in enumerate(lines) if line and not line.startswith("#"))
    lines[header] += "".join(f",x{k}" for k in range(100_000))
    r = client_once.post("/v1/equilibrium", files={"table": ("t.csv", "\n".join(lines).encode())})
    assert r.status_code == 422 and "DISPATCH_MAX_COLUMNS" in r.json()["detail"][0]["msg"]


def test_warnings_and_messages_quote_bounded_values(
    client_once: TestClient, seed_body: dict[str, Any]
) -> None:
    wide = json.loads(json.dumps(seed_body))
    wide["generators"][0].update({f"{k}{'x' * 10_000}": 1.0 for k in range(80)})
    r = client_once.post("/v1/equilibrium", json=wide)
    assert r.status_code == 200
    (note,) = r.json()["warnings"]
    assert note.startswith("ignoring column(s)") and len(note) <= 400  # before: 800 kB
    long = json.loads(json.dumps(seed_body))
    long["market"]["p0"] = "9" * 100_000
    r = client_once.post("/v1/equilibrium", json=long)
    assert r.status_code == 422 and len(r.content) < 2_000


# -- 9. start and stop: warm workers first, one line if they cannot start, 503 at SIGTERM -
def test_the_service_starts_once_its_workers_are_warm(tmp_path: Path) -> None:
    runtime = Runtime(Settings(data_dir=tmp_path, workers=1, request_workers=1))
    try:
        runtime.start()
        pools = [runtime.runs, runtime.requests]
        # Before: workers said ready only when their first job came (15-80 s later).
        assert all(isinstance(p, ProcessPool) for p in pools)
        assert all(w.ready for p in pools for w in p._workers.values())  # type: ignore[union-attr]
        # A job nobody waits for any more stops, and its worker is replaced.
        cancel = threading.Event()
        cancel.set()
        outcome = runtime.runs.call("plot", {}, timeout_s=60.0, label="a plot", cancel=cancel)  # type: ignore[union-attr]
        assert outcome["error"]["kind"] == "cancelled" and runtime.runs.restarts == 1  # type: ignore[union-attr]
    finally:
        runtime.stop()


def test_workers_that_cannot_start_stop_the_server_with_one_line(tmp_path: Path) -> None:
    script = (
        "import sys, api.workers as w; w._BOOT = 'import sys; sys.exit(3)'; "
        "from api.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    args = ["serve", "--data-dir", str(tmp_path), "--port", "0", "--workers", "1"]
    done = subprocess.run(
        [sys.executable, "-c", script, *args], cwd=ROOT, env=settings_env(tmp_path),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode != 0
    assert "Traceback" not in done.stderr, done.stderr
    assert "cannot start the worker processes: worker runs-0" in done.stderr
    assert "exited with status 3 before it was ready" in done.stderr


def test_at_sigterm_a_waiting_post_gets_503_not_202(
    tmp_path: Path, seed_body: dict[str, Any]
) -> None:
    long = {**seed_body, "simulation": {"horizon_s": 1000.0, "samples": 1001}}
    with serve(tmp_path / "data", tmp_path / "log.txt", workers=1, request_workers=1,
               wait_s=120) as server, server.client() as http:  # fmt: skip
        # A run that has answered one job first, then held: the next run stays in
        # progress however fast the machine (service_server.held).
        first = http.post("/v1/simulations", json=seed_body)
        assert first.status_code in (201, 202), first.text
        assert wait_status(http, first.headers["location"], ("succeeded",))["status"] == "succeeded"
        answers: list[httpx.Response] = []
        poster = threading.Thread(
            target=lambda: answers.append(http.post("/v1/simulations", json=long))
        )
        with held([server.worker("runs-0")]):
            poster.start()
            assert wait_for(
                lambda: any(
                    r["status"] == "running" for r in http.get("/v1/simulations").json()["data"]
                )
            )
            server.proc.send_signal(signal.SIGTERM)
            poster.join(120)
        (answer,) = answers
        # Before: 202 "running" for a run then failed as interrupted.
        assert answer.status_code == 503, answer.text
        assert (
            "the server is stopping" in answer.json()["detail"]
            and "interrupted" in answer.json()["detail"]
        )
        assert answer.headers["retry-after"] == "5"
        server.proc.wait(60)  # uvicorn re-raises the SIGTERM it handled: status -15
        assert "Application shutdown complete" in server.text()
