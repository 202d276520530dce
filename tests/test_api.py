"""The HTTP service: every route, error and limit, through FastAPI's TestClient.

Each test gets its own data directory. Simulations use short horizons (20 s,
201 samples) except the convergence test, which needs the seed's default
100 s (it converges in about 50 s of simulated time).
"""

from __future__ import annotations

import io
import json
import logging
import sqlite3
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from service_server import HANG_GUARD_S

import dispatch
from api.settings import Settings, key_id
from api.store import RunStore

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[1]
SEED_CSV = (ROOT / "data" / "seed_table.csv").read_bytes()
SHORT = {"horizon_s": 20.0, "samples": 201}


# Every ERROR line fails a test here (tests/conftest.py's make_client).
FORBID_ERROR_LOGS = True


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


@pytest.fixture(scope="module")
def seed_body() -> dict[str, Any]:
    return json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))


def body(seed: dict[str, Any], **changes: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(seed))
    out.update(changes)
    return out


def short(seed: dict[str, Any], **changes: Any) -> dict[str, Any]:
    return body(seed, simulation=dict(SHORT), **changes)


def upload(csv: bytes = SEED_CSV, **fields: Any) -> dict[str, Any]:
    return {
        "files": {"table": ("seed_table.csv", csv, "text/csv")},
        "data": {k: str(v) for k, v in fields.items()},
    }


def only_error(response: Any) -> dict[str, Any]:
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, list) and detail
    for entry in detail:
        assert set(entry) >= {"loc", "msg", "type", "field", "generator"}
    return detail[0]


def poll(client: TestClient, location: str, timeout: float = HANG_GUARD_S) -> dict[str, Any]:
    """Poll a run until it is done; the bound only stops a test that would hang."""
    deadline = time.monotonic() + timeout
    while True:
        run = client.get(location).json()
        if run["status"] in ("succeeded", "failed") or time.monotonic() > deadline:
            return run
        time.sleep(0.05)


def by_name(entries: list[dict[str, Any]]) -> dict[str, float]:
    return {e["name"]: e["p_mw"] for e in entries}


# ----------------------------------------------------------------- health, scenarios
def test_health(client: TestClient) -> None:
    r = client.get("/health")
    assert r.status_code == 200
    assert r.json() == {
        "status": "ok",
        "version": dispatch.__version__,
        "store": "sqlite",
        "executor": "thread",
        "workers": 2,
        "active_runs": 0,
    }


def test_scenarios_list_and_bodies(client: TestClient) -> None:
    listing = client.get("/v1/scenarios").json()
    assert listing["count"] == 3
    assert {s["name"] for s in listing["data"]} == set(dispatch.shipped_scenarios())
    seed = next(s for s in listing["data"] if s["name"] == "seed")
    assert seed["n_units"] == 6 and seed["href"] == "/v1/scenarios/seed"
    for name in dispatch.shipped_scenarios():
        got = client.get(f"/v1/scenarios/{name}")
        assert got.status_code == 200
        assert got.json() == json.loads(json.dumps(dispatch.load_scenario(name).to_dict()))


def test_unknown_scenario_is_404_and_never_a_path(client: TestClient) -> None:
    for name in ("nope", "..%2Fpyproject.toml", "seed.json", "%2Fetc%2Fpasswd"):
        r = client.get(f"/v1/scenarios/{name}")
        assert r.status_code == 404, name
        assert "shipped" in r.json()["detail"] or "%2F" in name  # a decoded "/" matches no route


# ---------------------------------------------------------------------- equilibrium
def test_equilibrium_of_a_json_body(client: TestClient, seed_body: dict[str, Any]) -> None:
    r = client.post("/v1/equilibrium", json=seed_body)
    assert r.status_code == 200, r.text
    out = r.json()
    ref = dispatch.equilibrium(dispatch.load_scenario("seed"))
    assert [e["name"] for e in out["dispatch"]] == list(ref.dispatch.index)
    assert by_name(out["dispatch"]) == pytest.approx(ref.dispatch.to_dict(), abs=1e-12)
    assert out["multiplier"] == pytest.approx(ref.multiplier)
    assert out["price"] == pytest.approx(ref.price) == pytest.approx(59.9)
    assert out["kkt_residual"] < 1e-9 and out["converged"] is True
    assert next(e for e in out["dispatch"] if e["name"] == "G6")["at_limit"] == "upper"
    assert out["least_cost"]["system_marginal_price"] > 0
    assert out["scenario_name"] == "seed" and out["n_units"] == 6 and out["warnings"] == []


def test_equilibrium_of_a_csv_upload_with_market_fields(client: TestClient) -> None:
    r = client.post("/v1/equilibrium", **upload(p0=90, a=0.2))
    assert r.status_code == 200, r.text
    ref = dispatch.equilibrium(dispatch.load_scenario(dispatch.read_table(SEED_CSV), p0=90, a=0.2))
    assert by_name(r.json()["dispatch"]) == pytest.approx(ref.dispatch.to_dict(), abs=1e-12)
    assert r.json()["price"] == pytest.approx(ref.price)
    assert r.json()["scenario_name"] == "seed_table"


