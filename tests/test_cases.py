"""Tests of dispatch.io.cases: grid cases in, against PYPOWER, pandapower and networkx."""

from __future__ import annotations

import copy
import math
import sys
from importlib import import_module

import networkx as nx
import numpy as np
import pandas as pd
import pytest
from pypower import idx_brch, idx_bus, idx_cost, idx_gen
from pypower.api import ppoption, rundcopf

import dispatch
from dispatch.cli import main
from dispatch.errors import DispatchError, InfeasibleError
from dispatch.io.cases import (
    GRID_COLUMNS,
    CaseError,
    grid_case_names,
    read_case,
)
from dispatch.io.data import data_path
from dispatch.io.dynamics import UNIT_DEFAULTS, DynamicsError
from dispatch.io.matpower import write_matpower, write_pypower_cases
from dispatch.model.table import COLUMN_NAMES

SHIPPED = ["case14", "case30", "case39", "case57", "case118", "case300"]
PGLIB = ["pglib_opf_case5_pjm", "pglib_opf_case30_ieee", "pglib_opf_case39_epri__api",
         "pglib_opf_case118_ieee", "pglib_opf_case300_ieee"]  # fmt: skip
MW_TOL = 1e-6  # dispatch against the DC OPF, MW
COST_RTOL = 1e-6  # total cost where linear costs leave the dispatch non-unique
OPF_OPTIONS = ppoption(
    VERBOSE=0, OUT_ALL=0, OPF_VIOLATION=1e-10, PDIPM_GRADTOL=1e-12,
    PDIPM_COMPTOL=1e-12, PDIPM_COSTTOL=1e-12, PDIPM_FEASTOL=1e-12,
)  # fmt: skip


def pypower_case(name: str) -> dict:
    return getattr(import_module(f"pypower.{name}"), name)()


def dc_opf_without_limits(ppc: dict) -> dict:
    """PYPOWER's DC OPF with every branch rating removed (RATE_A = 0: unlimited)."""
    ppc = copy.deepcopy(ppc)
    ppc["branch"][:, idx_brch.RATE_A] = 0.0
    result = rundcopf(ppc, OPF_OPTIONS)
    assert result["success"]
    return result


def equilibrium_of(case) -> dispatch.EquilibriumResult:
    scenario = dispatch.load_scenario(
        case.generators[list(COLUMN_NAMES)], p0=case.market["p0"], a=0.0
    )
    return dispatch.equilibrium(scenario)


def opf_rows(case) -> np.ndarray:
    """Each unit's row in the case's gen matrix (names are G<row>@bus<b>)."""
    return np.array([int(n.split("@")[0][1:]) - 1 for n in case.generators.index])


def total_cost(case, y: np.ndarray) -> float:
    g = case.generators
    return float(np.sum(g["alpha"] + g["beta"] * y + g["xi"] * y * y))


def assert_matches_dc_opf(case, ppc: dict) -> float:
    """The equilibrium at a = 0 is the DC OPF's dispatch; returns max |Δy| in MW."""
    eq = equilibrium_of(case)
    opf = dc_opf_without_limits(ppc)
    y = eq.dispatch.to_numpy()
    pg = opf["gen"][opf_rows(case), idx_gen.PG]
    off = np.ones(opf["gen"].shape[0], bool)
    off[opf_rows(case)] = False
    assert np.all(opf["gen"][off, idx_gen.PG] == 0)  # the same generator set
    lam = opf["bus"][:, idx_bus.LAM_P]
    assert np.ptp(lam) < 1e-6  # no line limit: one price everywhere
    assert eq.price == pytest.approx(float(np.mean(lam)), abs=1e-6)
    assert abs(eq.multiplier) < 1e-9  # p0 = λ: the price-taking market clears at μ* = 0
    if np.all(case.generators["xi"] > 0):
        assert np.max(np.abs(y - pg)) <= MW_TOL
    else:  # linear costs: the dispatch may be non-unique, the total cost is not. (Both
        # dispatches are costed alike: PYPOWER's DC OPF drops a constant-only cost's c0.)
        assert total_cost(case, y) == pytest.approx(total_cost(case, pg), rel=COST_RTOL)
        assert math.fsum(y) == pytest.approx(math.fsum(pg), abs=MW_TOL)
    return float(np.max(np.abs(y - pg)))


