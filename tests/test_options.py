"""Library options are read when used: a change takes effect, a block restores it, threads keep theirs."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

import dispatch
from dispatch import options
from dispatch.batch import simulate_batch
from dispatch.errors import DispatchError, OptionError


def _method(scenario: object = "seed") -> str:
    return dispatch.simulate(scenario).solver["method"]


def test_changing_the_exact_threshold_changes_the_method_and_the_block_restores_it():
    assert options.get("exact_max_states") == options.EXACT_MAX_STATES == 256
    assert _method() == "exact"
    with options.set(exact_max_states=0):
        assert options.get("exact_max_states") == 0
        assert _method() == "explicit"
        with options.set(EXACT_MAX_STATES=10_000):  # any case; nested blocks
            assert _method() == "exact"
        assert options.get("exact_max_states") == 0
    assert options.get("exact_max_states") == 256
    assert _method() == "exact"


def test_a_block_restores_the_option_when_its_code_raises():
    with pytest.raises(RuntimeError, match="inside"), options.set(event_step_s=0.25):
        assert options.get("event_step_s") == 0.25
        raise RuntimeError("inside")
    assert options.get("event_step_s") == options.EVENT_STEP_S == 1.0
    assert options.changed() == {}


def test_the_process_default_is_read_at_call_time(monkeypatch):
    assert _method() == "exact"
    monkeypatch.setattr(options, "EXACT_MAX_STATES", 0)
    assert options.get("exact_max_states") == 0 and _method() == "explicit"
    with options.set(exact_max_states=256):  # a block wins over the default
        assert _method() == "exact"


def test_set_default_changes_every_thread_until_changed_back():
    old = options.get("failure_windows")
    try:
        options.set_default("failure_windows", 6)
        with ThreadPoolExecutor(1) as pool:
            assert pool.submit(options.get, "failure_windows").result() == 6
    finally:
        options.set_default("failure_windows", old)
    assert options.get("failure_windows") == old


@pytest.mark.parametrize("call", [
    lambda: options.get("exact_max_state"),
    lambda: options.set(exact_max_state=3).__enter__(),
    lambda: options.set_default("exact_max_state", 3),
])  # fmt: skip
def test_unknown_names_are_refused_by_name(call):
    with pytest.raises(OptionError) as info:
        call()
    assert isinstance(info.value, DispatchError)
    assert info.value.field == "exact_max_state"
    assert "unknown option 'exact_max_state'" in str(info.value)
    assert "exact_max_states" in str(info.value)  # the nearest known name
    assert options.changed() == {}


@pytest.mark.parametrize(("name", "value", "words"), [
    ("exact_max_states", "256", "a number"),
    ("exact_max_states", True, "a number"),
    ("compiled_kernels", 0, "True or False"),
    ("integrator_blas_threads", 1.5, "None or an integer"),
    ("candidate_epsilon", [0.1], "a tuple"),
])  # fmt: skip
def test_values_of_the_wrong_kind_are_refused_and_nothing_changes(name, value, words):
    before = options.get(name)
    with pytest.raises(OptionError, match=words) as info, options.set(margin=1.0, **{name: value}):
        pass
    assert info.value.field == name
    assert options.get(name) == before and options.get("margin") == options.MARGIN


def test_every_option_is_known_by_its_lower_case_name():
    for name in options.NAMES:
        assert options.get(name) == getattr(options, name.upper())
    assert "exact_max_states" in options.NAMES and "names" not in options.NAMES


def test_a_block_in_one_thread_leaves_another_threads_run_alone():
    inside, done = threading.Event(), threading.Event()
    seen: dict[str, object] = {}

    def changed() -> None:
        with options.set(exact_max_states=0):
            seen["changed"] = _method()
            inside.set()
            done.wait()  # hold the block open while the other thread runs

    def unchanged() -> None:
        inside.wait()
        seen["unchanged"] = _method()
        seen["value"] = options.get("exact_max_states")
        done.set()

    threads = [threading.Thread(target=changed), threading.Thread(target=unchanged)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == {"changed": "explicit", "unchanged": "exact", "value": 256}


def test_a_local_sweeps_threads_see_the_callers_options():
    """The chunks run in threads of their own: they take the caller's block with them."""
    run = dict(chunk_size=2, workers=2, samples=101)
    assert simulate_batch("seed", 4, **run)["converged"].all()
    with options.set(blow_up=1e-9):  # every state is then "beyond every bounded region"
        assert not simulate_batch("seed", 4, **run)["converged"].any()
