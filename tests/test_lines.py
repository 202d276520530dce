"""Transmission limits and LMPs, against PYPOWER's DC OPF, its PTDF and an independent QP.

For a = 0 the equilibrium with line limits is the DC OPF: PYPOWER's ``rundcopf``
(its own B matrices, its own interior-point QP) gives the dispatch, the LMPs
(``LAM_P``), the flows and the cost. For a > 0 cvxpy with CLARABEL solves the
Cournot potential on PYPOWER's ``makePTDF``. The KKT conditions are recomputed
here from the outputs, the LMPs and the flows, never read from the result.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re

import cvxpy as cp
import numpy as np
import pytest
from pypower import idx_brch, idx_bus, idx_gen
from pypower.api import ppoption, rundcopf
from pypower.ext2int import ext2int
from pypower.makeBdc import makeBdc
from pypower.makePTDF import makePTDF

import dispatch
from api.results import equilibrium_payload
from api.schemas import EquilibriumPublic
from dispatch.cli import main
from dispatch.errors import InfeasibleError, LineLimitError, ScenarioError
from dispatch.io.cases import grid_case_names, read_case
from dispatch.io.data import data_path
from dispatch.market.lines import Transmission
from dispatch.plots import plot_lmp, save_lmp

PGLIB = ["pglib_opf_case5_pjm", "pglib_opf_case30_ieee", "pglib_opf_case39_epri__api",
         "pglib_opf_case118_ieee", "pglib_opf_case300_ieee"]  # fmt: skip
CASES = grid_case_names()
MW_TOL = 1e-4
LMP_TOL = 1e-3
OPF_OPTIONS = ppoption(
    VERBOSE=0, OUT_ALL=0, OPF_VIOLATION=1e-10, PDIPM_GRADTOL=1e-10,
    PDIPM_COMPTOL=1e-10, PDIPM_COSTTOL=1e-10, PDIPM_FEASTOL=1e-10,
)  # fmt: skip


def case_dict(name: str) -> dict:
    return copy.deepcopy(read_case(name).matpower)


def rundcopf_of(ppc: dict) -> dict:
    result = rundcopf(ppc, OPF_OPTIONS)
    assert result["success"]
    return result


def opf_rows(names) -> np.ndarray:
    return np.array([int(n.split("@")[0][1:]) - 1 for n in names])


def check_kkt(result, case, a: float) -> None:
    """Recompute the equilibrium's conditions from its outputs, LMPs and flows."""
    g = case.generators
    y = result.dispatch.to_numpy()
    lmp_at_unit = result.lmp.loc[g["bus"].to_numpy()].to_numpy()
    marginal = g["beta"].to_numpy() + (2 * g["xi"].to_numpy() + a) * y
    lo, hi = g["p_min"].to_numpy(), g["p_max"].to_numpy()
    inside = (y > lo + 1e-6) & (y < hi - 1e-6)
    assert np.max(np.abs(marginal - lmp_at_unit)[inside], initial=0.0) < 1e-6
    movable = lo < hi  # a fixed unit (p_min = p_max) has no condition
    at_lo, at_hi = movable & (y <= lo + 1e-6), movable & (y >= hi - 1e-6)
    assert np.all(marginal[at_lo] >= lmp_at_unit[at_lo] - 1e-6)  # would lose by producing more
    assert np.all(marginal[at_hi] <= lmp_at_unit[at_hi] + 1e-6)  # would lose by producing less
    assert y.sum() == pytest.approx(case.buses["demand_mw"].sum(), abs=1e-6)
    flows = result.line_flows
    rated = flows["monitored"]
    assert np.all(np.abs(flows["flow_mw"][rated]) <= flows["rating_mw"][rated] + 1e-6)
    mult = flows["multiplier"]
    slack = flows["rating_mw"] - flows["flow_mw"].abs()
    assert np.all((mult == 0) | (slack.abs() < 1e-6))  # complementarity
    assert np.all(mult * np.sign(flows["flow_mw"]) >= 0)  # μ⁺ on the from→to limit


