"""Settings of the HTTP service, read from ``DISPATCH_*`` environment variables.

Every field below can be set as ``DISPATCH_<NAME>`` (for example
``DISPATCH_DATA_DIR=/var/lib/dispatch``, ``DISPATCH_WAIT_S=0``) or passed to
:func:`api.main.create_app` as ``Settings(...)``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings"]


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


class Settings(BaseSettings):
    """Configuration of the service: storage, worker pool, limits, access."""

    model_config = SettingsConfigDict(env_prefix="DISPATCH_", extra="ignore")

    data_dir: Path = Field(
        Path("dispatch-data"),
        description="Folder of the default SQLite run store (created if missing).",
    )
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL of the run store; default: SQLite file "
        "`<data_dir>/runs.sqlite3` in WAL mode.",
    )
    executor: Literal["process", "thread"] = Field(
        "process",
        description="Where simulations run: `process` (a pool of worker processes, no GIL "
        "contention with the server) or `thread` (a thread pool in the server process).",
    )
    workers: int = Field(
        default_factory=_default_workers,
        ge=1,
        le=64,
        description="Size of the worker pool (simulations running at the same time).",
    )
    wait_s: float = Field(
        10.0,
        ge=0.0,
        le=300.0,
        description="How long `POST /v1/simulations` waits for the run before answering "
        "202 with a `Location` to poll, in s.",
    )
    run_timeout_s: float = Field(
        600.0, gt=0.0, description="Wall-clock limit of one simulation run, in s."
    )
    max_body_bytes: int = Field(
        2_000_000, ge=1024, description="Largest accepted request body, in bytes (else 413)."
    )
    max_units: int = Field(
        50, ge=1, description="Most generators (or agents) per scenario (else 422)."
    )
    max_horizon_s: float = Field(
        3600.0, gt=0.0, description="Longest simulated horizon, in s (else 422)."
    )
    max_samples: int = Field(
        20_001, ge=2, description="Most output samples per simulation (else 422)."
    )
    max_concurrent_runs: int = Field(
        8,
        ge=1,
        description="Most runs queued or running at once; beyond it POST answers 429 with "
        "`Retry-After`.",
    )
    retry_after_s: int = Field(5, ge=1, description="The `Retry-After` value, in s, sent with 429.")
    page_size: int = Field(20, ge=1, le=1000, description="Default page size of run listings.")
    max_page_size: int = Field(100, ge=1, le=10_000, description="Largest page size.")
    api_key: SecretStr | None = Field(
        None,
        description="When set, POST and DELETE require the header `X-API-Key` with this value "
        "(else 401).",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Origins allowed by CORS, comma-separated or a JSON list; empty: "
        "cross-origin requests are refused (no CORS headers).",
    )

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_none(cls, value: object) -> object:
        return None if isinstance(value, str) and not value else value

    def resolved_database_url(self) -> str:
        """The SQLAlchemy URL of the run store."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'runs.sqlite3').resolve()}"
