"""Time-varying operation: events, profiles, the moving reference, warm starts.

The reference of every segment is checked against ``dispatch.equilibrium`` on
the scenario with that segment's demand and limits, and that in turn against
scipy's SLSQP on the equivalent QP (design brief 2.5), which nobody here wrote.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient
from scipy import integrate as sp_integrate
from scipy import optimize

import dispatch
from dispatch.errors import EventError, InfeasibleEventError
from dispatch.events import Conditions, Event, read_profile, schedule, shipped_profile, table_with
from dispatch.integrate import integrate_segments
from dispatch.simulate import build_closed_loop

TOL = 1e-4  # MW


def _qp_dispatch(table: pd.DataFrame, p0: float, a: float) -> np.ndarray:
    """The variational equilibrium as the QP of the brief (2.5), solved by scipy."""
    beta, xi = table["beta"].to_numpy(), table["xi"].to_numpy()
    lo, hi = table["p_min"].to_numpy(), table["p_max"].to_numpy()
    D = float(table["d"].sum())
    lin = beta - (p0 - a * D)

    def f(y: np.ndarray) -> float:
        return float(np.sum(lin * y + (xi + a / 2) * y * y))

    def g(y: np.ndarray) -> np.ndarray:
        return lin + (2 * xi + a) * y

    y0 = np.clip(np.full(lo.size, D / lo.size), lo, hi)
    res = optimize.minimize(
        f, y0, jac=g, method="SLSQP", bounds=list(zip(lo, hi, strict=True)),
        constraints=[{"type": "eq", "fun": lambda y: y.sum() - D, "jac": lambda y: np.ones_like(y)}],
        options={"ftol": 1e-12, "maxiter": 500},
    )  # fmt: skip
    assert res.success
    return res.x


def _end_of_segments(result):
    """Index of the last sample in each segment."""
    seg = result.segment_of_sample
    return [int(np.flatnonzero(seg == k)[-1]) for k in range(len(result.segments))]


# ---------------------------------------------------------------------- tracking
STEPS = [
    {"time_s": 80.0, "unit": "G5", "demand_mw": 23.0},
    {"time_s": 160.0, "unit": "G2", "p_max": 47.0},
    {"time_s": 160.0, "unit": "G3", "demand_mw": 31.0},
    {"time_s": 240.0, "unit": "G6", "p_min": 22.0, "p_max": 33.0},
]


@pytest.fixture(scope="module")
def steps():
    return dispatch.simulate("seed", events=STEPS, horizon_s=320.0, samples=321)


def test_after_each_step_the_dispatch_reaches_the_new_equilibrium(steps):
    scenario = dispatch.load_scenario("seed")
    assert len(steps.segments) == 4
    for k, idx in enumerate(_end_of_segments(steps)):
        seg = steps.segments[k]
        modified = scenario.replace(generators=table_with(scenario.generators, seg.conditions))
        ref = dispatch.equilibrium(modified)
        y = steps.y[idx, :, 0]
        np.testing.assert_allclose(y, ref.dispatch.to_numpy(), atol=TOL)
        np.testing.assert_allclose(steps.segment_equilibria[k].y[:, 0], ref.dispatch, atol=1e-12)
        qp = _qp_dispatch(modified.generators, scenario.price.p0, scenario.price.a)
        np.testing.assert_allclose(ref.dispatch.to_numpy(), qp, atol=1e-6)
        assert np.all(y >= seg.p_min - 1e-12) and np.all(y <= seg.p_max + 1e-12)
    # The last one is the scenario with the last event applied.
    assert steps.converged
    final = scenario.replace(generators=table_with(scenario.generators, steps.segments[-1].conditions))
    np.testing.assert_allclose(steps.final_dispatch, dispatch.equilibrium(final).dispatch, atol=TOL)


def test_reference_and_tracking(steps):
    traj = steps.trajectories
    assert "reference_mw" in traj.columns
    at = traj[traj["time_s"] == 200.0].set_index("unit")["reference_mw"]
    np.testing.assert_allclose(at.to_numpy(), steps.segment_equilibria[2].y[:, 0], atol=0)
    tr = steps.tracking
    assert list(tr["start_s"]) == [0.0, 80.0, 160.0, 240.0]
    assert tr.loc[1, "cause"] == "events[0]" and tr.loc[2, "cause"] == "events[1], events[2]"
    assert (tr["final_error_mw"] <= TOL).all()
    # Re-converged within each 80 s segment, measured on the stepping grid.
    assert tr["reconverge_s"].notna().all() and (tr["reconverge_s"] < 80).all()
    assert (tr["resolution"] == "stepping grid").all()
    # The error right after a step is the step's size, at least.
    jump = np.abs(steps.segment_equilibria[1].y - steps.segment_equilibria[0].y).max()
    assert tr.loc[1, "max_error_mw"] >= jump - 1e-9
    np.testing.assert_allclose(tr["price"], [eq.price for eq in steps.segment_equilibria])


def test_the_exact_switches_agree_with_solve_ivp():
    """The segment-switching stepper against scipy's Radau restarted at each event."""
    s = dispatch.load_scenario("seed")
    loops = []
    t = np.linspace(0.0, 60.0, 61)
    starts = np.array([0.0, 20.0, 40.0])
    for d5, pmax1 in ((33.0, 30.0), (23.0, 30.0), (23.0, 26.0)):
        g = s.generators.copy()
        g.loc["G5", "d"], g.loc["G1", "p_max"] = d5, pmax1
        loops.append(build_closed_loop(s.replace(generators=g)))
    exact = integrate_segments(loops, starts, loops[0].initial_state(), t, "exact")
    assert exact.stats["segments"] == 3 and exact.stats["term_stacks"] > 0
    x = loops[0].initial_state()
    states = [x]
    for k, loop in enumerate(loops):
        grid = t[(t >= starts[k]) & (t <= (starts[k + 1] if k + 1 < 3 else 60.0))]
        sol = sp_integrate.solve_ivp(loop.rhs, (grid[0], grid[-1]), x, method="Radau",
                                     t_eval=grid, rtol=1e-11, atol=1e-12)  # fmt: skip
        states.append(sol.y.T[1:])
        x = sol.y[:, -1]
    ref = np.vstack(states)
    np.testing.assert_allclose(exact.states, ref, atol=2e-6)


