"""The service against a hostile client: each finding of the service review, reproduced.

Every test here failed on the code before its fix. Runs are stored directly
(synthetic trajectories of the size the limits allow) where the finding is
about reading them, so that no test waits for a long simulation.
"""

from __future__ import annotations

import asyncio
import io
import logging
import sqlite3
import threading
import tracemalloc
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from api.main import create_app
from api.results import encode_trajectories
from api.settings import Settings
from api.store import RunStore

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient


@pytest.fixture
def make_client(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> Iterator[Callable[..., TestClient]]:
    """TestClients on fresh apps (thread pool, tmp data dir); no 500 and no traceback."""
    clients: list[TestClient] = []
    caplog.set_level(logging.WARNING)

    def make(**overrides: Any) -> TestClient:
        options: dict[str, Any] = {
            "data_dir": tmp_path / "data",
            "executor": "thread",
            "workers": 2,
            "wait_s": 30.0,
        }
        options.update(overrides)
        client = TestClient(create_app(Settings(**options)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)
    assert all(c.app.state.runtime.internal_errors == 0 for c in clients)
    assert not any(r.exc_info for r in caplog.records), "a traceback reached the log"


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