# -------------------------------------------------------------- shipped cases


def test_grid_case_names_lists_the_shipped_files() -> None:
    assert sorted(grid_case_names()) == sorted(SHIPPED + PGLIB)
    for name in SHIPPED:
        assert data_path(f"cases/{name}.m").is_file()
    assert (data_path("cases") / "LICENSE").is_file()
    assert (data_path("cases") / "README.md").is_file()


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_case_equilibrium_is_the_dc_opf_without_line_limits(name: str) -> None:
    case = read_case(name)
    assert list(case.generators.columns) == list(GRID_COLUMNS)
    assert assert_matches_dc_opf(case, pypower_case(name)) <= MW_TOL


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_m_file_parses_to_the_pypower_dict(name: str) -> None:
    parsed = read_case(name).matpower
    ppc = pypower_case(name)
    assert parsed["baseMVA"] == ppc["baseMVA"]
    for key in ("bus", "gen", "branch", "gencost"):
        np.testing.assert_array_equal(parsed[key], np.asarray(ppc[key], dtype=float), err_msg=key)


def test_shipped_files_are_what_the_regeneration_writes(tmp_path) -> None:
    def data_lines(path) -> list[str]:  # the header comment names the PYPOWER version
        return [line for line in path.read_text().splitlines() if not line.startswith("%")]

    for path in write_pypower_cases(tmp_path):
        assert data_lines(path) == data_lines(data_path(f"cases/{path.name}")), path.name


def test_write_matpower_round_trip_is_exact(tmp_path) -> None:
    rng = np.random.default_rng(7)
    ppc = pypower_case("case30")
    ppc["bus"][:, idx_bus.PD] = rng.uniform(0, 10, ppc["bus"].shape[0])
    ppc["gencost"][:, idx_cost.COST] = rng.uniform(0, 0.1, ppc["gencost"].shape[0]) / 3.0
    ppc["branch"][0, idx_brch.RATE_A] = np.inf
    path = write_matpower(ppc, tmp_path / "random30.m")
    back = read_case(path).matpower
    for key in ("bus", "gen", "branch", "gencost"):
        np.testing.assert_array_equal(back[key], ppc[key], err_msg=key)
    assert read_case(path).name == "random30"


@pytest.mark.parametrize("name", SHIPPED)
def test_demand_is_conserved(name: str) -> None:
    case = read_case(name)
    bus = pypower_case(name)["bus"]
    total = math.fsum(bus[:, idx_bus.PD]) + math.fsum(bus[:, idx_bus.GS])
    assert math.isclose(math.fsum(case.generators["d"]), total, rel_tol=1e-12, abs_tol=1e-9)
    assert math.isclose(math.fsum(case.buses["demand_mw"]), total, rel_tol=1e-12)


def nearest_units_by_networkx(case) -> dict[int, set[str]]:
    """The demand rule, recomputed with networkx from the branch table."""
    graph = nx.Graph()
    graph.add_nodes_from(case.buses.index)
    live = case.branches[case.branches["in_service"]]
    susceptance: dict[tuple[int, int], float] = {}
    for f, t, x in live[["from_bus", "to_bus", "x_pu"]].itertuples(index=False):
        if f == t:
            continue
        key = (min(f, t), max(f, t))  # parallel branches combine in parallel
        susceptance[key] = susceptance.get(key, 0.0) + 1.0 / abs(x)
    for (f, t), b in susceptance.items():
        graph.add_edge(f, t, weight=1.0 / b)
    units_at: dict[int, list[str]] = {}
    for unit, bus in case.generators["bus"].items():
        units_at.setdefault(int(bus), []).append(unit)
    dist = {b: nx.single_source_dijkstra_path_length(graph, b) for b in units_at}
    out = {}
    for bus in case.buses.index[case.buses["demand_mw"] != 0]:
        d = {b: dist[b].get(bus, math.inf) for b in units_at}
        best = min(d.values())
        out[int(bus)] = {u for b, v in d.items() if v <= best * (1 + 1e-9) for u in units_at[b]}
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_each_load_goes_to_the_electrically_nearest_units(name: str) -> None:
    case = read_case(name)
    expected = nearest_units_by_networkx(case)
    d = pd.Series(0.0, index=case.generators.index)
    for bus, units in expected.items():
        served = set(case.buses.loc[bus, "served_by"].split(", "))
        assert served == units, bus
        for unit in units:
            d[unit] += case.buses.loc[bus, "demand_mw"] / len(units)
    np.testing.assert_allclose(case.generators["d"], d, rtol=1e-12, atol=1e-9)