# ---------------------------------------------------------------- data


def test_pglib_files_are_the_published_ones() -> None:
    readme = data_path("cases/README.md").read_text()
    for name in PGLIB:
        digest = hashlib.sha256(data_path(f"cases/{name}.m").read_bytes()).hexdigest()
        assert re.search(rf"`{name}\.m` \| `{digest}`", readme), name
        text = data_path(f"cases/{name}.m").read_text()
        assert f"function mpc = {name}" in text
        assert "Creative Commons Attribution 4.0" in data_path("cases/LICENSE-PGLIB").read_text()


@pytest.mark.parametrize("name", PGLIB)
def test_pglib_cases_load_by_stem_and_path_with_their_ratings(name: str) -> None:
    by_name = dispatch.load_scenario(name)
    by_path = read_case(data_path(f"cases/{name}.m"))
    rate = by_path.matpower["branch"][:, idx_brch.RATE_A]
    assert by_name.n_players == by_path.n_units
    np.testing.assert_array_equal(by_path.branches["rate_a_mva"], np.where(rate > 0, rate, np.inf))
    assert by_name.enforces_line_limits


@pytest.mark.parametrize("name", CASES)
def test_ptdf_is_pypowers(name: str) -> None:
    case = read_case(name)
    net = Transmission.from_case(case)
    internal = ext2int(case_dict(name))
    live = np.flatnonzero(net.live_bus)
    on = np.flatnonzero(case.matpower["branch"][:, idx_brch.BR_STATUS] > 0)
    slack = int(np.flatnonzero(internal["bus"][:, idx_bus.BUS_TYPE] == 3)[0])
    ref = makePTDF(internal["baseMVA"], internal["bus"], internal["branch"], slack)
    np.testing.assert_allclose(net.ptdf(on)[:, live], ref, atol=1e-10)


# ---------------------------------------------------------------- a = 0: the DC OPF


@pytest.mark.parametrize("name", CASES)
def test_equilibrium_with_limits_is_rundcopf(name: str) -> None:
    case = read_case(name)
    ppc = case_dict(name)
    opf = rundcopf_of(ppc)
    result = dispatch.equilibrium(name)
    rows = opf_rows(case.generators.index)
    pg = opf["gen"][rows, idx_gen.PG]
    y = result.dispatch.to_numpy()
    assert np.max(np.abs(y - pg)) <= MW_TOL
    np.testing.assert_allclose(result.lmp.to_numpy(), opf["bus"][:, idx_bus.LAM_P], atol=LMP_TOL)
    np.testing.assert_array_equal(result.lmp.index, case.matpower["bus"][:, idx_bus.BUS_I])
    np.testing.assert_allclose(result.line_flows["flow_mw"], opf["branch"][:, idx_brch.PF],
                               atol=MW_TOL)  # fmt: skip
    g = case.generators
    cost = float(np.sum(g["alpha"] + g["beta"] * y + g["xi"] * y * y))
    assert cost == pytest.approx(opf["f"], rel=1e-9)
    lam = result.energy_price
    np.testing.assert_allclose(result.lmp, lam + result.lmp_congestion, atol=1e-9)
    # congestion rent: what loads pay less what units earn, at the LMPs
    injection = np.zeros(case.n_buses)
    pos = {b: k for k, b in enumerate(case.buses.index)}
    np.add.at(injection, [pos[b] for b in g["bus"]], y)
    internal = ext2int(case_dict(name))
    *_, p_shift, _ = makeBdc(internal["baseMVA"], internal["bus"], internal["branch"])
    shift = np.zeros(case.n_buses)
    shift[np.flatnonzero(case.buses["type"].to_numpy() != 4)] = p_shift * internal["baseMVA"]
    rent = float(result.lmp.to_numpy() @ (case.buses["demand_mw"].to_numpy() + shift - injection))
    assert result.congestion_rent == pytest.approx(rent, abs=1e-6 * max(1.0, abs(rent)))
    check_kkt(result, case, 0.0)


