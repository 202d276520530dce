"""The main job prints no library warnings: ``dispatch run`` on the seed, warnings as errors.

It runs in a fresh interpreter, as a user's would, so that warnings raised while
the package and its libraries import count too, and none was already shown (and
so hidden) by an earlier test.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_dispatch_run_on_the_seed_emits_no_warning(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONWARNINGS": "error", "MPLBACKEND": "Agg"}
    out = tmp_path / "seed"
    done = subprocess.run(
        [sys.executable, "-W", "error", "-m", "api.cli", "run", "seed", "--out", str(out)],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "Warning" not in done.stderr and "Warning" not in done.stdout, done.stderr
    assert "converged: yes" in done.stdout
    assert (out / "summary.json").is_file() and (out / "trajectories.csv").is_file()
