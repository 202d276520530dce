"""A bounded load on the real server: concurrent equilibria and simulations.

The smaller sibling of ``benchmarks/service.py`` (200 equilibria and 50
simulations there): 40 equilibria and 12 simulations of the seed case at once,
on loopback, with at most 4 runs in flight so that some are refused. No answer
may be a 5xx, every 429 must carry ``Retry-After``, every accepted run must
succeed, and everything must be answered before the load's own deadline.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from service_server import ROOT, serve

if str(ROOT) not in sys.path:  # benchmarks/ is not installed with the package
    sys.path.insert(0, str(ROOT))

from benchmarks.service import load_test

pytestmark = pytest.mark.slow  # real server or worker processes


def test_concurrent_equilibria_and_simulations(tmp_path: Path) -> None:
    with serve(tmp_path / "data", tmp_path / "server.log", workers=2, max_concurrent_runs=4,
               retry_after_s=1, log_level="warning") as server:  # fmt: skip
        result = load_test(server.base, equilibria=40, simulations=12, deadline_s=180)
    print(result.summary())
    assert result.server_errors == 0 and result.transport_errors == 0, result.summary()
    assert result.refusals_without_retry_after == 0
    assert result.unfinished == 0, result.summary()
    assert len(result.latencies("equilibrium")) == 40
    assert result.runs == ["succeeded"] * 12, result.summary()
    assert any(e[1] == 429 for e in result.exchanges if e[0] == "simulation"), (
        "the load was meant to exceed max_concurrent_runs"
    )
    assert "Traceback" not in server.text()
