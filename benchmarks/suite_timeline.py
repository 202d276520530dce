"""``python -m pytest -n 2 -p benchmarks.suite_timeline``: where the suite's wall time goes.

A pytest plugin. It reads each test report's start and stop (setup, call and
teardown; under xdist the controller receives every worker's reports) and, at
the end of the run, prints for each worker the time it spent in tests, when its
last test ended, and the gap between the first and the last worker to finish
(the tail a scheduler leaves) with the tests that ran on in it; then the files that
took most test time in all.
It measures; it changes nothing about how the tests run.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import pytest

#: (worker, nodeid, start, stop) of every report, in the order received.
_REPORTS: list[tuple[str, str, float, float]] = []
#: How many files the summary lists.
TOP_FILES = 15
#: How many of the tests that ran on after the first worker was done it lists.
TOP_TAIL = 5


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Record one report's interval, by the xdist worker that ran it (``main`` without xdist)."""
    node: Any = getattr(report, "node", None)
    worker = getattr(getattr(node, "gateway", None), "id", "main")
    _REPORTS.append((worker, report.nodeid, float(report.start), float(report.stop)))


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """Per worker: time in tests and last stop (s from the first start); the tail; the top files."""
    if not _REPORTS:
        return
    first = min(r[2] for r in _REPORTS)
    busy: dict[str, float] = defaultdict(float)
    last: dict[str, float] = defaultdict(float)
    by_file: dict[str, float] = defaultdict(float)
    for worker, nodeid, start, stop in _REPORTS:
        busy[worker] += stop - start
        last[worker] = max(last[worker], stop - first)
        by_file[nodeid.split("::")[0]] += stop - start
    write = terminalreporter.write_line
    terminalreporter.section("suite timeline")
    for worker in sorted(busy):
        write(f"{worker}: {busy[worker]:7.1f} s in tests, last test ended at {last[worker]:7.1f} s")
    done = min(last.values())
    write(f"tail (first worker done to last): {max(last.values()) - done:.1f} s")
    tail: dict[str, float] = defaultdict(float)  # the tests that ran on after it
    for _, nodeid, start, stop in _REPORTS:
        if stop - first > done:
            tail[nodeid] += stop - start
    for nodeid, seconds in sorted(tail.items(), key=lambda kv: -kv[1])[:TOP_TAIL]:
        write(f"  {seconds:7.1f} s  {nodeid}")
    write(f"test time in all: {sum(busy.values()):.1f} s; files that took most:")
    for path, seconds in sorted(by_file.items(), key=lambda kv: -kv[1])[:TOP_FILES]:
        write(f"  {seconds:7.1f} s  {path}")
