"""Shared test data: Table 1 of the paper, the reference equilibria, a random-table factory.

``SEED_CSV`` is Table 1 of the paper (Sec. V.B) typed from the paper as printed,
d_5 = 33 MW; ``tests/test_table.py`` checks that the shipped
``data/seed_table.csv`` says the same. ``REFERENCES`` are the reference
equilibria tabulated in ``data/README.md`` (p0 = 80 $/MWh, a = 0.1 $/MWh per
MW, the assumed market of docs/model.md), rounded to six decimals;
``tests/test_equilibrium.py`` checks them against two solvers that share no
code with ``dispatch`` (a ``brentq`` root of the dual and SciPy's BVLS on the
primal QP).

Fixtures: ``seed_table`` (a fresh DataFrame of Table 1, as pandas reads the
CSV, not validated), ``references`` (by scenario name) and ``random_table``
(the factory :func:`make_random_table`).
"""

from __future__ import annotations

import io
import logging
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from api.main import create_app
from api.settings import Settings
from dispatch.batch import load_compiled_kernels

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's notice that it prefers httpx2 over httpx
    from fastapi.testclient import TestClient


def pytest_configure(config: pytest.Config) -> None:
    """Compile the numba kernels (if numba is installed) before any test worker or server starts.

    A first run on a fresh clone compiles them (some seconds) and caches them
    on disk; done here once, no test's timing (a service's wait, a run's time
    limit) includes it, and the xdist workers and the servers the tests start
    load them from the cache.
    """
    if not hasattr(config, "workerinput"):  # (an xdist worker: the controller has done it)
        load_compiled_kernels()


SEED_CSV = """\
name,T_m,T_e,K_m,K_e,D,H,R,alpha,beta,xi,P0,d,p_min,p_max
G1,0.35,0.10,1.0,1.0,5.0,4.0,0.05,5,12,1.0,30,30,20,30
G2,0.30,0.12,1.1,1.1,4.0,3.5,0.04,8,10,0.5,35,45,45,50
G3,0.28,0.08,0.9,0.9,3.0,2.8,0.03,6,11,0.8,20,28,25,35
G4,0.40,0.11,1.2,1.2,4.5,4.2,0.06,9,11,0.7,35,40,30,40
G5,0.43,0.90,0.8,0.8,3.5,3.0,0.04,7,13,1.1,22,33,20,30
G6,0.35,0.10,1.0,1.0,5.0,4.0,0.05,8,14,0.6,28,25,20,37
"""
SEED_NAMES = ("G1", "G2", "G3", "G4", "G5", "G6")


@dataclass(frozen=True)
class Reference:
    """The reference equilibrium of a shipped six-unit scenario.

    ``tol`` is the rounding of the tabulated values (six decimals, so at most
    5e-7 off): compare within it, never tighter.
    """

    d5_mw: float
    y_mw: tuple[float, ...]
    mu: float  # $/MWh
    price: float  # $/MWh, p0 − a·Σd
    at_limit: dict[str, str]
    tol: float = 1e-6

    @property
    def dispatch(self) -> dict[str, float]:
        return dict(zip(SEED_NAMES, self.y_mw, strict=True))


REFERENCES = {
    "seed": Reference(
        d5_mw=33.0,
        y_mw=(24.988538, 49.523573, 31.456430, 35.650620, 22.380839, 37.000000),
        mu=-4.575930,
        price=59.9,  # 80 − 0.1·201
        at_limit={"G6": "upper"},
    ),
    "seed-text-demand": Reference(
        d5_mw=23.0,
        y_mw=(23.523418, 46.726526, 29.646576, 33.599452, 21.043121, 36.460907),
        mu=-0.499179,
        price=60.9,  # 80 − 0.1·191
        at_limit={},
    ),
}