def test_ties_are_split_evenly_and_units_at_one_bus_share() -> None:
    # bus 1 (two units) --0.1-- bus 2 --0.1-- bus 3 (one unit); bus 4 hangs off bus 2.
    ppc = small_case()
    case = read_case(ppc)
    d = case.generators["d"]
    # bus 2 (30 MW) and bus 4 (10 MW) are as near to bus 1 as to bus 3: 40/3 each
    assert d["G1@bus1"] == pytest.approx(5.0 + 40.0 / 3)
    assert d["G2@bus1"] == pytest.approx(5.0 + 40.0 / 3)
    assert d["G3@bus3"] == pytest.approx(20.0 + 40.0 / 3)
    assert math.fsum(d) == pytest.approx(70.0, abs=1e-12)


def test_zero_reactance_joins_two_buses_and_negative_reactance_counts_by_size() -> None:
    ppc = small_case()
    ppc["branch"][1, idx_brch.BR_X] = 0.0  # bus 2 and bus 3 (G3) become one
    ppc["branch"][2, idx_brch.BR_X] = -0.05  # series-compensated: |x| is its distance
    case = read_case(ppc)
    d = case.generators["d"]
    assert (d["G1@bus1"], d["G2@bus1"], d["G3@bus3"]) == (5.0, 5.0, 60.0)
    assert "zero reactance" in note_for(case, "branch 2")
    assert "negative reactance" in note_for(case, "branch 3")


def small_case() -> dict:
    bus = np.zeros((4, 13))
    bus[:, idx_bus.BUS_I] = [1, 2, 3, 4]
    bus[:, idx_bus.BUS_TYPE] = [3, 1, 2, 1]
    bus[:, idx_bus.PD] = [10.0, 30.0, 20.0, 10.0]
    bus[:, idx_bus.VM] = 1.0
    gen = np.zeros((3, 21))
    gen[:, idx_gen.GEN_BUS] = [1, 1, 3]
    gen[:, idx_gen.PG] = [20, 20, 30]
    gen[:, idx_gen.MBASE] = 100
    gen[:, idx_gen.GEN_STATUS] = 1
    gen[:, idx_gen.PMAX] = [60, 60, 60]
    branch = np.zeros((3, 13))
    branch[:, [idx_brch.F_BUS, idx_brch.T_BUS]] = [[1, 2], [2, 3], [2, 4]]
    branch[:, idx_brch.BR_X] = [0.1, 0.1, 0.05]
    branch[:, idx_brch.BR_STATUS] = 1
    gencost = np.array([[2, 0, 0, 3, 0.02, 10, 0], [2, 0, 0, 3, 0.03, 12, 0],
                        [2, 0, 0, 3, 0.01, 15, 0]], dtype=float)  # fmt: skip
    return {"baseMVA": 100.0, "bus": bus, "gen": gen, "branch": branch, "gencost": gencost}


# -------------------------------------------------------------- special units


def special_case() -> dict:
    """case118 with one unit of every special kind (the first nine rows)."""
    ppc = pypower_case("case118")
    g, c = ppc["gen"], ppc["gencost"]
    g[0, [idx_gen.PMIN, idx_gen.PMAX, idx_gen.PG]] = [50.0, 50.0, 50.0]  # fixed output
    g[1, [idx_gen.PMIN, idx_gen.PMAX, idx_gen.PG]] = [0.0, 0.0, 0.0]  # no capacity
    g[2, [idx_gen.PMIN, idx_gen.PMAX]] = [-40.0, 80.0]  # storage
    g[3, [idx_gen.PMIN, idx_gen.PMAX, idx_gen.PG]] = [-30.0, 0.0, -10.0]  # dispatchable load
    c[4, idx_cost.NCOST : idx_cost.COST + 3] = [2, 25.0, 0.0, 0.0]  # linear: 25 y
    c[5, idx_cost.NCOST : idx_cost.COST + 3] = [1, 7.0, 0.0, 0.0]  # constant: no marginal cost
    g[6, idx_gen.GEN_STATUS] = 0  # out of service
    g[7, idx_gen.MBASE] = 0.0  # no machine base
    g[8, [idx_gen.PMIN, idx_gen.PMAX, idx_gen.PG]] = [0.0, 300.0, 400.0]  # PG above PMAX
    return ppc