def test_equilibrium_of_the_formation(client: TestClient) -> None:
    formation = client.get("/v1/scenarios/formation").json()
    out = client.post("/v1/equilibrium", json=formation).json()
    assert out["dispatch"] == [] and out["price"] is None
    ref = dispatch.equilibrium(dispatch.load_scenario("formation"))
    got = [y for s in out["strategies"] for y in s["y"]]
    assert got == pytest.approx(ref.dispatch.to_numpy().ravel().tolist())


def test_extra_columns_are_ignored_with_a_warning(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    b = body(seed_body)
    b["generators"][0]["owner"] = "utility"
    out = client.post("/v1/equilibrium", json=b).json()
    assert out["warnings"] == ["ignoring column(s) not in the generator table format: owner"]
    text = SEED_CSV.decode().replace("p_min,p_max", "p_min,p_max,note", 1)
    lines = [ln if ln.startswith("#") or "p_min" in ln else ln + ",x" for ln in text.splitlines()]
    r = client.post("/v1/equilibrium", **upload("\n".join(lines).encode()))
    assert r.status_code == 200, r.text
    assert any("note" in w for w in r.json()["warnings"])


# -------------------------------------------------------------------- input errors
def test_bad_value_names_the_field_and_the_generator(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    b = body(seed_body)
    b["generators"][3]["T_m"] = -1.0
    e = only_error(client.post("/v1/equilibrium", json=b))
    assert e["loc"] == ["body", "generators", 3, "T_m"]
    assert e["field"] == "T_m" and e["generator"] == "G4" and e["type"] == "table_error"
    assert "G4" in e["msg"] and "T_m" in e["msg"] and "> 0" in e["msg"]


def test_wrong_type_and_missing_value_name_the_generator(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    b = body(seed_body)
    b["generators"][1]["H"] = "heavy"
    e = only_error(client.post("/v1/equilibrium", json=b))
    assert e["loc"] == ["body", "generators", 1, "H"] and e["generator"] == "G2"
    assert e["msg"].startswith("generator 'G2', field 'H': ")
    del b["generators"][1]["H"]
    e = only_error(client.post("/v1/equilibrium", json=b))
    assert e["loc"] == ["body", "generators", 1, "H"] and e["type"] == "missing"


def test_csv_errors_point_into_the_table(client: TestClient) -> None:
    bad = SEED_CSV.decode().replace("G3,", "G3x,", 1)
    lines = bad.splitlines()
    row = next(i for i, ln in enumerate(lines) if ln.startswith("G3x,"))
    cells = lines[row].split(",")
    cells[1] = "abc"
    lines[row] = ",".join(cells)
    e = only_error(client.post("/v1/equilibrium", **upload("\n".join(lines).encode())))
    assert e["loc"] == ["body", "table", 2, "T_m"] and e["generator"] == "G3x"
    missing = "\n".join(
        ln.rsplit(",", 1)[0] if not ln.startswith("#") else ln
        for ln in SEED_CSV.decode().splitlines()
    )
    e = only_error(client.post("/v1/equilibrium", **upload(missing.encode())))
    assert e["loc"] == ["body", "table"] and e["field"] == "p_max"
    for junk in (b"", b"\xff\xfe\x00garbage", b'name,T_m\n"unterminated', b"a,b\n1,2,3,4\n"):
        e = only_error(client.post("/v1/equilibrium", **upload(junk)))
        assert e["loc"][:2] == ["body", "table"]


def test_infeasible_demand_gives_the_three_totals(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    b = body(seed_body)
    b["generators"][4]["d"] = 500.0
    for url in ("/v1/equilibrium", "/v1/simulations"):
        e = only_error(client.post(url, json=b))
        assert e["type"] == "infeasible_error"
        for total in ("Σ p_min = 160 MW", "Σ d = 668 MW", "Σ p_max = 222 MW"):
            assert total in e["msg"]
    assert client.get("/v1/simulations").json()["count"] == 0


def test_structural_errors(client: TestClient, seed_body: dict[str, Any]) -> None:
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, colour="red")))
    assert e["loc"] == ["body", "colour"] and e["type"] == "extra_forbidden"
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, market={"p0": "dear"})))
    assert e["loc"] == ["body", "market", "p0"] and e["field"] == "market.p0"
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, market={"a": -1})))
    assert e["loc"] == ["body", "market", "a"] and "a = -1" in e["msg"]
    b = body(seed_body)
    b["generators"][5]["name"] = "G1"
    e = only_error(client.post("/v1/equilibrium", json=b))
    assert e["loc"] == ["body", "generators", 0, "name"] and "duplicate" in e["msg"]
    e = only_error(client.post("/v1/equilibrium", json=[1, 2, 3]))
    assert e["loc"] == ["body"]
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, demand_mw={"G9": 3})))
    assert e["loc"] == ["body", "demand_mw", "G9"]


def test_graph_and_controller_errors(client: TestClient, seed_body: dict[str, Any]) -> None:
    edges = [["G1", "G2", 1.0], ["G2", "G1", 2.0]]
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, graph={"edges": edges})))
    assert e["loc"][:2] == ["body", "graph"] and e["type"] == "graph_error"
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, graph={"builder": "star"})))
    assert e["loc"] == ["body", "graph", "builder"]
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, controller={"k": [3, -1]})))
    assert e["loc"] == ["body", "controller", "k", 1] and e["type"] == "gain_error"
    e = only_error(client.post("/v1/equilibrium", json=body(seed_body, controller={"order": 99})))
    assert e["loc"] == ["body", "controller", "order"]


