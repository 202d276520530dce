"""The worker pool: deadlines, the memory cap, and a run that cannot finish.

* A job past its deadline is stopped by killing its worker, which is replaced;
  the other worker keeps its process and the pool keeps answering.
* An allocation beyond the worker's address-space cap fails the job with a
  message; the worker survives it.
* A job's settings, sent apart from it, are the ones the job runs with.
* A run whose pace shows that it cannot finish within its limit stops early
  with a message naming the setting that raises the limit.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any

import numpy as np
import pytest
from conftest import make_random_table as random_table
from service_server import wait_for

import dispatch
from api.settings import Settings
from api.worker import answer_equilibrium, run_simulation
from api.workers import PoolBusy, ProcessPool

pytestmark = pytest.mark.slow  # real server or worker processes

# About ten seconds of explicit integration (40 units, 1200 s).
LONG = dispatch.load_scenario(
    random_table(40, 5),
    controller={"order": 3, "k": [3.0, 3.0], "consensus_gain": 300.0, "epsilon": 0.03},
    horizon_s=1200.0, samples=601,
)  # fmt: skip
SEED = dispatch.load_scenario("seed")


def simulation_job(scenario: Any, timeout_s: float) -> dict[str, Any]:
    return {"scenario": scenario, "max_horizon_s": 3600.0, "timeout_s": timeout_s,
            "timeout_setting": "DISPATCH_RUN_TIMEOUT_S"}  # fmt: skip


@pytest.fixture
def pools() -> Any:
    started: list[ProcessPool] = []

    def make(size: int, memory_mb: int = 0) -> ProcessPool:
        pool = ProcessPool("test", size, memory_mb).start()
        started.append(pool)
        return pool

    yield make
    for pool in started:
        pool.stop()
        assert pool.pids == []


def equilibrium_price(pool: ProcessPool) -> float:
    out = pool.call("equilibrium", {"scenario": SEED}, timeout_s=120, label="check")
    return float(out["result"]["price"])


def test_a_job_past_its_deadline_kills_only_its_worker(
    pools: Any, caplog: pytest.LogCaptureFixture
) -> None:
    pool = pools(2)
    assert equilibrium_price(pool) == pytest.approx(59.9)  # both workers have started
    before = set(pool.pids)
    out = pool.call("simulation", simulation_job(LONG, 600.0), timeout_s=1.0, label="a long run",
                    setting="DISPATCH_RUN_TIMEOUT_S")  # fmt: skip
    assert out["error"]["kind"] == "timeout"
    assert out["error"]["message"] == (
        "the job exceeded the time limit of 1 s and was stopped (raise DISPATCH_RUN_TIMEOUT_S)"
    )
    after = set(pool.pids)
    assert len(before & after) == 1 and len(after) == 2  # one replaced, one untouched
    (record,) = [r for r in caplog.records if r.levelno == logging.ERROR]
    (old,) = before - after
    (new,) = after - before
    assert record.getMessage() == (
        f"worker test-{_slot(pool, new)} (pid {old}) "
        f"exceeded the time limit of 1 s during a long run; restarted as pid {new}"
    )
    for _ in range(3):
        assert equilibrium_price(pool) == pytest.approx(59.9)
    assert pool.restarts == 1


def _slot(pool: ProcessPool, pid: int) -> int:
    return next(w.slot for w in pool._workers.values() if w.pid == pid)


def test_the_memory_cap_fails_the_job_not_the_worker(pools: Any) -> None:
    probe = pools(1)
    assert equilibrium_price(probe) == pytest.approx(59.9)
    baseline_mb = probe.baseline_bytes // 2**20
    assert 0 < baseline_mb < 2048
    probe.stop()
    pool = pools(1, memory_mb=baseline_mb + 150)  # 150 MiB for the jobs
    assert equilibrium_price(pool) == pytest.approx(59.9)
    (pid,) = pool.pids
    body = dispatch.load_scenario("formation").to_dict()
    rng = np.random.default_rng(0)
    for key in ("landmarks", "offsets", "y0"):
        body["formation"][key] = rng.uniform(-1, 1, (5, 300)).tolist()
    large = dispatch.load_scenario(body)  # dense Jacobians of side 3000: 72 MB each
    out = pool.call("equilibrium", {"scenario": large}, timeout_s=300, label="a large one")
    assert out["error"]["kind"] == "input", out
    assert "needs more memory than the server has" in out["error"]["message"]
    assert pool.pids == [pid] and pool.restarts == 0
    assert equilibrium_price(pool) == pytest.approx(59.9)


def test_a_run_that_cannot_finish_stops_early() -> None:
    out = run_simulation(simulation_job(LONG, 1.0))
    assert out["error"]["kind"] == "timeout"
    assert out["error"]["message"].endswith("(raise DISPATCH_RUN_TIMEOUT_S)")


def test_a_worker_answers_each_job_with_that_jobs_settings(pools: Any) -> None:
    """The settings travel apart from the job and are loaded again when they change."""
    pool = pools(1)
    body = json.dumps(dispatch.load_scenario("seed").to_dict()).encode()
    default, narrow = Settings(), Settings(max_units=3)
    answers = []
    for settings in (default, default, narrow, narrow, default):
        job = {"body": body, "settings": settings, "headroom": None}
        answers.append((pool.call("answer_equilibrium", job, timeout_s=120, label="answer"),
                        answer_equilibrium(job)))  # fmt: skip
    for got, inline in answers:
        assert got == inline
    kinds = ["error" in got for got, _ in answers]
    assert kinds == [False, False, True, True, False]
    assert "limit of 3" in answers[2][0]["error"]["message"]


def _seed_answer_job(p0: float) -> dict[str, Any]:
    body = dispatch.load_scenario("seed").to_dict()
    body["market"]["p0"] = p0
    return {"body": json.dumps(body).encode(), "settings": Settings(), "headroom": None}


def test_callers_waiting_for_a_worker_are_each_sent_their_own_job(pools: Any) -> None:
    """The caller that frees the worker sends the next waiting caller's message itself:
    each caller still gets the answer to its own job, and one that stopped waiting
    (PoolBusy) has nothing sent."""
    pool = pools(1)
    assert equilibrium_price(pool) == pytest.approx(59.9)
    held = pool._acquire(("held by the test",), None).worker  # the only worker, taken
    assert held is not None
    with pytest.raises(PoolBusy, match=r"no test worker became free within 0\.05 s"):
        pool.call("answer_equilibrium", _seed_answer_job(1.0), timeout_s=120, label="x",
                  wait_s=0.05)  # fmt: skip
    assert not pool._turns  # the caller that gave up left the queue
    jobs = [_seed_answer_job(100.0 + 10.0 * k) for k in range(8)]
    answers: dict[int, Any] = {}

    def ask(k: int) -> None:
        answers[k] = pool.call("answer_equilibrium", jobs[k], timeout_s=120, label=f"job {k}")

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(len(jobs))]
    for t in threads:
        t.start()
    assert wait_for(lambda: len(pool._turns) == len(jobs))  # every caller waits for the worker
    pool._release(held)
    for t in threads:
        t.join()
    for k, job in enumerate(jobs):
        assert answers[k] == answer_equilibrium(job), k
    prices = {json.loads(a["answer"])["price"] for a in answers.values()}
    assert len(prices) == len(jobs)  # eight different answers, each to its own job
    assert pool.restarts == 0 and not pool._turns and len(pool._idle) == 1