def note_for(case, unit: str) -> str:
    rows = case.notes[case.notes["unit"] == unit]
    assert len(rows) >= 1, f"no note for {unit}"
    return " / ".join(rows["what"] + ": " + rows["action"])


def test_every_special_unit_gets_its_note() -> None:
    case = read_case(special_case())
    names = list(read_case("case118").generators.index)
    assert "fixed output" in note_for(case, names[0])
    assert "no capacity" in note_for(case, names[1])
    assert "storage" in note_for(case, names[2])
    assert "dispatchable load" in note_for(case, names[3])
    assert "linear cost" in note_for(case, names[4])
    assert "2·xi + a > 0" in note_for(case, names[4])
    assert "zero cost" in note_for(case, names[5])
    assert "out of service" in note_for(case, names[6])
    assert names[6] not in case.generators.index
    assert "PG = 400 MW" in note_for(case, names[8])
    assert case.generators.loc[names[8], "P0"] == 300.0
    s_n = case.defaults_used[(case.defaults_used["unit"] == names[7])
                             & (case.defaults_used["column"] == "S_n")]  # fmt: skip
    assert len(s_n) == 1 and "no rating" in s_n["source"].iloc[0]
    g = case.generators
    assert (g.loc[names[4], "xi"], g.loc[names[4], "beta"]) == (0.0, 25.0)
    assert (g.loc[names[5], "xi"], g.loc[names[5], "beta"], g.loc[names[5], "alpha"]) == (0, 0, 7)
    assert g.loc[names[3], ["p_min", "p_max"]].tolist() == [-30.0, 0.0]


def test_special_units_still_match_the_dc_opf() -> None:
    ppc = special_case()
    case = read_case(ppc)
    assert_matches_dc_opf(case, ppc)  # linear costs: compared by total cost
    eq = equilibrium_of(case)
    names = list(case.generators.index)
    assert eq.dispatch[names[0]] == 50.0  # fixed output
    assert eq.dispatch[names[1]] == 0.0  # no capacity
    assert eq.dispatch[names[5]] == case.generators.loc[names[5], "p_max"]  # free energy


def test_linear_cost_ties_compare_by_total_cost() -> None:
    ppc = pypower_case("case57")
    # every unit linear at one price: the least-cost dispatch is any split of the demand
    ppc["gencost"][:, idx_cost.NCOST : idx_cost.COST + 3] = [2, 30.0, 0.0, 0.0]
    case = read_case(ppc)
    assert assert_matches_dc_opf(case, ppc) >= 0.0
    assert case.market["p0"] == 30.0


# -------------------------------------------------------------- pandapower


@pytest.mark.parametrize("name", ["case9", "case14"])
def test_pandapower_network_gives_the_units_and_costs_of_its_matpower_dict(name: str) -> None:
    pn = pytest.importorskip("pandapower.networks")
    net = getattr(pn, name)()
    via_pandapower = read_case(net)
    via_dict = read_case(pypower_case(name))
    a, b = via_pandapower.generators, via_dict.generators
    assert list(a.index) == list(b.index)
    columns = ["alpha", "beta", "xi", "p_min", "p_max", "bus", "d"]
    np.testing.assert_allclose(a[columns].to_numpy(float), b[columns].to_numpy(float),
                               rtol=0, atol=1e-9)  # fmt: skip
    assert not via_pandapower.notes["what"].str.contains("negative p_min").any()
    assert via_pandapower.market["p0"] == pytest.approx(via_dict.market["p0"], abs=1e-9)


def test_pandapower_missing_is_a_named_error(monkeypatch) -> None:
    pn = pytest.importorskip("pandapower.networks")
    net = pn.case9()
    monkeypatch.setitem(sys.modules, "pandapower.converter.matpower.to_mpc", None)
    with pytest.raises(CaseError, match=r"dispatch\[grid\]"):
        read_case(net)


# -------------------------------------------------------------- bad cases


def test_unknown_name_lists_the_shipped_cases() -> None:
    with pytest.raises(CaseError) as info:
        read_case("case2000")
    assert info.value.field == "case"
    assert "case118" in str(info.value)


