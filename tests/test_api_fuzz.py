"""Fuzzing the HTTP service: no input may give a 5xx.

* Schemathesis generates requests from the app's own OpenAPI document (valid and
  invalid, every operation and method) and checks that no answer is a server
  error and that every answer conforms to its declared status codes, content
  types, headers and schemas.
* Hypothesis mutates the shipped seed case (extreme numbers, broken CSV bytes,
  arbitrary graph and controller sections) to reach the numerical code with
  values that pass every type check.

Both run against apps with small limits (horizon, samples, units) so that the
simulations they start stay cheap; the whole module takes well under a minute.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

import dispatch
from api.main import create_app
from api.settings import Settings
from dispatch.model.table import COLUMN_NAMES

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[1]
SEED_CSV = (ROOT / "data" / "seed_table.csv").read_bytes()
SEED = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))

LIMITS = {
    "executor": "thread",
    "workers": 1,
    "max_units": 12,
    "max_horizon_s": 3.0,
    "max_samples": 31,
    "run_timeout_s": 10.0,
    "max_body_bytes": 200_000,
}
_DATA = Path(tempfile.mkdtemp(prefix="dispatch-api-fuzz-"))
# Schemathesis' app: POST answers at once (202) and at most two runs are in flight.
APP = create_app(Settings(data_dir=_DATA / "schema", wait_s=0, max_concurrent_runs=2, **LIMITS))

CONFIG = schemathesis.Config.from_dict(
    {
        "phases": {"stateful": {"enabled": False}},
        "generation": {"max-examples": 200, "mode": "all"},
        # The coverage phase enumerates every boundary of the request bodies: hundreds
        # of scenarios per POST. The mutation tests below cover those bodies instead.
        "operations": [{"include-method": "POST", "phases": {"coverage": {"enabled": False}}}],
    }
)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP, config=CONFIG)
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


@pytest.fixture(scope="module", autouse=True)
def _cleanup() -> Any:
    yield
    APP.state.runtime.stop()
    shutil.rmtree(_DATA, ignore_errors=True)


@schema.parametrize()
def test_schema_conformance_and_no_server_errors(case: Any) -> None:
    case.call_and_validate(checks=CHECKS)
    assert APP.state.runtime.internal_errors == 0


@pytest.fixture(scope="module")
def client() -> Any:
    app = create_app(Settings(data_dir=_DATA / "mutations", wait_s=20, **LIMITS))
    with TestClient(app) as c:
        yield c
        assert app.state.runtime.internal_errors == 0


FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
numbers = st.one_of(
    st.sampled_from([0.0, -0.0, 1e-320, -1e-320, 1e-300, 1e300, -1e300, 1.7e308, -1.7e308]),
    st.floats(allow_nan=False, allow_infinity=False),
    st.integers(-(10**20), 10**20),
)


def assert_client_side(r: Any) -> None:
    assert r.status_code in (200, 201, 202, 422), r.text
    if r.status_code == 422:
        for entry in r.json()["detail"]:
            assert entry["loc"] and entry["loc"][0] == "body" and entry["msg"]


@FUZZ
@given(
    changes=st.lists(
        st.tuples(st.integers(0, 5), st.sampled_from(COLUMN_NAMES[1:]), numbers),
        min_size=1,
        max_size=4,
    ),
    market=st.none() | st.fixed_dictionaries({"p0": numbers, "a": numbers}),
)
def test_extreme_table_values(client: Any, changes: list[Any], market: Any) -> None:
    body = json.loads(json.dumps(SEED))
    for row, column, value in changes:
        body["generators"][row][column] = value
    if market is not None:
        body["market"] = market
    assert_client_side(client.post("/v1/equilibrium", json=body))


@FUZZ
@given(
    edits=st.lists(
        st.tuples(
            st.integers(0, len(SEED_CSV)),
            st.integers(0, 30),
            st.sampled_from([b"", b",", b"\n", b"nan", b"inf", b"-1", b'"', b"#", b"\x00",
                             b"\xff\xfe", b"1e400", b"G1", b" ", b"\r\n", b",,,", b"\xef\xbb\xbf"])
            | st.binary(max_size=4),
        ),
        min_size=1,
        max_size=6,
    ),
    p0=st.none() | st.sampled_from(["80", "x", "nan", "1e400", "-5", ""]),
)  # fmt: skip
def test_broken_csv_uploads(client: Any, edits: list[Any], p0: Any) -> None:
    data = bytearray(SEED_CSV)
    for pos, cut, insert in edits:
        pos = min(pos, len(data))
        data[pos : pos + cut] = insert
    fields = {} if p0 is None else {"p0": p0}
    files = {"table": ("t.csv", bytes(data), "text/csv")}
    assert_client_side(client.post("/v1/equilibrium", files=files, data=fields))


names = st.sampled_from(["G1", "G2", "G6", "G7", "", " G1"]) | st.integers(-2, 7)
graphs = st.one_of(
    st.fixed_dictionaries(
        {"builder": st.sampled_from(["ring-plus-skip", "directed-ring", "complete", "path",
                                     "random-hamiltonian-cycles"])},
        optional={"ring_weight": numbers, "skip_weight": numbers, "weight": numbers,
                  "cycles": st.integers(-1, 70), "seed": st.integers(-1, 2**64)},
    ),
    st.fixed_dictionaries(
        {"edges": st.lists(st.tuples(names, names, numbers), max_size=10)},
        optional={"nodes": st.lists(st.sampled_from(["G1", "G2", "G3", "G4", "G5", "G6", "X"]), max_size=8)},
    ),
    st.integers(0, 7).flatmap(
        lambda n: st.fixed_dictionaries(
            {"weights": st.lists(st.lists(st.sampled_from([0, 1, 0.5, -1, 1e308]), min_size=n, max_size=n),
                                 min_size=n, max_size=n)}
        )
    ),
)  # fmt: skip
controllers = st.fixed_dictionaries(
    {},
    optional={
        "order": st.integers(0, 9),
        "k": st.lists(numbers, max_size=4) | numbers,
        "alpha": numbers,
        "epsilon": numbers,
        "estimator": st.sampled_from(["transpose", "paper"]),
    },
)


@settings(FUZZ, max_examples=25)
@given(graph=st.none() | graphs, controller=st.none() | controllers, simulate=st.booleans())
def test_arbitrary_graphs_and_controllers(
    client: Any, graph: Any, controller: Any, simulate: bool
) -> None:
    body = json.loads(json.dumps(SEED))
    body["graph"] = graph
    body["controller"] = controller
    body["simulation"] = {"horizon_s": 2.0, "samples": 3}
    r = client.post("/v1/simulations" if simulate else "/v1/equilibrium", json=body)
    assert_client_side(r)
    if r.status_code == 201:
        run = r.json()
        assert run["status"] == "succeeded" or run["error"]["kind"] != "internal", run["error"]