# ----------------------------------------------------------------------- outages
def test_a_forced_outage_drives_the_unit_to_zero_and_the_others_take_up_the_load():
    outage = [{"time_s": 60.0, "unit": "G1", "p_min": 0.0, "p_max": 0.0}]
    r = dispatch.simulate("seed-text-demand", events=outage, horizon_s=400.0, samples=401)
    before = r.y[np.flatnonzero(r.time_s < 60)[-1], :, 0]
    assert before[0] > 20.0  # G1 was producing
    fin = r.final_dispatch
    assert fin["G1"] == 0.0
    assert abs(fin.sum() - 191.0) <= TOL  # the others serve the whole demand
    assert (fin.drop("G1") >= r.y[0, 1:, 0] - 1e-9).all() or fin.drop("G1").sum() > before[1:].sum()
    s = dispatch.load_scenario("seed-text-demand")
    out = s.replace(generators=table_with(s.generators, r.segments[-1].conditions))
    np.testing.assert_allclose(fin, dispatch.equilibrium(out).dispatch, atol=TOL)
    np.testing.assert_allclose(fin, _qp_dispatch(out.generators, 80.0, 0.1), atol=TOL)
    # The unit stays in the graph: its multiplier keeps reaching consensus.
    assert abs(r.mu[-1, 0, 0] - r.equilibrium.multiplier) <= TOL
    assert r.within_limits