def test_issue_figures_case5_pjm() -> None:
    result = dispatch.equilibrium("pglib_opf_case5_pjm")
    free = dispatch.equilibrium("pglib_opf_case5_pjm", line_limits="ignore")
    case = read_case("pglib_opf_case5_pjm")
    g = case.generators

    def cost(r) -> float:
        y = r.dispatch.to_numpy()
        return float(np.sum(g["alpha"] + g["beta"] * y + g["xi"] * y * y))

    assert round(cost(result), 2) == 17479.90
    assert round(cost(free), 2) == 14810.00
    binding = result.line_flows[result.line_flows["multiplier"] != 0]
    assert len(binding) == 1 and float(binding["flow_mw"].abs().iloc[0]) == pytest.approx(240.0)
    assert (round(float(result.lmp.min()), 2), round(float(result.lmp.max()), 2)) == (10.0, 39.94)
    # without limits the same branch is overloaded
    assert float(free.line_flows.loc[binding.index, "loading"].iloc[0]) > 1.0


def test_issue_figures_case39_epri_api() -> None:
    result = dispatch.equilibrium("pglib_opf_case39_epri__api")
    assert int((result.line_flows["multiplier"] != 0).sum()) == 5
    assert (round(float(result.lmp.min()), 2), round(float(result.lmp.max()), 2)) == (18.16, 38.15)
    assert round(result.congestion_rent) == 36857


def test_ignore_and_placeholder_ratings_keep_the_exact_dispatch() -> None:
    for name in ("case14", "case118", "case300"):
        scenario = dispatch.load_scenario(name)
        assert not scenario.enforces_line_limits
        base = dispatch.equilibrium(
            dispatch.load_scenario(scenario.generators, p0=scenario.price.p0, a=0.0)
        )
        r = dispatch.equilibrium(scenario)
        np.testing.assert_array_equal(r.dispatch.to_numpy(), base.dispatch.to_numpy())
        assert r.multiplier == base.multiplier and r.method == "exact-dispatch"
        assert r.line_limits == "ignore"
    r = dispatch.equilibrium("pglib_opf_case39_epri__api", line_limits="ignore")
    base = dispatch.equilibrium(dispatch.load_scenario("pglib_opf_case39_epri__api").generators,
                                p0=dispatch.load_scenario("pglib_opf_case39_epri__api").price.p0,
                                a=0.0)  # fmt: skip
    np.testing.assert_array_equal(r.dispatch.to_numpy(), base.dispatch.to_numpy())
    assert r.method == "exact-dispatch" and np.ptp(r.lmp) == 0
    assert (r.line_flows["loading"] > 1).sum() > 0  # the overloads are reported


def test_infeasible_limits_name_the_branches() -> None:
    ppc = case_dict("pglib_opf_case5_pjm")
    ppc["branch"][:, idx_brch.RATE_A] = [400, 426, 426, 426, 426, 5]  # branch 6 (4-5) at 5 MW
    ppc["gen"][4, idx_gen.PMAX] = 600
    ppc["gen"][3, idx_gen.PMAX] = 0.0  # bus 4 has no unit left; its 300 MW must cross branches
    ppc["bus"][:, idx_bus.PD] = [0, 300, 300, 400, 0]
    ppc["branch"][:, idx_brch.RATE_A] = [5, 5, 5, 400, 400, 5]
    with pytest.raises(LineLimitError) as info:
        dispatch.equilibrium(ppc)
    assert isinstance(info.value, InfeasibleError)
    assert info.value.branches and info.value.field == "line_limits"
    for k in info.value.branches:
        assert f"branch {k} " in str(info.value)


