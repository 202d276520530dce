"""Tests of ``dispatch equilibrium``: JSON and human output, overrides, errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dispatch
from dispatch.cli import main
from dispatch.scenario import data_path

HEADER = "name,T_m,T_e,K_m,K_e,D,H,R,alpha,beta,xi,P0,d,p_min,p_max"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def run_json(capsys, *argv: str) -> dict:
    status, out, err = run(capsys, "equilibrium", *argv, "--json")
    assert status == 0, err
    assert out.endswith("\n") and out.count("\n") == 1  # one JSON object on one line
    body = json.loads(out)
    assert isinstance(body, dict)
    return body


def assert_one_error_line(status: int, out: str, err: str) -> str:
    assert status == 2
    assert out == ""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dispatch: error: ")
    return lines[0]


def write_table(path: Path, *rows: str) -> Path:
    path.write_text("\n".join([HEADER, *rows]) + "\n")
    return path


# --------------------------------------------------------------------------- #
# output


def test_json_has_the_reference_values(capsys, references) -> None:
    ref = references["seed"]
    body = run_json(capsys)
    assert set(body) >= {"dispatch", "multiplier", "price"}
    assert list(body["dispatch"]) == ["G1", "G2", "G3", "G4", "G5", "G6"]
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, rtol=0, atol=ref.tol)
    assert body["multiplier"] == pytest.approx(ref.mu, abs=ref.tol)
    assert body["price"] == pytest.approx(ref.price, abs=1e-12)
    assert body["at_limit"] == ref.at_limit


def test_json_of_a_shipped_variant(capsys, references) -> None:
    ref = references["seed-text-demand"]
    body = run_json(capsys, "seed-text-demand")
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, rtol=0, atol=ref.tol)
    assert body["multiplier"] == pytest.approx(ref.mu, abs=ref.tol)
    assert body["price"] == pytest.approx(ref.price, abs=1e-12)
    assert body["at_limit"] == ref.at_limit


def test_human_table(capsys, references) -> None:
    ref = references["seed"]
    status, out, err = run(capsys, "equilibrium")
    assert status == 0 and err == ""
    assert "Scenario seed: 6 units, method exact-dispatch" in out
    assert "p0 = 80 $/MWh, a = 0.1 $/MWh per MW" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("G")}
    assert list(rows) == ["G1", "G2", "G3", "G4", "G5", "G6"]
    for name, expected in zip(rows, ref.y_mw, strict=True):
        assert float(rows[name][1]) == pytest.approx(expected, abs=ref.tol)
    assert rows["G6"][2] == "upper"
    assert "mu* = -4.575930 $/MWh, price p = 59.900000 $/MWh" in out
    assert "least-cost (price-taking) system marginal price = 61.312810 $/MWh" in out
    assert "KKT residual" in out


def test_formation_output(capsys) -> None:
    body = run_json(capsys, "formation")
    assert body["price"] is None
    assert body["dispatch"]["A1"] == pytest.approx([6.0, 2.0], abs=1e-9)
    status, out, _ = run(capsys, "equilibrium", "formation")
    assert status == 0 and "A5" in out


def test_p0_and_a_overrides(capsys, references) -> None:
    ref = references["seed"]
    body = run_json(capsys, "--p0", "95", "--a", "0.2")
    expected = dispatch.equilibrium(p0=95.0, a=0.2)
    np.testing.assert_allclose(
        list(body["dispatch"].values()), expected.dispatch, rtol=0, atol=1e-12
    )
    assert body["multiplier"] == pytest.approx(expected.multiplier, abs=1e-12)
    assert body["price"] == pytest.approx(95.0 - 0.2 * 201.0, abs=1e-12)
    # p0 alone moves only the multiplier and the price.
    shifted = run_json(capsys, "--p0", "90")
    np.testing.assert_allclose(list(shifted["dispatch"].values()), ref.y_mw, rtol=0, atol=ref.tol)
    assert shifted["multiplier"] == pytest.approx(ref.mu + 10.0, abs=ref.tol)


def test_csv_path(capsys, tmp_path) -> None:
    path = write_table(
        tmp_path / "two.csv",
        "A,0.35,0.1,1,1,5,4,0.05,0,0,1,10,20,0,10",
        "B,0.35,0.1,1,1,5,4,0.05,0,50,1,30,20,0,100",
    )
    body = run_json(capsys, str(path))
    # Solved by hand in test_equilibrium: A capped at 10 MW, B takes 30, μ = −37.
    assert body["dispatch"] == pytest.approx({"A": 10.0, "B": 30.0}, abs=1e-12)
    assert body["multiplier"] == pytest.approx(-37.0, abs=1e-12)
    assert body["at_limit"] == {"A": "upper"}


def test_shipped_table_path(capsys, references) -> None:
    ref = references["seed"]
    body = run_json(capsys, str(data_path("seed_table.csv")))
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, rtol=0, atol=ref.tol)


def test_extra_columns_warn_on_stderr_only(capsys, tmp_path) -> None:
    path = tmp_path / "extra.csv"
    path.write_text(
        HEADER + ",owner\nA,0.35,0.1,1,1,5,4,0.05,0,0,1,10,20,0,10,x\n"
        "B,0.35,0.1,1,1,5,4,0.05,0,50,1,30,20,0,100,y\n"
    )
    status, out, err = run(capsys, "equilibrium", str(path), "--json")
    assert status == 0
    assert json.loads(out)["dispatch"]["B"] == pytest.approx(30.0, abs=1e-12)
    assert err.strip().splitlines() == [
        "dispatch: warning: ignoring column(s) not in the generator table format: owner"
    ]


# --------------------------------------------------------------------------- #
# errors: one line on stderr, exit status 2, no traceback


def test_bad_table(capsys, tmp_path) -> None:
    path = write_table(
        tmp_path / "bad.csv",
        "G1,0.35,0.1,1,1,5,4,0.05,5,12,1,30,30,20,30",
        "G2,0.30,0.12,1.1,1.1,4,-3.5,0.04,8,10,0.5,35,45,45,50",
    )
    line = assert_one_error_line(*run(capsys, "equilibrium", str(path), "--json"))
    assert "generator 'G2'" in line and "field 'H'" in line


def test_unparseable_table(capsys, tmp_path) -> None:
    path = write_table(tmp_path / "ragged.csv", "G1,0.35,0.1,1,1,5,4,0.05,5,12,1,30,30,20,30,7")
    line = assert_one_error_line(*run(capsys, "equilibrium", str(path)))
    assert "line 2" in line


def test_nonexistent_file(capsys, tmp_path) -> None:
    missing = tmp_path / "absent.csv"
    line = assert_one_error_line(*run(capsys, "equilibrium", str(missing), "--json"))
    assert str(missing) in line


def test_infeasible_demand(capsys, tmp_path) -> None:
    path = write_table(
        tmp_path / "short.csv",
        "G1,0.35,0.1,1,1,5,4,0.05,5,12,1,30,90,20,30",
        "G2,0.30,0.12,1.1,1.1,4,3.5,0.04,8,10,0.5,35,30,20,30",
    )
    line = assert_one_error_line(*run(capsys, "equilibrium", str(path)))
    assert "Σ p_min = 40 MW" in line and "Σ d = 120 MW" in line and "Σ p_max = 60 MW" in line


def test_bad_override(capsys) -> None:
    line = assert_one_error_line(*run(capsys, "equilibrium", "--a", "-1"))
    assert "market.a" in line


# --------------------------------------------------------------------------- #
# the installed console script


def test_console_script(tmp_path, references) -> None:
    ref = references["seed"]
    script = Path(sys.executable).with_name("dispatch")
    exe = str(script) if script.is_file() else shutil.which("dispatch")
    if exe is None:
        pytest.skip("the dispatch console script is not installed")
    proc = subprocess.run(
        [exe, "equilibrium", "--json"], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    body = json.loads(proc.stdout)
    np.testing.assert_allclose(list(body["dispatch"].values()), ref.y_mw, rtol=0, atol=ref.tol)
    assert body["multiplier"] == pytest.approx(ref.mu, abs=ref.tol)
