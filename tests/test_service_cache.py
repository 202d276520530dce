"""What the server derives from a body once: its parse, estimate and equilibrium by content.

Identical bytes are parsed once (:class:`api.runtime.ContentCache`); these tests check
that the cache answers only for identical bytes (a changed value, a changed field order
or another kind of request is parsed anew), that it never keeps a refusal, and that the
answers it gives are the market's own (the dispatch sums to the demand, the price is
p0 − a·Σp) whether they came from it or not. The trajectory JSON (written with orjson)
is checked against the stored floats, bit for bit.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.results import EncodedTrajectories, TrajectoryLayout, decode_trajectories

FORBID_ERROR_LOGS = True


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


def _seed(client: TestClient) -> dict[str, Any]:
    r = client.get("/v1/scenarios/seed")
    assert r.status_code == 200, r.text
    return dict(r.json())


def _market_holds(answer: dict[str, Any], body: dict[str, Any]) -> None:
    """The answer is the market's: outputs sum to the demand, price p0 − a·Σp."""
    total = sum(d["p_mw"] for d in answer["dispatch"])
    demand = sum(g["d"] for g in body["generators"])
    assert total == pytest.approx(demand, abs=1e-6)
    market = body["market"]
    assert answer["price"] == pytest.approx(market["p0"] - market["a"] * total, abs=1e-9)


def _post(client: TestClient, url: str, body: dict[str, Any]) -> Any:
    # The same bytes each time: json.dumps of equal dicts built in the same order.
    return client.post(url, content=json.dumps(body), headers={"Content-Type": "application/json"})


def test_identical_bytes_are_parsed_once_and_answered_alike(client: TestClient) -> None:
    cache = client.app.state.runtime.cache
    seed = _seed(client)
    first = _post(client, "/v1/equilibrium", seed)
    assert first.status_code == 200, first.text
    hits = cache.hits
    second = _post(client, "/v1/equilibrium", seed)
    assert second.status_code == 200, second.text
    # The answer: a JSON body is decoded, parsed and solved by a request worker, once.
    assert cache.hits >= hits + 1 and cache.get(
        cache.key(b"json", b"equilibrium", json.dumps(seed).encode()), "answer"
    )
    assert second.json() == first.json()
    _market_holds(second.json(), seed)


def test_other_bytes_are_parsed_again(client: TestClient) -> None:
    cache = client.app.state.runtime.cache
    seed = _seed(client)
    assert _post(client, "/v1/equilibrium", seed).status_code == 200
    dearer = {**seed, "market": {**seed["market"], "p0": seed["market"]["p0"] + 7.0}}
    hits = cache.hits
    r = _post(client, "/v1/equilibrium", dearer)
    assert r.status_code == 200, r.text
    assert cache.hits == hits
    _market_holds(r.json(), dearer)
    # The same scenario with its keys in another order is other bytes: parsed anew,
    # and the same equilibrium.
    reordered = dict(reversed(list(seed.items())))
    r2 = _post(client, "/v1/equilibrium", reordered)
    assert cache.hits == hits and r2.status_code == 200
    assert r2.json()["dispatch"] == _post(client, "/v1/equilibrium", seed).json()["dispatch"]


def test_a_refusal_is_not_kept(client: TestClient) -> None:
    seed = _seed(client)
    bad = {**seed, "generators": [{**seed["generators"][0], "T_m": -1.0}, *seed["generators"][1:]]}
    for _ in range(2):
        r = _post(client, "/v1/equilibrium", bad)
        assert r.status_code == 422, r.text
        assert "T_m" in r.text
    assert client.app.state.runtime.cache.hits == 0


def test_an_equilibrium_body_and_a_run_body_are_kept_apart(client: TestClient) -> None:
    seed = _seed(client)
    body = {**seed, "simulation": {"horizon_s": 20, "samples": 101}}
    assert _post(client, "/v1/equilibrium", body).status_code == 200
    hits = client.app.state.runtime.cache.hits
    runs = [_post(client, "/v1/simulations", body) for _ in range(2)]
    # The first run parses the body again (a run's limits differ), the second does not.
    assert all(r.status_code == 201 for r in runs), [r.text for r in runs]
    assert client.app.state.runtime.cache.hits > hits
    first, second = (r.json() for r in runs)
    assert first["id"] != second["id"] and first["status"] == second["status"] == "succeeded"
    assert first["scenario"] == second["scenario"]
    assert first["equilibrium"] == second["equilibrium"]
    _market_holds(second["equilibrium"], seed)


def test_trajectory_json_is_the_stored_floats(client: TestClient) -> None:
    seed = _seed(client)
    r = _post(client, "/v1/simulations", {**seed, "simulation": {"horizon_s": 20, "samples": 201}})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    got = client.get(f"/v1/simulations/{run_id}/trajectories")
    assert got.status_code == 200, got.text
    columns = got.json()["columns"]
    store = client.app.state.runtime.store
    seq, layout = store.trajectory_layout(run_id)
    shape = TrajectoryLayout.from_bytes(layout)
    blocks = {
        (k, b): store.trajectory_block(seq, b, [k])[k]
        for k in range(len(shape.columns))
        for b in range(shape.blocks)
    }
    frame = decode_trajectories(EncodedTrajectories(layout, blocks))
    assert list(columns) == list(frame.columns)
    for name in frame.columns:
        stored = frame[name].to_numpy()
        if stored.dtype == object:
            assert columns[name] == list(stored)
        else:  # exact: the shortest repr reads back as the same float
            sent = np.array([np.nan if v is None else v for v in columns[name]], dtype=float)
            assert np.array_equal(sent, stored.astype(float), equal_nan=True), name