# ---------------------------------------------------------------------- profiles
def test_a_profile_per_unit_or_as_a_total_with_shares_gives_the_same_run():
    s = dispatch.load_scenario("seed")
    names = list(s.names)
    d = s.generators["d"].to_numpy()
    totals = np.array([201.0, 195.0, 190.0])
    per_unit = pd.DataFrame(totals[:, None] * d[None, :] / d.sum(), columns=names)
    per_unit.insert(0, "time_s", [0.0, 40.0, 80.0])
    csv = per_unit.to_csv(index=False).encode()
    total = pd.DataFrame({"time_s": [0.0, 40.0, 80.0], "total_mw": totals})
    a = dispatch.simulate(s, profile=read_profile(csv), horizon_s=120, samples=121)
    b = dispatch.simulate(s, profile=total, horizon_s=120, samples=121)
    events = [{"time_s": t, "unit": n, "demand_mw": float(v)}
              for t, row in zip((40.0, 80.0), per_unit.to_numpy()[1:, 1:], strict=True)
              for n, v in zip(names, row, strict=True)]  # fmt: skip
    c = dispatch.simulate(s, events=events, horizon_s=120, samples=121)
    np.testing.assert_allclose(a.states, b.states, atol=1e-9)
    np.testing.assert_allclose(a.states, c.states, atol=1e-9)
    assert [seg.demand_mw.sum() for seg in a.segments] == pytest.approx(list(totals))


def test_the_shipped_day_profiles_fit_their_cases():
    for case, lo, hi in (("seed", 164.1, 201.0), ("case39", 1267.2, 6254.23)):
        s = dispatch.load_scenario(case)
        p = shipped_profile(case)
        total = p.total(list(s.names), s.generators["d"].to_numpy())
        assert p.time_s.size == 288 and p.time_s[1] - p.time_s[0] == 300.0
        assert total.max() == pytest.approx(s.generators["d"].sum(), abs=1e-4)
        assert lo - 0.1 <= total.min() <= lo + 0.1 and total.max() <= hi + 1e-3
        schedule(s.names, Conditions.of_table(s.generators), (), p, 0.0, 86_400.0)  # feasible


def test_profile_and_events_in_a_scenario_file(tmp_path):
    (tmp_path / "day.csv").write_text("time_s,G5\n0,33\n50,23\n")
    body = dispatch.load_scenario("seed").to_dict()
    body["profile"] = "day.csv"
    body["events"] = [{"time_s": 100.0, "unit": "G2", "p_max": 47.0}]
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(body))
    s = dispatch.load_scenario(path)
    assert s.events == (Event(100.0, "G2", p_max=47.0),)
    assert s.profile.demand_mw["G5"].tolist() == [33.0, 23.0]
    again = dispatch.load_scenario(s.to_dict())  # the expanded body round-trips
    assert again.events == s.events and again.profile.to_dict() == s.profile.to_dict()
    r = dispatch.simulate(s, horizon_s=150, samples=151)
    assert [seg.start_s for seg in r.segments] == [0.0, 50.0, 100.0]