def test_malformed_requests_get_4xx(client: TestClient) -> None:
    r = client.post(
        "/v1/equilibrium", content=b'{"name": ', headers={"content-type": "application/json"}
    )
    assert only_error(r)["type"] == "json_invalid"
    r = client.post(
        "/v1/equilibrium", content=b"[" * 100_000, headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    r = client.post(
        "/v1/equilibrium",
        content=b'{"market": {"p0": NaN}}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422
    huge = b'{"simulation": {"samples": 1' + b"0" * 5000 + b"}}"
    r = client.post("/v1/equilibrium", content=huge, headers={"content-type": "application/json"})
    assert only_error(r)["type"] == "json_invalid"
    r = client.post("/v1/equilibrium", content=b"", headers={"content-type": "application/json"})
    assert only_error(r)["type"] == "missing"
    r = client.post("/v1/equilibrium", content=b"p0=1", headers={"content-type": "text/plain"})
    assert r.status_code == 415
    r = client.post(
        "/v1/equilibrium",
        content=b"--x\r\nbroken",
        headers={"content-type": "multipart/form-data; boundary=x"},
    )
    assert 400 <= r.status_code < 500
    r = client.post("/v1/equilibrium", files={"other": ("a.csv", b"x")})
    assert only_error(r)["loc"] == ["body", "other"]
    r = client.post("/v1/equilibrium", files={"p0": (None, "80")})
    assert only_error(r)["loc"] == ["body", "table"]
    r = client.post("/v1/equilibrium", **upload(p0="cheap"))
    assert only_error(r)["loc"] == ["body", "p0"]
    r = client.post("/v1/equilibrium", **upload(horizon_s=5))
    assert only_error(r)["type"] == "extra_forbidden"


def test_absurd_magnitudes_are_422_not_500(client: TestClient, seed_body: dict[str, Any]) -> None:
    b = body(seed_body, market={"p0": 1.7e308, "a": 1e-300})
    b["generators"][2]["xi"] = 1e-320
    e = only_error(client.post("/v1/equilibrium", json=b))
    assert e["type"] == "numerical_error"
    r = client.post("/v1/simulations", json=short(seed_body, controller={"k": 1e300}))
    assert only_error(r)["loc"] == ["body", "controller", "k"]


def test_one_rule_for_names_in_every_input_path(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    def names(r: Any) -> list[str]:
        assert r.status_code == 200, r.text
        return [e["name"] for e in r.json()["dispatch"]]

    # "#" is part of a name; only a line that starts with it is a comment.
    csv = SEED_CSV.decode().replace("\nG1,", "\nG#1,", 1).encode()
    assert names(client.post("/v1/equilibrium", **upload(csv)))[0] == "G#1"
    b = body(seed_body)
    b["generators"][0]["name"] = "G#1"
    assert names(client.post("/v1/equilibrium", json=b))[0] == "G#1"
    # NUL and other control characters are refused, in CSV and in JSON.
    e = only_error(client.post("/v1/equilibrium", **upload(csv.replace(b"G#1", b"G\x001"))))
    assert e["loc"] == ["body", "table"] and "NUL" in e["msg"]
    for bad in ("G\x001", "G\n1", "G\t1"):
        b["generators"][0]["name"] = bad
        e = only_error(client.post("/v1/equilibrium", json=b))
        assert e["loc"] == ["body", "generators", 0, "name"] and "control character" in e["msg"]
    # A length limit, and errors that echo a bounded prefix only.
    long = "x" * 100_000
    for r in (
        client.post("/v1/equilibrium", **upload(csv.replace(b"G#1", long.encode()))),
        client.post("/v1/simulations", **upload(csv.replace(b"G#1", long.encode()))),
        client.post("/v1/equilibrium", json=body(b, generators=[
            {**b["generators"][0], "name": long, "T_m": -1}, *b["generators"][1:]])),
    ):  # fmt: skip
        e = only_error(r)
        assert e["loc"][:2] in (["body", "table"], ["body", "generators"])
        assert len(r.text) < 1000 and long[:200] not in r.text
    formation = client.get("/v1/scenarios/formation").json()
    formation["formation"]["agents"][2] = "A\x003"
    e = only_error(client.post("/v1/equilibrium", json=formation))
    assert e["loc"] == ["body", "formation", "agents", 2] and "control character" in e["msg"]


# --------------------------------------------------------------------------- limits
def test_body_size_limit(make_client: Callable[..., TestClient], seed_body: dict[str, Any]) -> None:
    c = make_client(max_body_bytes=4096)
    big = json.dumps(body(seed_body, description="x" * 5000)).encode()
    r = c.post("/v1/equilibrium", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "4096" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: the bytes read are counted
        for k in range(0, len(big), 1000):
            yield big[k : k + 1000]

    r = c.post("/v1/equilibrium", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    r = c.post("/v1/simulations", **upload(SEED_CSV + b"#" * 5000))
    assert r.status_code == 413
    r = c.post(
        "/v1/equilibrium",
        content=b"{}",
        headers={"content-type": "application/json", "content-length": "x"},
    )
    assert r.status_code == 400
    assert c.post("/v1/equilibrium", **upload()).status_code == 200


def test_unit_horizon_and_sample_limits(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client(max_units=5, max_simulation_units=4, max_horizon_s=50, max_samples=500)
    e = only_error(c.post("/v1/equilibrium", json=seed_body))
    assert e["loc"] == ["body", "generators"] and "limit of 5" in e["msg"]
    assert e["msg"].endswith("(raise DISPATCH_MAX_UNITS)")
    e = only_error(c.post("/v1/equilibrium", **upload()))
    assert e["loc"] == ["body", "table"] and "(raise DISPATCH_MAX_UNITS)" in e["msg"]
    for request in ({"json": short(seed_body)}, upload(horizon_s=20)):
        e = only_error(c.post("/v1/simulations", **request))
        assert e["loc"][:2] in (["body", "generators"], ["body", "table"])
        assert "limit of 4 per simulation (raise DISPATCH_MAX_SIMULATION_UNITS)" in e["msg"]
    c = make_client(max_horizon_s=50, max_samples=500)
    r = c.post(
        "/v1/simulations", json=body(seed_body, simulation={"horizon_s": 60, "samples": 600})
    )
    detail = r.json()["detail"]
    assert r.status_code == 422
    assert [e["loc"] for e in detail] == [
        ["body", "simulation", "horizon_s"],
        ["body", "simulation", "samples"],
    ]
    assert "(raise DISPATCH_MAX_HORIZON_S)" in detail[0]["msg"]
    assert "(raise DISPATCH_MAX_SAMPLES)" in detail[1]["msg"]
    e = only_error(c.post("/v1/simulations", **upload(horizon_s=60)))
    assert e["loc"] == ["body", "horizon_s"]
    # An automatic horizon beyond the limit is found by the run itself: still 422.
    e = only_error(c.post("/v1/simulations", **upload()))
    assert e["loc"] == ["body", "horizon_s"] and "(raise DISPATCH_MAX_HORIZON_S)" in e["msg"]
    assert c.get("/v1/simulations").json()["count"] == 0


def test_estimated_cost_beyond_the_limits_is_422_naming_the_setting(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client(run_timeout_s=30, equilibrium_timeout_s=5)
    stiff = body(seed_body, controller={"order": 3, "k": [1e6, 1e6]},
                 simulation={"horizon_s": 3600, "samples": 101})  # fmt: skip
    e = only_error(c.post("/v1/simulations", json=stiff))
    assert e["type"] == "too_large" and e["msg"].endswith("(raise DISPATCH_RUN_TIMEOUT_S)")
    assert "48 states" in e["msg"] and "1e+06 1/s" in e["msg"]
    formation = c.get("/v1/scenarios/formation").json()
    agents = len(formation["formation"]["agents"])
    for key in ("landmarks", "offsets", "y0"):
        formation["formation"][key] = [[0.0] * 300 for _ in range(agents)]
    e = only_error(c.post("/v1/equilibrium", json=formation))
    assert e["msg"].endswith("(raise DISPATCH_EQUILIBRIUM_TIMEOUT_S)")
    assert c.post("/v1/simulations", json=short(seed_body)).status_code == 201
    assert c.get("/v1/simulations").json()["count"] == 1


def test_concurrent_run_limit(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client(max_concurrent_runs=1, wait_s=0, retry_after_s=7)
    first = c.post("/v1/simulations", json=body(seed_body))
    assert first.status_code == 202
    second = c.post("/v1/simulations", json=short(seed_body))
    assert second.status_code == 429 and second.headers["retry-after"] == "7"
    assert "(raise DISPATCH_MAX_CONCURRENT_RUNS)" in second.json()["detail"]
    assert poll(c, first.headers["location"])["status"] == "succeeded"
    assert c.post("/v1/simulations", json=short(seed_body)).status_code in (201, 202)


def test_requests_beyond_the_queue_get_429_with_retry_after(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client(max_concurrent_requests=1, max_queued_requests=0, retry_after_s=3)
    assert c.post("/v1/equilibrium", json=seed_body).status_code == 200
    admission = c.app.state.runtime._admission
    c.portal.call(admission.acquire)  # another request holds the only place
    try:
        r = c.post("/v1/equilibrium", json=seed_body)
        assert r.status_code == 429 and r.headers["retry-after"] == "3"
        assert "(raise DISPATCH_MAX_QUEUED_REQUESTS)" in r.json()["detail"]
        assert c.post("/v1/simulations", json=short(seed_body)).status_code == 429
        assert c.get("/v1/simulations").status_code == 200  # reads are not queued
    finally:
        c.portal.call(admission.release)
    assert c.post("/v1/simulations", json=short(seed_body)).status_code == 201


KEYS = {"X-API-Key": "alice-key"}, {"X-API-Key": "bob-key"}, {"X-API-Key": "root-key"}


def test_api_keys_and_run_ownership(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    alice, bob, root = KEYS
    c = make_client(api_keys="alice-key, bob-key", admin_keys=["root-key"])
    tiny = body(seed_body, simulation={"horizon_s": 1, "samples": 2})
    for method, url in (("post", "/v1/equilibrium"), ("post", "/v1/simulations"),
                        ("get", "/v1/simulations"), ("get", "/v1/simulations/abc"),
                        ("delete", "/v1/simulations/abc")):  # fmt: skip
        kwargs = {"json": tiny} if method == "post" else {}
        for headers in ({}, {"X-API-Key": ""}, {"X-API-Key": "wrong"}, {"X-API-Key": "alice-key "}):
            r = getattr(c, method)(url, headers=headers, **kwargs)
            assert r.status_code == 401, (method, url, headers)
    assert c.post("/v1/equilibrium", json=seed_body, headers=alice).status_code == 200
    assert c.get("/v1/scenarios").status_code == 200  # the shipped cases are public
    mine = c.post("/v1/simulations", json=tiny, headers=alice).json()
    theirs = c.post("/v1/simulations", json=tiny, headers=bob).json()
    url = mine["links"]["self"]
    for path in (url, mine["links"]["trajectories"], mine["links"]["plots"]["price"]):
        assert c.get(path, headers=alice).status_code == 200
        assert c.get(path, headers=bob).status_code == 404
    assert [r["id"] for r in c.get("/v1/simulations", headers=alice).json()["data"]] == [mine["id"]]
    assert c.get("/v1/simulations", headers=bob).json()["count"] == 1
    assert c.delete(url, headers=bob).status_code == 404
    assert c.get("/v1/simulations", headers=root).json()["count"] == 2
    assert c.get(theirs["links"]["self"], headers=root).status_code == 200
    assert c.delete(theirs["links"]["self"], headers=root).status_code == 204
    assert c.get("/v1/simulations", headers=root).json()["count"] == 1
    assert c.delete(url, headers=alice).status_code == 204
    assert c.post("/v1/simulations", json=tiny, headers=alice).status_code == 201
    # /health tells only the status to a caller without a key.
    assert c.get("/health").json() == {"status": "ok"}
    assert c.get("/health", headers=bob).json()["workers"] == 2
    # The key of servers configured before several keys: an admin key.
    c = make_client(api_key="s3cret")
    assert c.post("/v1/simulations", json=tiny).status_code == 401
    assert c.post("/v1/simulations", json=tiny, headers={"X-API-Key": "s3cret"}).status_code == 201
    assert c.get("/v1/simulations", headers={"X-API-Key": "s3cret"}).json()["count"] == 2


def test_every_route_that_takes_a_key_documents_it(make_client: Callable[..., TestClient]) -> None:
    # Some routes read the key themselves (api.deps.context), others declare it: the
    # OpenAPI document says the same of all of them.
    schema = make_client().get("/openapi.json").json()
    scheme = schema["components"]["securitySchemes"]["APIKeyHeader"]
    assert (scheme["type"], scheme["in"], scheme["name"]) == ("apiKey", "header", "X-API-Key")
    keyed = [(path, method) for path, operations in schema["paths"].items()
             for method, operation in operations.items() if "security" in operation]  # fmt: skip
    for path, method in (("/v1/equilibrium", "post"), ("/v1/simulations", "post"),
                         ("/v1/simulations", "get"), ("/v1/simulations/{run_id}", "get"),
                         ("/v1/simulations/{run_id}", "delete")):  # fmt: skip
        assert schema["paths"][path][method]["security"] == [{"APIKeyHeader": []}], (path, method)
        assert (path, method) in keyed
    assert "security" not in schema["paths"]["/v1/scenarios"]["get"]


def test_cors_only_when_configured(make_client: Callable[..., TestClient]) -> None:
    preflight = {"Origin": "https://ui.example", "Access-Control-Request-Method": "POST"}
    c = make_client()
    assert (
        "access-control-allow-origin"
        not in c.get("/health", headers={"Origin": "https://ui.example"}).headers
    )
    assert (
        "access-control-allow-origin" not in c.options("/v1/equilibrium", headers=preflight).headers
    )
    c = make_client(cors_origins=["https://ui.example"])
    r = c.options("/v1/equilibrium", headers=preflight)
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://ui.example"
    r = c.get("/health", headers={"Origin": "https://other.example"})
    assert "access-control-allow-origin" not in r.headers


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("DISPATCH_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("DISPATCH_WAIT_S", "0.5")
    monkeypatch.setenv("DISPATCH_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("DISPATCH_API_KEY", "k")
    monkeypatch.setenv("DISPATCH_API_KEYS", '["a", "b,c"]')
    monkeypatch.setenv("DISPATCH_ADMIN_KEYS", "z")
    s = Settings()
    assert s.data_dir == tmp_path and s.wait_s == 0.5
    assert s.cors_origins == ["https://a.example", "https://b.example"]
    assert s.api_key is not None and s.api_key.get_secret_value() == "k"
    assert [k.get_secret_value() for k in s.api_keys] == ["a", "b,c"]
    assert s.identify("b,c") == (key_id("b,c"), False)
    assert s.identify("z") == (key_id("z"), True) and s.identify("k") == (key_id("k"), True)
    assert s.identify("zz") is None and "b,c" not in repr(s)
    assert s.resolved_database_url() == f"sqlite:///{tmp_path.resolve() / 'runs.sqlite3'}"


# ---------------------------------------------------------------------- simulations
def test_simulation_run_lifecycle(client: TestClient, seed_body: dict[str, Any]) -> None:
    r = client.post("/v1/simulations", json=short(seed_body))
    assert r.status_code == 201, r.text
    run = r.json()
    assert r.headers["location"] == f"/v1/simulations/{run['id']}" == run["links"]["self"]
    assert run["status"] == "succeeded" and run["finished_at"] is not None
    assert run["scenario"]["simulation"] == SHORT
    assert [e["name"] for e in run["dispatch"]] == ["G1", "G2", "G3", "G4", "G5", "G6"]
    assert run["equilibrium"]["price"] == pytest.approx(59.9)
    assert run["gains"] == {
        "order": 3,
        "k": [3.0, 3.0],
        "consensus_gain": 1.0,
        "epsilon": 0.1,
        "estimator": "transpose",
        "output": "in-box",
        "gradient_gain": 1.0,
        "multiplier_step": 1.0,
        "normalization": "none",
        "wrapping": "paper",
        "rule": "on",
        "integral_gain": 1.0,
    }
    assert run["gains_source"] == "scenario"
    assert run["diagnostics"]["horizon_s"] == 20.0 and run["diagnostics"]["samples"] == 201
    # The spectrum says converges; 20 s of the seed (within tolerance from ~32 s) do
    # not show it yet, and the verdict says what it rests on.
    assert run["stability"]["verdict"] == "unconfirmed"
    assert "simulation" in run["stability"]["basis"]
    # What a power engineer reads first, and the criterion's scales beside its errors.
    assert run["physics"]["model"] == "single-area"
    assert run["physics"]["final_abs_deviation_hz"] >= 0.0
    assert run["criterion"]["power_scale"] == 50.0 and run["criterion"]["relative_error"] > 0
    assert run["criterion"]["tolerance"] == 1e-4 and isinstance(run["converged"], bool)
    assert set(run["links"]["plots"]) == {"strategies", "multipliers", "frequency", "price"}
    again = client.get(run["links"]["self"]).json()
    assert again == run
    assert client.get("/v1/simulations/nope").status_code == 404


def test_seed_converges_to_the_equilibrium(client: TestClient, seed_body: dict[str, Any]) -> None:
    run = client.post("/v1/simulations", json=seed_body).json()
    assert run["status"] == "succeeded" and run["converged"] is True
    assert run["diagnostics"]["horizon_s"] == 100.0
    assert 30 < run["time_to_converge_s"] < 80
    final, reference = by_name(run["dispatch"]), by_name(run["equilibrium"]["dispatch"])
    assert final == pytest.approx(reference, abs=1e-4)
    assert run["multiplier"] == pytest.approx(run["equilibrium"]["multiplier"], abs=1e-4)


def test_csv_upload_with_options(client: TestClient) -> None:
    graph = json.dumps({"builder": "complete"})
    controller = json.dumps({"order": 3, "k": [3, 3]})
    r = client.post(
        "/v1/simulations",
        **upload(
            horizon_s=20, samples=101, estimator="paper", graph=graph, controller=controller, p0=85
        ),
    )
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["gains"]["estimator"] == "paper" and run["gains_source"] == "scenario"
    assert run["scenario"]["graph"] == {"builder": "complete"}
    assert run["scenario"]["market"]["p0"] == 85.0 and run["diagnostics"]["samples"] == 101
    r = client.post("/v1/simulations", **upload(horizon_s=20, samples=21, estimator="paper"))
    assert r.json()["gains"]["estimator"] == "paper" and r.json()["gains_source"] == "automatic"
    e = only_error(client.post("/v1/simulations", **upload(controller="{order: 3}")))
    assert e["loc"][:2] == ["body", "controller"]


def test_accepted_run_is_polled_via_location(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client(wait_s=0)
    r = c.post("/v1/simulations", json=body(seed_body, simulation={"horizon_s": 60, "samples": 61}))
    assert r.status_code == 202 and r.json()["status"] in ("queued", "running")
    assert r.json()["equilibrium"]["price"] == pytest.approx(59.9)  # known before the run
    early = c.get(f"{r.headers['location']}/trajectories")
    assert early.status_code in (200, 409)
    assert poll(c, r.headers["location"])["status"] == "succeeded"


def test_run_time_input_errors(
    make_client: Callable[..., TestClient], seed_body: dict[str, Any]
) -> None:
    c = make_client()
    mismatch = short(seed_body, controller={"order": 2, "k": [3.0]})
    e = only_error(c.post("/v1/simulations", json=mismatch))
    assert e["loc"] == ["body", "controller", "order"] and e["type"] == "gain_error"
    assert c.get("/v1/simulations").json()["count"] == 0  # a 422 stores nothing
    # The order is checked when the scenario loads, so even a POST that would not
    # wait for its run answers 422 and stores nothing.
    c = make_client(wait_s=0)
    e = only_error(c.post("/v1/simulations", json=mismatch))
    assert e["loc"] == ["body", "controller", "order"]
    assert c.get("/v1/simulations").json()["count"] == 0
    hydro = short(seed_body, plant={"model": "hydro"}, controller=None)
    e = only_error(c.post("/v1/simulations", json=hydro))
    assert e["type"] == "model_error" and "non-minimum-phase" in e["msg"]


def test_formation_run(client: TestClient) -> None:
    formation = client.get("/v1/scenarios/formation").json()
    formation["simulation"] = {"horizon_s": 10, "samples": 11}
    run = client.post("/v1/simulations", json=formation).json()
    assert run["status"] == "succeeded" and run["dispatch"] == [] and run["price"] is None
    assert len(run["strategies"]) == 5 and "formation" in run["links"]["plots"]


def test_listing_is_newest_first_and_paginated(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    ids = []
    for k in range(3):
        tiny = body(seed_body, name=f"run{k}", simulation={"horizon_s": 1, "samples": 2})
        ids.append(client.post("/v1/simulations", json=tiny).json()["id"])
    newest_first = ids[::-1]
    page = client.get("/v1/simulations", params={"limit": 2}).json()
    assert [r["id"] for r in page["data"]] == newest_first[:2]
    assert page["count"] == 3 and page["next_cursor"]
    rest = client.get("/v1/simulations", params={"limit": 2, "cursor": page["next_cursor"]}).json()
    assert [r["id"] for r in rest["data"]] == newest_first[2:] and rest["next_cursor"] is None
    offset = client.get("/v1/simulations", params={"limit": 1, "offset": 1}).json()
    assert [r["id"] for r in offset["data"]] == newest_first[1:2]
    assert client.get("/v1/simulations", params={"status": "failed"}).json()["count"] == 0
    assert page["data"][0]["scenario_name"] == "run2" and page["data"][0]["converged"] is False
    assert only_error(client.get("/v1/simulations", params={"cursor": "!!"}))["loc"] == [
        "query",
        "cursor",
    ]
    assert client.get("/v1/simulations", params={"limit": 0}).status_code == 422
    assert client.get("/v1/simulations", params={"status": "lost"}).status_code == 422


def test_trajectories_json_csv_filters_and_thinning(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    run = client.post("/v1/simulations", json=short(seed_body)).json()
    url = run["links"]["trajectories"]
    full = client.get(url).json()
    assert full["rows"] == 201 * 6 and full["samples"] == 201
    assert full["units"] == ["G1", "G2", "G3", "G4", "G5", "G6"]
    assert list(full["columns"]) == ["time_s", "unit", *full["variables"]]
    for col in (
        "P_mw",
        "X_e_mw",
        "omega_rad_s",
        "u_mw",
        "y_mw",
        "mu",
        "eta_mw",
        "price",
        "imbalance_mw",
    ):
        assert col in full["variables"]
    cols = full["columns"]
    last = {
        u: y
        for t, u, y in zip(cols["time_s"], cols["unit"], cols["y_mw"], strict=True)
        if t == 20.0
    }
    assert last == pytest.approx(by_name(run["dispatch"]), abs=1e-12)

    part = client.get(
        url, params={"unit": ["G2", "G5"], "variable": ["y_mw", "price"], "max_samples": 5}
    ).json()
    assert part["units"] == ["G2", "G5"] and part["variables"] == ["y_mw", "price"]
    assert part["samples"] == 5 and part["rows"] == 10
    assert part["columns"]["time_s"][::2] == [0.0, 5.0, 10.0, 15.0, 20.0]
    thin = client.get(url, params={"every": 60, "unit": "G1", "variable": "y_mw"}).json()
    assert thin["columns"]["time_s"] == [0.0, 6.0, 12.0, 18.0, 20.0]

    csv = client.get(url, params={"format": "csv", "unit": "G1", "every": 100})
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    frame = pd.read_csv(io.StringIO(csv.text))
    assert list(frame.columns) == ["time_s", "unit", *full["variables"]]
    assert frame["time_s"].tolist() == [0.0, 10.0, 20.0] and set(frame["unit"]) == {"G1"}
    negotiated = client.get(
        url, headers={"Accept": "text/csv"}, params={"variable": "y_mw", "every": 100}
    )
    assert negotiated.headers["content-type"].startswith("text/csv")
    assert negotiated.text.splitlines()[0] == "time_s,unit,y_mw"
    assert (
        client.get(url, headers={"Accept": "text/csv"}, params={"format": "json"}).json()["rows"]
        == 1206
    )

    assert only_error(client.get(url, params={"unit": "G9"}))["generator"] == "G9"
    assert only_error(client.get(url, params={"variable": "speed"}))["loc"] == ["query", "variable"]
    assert client.get(url, params={"every": 0}).status_code == 422
    assert client.get(url, params={"format": "xml"}).status_code == 422
    assert client.get("/v1/simulations/nope/trajectories").status_code == 404


def test_plots(client: TestClient, seed_body: dict[str, Any]) -> None:
    run = client.post(
        "/v1/simulations", json=body(seed_body, simulation={"horizon_s": 5, "samples": 51})
    ).json()
    png = client.get(run["links"]["plots"]["price"])
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG\r\n\x1a\n")
    assert client.get(run["links"]["plots"]["price"]).content == png.content  # cached
    assert client.app.state.runtime.store.counts()["plots"] == 1
    base = run["links"]["self"]
    assert client.get(f"{base}/plots/formation.png").status_code == 404
    assert client.get(f"{base}/plots/pie.png").status_code == 422
    assert client.get("/v1/simulations/nope/plots/price.png").status_code == 404


def test_delete_removes_the_run_and_its_trajectories(
    client: TestClient, seed_body: dict[str, Any]
) -> None:
    run = client.post(
        "/v1/simulations", json=body(seed_body, simulation={"horizon_s": 5, "samples": 51})
    ).json()
    assert client.get(run["links"]["plots"]["strategies"]).status_code == 200
    store = client.app.state.runtime.store
    assert store.counts() == {"runs": 1, "trajectories": 1, "plots": 1}
    assert client.delete(run["links"]["self"]).status_code == 204
    assert store.counts() == {"runs": 0, "trajectories": 0, "plots": 0}
    assert client.get(run["links"]["self"]).status_code == 404
    assert client.get(run["links"]["trajectories"]).status_code == 404
    assert client.delete(run["links"]["self"]).status_code == 404


# ---------------------------------------------------------------------------- store
def test_runs_survive_a_restart_and_interrupted_runs_fail(
    make_client: Callable[..., TestClient], tmp_path: Path, seed_body: dict[str, Any]
) -> None:
    c = make_client()
    run = c.post("/v1/simulations", json=short(seed_body)).json()
    c.__exit__(None, None, None)
    c.__enter__()  # the same app restarted on the same store
    url = f"sqlite:///{tmp_path / 'data' / 'runs.sqlite3'}"
    leftover = RunStore(url).create(seed_body, {}, "crashed", 6)
    second = make_client()
    got = second.get(run["links"]["self"]).json()
    assert got["status"] == "succeeded" and got["dispatch"] == run["dispatch"]
    assert second.get(run["links"]["trajectories"]).json()["rows"] == 201 * 6
    failed = second.get(f"/v1/simulations/{leftover.id}").json()
    assert failed["status"] == "failed"
    assert failed["error"]["message"] == "the server stopped while the run was in progress"
    with sqlite3.connect(tmp_path / "data" / "runs.sqlite3") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


@pytest.mark.parametrize("url", ["sqlite://", "sqlite:///{tmp}/elsewhere.db"])
def test_any_sqlalchemy_url(
    make_client: Callable[..., TestClient], tmp_path: Path, seed_body: dict[str, Any], url: str
) -> None:
    c = make_client(database_url=url.format(tmp=tmp_path), data_dir=tmp_path / "unused")
    run = c.post("/v1/simulations", json=body(seed_body, simulation={"horizon_s": 2, "samples": 3}))
    assert run.status_code == 201
    assert c.get("/v1/simulations").json()["count"] == 1
    assert not (tmp_path / "unused").exists()


def test_a_deleted_database_gives_503_with_the_reason_and_a_log_line(
    make_client: Callable[..., TestClient],
    tmp_path: Path,
    seed_body: dict[str, Any],
    caplog: pytest.LogCaptureFixture,
) -> None:
    c = make_client()
    run = c.post("/v1/simulations", json=short(seed_body))
    assert run.status_code == 201 and c.get("/health").status_code == 200
    database = tmp_path / "data" / "runs.sqlite3"
    database.unlink()
    r = c.get("/health")
    assert r.status_code == 503 and r.headers["retry-after"] == "5"
    assert r.json()["detail"] == (  # the path only for a caller with a key
        "the run store cannot be written and read back: the database file runs.sqlite3 is missing"
    )
    r = c.post("/v1/simulations", json=short(seed_body))
    assert r.status_code == 503 and "is missing" in r.json()["detail"]
    assert c.get(run.json()["links"]["self"]).status_code == 503
    assert c.get("/v1/simulations").status_code == 503
    assert c.post("/v1/equilibrium", json=seed_body).status_code == 200  # no store needed
    lines = [rec.getMessage() for rec in caplog.records if rec.levelno == logging.ERROR]
    assert lines[0] == f"run store failure (health check): the database file {database} is missing"
    assert lines[1].startswith("run store failure (POST /v1/simulations): ")
    assert len(lines) == 4 and not any(rec.exc_info for rec in caplog.records)
    assert c.app.state.runtime.storage_errors == 4
    caplog.clear()  # the errors were the point; the fixture checks the other tests' logs


# ------------------------------------------------------------------ the last resort
def test_internal_errors_are_one_log_line_and_a_500(
    make_client: Callable[..., TestClient],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    from api.routes import scenarios

    c = make_client()

    def broken() -> None:
        raise RuntimeError("simulated bug\nsecond line")

    monkeypatch.setattr(scenarios, "_bodies", broken)
    r = c.get("/v1/scenarios")
    assert r.status_code == 500 and r.json() == {"detail": "internal server error"}
    records = [rec for rec in caplog.records if rec.name == "api"]
    assert len(records) == 1 and records[0].exc_info is None
    assert (
        records[0].getMessage()
        == "internal error on GET /v1/scenarios: RuntimeError: simulated bug"
    )
    # Leave the fixture's checks to the other tests.
    c.app.state.runtime.internal_errors = 0
    caplog.clear()


def test_the_body_is_the_library_schema() -> None:
    from api.schemas import ScenarioCreate, SimulationTableUpload
    from dispatch.schema import ScenarioBody

    assert issubclass(ScenarioCreate, ScenarioBody)
    own = {k: repr(v) for k, v in ScenarioCreate.model_fields.items()}
    assert own == {k: repr(v) for k, v in ScenarioBody.model_fields.items()}  # none of its own
    # Every upload field but the table or the case is a load_scenario override (or the
    # estimator).
    fields = set(SimulationTableUpload.model_fields) - {"table", "case", "estimator"}
    assert fields <= set(dispatch.scenario.OVERRIDES)


def test_openapi_documents_both_bodies_with_examples(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/v1/simulations"]["post"]["requestBody"]["content"]
    assert set(content) == {"application/json", "multipart/form-data"}
    assert content["application/json"]["examples"]["seed"]["value"] == json.loads(
        json.dumps(dispatch.load_scenario("seed").to_dict())
    )
    row = spec["components"]["schemas"]["GeneratorRow"]["properties"]["T_m"]
    assert row["x-unit"] == "s" and "time constant" in row["description"]
    assert client.get("/docs").status_code == 200