def test_missing_gencost_is_named() -> None:
    ppc = pypower_case("case14")
    del ppc["gencost"]
    with pytest.raises(CaseError) as info:
        read_case(ppc)
    assert info.value.field == "gencost"


def test_no_in_service_generator_is_an_error() -> None:
    ppc = pypower_case("case14")
    ppc["gen"][:, idx_gen.GEN_STATUS] = 0
    with pytest.raises(CaseError, match="no in-service generator"):
        read_case(ppc)


def test_pmax_below_pmin_names_the_generator() -> None:
    ppc = pypower_case("case14")
    ppc["gen"][2, [idx_gen.PMIN, idx_gen.PMAX]] = [10.0, -5.0]
    with pytest.raises(CaseError) as info:
        read_case(ppc)
    assert (info.value.generator, info.value.field) == ("G3@bus3", "gen.PMAX")
    assert "PMAX = -5 MW is below PMIN = 10 MW" in str(info.value)


def test_non_finite_limit_names_the_generator() -> None:
    ppc = pypower_case("case30")
    ppc["gen"][1, idx_gen.PMAX] = np.nan
    with pytest.raises(CaseError) as info:
        read_case(ppc)
    assert (info.value.generator, info.value.field) == ("G2@bus2", "gen.PMAX")


def test_cubic_and_concave_costs_are_refused() -> None:
    ppc = pypower_case("case14")
    ppc["gencost"] = np.hstack([ppc["gencost"], np.zeros((5, 1))])
    ppc["gencost"][1, idx_cost.NCOST : idx_cost.COST + 4] = [4, 0.001, 0.25, 20, 0]
    with pytest.raises(CaseError, match="degree 3") as info:
        read_case(ppc)
    assert info.value.generator == "G2@bus2"
    ppc["gencost"][1, idx_cost.NCOST : idx_cost.COST + 4] = [4, 0.0, 0.25, 20, 0]
    assert read_case(ppc).generators.loc["G2@bus2", "xi"] == 0.25  # zero leading coefficient
    ppc["gencost"][1, idx_cost.NCOST : idx_cost.COST + 4] = [3, -0.1, 20, 0, 0]
    with pytest.raises(CaseError, match="concave"):
        read_case(ppc)


def test_piecewise_linear_costs_are_refused_or_fitted() -> None:
    ppc = pypower_case("case30pwl")
    with pytest.raises(CaseError, match="piecewise") as info:
        read_case(ppc)
    assert info.value.generator == "G1@bus1" and info.value.field == "gencost"
    case = read_case(ppc, piecewise="fit")
    assert (case.generators["xi"] >= 0).all()
    for k, unit in enumerate(case.generators.index):
        row = ppc["gencost"][k]
        n = int(row[idx_cost.NCOST])
        p, f = row[idx_cost.COST : idx_cost.COST + 2 * n : 2], row[idx_cost.COST + 1 :: 2][:n]
        c2, c1, c0 = np.polyfit(p, f, 2)  # convex here, so the bounded fit is the plain one
        assert c2 > 0
        g = case.generators.loc[unit]
        np.testing.assert_allclose([g.xi, g.beta, g.alpha], [c2, c1, c0], rtol=1e-8, atol=1e-8)
        assert "piecewise-linear" in note_for(case, unit)
    with pytest.raises(CaseError, match="piecewise"):
        read_case("case14", piecewise="guess")


def test_unreachable_load_is_an_error() -> None:
    ppc = small_case()
    ppc["branch"][2, idx_brch.BR_STATUS] = 0  # bus 4 (10 MW) loses its only branch
    with pytest.raises(CaseError, match="bus 4 carries 10 MW"):
        read_case(ppc)


def test_infeasible_demand_is_an_infeasible_error() -> None:
    ppc = small_case()
    ppc["gen"][:, idx_gen.PMAX] = 10.0
    with pytest.raises(InfeasibleError):
        read_case(ppc)


def test_bad_m_file_and_bad_source_are_case_errors(tmp_path) -> None:
    path = tmp_path / "broken.m"
    path.write_text("mpc.bus = [1 2 3];\n")
    with pytest.raises(CaseError):
        read_case(path)
    with pytest.raises(CaseError, match="no such file"):
        read_case(tmp_path / "missing.m")
    with pytest.raises(CaseError):
        read_case(42)
    assert issubclass(CaseError, DispatchError)