def test_line_limits_option_is_checked() -> None:
    with pytest.raises(ScenarioError, match="line_limits"):
        dispatch.load_scenario("pglib_opf_case5_pjm", line_limits="sometimes")
    with pytest.raises(ScenarioError, match="line_limits"):
        dispatch.load_scenario("seed", line_limits="enforce")
    s = dispatch.load_scenario("pglib_opf_case5_pjm", line_limits="ignore")
    assert s.to_dict()["line_limits"] == "ignore"


# ---------------------------------------------------------------- a > 0: the Cournot potential


def independent_qp(name: str, a: float, p0: float) -> tuple[np.ndarray, np.ndarray]:
    """Cournot potential with line limits on PYPOWER's PTDF, by cvxpy + CLARABEL; y and LMPs."""
    case = read_case(name)
    internal = ext2int(case_dict(name))
    bus = internal["bus"]
    slack = int(np.flatnonzero(bus[:, idx_bus.BUS_TYPE] == 3)[0])
    ptdf = makePTDF(internal["baseMVA"], bus, internal["branch"], slack)
    g = case.generators
    pos = {b: k for k, b in enumerate(case.buses.index)}
    cg = np.zeros((bus.shape[0], len(g)))
    cg[[pos[b] for b in g["bus"]], np.arange(len(g))] = 1.0
    d = bus[:, idx_bus.PD] + bus[:, idx_bus.GS]
    rate = internal["branch"][:, idx_brch.RATE_A]
    rated = (rate > 0) & (rate < 9900)
    y = cp.Variable(len(g))
    sigma = cp.sum(y)
    cost = g["alpha"].to_numpy() @ np.ones(len(g)) + g["beta"].to_numpy() @ y
    cost += cp.sum(cp.multiply(g["xi"].to_numpy(), cp.square(y)))
    objective = cost - p0 * sigma + (a / 2) * (cp.square(sigma) + cp.sum_squares(y))
    flow = ptdf[rated] @ (cg @ y - d)
    balance = sigma == d.sum()
    upper, lower = flow <= rate[rated], flow >= -rate[rated]
    box = [y >= g["p_min"].to_numpy(), y <= g["p_max"].to_numpy()]
    cp.Problem(cp.Minimize(objective), [balance, upper, lower, *box]).solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10
    )
    # stationarity: ∇ + μ_bal + PTDFᵀ(ν⁺ − ν⁻) = 0 ⇒ LMP_b = p0 − a·Σd − μ_bal − Σ_l PTDF_lb·ν_l
    nu = np.asarray(upper.dual_value) - np.asarray(lower.dual_value)
    lam = p0 - a * d.sum() - float(balance.dual_value)
    return np.asarray(y.value), lam - ptdf[rated].T @ nu


@pytest.mark.parametrize("name", PGLIB[:4])
@pytest.mark.parametrize("a", [0.01, 0.1])
def test_cournot_with_limits_is_an_independent_qp(name: str, a: float) -> None:
    scenario = dispatch.load_scenario(name, a=a)
    result = dispatch.equilibrium(scenario)
    y_ref, lmp_ref = independent_qp(name, a, scenario.price.p0)
    assert np.max(np.abs(result.dispatch.to_numpy() - y_ref)) <= MW_TOL
    np.testing.assert_allclose(result.lmp.to_numpy(), lmp_ref, atol=LMP_TOL)
    check_kkt(result, read_case(name), a)
    # the game's multiplier and price, in the sign of the exact solver
    demand = float(scenario.generators["d"].sum())
    assert result.price == pytest.approx(scenario.price.p0 - a * demand)
    assert result.multiplier == pytest.approx(result.price - result.energy_price)


# ---------------------------------------------------------------- reports


