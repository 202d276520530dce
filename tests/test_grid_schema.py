"""A grid case as a scenario body: ``to_dict()``, a file and HTTP carry the grid and its model.

The reference is the case read straight from MATPOWER's file (and PYPOWER's DC OPF for
the equilibrium, in ``test_cases.py``); the body, written and read back, must give the
same buses, branches, units' buses, network model and equilibrium.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import dispatch
from api.main import create_app
from api.settings import Settings
from dispatch.errors import CaseError, ScenarioError

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient

CASES = ("case14", "case118")


def _json(body: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(body, allow_nan=False))


def _same_grid(a: dispatch.Scenario, b: dispatch.Scenario) -> None:
    assert a.grid is not None and b.grid is not None
    pd.testing.assert_frame_equal(a.grid.buses, b.grid.buses)
    pd.testing.assert_frame_equal(a.grid.branches, b.grid.branches)
    pd.testing.assert_frame_equal(a.grid.generators, b.grid.generators)
    pd.testing.assert_frame_equal(a.grid.notes, b.grid.notes)
    assert a.grid.defaults_used.to_dict("records") == b.grid.defaults_used.to_dict("records")
    assert a.grid.base_mva == b.grid.base_mva
    pd.testing.assert_frame_equal(a.generators, b.generators)


def _max_gap_mw(a: dispatch.Scenario, b: dispatch.Scenario) -> float:
    ea, eb = dispatch.equilibrium(a).dispatch, dispatch.equilibrium(b).dispatch
    assert list(ea.index) == list(eb.index)
    return float((ea - eb).abs().max())


@pytest.fixture(scope="module")
def cases() -> dict[str, dispatch.Scenario]:
    return {name: dispatch.load_scenario(name) for name in CASES}


@pytest.mark.parametrize("name", CASES)
def test_to_dict_round_trip_keeps_the_grid(cases: dict[str, dispatch.Scenario], name: str) -> None:
    s = cases[name]
    body = _json(s.to_dict())
    assert "grid" in body and "model" not in body["network"]  # the default is kept as a default
    again = dispatch.load_scenario(body)
    assert s.network_model == again.network_model == "dc"
    _same_grid(s, again)
    assert "S_n" in body["generators"][0]  # the machine bases go with the table
    assert _max_gap_mw(s, again) <= 1e-9
    # the dc network block is the same: the grid's reduction, not a single area
    na, nb = s.network_block(), again.network_block()
    assert na.model == nb.model == "dc"
    np.testing.assert_array_equal(na.p_e0_mw, nb.p_e0_mw)


@pytest.mark.parametrize("name", CASES)
def test_file_round_trip_keeps_the_grid(
    cases: dict[str, dispatch.Scenario], name: str, tmp_path: Path
) -> None:
    s = cases[name]
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(s.to_dict(), allow_nan=False), encoding="utf-8")
    again = dispatch.load_scenario(path)
    assert again.network_model == "dc"
    _same_grid(s, again)
    assert _max_gap_mw(s, again) <= 1e-9


def test_branch_ratings_and_taps_travel_with_the_case(cases: dict[str, dispatch.Scenario]) -> None:
    s = cases["case118"]
    branch = np.asarray(s.to_dict()["grid"]["case"]["branch"])
    rows = np.asarray(s.grid.matpower["branch"])
    np.testing.assert_array_equal(branch, rows)  # RATE_A (col 6), TAP (9), SHIFT (10) included
    rating = s.grid.branches["rate_a_mva"].to_numpy()
    np.testing.assert_array_equal(np.where(rows[:, 5] > 0, rows[:, 5], np.inf), rating)


def test_an_explicit_model_survives_and_a_changed_demand_stays_local(
    cases: dict[str, dispatch.Scenario],
) -> None:
    s = dispatch.load_scenario("case14", network="paper")
    assert dispatch.load_scenario(_json(s.to_dict())).network_model == "paper"
    # a unit's demand changed after reading: the case's own allocation stays the grid's
    unit = s.names[0]
    moved = dispatch.load_scenario(cases["case14"], demand_mw={unit: 10.0})
    again = dispatch.load_scenario(_json(moved.to_dict()))
    assert again.generators.loc[unit, "d"] == 10.0
    assert again.grid.generators.loc[unit, "d"] == cases["case14"].grid.generators.loc[unit, "d"]
    np.testing.assert_array_equal(again.network_block().p_e0_mw, moved.network_block().p_e0_mw)


def test_a_grid_that_disagrees_with_the_table_is_refused(
    cases: dict[str, dispatch.Scenario],
) -> None:
    body = _json(cases["case14"].to_dict())
    body["generators"][0]["name"] = "renamed"
    with pytest.raises(ScenarioError, match="the generator table and the grid disagree") as info:
        dispatch.load_scenario(body)
    assert info.value.field == "grid"
    body = _json(cases["case14"].to_dict())
    body["grid"]["case"]["baseMVA"] = -1
    with pytest.raises(CaseError) as err:
        dispatch.load_scenario(body)
    assert err.value.field == "grid.case.baseMVA"
    body = _json(cases["case14"].to_dict())
    body["grid"]["case"]["branch"][0][0] = 99  # no bus 99
    with pytest.raises(CaseError, match="bus 99 is not in the bus matrix") as err:
        dispatch.load_scenario(body)
    assert err.value.field == "grid.case.branch"


def test_dc_without_a_grid_is_still_refused(cases: dict[str, dispatch.Scenario]) -> None:
    body = _json(cases["case14"].to_dict())
    del body["grid"]
    body["network"] = {"model": "dc"}
    with pytest.raises(ScenarioError, match="needs a grid case"):
        dispatch.load_scenario(body)


# -------------------------------------------------------------------------------- HTTP
@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Any:
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("data"), executor="thread",
                              workers=1, wait_s=120.0))  # fmt: skip
    with TestClient(app) as c:
        yield c


@pytest.mark.parametrize("name", CASES)
def test_http_equilibrium_of_a_body_with_a_case(
    client: Any, cases: dict[str, dispatch.Scenario], name: str
) -> None:
    s = cases[name]
    response = client.post("/v1/equilibrium", json=_json(s.to_dict()))
    assert response.status_code == 200, response.text
    got = {e["name"]: e["p_mw"] for e in response.json()["dispatch"]}
    want = dispatch.equilibrium(s).dispatch
    assert list(got) == list(want.index)
    assert max(abs(got[k] - float(want[k])) for k in got) <= 1e-9


def test_http_simulation_of_a_case_runs_the_dc_model(
    client: Any, cases: dict[str, dispatch.Scenario]
) -> None:
    body = _json(cases["case14"].to_dict())
    body["simulation"] = {"horizon_s": 5.0, "samples": 51}
    response = client.post("/v1/simulations", json=body)
    assert response.status_code in (201, 202), response.text
    run = response.json()  # the service waits for the run up to wait_s, else it is polled
    while run["status"] not in ("succeeded", "failed"):
        time.sleep(0.05)
        run = client.get(response.headers["location"]).json()
    assert run["status"] == "succeeded", run
    assert run["physics"]["model"] == "dc"
    assert len(run["physics"]["lines"]["final_flow_mw"]) == 20  # case14's branches
    # every plot the run lists is served, the dc model's line loading too (it was a 422)
    assert "lines" in run["links"]["plots"]
    for kind, href in run["links"]["plots"].items():
        png = client.get(href)
        assert png.status_code == 200, (kind, png.text)
        assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    # the stored body carries the grid: posted back, it is the same case
    stored = run["scenario"]
    assert stored["grid"]["case"]["branch"] == body["grid"]["case"]["branch"]
    assert dispatch.load_scenario(stored).network_model == "dc"


def test_http_grid_errors_are_422_naming_the_field(
    client: Any, cases: dict[str, dispatch.Scenario]
) -> None:
    body = _json(cases["case14"].to_dict())
    body["grid"]["case"]["baseMVA"] = 0
    response = client.post("/v1/equilibrium", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["field"] == "grid.case.baseMVA"


def test_a_ragged_case_matrix_is_422_naming_its_row(
    client: Any, cases: dict[str, dispatch.Scenario]
) -> None:
    """A body whose bus rows differ in length (found by schema fuzzing: it was a 500)."""
    body = _json(cases["case14"].to_dict())
    body["grid"]["case"]["bus"][3] = body["grid"]["case"]["bus"][3][:4]
    response = client.post("/v1/simulations", json=body)
    assert response.status_code == 422, response.text
    problem = response.json()["detail"][0]
    assert problem["field"] == "grid.case.bus[3]" and "one length" in problem["msg"]


# -------------------------------------------------------------------- pandapower networks
@pytest.mark.parametrize("name", ["case14", "case30"])
def test_load_scenario_of_a_pandapower_network(name: str) -> None:
    """pandapower's own copy of the case, through its own converter, against MATPOWER's file."""
    pn = pytest.importorskip("pandapower.networks")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # pandapower's, about its own data
        s = dispatch.load_scenario(getattr(pn, name)())
    ref = dispatch.load_scenario(name)
    assert s.network_model == "dc" and s.grid is not None
    assert s.grid.source == "pandapower network"
    got, want = dispatch.equilibrium(s).dispatch, dispatch.equilibrium(ref).dispatch
    assert list(got.index) == list(want.index)  # same units, same buses
    assert float((got - want).abs().max()) <= 1e-9
    assert float(got.sum()) == pytest.approx(float(s.grid.buses["demand_mw"].sum()), abs=1e-9)
    what = s.grid.notes["what"]
    assert not what.str.contains("storage").any()  # pandapower's 1e-10 MW widening undone
    assert what.str.contains("external grid").sum() == 1  # the slack unit says where it is from
    # and the scenario travels as a body like any other case
    again = dispatch.load_scenario(_json(s.to_dict()))
    assert again.network_model == "dc"
    assert float((dispatch.equilibrium(again).dispatch - got).abs().max()) <= 1e-9


def test_pandapower_to_mpc_dict_is_not_read_as_storage() -> None:
    """GBnetwork through pandapower's to_mpc: its P limits are pandapower's, widened by 1e-10 MW."""
    pn = pytest.importorskip("pandapower.networks")
    to_mpc = pytest.importorskip("pandapower.converter.matpower.to_mpc").to_mpc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        net = pn.GBnetwork()
        mpc = to_mpc(net, init="flat")["mpc"]
        direct = dispatch.io.cases.read_case(net)
    widened = np.asarray(mpc["gen"])[:, 9]
    zero_min = int((net.gen["min_p_mw"] == 0).sum() + (net.ext_grid["min_p_mw"] == 0).sum())
    assert (widened == -1e-10).sum() == zero_min  # every lower limit of 0 as pandapower gives it
    case = dispatch.io.cases.read_case(mpc)
    what = case.notes["what"]
    assert not what.str.contains("storage").any()
    assert what.str.contains("widens P limits by 1e-10 MW").sum() == 1
    assert (case.generators["p_min"] >= 0).all()
    pd.testing.assert_frame_equal(case.generators, direct.generators)
    # units without capacity come back as [0, 0] exactly, not as a 2e-10 MW range
    no_capacity = net.gen["max_p_mw"].to_numpy() == 0
    assert no_capacity.sum() > 0
    assert what.str.contains("no capacity").sum() == int(no_capacity.sum())


# ------------------------------------------------------------------- a case alone in a body
def _pypower_case14() -> dict[str, Any]:
    from pypower.case14 import case14

    ppc = case14()
    return {k: (np.asarray(v).tolist() if k != "baseMVA" else float(v))
            for k, v in ppc.items() if k in ("baseMVA", "bus", "gen", "branch", "gencost")}  # fmt: skip


def test_a_body_with_only_a_case_is_that_case(cases: dict[str, dispatch.Scenario]) -> None:
    """PYPOWER's own copy of case14, posted as a grid alone: the table, market and graph
    are read from it as from MATPOWER's file."""
    s = dispatch.load_scenario({"grid": {"case": _pypower_case14(), "name": "case14"}})
    ref = cases["case14"]
    assert s.network_model == "dc" and s.name == "case14"
    assert s.price == ref.price and s.graph == ref.graph
    assert _max_gap_mw(s, ref) <= 1e-9
    # the reading's own record, as the body gave none: every textbook default used
    assert len(s.grid.defaults_used) == len(ref.grid.defaults_used) > 0
    assert s.grid.defaults_used.to_dict("records") == ref.grid.defaults_used.to_dict("records")
    again = dispatch.load_scenario(_json(s.to_dict()))
    _same_grid(s, again)


def test_http_equilibrium_of_a_case_alone(client: Any, cases: dict[str, dispatch.Scenario]) -> None:
    response = client.post("/v1/equilibrium", json={"grid": {"case": _pypower_case14()}})
    assert response.status_code == 200, response.text
    got = {e["name"]: e["p_mw"] for e in response.json()["dispatch"]}
    want = dispatch.equilibrium(cases["case14"]).dispatch
    assert max(abs(got[k] - float(want[k])) for k in want.index) <= 1e-9
    # neither a table nor a case: the error names what is missing
    bare = client.post("/v1/equilibrium", json={"market": {"p0": 30.0, "a": 0.0}})
    assert bare.status_code == 422
    assert "generator table (or a grid case)" in bare.json()["detail"][0]["msg"]
