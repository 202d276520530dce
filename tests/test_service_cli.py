"""``dispatch serve``: every setting a flag, generated from the settings model."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
import uvicorn

from api.cli import _parser, main
from api.settings import Settings, env_name


def serve_parser() -> argparse.ArgumentParser:
    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["serve"]


def test_every_setting_is_a_flag_with_its_variable() -> None:
    parser = serve_parser()
    flags = {a.dest: a for a in parser._actions if a.dest != "help"}
    assert set(flags) == set(Settings.model_fields)
    for name, info in Settings.model_fields.items():
        action = flags[name]
        assert action.option_strings == [f"--{name.replace('_', '-')}"]
        assert action.help.endswith(f"[env {env_name(name)}]")
        assert (info.description or "").replace("%", "%%") in action.help
    assert flags["executor"].choices == ["process", "thread", "dask"]
    assert "--max-simulation-units" in parser.format_help()


def test_flags_win_over_the_environment_and_reach_uvicorn(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    seen: dict[str, Any] = {}

    def fake_run(app: Any, **kwargs: Any) -> None:
        seen.update(kwargs, settings=app.state.settings)

    monkeypatch.setattr(uvicorn, "run", fake_run)
    monkeypatch.setenv("DISPATCH_MAX_UNITS", "5")
    monkeypatch.setenv("DISPATCH_WAIT_S", "2")
    code = main(["serve", "--data-dir", str(tmp_path / "d"), "--max-units", "7", "--port", "8123",
                 "--api-keys", "a,b", "--keep-alive-s", "3", "--max-connections", "64"])  # fmt: skip
    assert code == 0
    s = seen["settings"]
    assert s.max_units == 7 and s.wait_s == 2.0 and s.data_dir == tmp_path / "d"
    assert [k.get_secret_value() for k in s.api_keys] == ["a", "b"]
    assert seen["port"] == 8123 and seen["host"] == "127.0.0.1"
    assert seen["timeout_keep_alive"] == 3 and seen["limit_concurrency"] == 64
    assert seen["log_config"]["formatters"]["plain"]["format"].startswith("%(asctime)s %(levelname)s")
    assert (tmp_path / "d" / "runs.sqlite3").exists()  # the store was checked before serving


def test_bad_settings_and_stores_are_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: pytest.fail("must not serve"))
    assert main(["serve", "--workers", "100"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["dispatch: error: invalid setting --workers / DISPATCH_WORKERS: "
                   "Input should be less than or equal to 64"]  # fmt: skip
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["serve", "--data-dir", str(blocker)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"dispatch: error: cannot open the run store at {blocker}")
    assert line.endswith("(check DISPATCH_DATA_DIR)")
