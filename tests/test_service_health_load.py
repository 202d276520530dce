"""``/health`` answers while heavy bodies are being decoded and parsed.

Decoding a JSON body and parsing a scenario run off the event loop (an equilibrium's in
a request worker, :func:`api.worker.answer_equilibrium`; here, with the thread
executor, in the request's thread), so that a server busy with expensive input still
answers ``/health`` (and every other light request).
The tests hold the decoding or the parse of POSTs still on an event and ask for
``/health`` meanwhile: nothing here depends on how fast anything runs. How long
``/health`` takes under real heavy parsing is measured by ``python -m
benchmarks.service`` (its ``/health`` row), not asserted.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from fastapi.testclient import TestClient

import api.inputs
import api.worker

FORBID_ERROR_LOGS = True
#: A bound on a hung test, not a speed requirement.
WAIT_S = 120.0


class Gate:
    """Holds callers of a function until released; counts who arrived."""

    def __init__(self, real: Callable[..., Any], expected: int):
        self.real = real
        self.arrived = threading.Semaphore(0)
        self.release = threading.Event()
        self.expected = expected

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self.arrived.release()
        assert self.release.wait(WAIT_S), "the test never released the gate"
        return self.real(*args, **kwargs)

    def wait_all(self) -> None:
        for _ in range(self.expected):
            assert self.arrived.acquire(timeout=WAIT_S), "a request never reached the gate"


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> Iterator[TestClient]:
    yield make_client(max_concurrent_requests=4, request_workers=4)


def _health_while_held(client: TestClient, gate: Gate, posts: int) -> None:
    seed = client.get("/v1/scenarios/seed").json()
    with ThreadPoolExecutor(posts) as pool:
        # A new body each (another p0): the content cache answers none of them.
        futures = [
            pool.submit(client.post, "/v1/equilibrium",
                        json={**seed, "market": {**seed["market"], "p0": 80.0 + k}})
            for k in range(posts)
        ]  # fmt: skip
        try:
            gate.wait_all()  # every POST is inside the held step now
            for _ in range(3):
                r = client.get("/health")
                assert r.status_code == 200 and r.json()["status"] == "ok", r.text
            assert not any(f.done() for f in futures)  # they were all still held
        finally:
            gate.release.set()
        answers = [f.result(timeout=WAIT_S) for f in futures]
    assert all(a.status_code == 200 for a in answers), [a.text for a in answers]
    assert sorted(a.json()["price"] for a in answers) == sorted(
        {a.json()["price"] for a in answers}
    )  # one equilibrium per body


def test_health_answers_while_bodies_are_parsed(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    # At most max_concurrent_requests parse at once: four are held in the parse itself.
    gate = Gate(api.worker.parse_scenario, expected=4)
    monkeypatch.setattr(api.worker, "parse_scenario", gate)
    _health_while_held(client, gate, posts=4)


def test_health_answers_while_bodies_are_decoded(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The JSON decoding of as many bodies as may be answered at once, all held.
    gate = Gate(api.inputs.loads, expected=4)
    monkeypatch.setattr(api.inputs, "loads", gate)
    _health_while_held(client, gate, posts=4)
