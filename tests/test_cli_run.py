"""Tests of ``dispatch run`` and ``dispatch simulate``: files written, JSON, errors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from dispatch.cli import main

TOL_MW = 1e-4


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_one_error_line(status: int, out: str, err: str) -> str:
    assert status == 2
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dispatch: error: ")
    return lines[0]


# --------------------------------------------------------------------------- #
# dispatch run
# --------------------------------------------------------------------------- #


def test_run_writes_trajectories_summary_and_plots(capsys, tmp_path, references):
    ref = references["seed"]
    names = list(ref.dispatch)
    out = tmp_path / "seed-out"
    status, stdout, stderr = run(capsys, "run", "--out", str(out))
    assert status == 0, stderr
    assert "Traceback" not in stderr
    # The comparison: every unit with its equilibrium and simulated output.
    for name, value in ref.dispatch.items():
        line = next(ln for ln in stdout.splitlines() if ln.startswith(name + " "))
        numbers = [float(tok) for tok in line.split()[1:4]]
        assert numbers[0] == pytest.approx(value, abs=ref.tol)
        assert numbers[1] == pytest.approx(value, abs=TOL_MW)
    assert "equilibrium_mw" in stdout and "simulated_mw" in stdout
    assert "converged: yes" in stdout
    assert "upper" in stdout  # G6 on its limit
    # Trajectories.
    tr = pd.read_csv(out / "trajectories.csv")
    assert {"time_s", "unit", "P_mw", "y_mw", "mu", "eta_mw", "price", "imbalance_mw"} <= set(
        tr.columns
    )
    assert sorted(tr["unit"].unique()) == names
    last = tr[tr["time_s"] == tr["time_s"].max()].set_index("unit")["y_mw"]
    np.testing.assert_allclose(last[names].to_numpy(), ref.y_mw, atol=TOL_MW)
    # Summary.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is True
    assert summary["dispatch"] == pytest.approx(ref.dispatch, abs=TOL_MW)
    assert summary["stability"]["verdict"] == "converges"
    # Plots.
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["frequency.png", "multipliers.png", "price.png", "strategies.png"]
    for name in pngs:
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000
    assert f"to {out}" in stdout


def test_run_formation(capsys, tmp_path):
    out = tmp_path / "formation"
    status, stdout, stderr = run(
        capsys, "run", "formation", "--out", str(out), "--samples", "201", "--quiet"
    )
    assert status == 0, stderr
    assert "converged: yes" in stdout
    assert (out / "formation.png").is_file() and (out / "trajectories.csv").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["converged"] is True and summary["price"] is None


# --------------------------------------------------------------------------- #
# dispatch simulate --json
# --------------------------------------------------------------------------- #


def _json(stdout: str) -> dict:
    assert stdout.endswith("\n") and stdout.count("\n") == 1  # one object on one line
    return json.loads(stdout)


def test_simulate_json_for_the_seed(capsys, references):
    ref = references["seed"]
    status, stdout, stderr = run(capsys, "simulate", "--json", "--horizon", "90", "--samples", "91")
    assert status == 0, stderr
    body = _json(stdout)
    assert {"dispatch", "multiplier", "price", "converged"} <= set(body)
    assert body["converged"] is True
    assert list(body["dispatch"]) == list(ref.dispatch)
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, atol=TOL_MW)
    assert body["multiplier"] == pytest.approx(ref.mu, abs=TOL_MW)
    assert body["price"] == pytest.approx(ref.price, abs=TOL_MW)
    assert body["gains_source"] == "scenario"


def test_simulate_json_on_a_random_table_uses_automatic_gains(capsys, tmp_path, random_table):
    path = tmp_path / "units.csv"
    random_table(10, 5).to_csv(path, index=False)
    status, stdout, stderr = run(capsys, "simulate", str(path), "--json", "--samples", "201")
    assert status == 0, stderr
    body = _json(stdout)
    assert body["converged"] is True, body["criterion"]
    assert body["gains_source"] == "automatic"
    assert body["stability"]["verdict"] == "converges"
    expected = body["equilibrium"]["dispatch"]
    assert len(expected) == 10
    for name, value in body["dispatch"].items():
        assert value == pytest.approx(expected[name], abs=TOL_MW)
    assert sum(body["dispatch"].values()) == pytest.approx(pd.read_csv(path)["d"].sum(), abs=TOL_MW)


def test_simulate_overrides_change_the_market(capsys, references):
    status, stdout, stderr = run(
        capsys, "simulate", "--json", "--p0", "90", "--horizon", "90", "--samples", "46"
    )
    assert status == 0, stderr
    body = _json(stdout)
    # p0 moves the price and the multiplier, not the dispatch (docs/model.md, "Assumed values").
    np.testing.assert_allclose(list(body["dispatch"].values()), references["seed"].y_mw, atol=TOL_MW)
    assert body["price"] == pytest.approx(90 - 0.1 * 201, abs=TOL_MW)


def test_simulate_human_output(capsys):
    status, stdout, stderr = run(capsys, "simulate", "--horizon", "10", "--samples", "11")
    assert status == 0, stderr
    assert "converged: NO" in stdout  # 10 s is too short, and the output says so
    # the spectrum says converges; the run, still approaching, leaves it unconfirmed
    assert "stability report: unconfirmed (basis: local spectrum" in stdout
    assert "not converged: horizon too short" in stdout


# --------------------------------------------------------------------------- #
# errors
# --------------------------------------------------------------------------- #


def test_errors_are_one_line_with_exit_status_2(capsys, tmp_path):
    bad_table = tmp_path / "bad.csv"
    bad_table.write_text(
        "name,T_m,T_e,K_m,K_e,D,H,R,alpha,beta,xi,P0,d,p_min,p_max\n"
        "G1,0.35,0.10,1.0,1.0,5.0,4.0,0.05,5,12,1.0,30,30,20,\n"
    )
    bad_graph = tmp_path / "graph.json"
    bad_graph.write_text(
        json.dumps(
            {
                "generators": [
                    dict(name=f"G{i}", T_m=0.35, T_e=0.1, K_m=1.0, K_e=1.0, D=5.0, H=4.0,
                         R=0.05, alpha=5, beta=12, xi=1.0, P0=30, d=30, p_min=20, p_max=40)
                    for i in (1, 2, 3)
                ],
                "graph": {"edges": [["G1", "G2", 1.0], ["G2", "G3", 1.0], ["G3", "G1", 2.0]]},
            }
        )
    )  # fmt: skip
    bad_gains = tmp_path / "gains.json"
    body = {**json.loads(bad_graph.read_text()), "graph": None}
    bad_gains.write_text(json.dumps({**body, "controller": {"order": 3, "k": [-1, 3]}}))
    cases = [
        (["simulate", str(tmp_path / "missing.csv"), "--json"], "missing.csv"),
        (["simulate", str(bad_table), "--json"], "p_max"),
        (["simulate", str(bad_graph), "--json"], "graph"),
        (["simulate", str(bad_gains), "--json"], "controller.k[0]"),
        (["simulate", "--horizon", "-5", "--json"], "horizon"),
        (["run", "--horizon", "0", "--out", str(tmp_path / "x")], "horizon"),
        (["simulate", "--samples", "1", "--json"], "samples"),
    ]
    for argv, word in cases:
        status, stdout, stderr = run(capsys, *argv)
        line = assert_one_error_line(status, stdout, stderr)
        assert word in line, (argv, line)
    assert not (tmp_path / "x").exists()  # nothing written when the run cannot start