def test_cli_reports_binding_lines_lmps_and_rundcopf(capsys) -> None:
    assert main(["equilibrium", "pglib_opf_case5_pjm"]) == 0
    out = capsys.readouterr().out
    assert "binding: 1, over their rating: 0" in out
    assert "branch 6 (4-5): -240.00 MW of 240" in out
    assert "LMP 10.00 to 39.94 $/MWh" in out
    assert "DC OPF with line limits (PYPOWER rundcopf): cost 17479.90 $/h" in out
    assert main(["equilibrium", "pglib_opf_case5_pjm", "--json", "--line-limits", "ignore"]) == 0
    body = json.loads(capsys.readouterr().out)
    assert body["line_limits"] == "ignore" and body["binding_lines"] == []
    assert len(body["lmp"]) == 5 and len(body["line_flows"]) == 6
    assert main(["cases"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in PGLIB)


def test_http_payload_carries_lmps_and_line_flows() -> None:
    payload = equilibrium_payload(dispatch.equilibrium("pglib_opf_case39_epri__api"))
    body = EquilibriumPublic(**payload, scenario_name="pglib_opf_case39_epri__api", n_units=10)
    assert body.line_limits == "enforce" and len(body.lmp) == 39 and len(body.line_flows) == 46
    prices = [p.lmp for p in body.lmp]
    assert (round(min(prices), 2), round(max(prices), 2)) == (18.16, 38.15)
    assert sum(f.multiplier != 0 for f in body.line_flows) == 5
    for p in body.lmp:
        assert p.lmp == pytest.approx(body.energy_price + p.congestion, abs=1e-9)
    bare = equilibrium_payload(dispatch.equilibrium())
    assert (
        "lmp" not in bare and EquilibriumPublic(**bare, scenario_name="seed", n_units=6).lmp is None
    )


@pytest.mark.parametrize("name", ["pglib_opf_case5_pjm", "pglib_opf_case39_epri__api"])
def test_equilibrium_with_limits_is_pandapowers_dc_opf(name: str) -> None:
    pp = pytest.importorskip("pandapower")
    from_ppc = pytest.importorskip("pandapower.converter.pypower.from_ppc").from_ppc
    case = read_case(name)
    net = from_ppc(case_dict(name), f_hz=60)
    pp.rundcopp(net, delta=1e-10)
    assert net.OPF_converged
    result = dispatch.equilibrium(name)
    g = case.generators
    y = result.dispatch.to_numpy()
    assert float(np.sum(g["alpha"] + g["beta"] * y + g["xi"] * y * y)) == pytest.approx(
        net.res_cost, rel=1e-8
    )
    np.testing.assert_allclose(result.lmp.to_numpy(), net.res_bus["lam_p"], atol=LMP_TOL)
    # output per bus (pandapower splits the units into ext_grid, gen and sgen tables)
    theirs = np.zeros(case.n_buses)
    at = {b: k for k, b in enumerate(net.bus.index)}  # pandapower's buses in the case's order
    for table in ("ext_grid", "gen", "sgen"):
        rows = [at[b] for b in net[table]["bus"]]
        np.add.at(theirs, rows, net[f"res_{table}"]["p_mw"].to_numpy())
    ours = np.zeros(case.n_buses)
    pos = {b: k for k, b in enumerate(case.buses.index)}
    np.add.at(ours, [pos[b] for b in g["bus"]], y)
    assert np.max(np.abs(ours - theirs)) <= MW_TOL


def test_lmp_plot_of_a_grid_case(tmp_path) -> None:
    path = save_lmp(dispatch.equilibrium("pglib_opf_case5_pjm"), tmp_path / "lmp.png")
    assert path.read_bytes().startswith(b"\x89PNG")
    ax = plot_lmp(dispatch.equilibrium("pglib_opf_case5_pjm"))
    assert [round(p.get_height(), 2) for p in ax.patches] == [16.98, 26.38, 30.0, 39.94, 10.0]
    assert "1 binding line(s): 4-5" in ax.get_title()
    with pytest.raises(ValueError, match="grid case"):
        plot_lmp(dispatch.equilibrium())