# -------------------------------------------------------------- dynamics and market


def test_dynamic_defaults_are_listed_with_their_source() -> None:
    case = read_case("case30")
    used = case.defaults_used
    steam = UNIT_DEFAULTS["steam"]
    for column, spec in steam.items():
        rows = used[used["column"] == column]
        assert len(rows) == case.n_units
        assert (case.generators[column] == spec.value).all()
        assert rows["source"].str.len().min() > 10
    assert used["source"][used["column"] == "H"].str.contains("Kundur").all()


def test_dynamic_table_merges_by_name_then_by_bus() -> None:
    table = pd.DataFrame(
        [
            {"bus": 2, "H": 6.0, "R": 0.04},
            {"name": "G2@bus2", "H": 7.0},
            {"name": "G1@bus1", "T_m": 0.5, "S_n": 150.0},
        ]
    )
    case = read_case("case30", dynamics=table)
    g, used = case.generators, case.defaults_used
    assert g.loc["G2@bus2", "H"] == 7.0  # the name's row wins over the bus's
    assert g.loc["G2@bus2", "R"] == 0.04  # the bus's row fills what the name's leaves
    assert (g.loc["G1@bus1", "T_m"], g.loc["G1@bus1", "S_n"]) == (0.5, 150.0)
    given = {("G2@bus2", "H"), ("G2@bus2", "R"), ("G1@bus1", "T_m")}
    listed = set(zip(used["unit"], used["column"], strict=True))
    assert not given & listed
    assert ("G1@bus1", "H") in listed


def test_machine_base_default_and_its_override() -> None:
    case = read_case("case14")  # mBase = 100 MVA everywhere; G1 and G2 exceed 100 MW
    used = case.defaults_used[case.defaults_used["column"] == "S_n"].set_index("unit")
    assert sorted(used.index) == ["G1@bus1", "G2@bus2"]
    assert case.generators.loc["G1@bus1", "S_n"] == pytest.approx(332.4 / 0.9)
    assert case.generators.loc["G3@bus3", "S_n"] == 100.0  # mBase kept: 100 MW fits 100 MVA
    given = read_case("case14", dynamics=[{"name": "G1@bus1", "S_n": 400.0}])
    used = given.defaults_used[given.defaults_used["column"] == "S_n"]
    assert list(used["unit"]) == ["G2@bus2"]
    assert given.generators.loc["G1@bus1", "S_n"] == 400.0


def test_dynamic_table_errors_name_the_generator_or_column(tmp_path) -> None:
    with pytest.raises(DynamicsError) as info:
        read_case("case30", dynamics=[{"name": "G9@bus9", "H": 5.0}])
    assert info.value.generator == "G9@bus9"
    with pytest.raises(DynamicsError, match="bus 3"):
        read_case("case30", dynamics=[{"bus": 3, "H": 5.0}])
    with pytest.raises(DynamicsError) as info:
        read_case("case30", dynamics=[{"name": "G1@bus1", "Hx": 5.0}])
    assert info.value.field == "dynamics.Hx"
    with pytest.raises(DispatchError) as info:
        read_case("case30", dynamics=[{"name": "G1@bus1", "H": -1.0}])
    assert (info.value.generator, info.value.field) == ("G1@bus1", "H")
    path = tmp_path / "dyn.csv"
    path.write_text("name,H\nG1@bus1,5.5\n")
    assert read_case("case30", dynamics=path).generators.loc["G1@bus1", "H"] == 5.5


@pytest.mark.parametrize("name", SHIPPED)
def test_market_default_is_price_taking_at_the_marginal_price(name: str) -> None:
    case = read_case(name)
    assert case.market["a"] == 0.0
    assert case.market["p0"] > 0
    result = dispatch.equilibrium(dispatch.load_scenario(case.to_body()))
    assert result.price == pytest.approx(case.market["p0"], abs=1e-9)
    assert result.least_cost is not None
    assert result.least_cost.system_marginal_price == pytest.approx(case.market["p0"], abs=1e-9)


def test_cases_command_lists_the_shipped_cases(capsys) -> None:
    assert main(["cases"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in out[1:] if line.startswith("case")}
    assert list(rows) == SHIPPED
    assert rows["case118"] == ["118", "54", "4242.00", "0"]  # 9,900 MVA placeholders: unrated
    assert rows["case300"][:2] == ["300", "69"]