# -------------------------------------------------------------------- warm start
def test_a_run_in_two_warm_started_halves_equals_one_run():
    s = dispatch.load_scenario("seed")
    day = shipped_profile("seed")
    whole = dispatch.simulate(s, profile=day, horizon_s=3600.0, samples=361)
    first = dispatch.simulate(s, profile=day, horizon_s=1800.0, samples=181)
    second = dispatch.simulate(s, profile=day, initial=first, horizon_s=1800.0, samples=181)
    assert second.time_s[0] == 1800.0 and second.time_s[-1] == 3600.0
    assert second.gains == first.gains and second.gains_source in ("initial", "given")
    joined = np.vstack([first.states, second.states[1:]])
    np.testing.assert_allclose(joined, whole.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(second.final_dispatch, whole.final_dispatch, atol=1e-9)
    assert [seg.start_s for seg in second.segments][:2] == [1800.0, 2100.0]


def test_a_warm_start_resets_nothing():
    first = dispatch.simulate("seed", events=[{"time_s": 10, "unit": "G5", "demand_mw": 23}],
                              horizon_s=20, samples=21)  # fmt: skip
    second = dispatch.simulate("seed", initial=first, horizon_s=5, samples=6)
    np.testing.assert_array_equal(second.states[0], first.states[-1])  # μ, z, η, w, plants
    assert float(second.segments[0].demand_mw.sum()) == 191.0  # the event's demand holds on
    assert np.abs(first.mu[-1]).max() > 0.1  # μ was not back at 0
    with pytest.raises(dispatch.ScenarioError, match="units"):
        dispatch.simulate("case14", initial=first, horizon_s=5)


# -------------------------------------------------------------------- bad events
BAD = [
    ([{"time_s": 10, "unit": "G9", "demand_mw": 3}], EventError, "events[0].unit", "unknown unit 'G9'"),
    ([{"time_s": 10, "unit": "G1", "demand_mw": 3}, {"time_s": 5, "unit": "G2", "demand_mw": 40}],
     EventError, "events[1].time_s", "must be sorted"),
    ([{"time_s": 500, "unit": "G1", "demand_mw": 3}], EventError, "events[0].time_s",
     "outside the run [0, 100) s"),
    ([{"time_s": 10, "unit": "G1", "p_max": 37}, {"time_s": 20, "unit": "G6", "p_min": 0, "p_max": 0}],
     InfeasibleEventError, "events[1]", "Σ p_min = 140 MW, Σ d = 201 MW, Σ p_max = 192 MW"),
    ([{"time_s": 10, "unit": "G2", "p_min": 55}], EventError, "events[0].p_min", "above p_max"),
    ([{"time_s": 10, "unit": "G2"}], EventError, "events[0]", "one or more of"),
]  # fmt: skip


@pytest.mark.parametrize(("events", "error", "field", "text"), BAD)
def test_bad_events_have_named_errors(events, error, field, text):
    with pytest.raises(error) as info:
        dispatch.simulate("seed", events=events, horizon_s=100, samples=11)
    assert info.value.field == field and text in str(info.value)
    if error is InfeasibleEventError:
        assert info.value.totals == (140.0, 201.0, 192.0) and info.value.time_s == 20.0
        assert info.value.index == 1 and isinstance(info.value, dispatch.InfeasibleError)


def test_bad_profiles_have_named_errors():
    with pytest.raises(EventError, match=r"profile\.demand_mw\.G9"):
        dispatch.simulate("seed", profile=pd.DataFrame({"time_s": [0], "G9": [1.0]}), horizon_s=5)
    with pytest.raises(InfeasibleEventError, match=r"profile\[1\].*Σ d = 300 MW"):
        dispatch.simulate("seed", profile=pd.DataFrame({"time_s": [0, 5], "total_mw": [201, 300]}))
    with pytest.raises(EventError, match=r"time_s\[1\]"):
        read_profile(b"time_s,G1\n5,1\n5,2\n")


def _cli(*args: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dispatch.cli", *args], capture_output=True,
                          text=True, cwd=tmp_path, timeout=300)  # fmt: skip


@pytest.mark.parametrize(("events", "error", "field", "text"), BAD[:4])
def test_bad_events_on_the_command_line(events, error, field, text, tmp_path):
    path = tmp_path / "events.json"
    path.write_text(json.dumps(events))
    out = _cli("simulate", "--events", str(path), "--horizon", "100", "--samples", "11", tmp_path=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and f"field '{field}'" in lines[0] and text in lines[0]


def test_events_and_profile_on_the_command_line(tmp_path):
    events = tmp_path / "events.json"
    events.write_text(json.dumps({"events": [{"time_s": 40, "unit": "G1", "p_max": 27}]}))
    profile = tmp_path / "profile.csv"
    profile.write_text("time_s,total_mw\n0,201\n20,195\n")
    out = _cli("simulate", "--events", str(events), "--profile", str(profile), "--horizon", "120",
               "--samples", "121", "--json", tmp_path=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout)
    assert [row["start_s"] for row in body["tracking"]] == [0.0, 20.0, 40.0]
    assert body["converged"] and body["dispatch"]["G1"] <= 27.0
    for name, p in body["equilibrium"]["dispatch"].items():
        assert body["dispatch"][name] == pytest.approx(p, abs=TOL)


# -------------------------------------------------------------------------- HTTP
@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from api.main import create_app
    from api.settings import Settings

    folder = tmp_path_factory.mktemp("service")
    settings = Settings(data_dir=folder, executor="thread", workers=2, wait_s=120.0)
    with TestClient(create_app(settings)) as c:
        yield c


def _body(**extra):
    body = dispatch.load_scenario("seed").to_dict()
    body["simulation"] = {"horizon_s": 100.0, "samples": 101}
    body.update(extra)
    return body


@pytest.mark.parametrize(("events", "error", "field", "text"), BAD)
def test_bad_events_over_http(client, events, error, field, text):
    r = client.post("/v1/simulations", json=_body(events=events))
    assert r.status_code == 422, r.text
    item = r.json()["detail"][0]
    assert item["field"] == field and text in item["msg"]
    path = field.replace("[", ".").replace("]", "").split(".")
    assert item["loc"] == ["body", *[int(p) if p.isdigit() else p for p in path]]


def test_a_posted_table_with_a_profile_and_an_outage_tracks_the_moving_equilibrium(client):
    table = dispatch.scenario.data_path("seed_table.csv").read_bytes()
    profile = b"time_s,total_mw\n0,185\n60,180\n"
    events = [{"time_s": 120, "unit": "G1", "p_min": 0, "p_max": 0}]
    r = client.post(
        "/v1/simulations",
        files={"table": ("seed.csv", table, "text/csv"), "profile": ("day.csv", profile, "text/csv")},
        data={"horizon_s": "240", "samples": "241", "events": json.dumps(events)},
    )
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["status"] == "succeeded" and run["converged"]
    assert [row["cause"] for row in run["tracking"]] == ["profile[0]", "profile[1]", "events[0]"]
    final = {e["name"]: e["p_mw"] for e in run["dispatch"]}
    assert final["G1"] == 0.0 and sum(final.values()) == pytest.approx(180.0, abs=TOL)
    # Trajectories in pages, the reference beside the simulated output.
    url = run["links"]["trajectories"]
    page = client.get(url, params={"offset": 0, "limit": 100}).json()
    assert page["samples"] == 100 and page["next_offset"] == 100 and page["total_samples"] == 241
    last = client.get(url, params={"offset": 200, "limit": 100}).json()
    assert last["samples"] == 41 and last["next_offset"] is None
    assert "reference_mw" in last["variables"]
    csv = client.get(url, params={"format": "csv", "offset": 100, "limit": 50})
    frame = pd.read_csv(io.StringIO(csv.text))
    assert len(frame) == 50 * 6 and csv.headers["x-next-offset"] == "150"
    # Continue the run by its id: nothing reset, the clock goes on.
    more = client.post("/v1/simulations", json={**_body(), "initial_run": run["id"],
                                                "simulation": {"horizon_s": 20.0, "samples": 21}})  # fmt: skip
    assert more.status_code == 201, more.text
    cont = more.json()
    assert cont["initial_run"] == run["id"] and cont["status"] == "succeeded"
    again = {e["name"]: e["p_mw"] for e in cont["dispatch"]}
    assert again["G1"] == 0.0 and sum(again.values()) == pytest.approx(180.0, abs=TOL)
    first = client.get(cont["links"]["trajectories"], params={"max_samples": 2}).json()
    assert first["columns"]["time_s"][0] == 240.0
    bad = client.post("/v1/simulations", json={**_body(), "initial_run": "nope"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "initial_run"]


def test_the_marginal_price_follows_the_segment_in_a_price_taking_market():
    """case14 (a = 0): p(σ) stays at p0 after a demand step, the marginal price p − μ moves
    to that of the scenario with the new demand, solved on its own."""
    s = dispatch.load_scenario("case14")
    unit = s.names[0]
    demand = float(s.generators.loc[unit, "d"]) + 10.0
    run = dispatch.simulate(s, events=[{"time_s": 5.0, "unit": unit, "demand_mw": demand}],
                            horizon_s=10.0, samples=101)  # fmt: skip
    after = dispatch.equilibrium(dispatch.load_scenario("case14", demand_mw={unit: demand}))
    first, second = run.tracking.iloc[0], run.tracking.iloc[1]
    assert second["price"] == pytest.approx(first["price"], rel=1e-12)  # p0: a = 0
    assert second["marginal_price"] == pytest.approx(after.price - after.multiplier, rel=1e-9)
    assert second["marginal_price"] > first["marginal_price"] + 0.5  # dearer units now set it