def make_random_table(n: int, seed: int, spread: float = 1.0) -> pd.DataFrame:
    """A seeded random generator table, not validated, units named ``U01 …``.

    Costs spread wide enough (``beta`` uniform in ``[5, 5 + 40·spread]`` $/MWh) that
    about a third or more of the units end on a limit; the tests that rely on it
    check it. The total demand lies between 30 % and 70 % of the way from
    ``Σ p_min`` to ``Σ p_max``, shared unevenly among the units.
    """
    rng = np.random.default_rng(seed)
    p_min = rng.uniform(10, 40, n).round(2)
    p_max = (p_min + rng.uniform(5, 30, n)).round(2)
    k = rng.uniform(0.8, 1.2, n).round(3)
    total = p_min.sum() + rng.uniform(0.3, 0.7) * (p_max - p_min).sum()
    share = rng.uniform(0.5, 1.5, n)
    d = (total * share / share.sum()).round(4)
    d[-1] = round(total - d[:-1].sum(), 4)
    return pd.DataFrame(
        {
            "name": [f"U{i + 1:02d}" for i in range(n)],
            "T_m": rng.uniform(0.2, 0.5, n).round(3),
            "T_e": rng.uniform(0.05, 0.9, n).round(3),
            "K_m": k,
            "K_e": k,
            "D": rng.uniform(2, 6, n).round(2),
            "H": rng.uniform(2.5, 5, n).round(2),
            "R": rng.uniform(0.03, 0.07, n).round(3),
            "alpha": rng.uniform(5, 10, n).round(2),
            "beta": rng.uniform(5, 5 + 40 * spread, n).round(3),
            "xi": rng.uniform(0.05, 1.5, n).round(3),
            "P0": rng.uniform(p_min, p_max).round(2),
            "d": d,
            "p_min": p_min,
            "p_max": p_max,
        }
    )


def central_difference_jacobian(loop, x: np.ndarray, rel_step: float) -> np.ndarray:
    """The closed loop's Jacobian at ``x`` by central differences of ``loop.rhs``: a check
    independent of the affine assembly and of the report's own linearization."""
    n = x.size
    jac = np.empty((n, n))
    for j in range(n):
        h = rel_step * max(1.0, abs(x[j]))
        e = np.zeros(n)
        e[j] = h
        jac[:, j] = (loop.rhs(0.0, x + e) - loop.rhs(0.0, x - e)) / (2 * h)
    return jac


@pytest.fixture
def seed_table() -> pd.DataFrame:
    """Table 1 of the paper as printed, a fresh frame for each test."""
    return pd.read_csv(io.StringIO(SEED_CSV))


@pytest.fixture(scope="session")
def references() -> dict[str, Reference]:
    return REFERENCES


@pytest.fixture(scope="session")
def random_table():
    return make_random_table


@pytest.fixture
def make_client(
    request: pytest.FixtureRequest, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> Iterator[Callable[..., TestClient]]:
    """TestClients on fresh apps (thread pool, tmp data dir); afterwards no 500 and no
    traceback, and no ERROR line where the test module sets ``FORBID_ERROR_LOGS``."""
    clients: list[TestClient] = []
    caplog.set_level(logging.WARNING)

    def make(**overrides: Any) -> TestClient:
        options: dict[str, Any] = {
            "data_dir": tmp_path / "data",
            "executor": "thread",
            "workers": 2,
            "wait_s": 30.0,
        }
        options.update(overrides)
        client = TestClient(create_app(Settings(**options)))
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.__exit__(None, None, None)
    assert all(c.app.state.runtime.internal_errors == 0 for c in clients)
    if getattr(request.module, "FORBID_ERROR_LOGS", False):
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert not errors, [r.getMessage() for r in errors]
    assert not any(r.exc_info for r in caplog.records), "a traceback reached the log"


@pytest.fixture(scope="module")
def workers() -> Iterator[TestClient]:
    """An app with its worker processes (one per pool), shared by a test module; no
    internal error afterwards."""
    data = Path(tempfile.mkdtemp(prefix="dispatch-workers-"))
    app = create_app(Settings(data_dir=data, executor="process", workers=1, request_workers=1,
                              wait_s=60))  # fmt: skip
    try:
        with TestClient(app) as client:
            yield client
            assert app.state.runtime.internal_errors == 0
    finally:
        shutil.rmtree(data, ignore_errors=True)
