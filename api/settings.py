"""Settings of the HTTP service, from ``DISPATCH_*`` environment variables or flags.

Every field below can be set as ``DISPATCH_<NAME>`` (for example
``DISPATCH_DATA_DIR=/var/lib/dispatch``, ``DISPATCH_WAIT_S=0``), as the flag
``--<name>`` of ``dispatch serve`` (``--data-dir``, ``--wait-s``: the flags are
generated from this model), or passed to :func:`api.main.create_app` as
``Settings(...)``. Every limit's error message names the variable that raises it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["ENV_PREFIX", "Settings", "env_name", "key_id", "markdown_table"]

ENV_PREFIX = "DISPATCH_"


def env_name(field: str) -> str:
    """The environment variable of a setting: ``env_name("max_units") == "DISPATCH_MAX_UNITS"``."""
    return f"{ENV_PREFIX}{field.upper()}"


def key_id(key: str) -> str:
    """The owner id of an API key: a digest, so that no key is ever stored."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()[:24]


def _default_workers() -> int:
    """CPUs, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def _default_request_workers() -> int:
    """CPUs, at most 2."""
    # With one, a burst of equilibria waits for that one worker whenever the server or
    # its clients hold it off a core (200 concurrent equilibria, a new body each, two
    # cores: p95 0.76-1.17 s with one, 0.55-0.80 s with two).
    return max(1, min(2, os.cpu_count() or 1))


def _split(value: object) -> object:
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [part.strip() for part in text.split(",") if part.strip()]
    return value


class Settings(BaseSettings):
    """Configuration of the service: storage, workers, limits, access, the HTTP server."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore")

    # -- storage ----------------------------------------------------------------------
    data_dir: Path = Field(
        Path("dispatch-data"),
        description="Folder of the default SQLite run store (created if missing).",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL of the run store; default: SQLite file "
        "`<data_dir>/runs.sqlite3` in WAL mode.",
    )
    min_free_mb: int = Field(
        64,
        ge=0,
        description="Free space the SQLite store's disk must keep, in MiB: below it `/health` "
        "answers 503 (a run's trajectories need up to about 250 MiB).",
    )
    lease_s: float = Field(
        30.0,
        gt=0.0,
        description="Lease of a server process on the store, in s: servers sharing one store "
        "fail the queued and running runs of a server that has not renewed its lease for "
        "this long (it was killed or lost the store). The servers' clocks must agree to "
        "well within it.",
    )
    heartbeat_s: float = Field(
        5.0,
        gt=0.0,
        description="How often a server renews its lease and looks for runs of servers whose "
        "lease expired, in s; less than `lease_s`.",
    )
    # -- workers ----------------------------------------------------------------------
    executor: Literal["process", "thread", "dask"] = Field(
        "process",
        description="Where computations run: `process` (worker processes with a memory and "
        "a time limit; the server computes nothing itself), `dask` (runs and plots on a "
        "Dask cluster, see `dask_scheduler`; equilibria in local worker processes) or "
        "`thread` (threads of the server process, without those limits: for tests and "
        "single-user use).",
    )
    dask_scheduler: str | None = Field(
        None,
        description="Address of the Dask scheduler for `executor=dask` (`tcp://host:8786`); "
        "unset: a local cluster of `workers` processes with `worker_memory_mb` each.",
    )
    workers: int = Field(
        default_factory=_default_workers,
        ge=1,
        le=64,
        description="Worker processes for simulation runs and plots (runs at the same time).",
    )
    request_workers: int = Field(
        default_factory=_default_request_workers,
        ge=1,
        le=64,
        description="Worker processes for equilibria and the checks before a run is stored.",
    )
    worker_memory_mb: int = Field(
        2048,
        ge=0,
        description="Address-space limit of each worker process, in MiB, about 0.4 GiB of it "
        "taken by the numerical libraries; requests estimated beyond it are refused (422). "
        "0: no limit.",
    )
    # -- time -------------------------------------------------------------------------
    wait_s: float = Field(
        10.0,
        ge=0.0,
        le=300.0,
        description="How long `POST /v1/simulations` waits for the run before answering "
        "202 with a `Location` to poll, in s.",
    )
    run_timeout_s: float = Field(
        600.0,
        gt=0.0,
        description="Wall-clock limit of one simulation run, in s: runs estimated beyond it "
        "are refused (422), a run that reaches it (or whose pace shows it would pass it "
        "twice over) fails, and its worker is killed 10 % + 10 s after it.",
    )
    equilibrium_timeout_s: float = Field(
        60.0,
        gt=0.0,
        description="Wall-clock limit of one equilibrium (and of the wait for a free worker), "
        "in s; equilibria estimated beyond it are refused (422).",
    )
    # -- limits -----------------------------------------------------------------------
    max_body_bytes: int = Field(
        4_000_000, ge=1024, description="Largest accepted request body, in bytes (else 413)."
    )
    body_timeout_s: float = Field(
        30.0,
        gt=0.0,
        description="Longest time a client may take to send a request body, in s (else 408).",
    )
    max_units: int = Field(
        10_000,
        ge=1,
        description="Most generators (or agents) per scenario for an equilibrium (else 422).",
    )
    max_simulation_units: int = Field(
        100,
        ge=1,
        description="Most generators (or agents) per simulation run (else 422).",
    )
    max_horizon_s: float = Field(
        3600.0, gt=0.0, description="Longest simulated horizon, in s (else 422)."
    )
    max_samples: int = Field(
        20_001, ge=2, description="Most output samples per simulation (else 422)."
    )
    max_events: int = Field(
        10_000,
        ge=0,
        description="Most events per scenario (else 422, counted before anything is parsed).",
    )
    max_columns: int = Field(
        100,
        ge=15,
        description="Most columns of a generator table or keys of a generator row, the 15 of "
        "the format included (else 422, counted before anything is parsed).",
    )
    max_case_bytes: int = Field(
        1_000_000,
        ge=1024,
        description="Largest MATPOWER `.m` case uploaded as the form field `case`, in bytes "
        "(else 422); the shipped 300-bus PGLib case has 154 kB.",
    )
    max_concurrent_runs: int = Field(
        8,
        ge=1,
        description="Most runs queued or running at once; beyond it POST answers 429 with "
        "`Retry-After`.",
    )
    max_concurrent_requests: int = Field(
        4,
        ge=1,
        description="Most POST requests parsed and computed at once (the others wait).",
    )
    max_queued_requests: int = Field(
        256,
        ge=0,
        description="Most POST requests waiting for their turn; beyond it 429 with "
        "`Retry-After`.",
    )
    retry_after_s: int = Field(5, ge=1, description="The `Retry-After` value, in s, sent with 429.")
    page_size: int = Field(20, ge=1, le=1000, description="Default page size of run listings.")
    max_page_size: int = Field(100, ge=1, le=10_000, description="Largest page size.")
    # -- access -----------------------------------------------------------------------
    api_keys: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="API keys, comma-separated or a JSON list. When any key is set, every "
        "`/v1/equilibrium` and `/v1/simulations` request needs the header `X-API-Key` (else "
        "401), each run belongs to the key that created it and other keys get 404 for it.",
    )
    admin_keys: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="API keys that may also read, list and delete every run.",
    )
    api_key: SecretStr | None = Field(
        None,
        description="One admin key (kept for servers configured before `api_keys`).",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Origins allowed by CORS, comma-separated or a JSON list; empty: "
        "cross-origin requests are refused (no CORS headers).",
    )
    # -- the HTTP server (dispatch serve) -------------------------------------------
    host: str = Field("127.0.0.1", description="Address `dispatch serve` listens on.")
    port: int = Field(8000, ge=0, le=65535, description="Port `dispatch serve` listens on.")
    keep_alive_s: float = Field(
        5.0,
        gt=0.0,
        description="How long an idle keep-alive connection stays open, in s (uvicorn's "
        "`timeout_keep_alive`).",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0.0,
        description="Longest time a client may take to send a request's line and headers, "
        "in s, from the connection's opening (or the next request's first byte); slower "
        "connections are closed.",
    )
    max_connections: int = Field(
        512,
        ge=1,
        description="Most connections served at once; beyond it uvicorn answers 503 "
        "(`limit_concurrency`).",
    )
    log_level: Literal["debug", "info", "warning", "error"] = Field(
        "info", description="Level of the server's log lines."
    )

    @model_validator(mode="after")
    def _heartbeat_within_lease(self) -> Settings:
        if self.heartbeat_s >= self.lease_s:
            raise ValueError(
                f"{env_name('heartbeat_s')} ({self.heartbeat_s:g} s) must be less than "
                f"{env_name('lease_s')} ({self.lease_s:g} s), or a live server's lease expires"
            )
        return self

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        return _split(value)

    @field_validator("api_keys", "admin_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        return _split(value)

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: object) -> object:
        return None if isinstance(value, str) and not value else value

    def resolved_database_url(self) -> str:
        """The SQLAlchemy URL of the run store."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'runs.sqlite3').resolve()}"

    def keys(self) -> list[tuple[bytes, bool]]:
        """Every configured key (UTF-8) with whether it is an admin key."""
        out = [(k.get_secret_value().encode("utf-8"), False) for k in self.api_keys]
        admins = [*self.admin_keys, *([self.api_key] if self.api_key is not None else [])]
        out += [(k.get_secret_value().encode("utf-8"), True) for k in admins]
        return [(k, admin) for k, admin in out if k]

    def identify(self, key: str | None) -> tuple[str, bool] | None:
        """``(owner id, admin)`` of a presented key, None if it is not configured.

        Every configured key is compared (in constant time), whichever matches.
        """
        if key is None:
            return None
        presented = key.encode("utf-8")
        matches = [admin for configured, admin in self.keys()
                   if secrets.compare_digest(presented, configured)]  # fmt: skip
        return (key_id(key), any(matches)) if matches else None


def _default_markdown(info: Any) -> str:
    """A field's default as the settings table shows it: the same on every machine."""
    factory = info.default_factory
    if factory is not None:
        # A factory of this module depends on the machine: its docstring says what it computes.
        if getattr(factory, "__module__", None) == __name__ and factory.__doc__:
            return factory.__doc__.strip().rstrip(".")
        return ", ".join(f"`{v}`" for v in factory()) or "–"
    if info.default is None:
        return "–"
    value = info.default
    return f"`{value:g}`" if isinstance(value, float) else f"`{value}`"


def markdown_table() -> str:
    """Every setting as a row of a Markdown table, as ``docs/service.md`` shows it.

    The rows follow the fields of :class:`Settings`: environment variable, flag
    of ``dispatch serve``, default ("–": none) and the field's description.

    Returns
    -------
    str
        The Markdown lines, header first, ending with a newline.

    Examples
    --------
    >>> lines = markdown_table().splitlines()
    >>> lines[0]
    '| variable | flag | default | meaning |'
    >>> lines[2].split(" | ")[:3]
    ['| `DISPATCH_DATA_DIR`', '`--data-dir`', '`dispatch-data`']
    """
    lines = ["| variable | flag | default | meaning |", "|---|---|---|---|"]
    for name, info in Settings.model_fields.items():
        cells = (
            f"`{env_name(name)}`",
            f"`--{name.replace('_', '-')}`",
            _default_markdown(info),
            " ".join((info.description or "").split()),
        )
        lines.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    return "\n".join(lines) + "\n"
