"""Turning ``dispatch`` results into the JSON of the HTTP service, and back.

Only reshaping happens here: every number is computed by ``dispatch``.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from dispatch.result import available_plots, jsonable

__all__ = [
    "decode_trajectories",
    "encode_trajectories",
    "equilibrium_payload",
    "simulation_payload",
]


def _entries(values: Mapping[str, Any], **extra: Mapping[str, Any]) -> list[dict[str, Any]]:
    out = []
    for name, value in values.items():
        entry = {"name": str(name), "p_mw": jsonable(value)}
        for key, table in extra.items():
            entry[key] = jsonable(table.get(name))
        out.append(entry)
    return out


def _strategies(values: Mapping[str, Any]) -> list[dict[str, Any]]:
    return [{"name": str(k), "y": jsonable(list(v))} for k, v in values.items()]


def equilibrium_payload(result: Any) -> dict[str, Any]:
    """The reference equilibrium as the service reports it.

    Dispatch games give ``dispatch`` as a list of ``{"name", "p_mw", "at_limit",
    "profit_per_h"}``; games with vector strategies (the formation) give
    ``strategies`` as ``{"name", "y"}`` and an empty ``dispatch``.
    """
    d = result.to_dict()
    vector = isinstance(result.dispatch, pd.DataFrame)
    least = d.get("least_cost")
    return jsonable(
        {
            "dispatch": []
            if vector
            else _entries(
                d["dispatch"],
                at_limit=d.get("at_limit") or {},
                profit_per_h=d.get("profit_per_h") or {},
            ),
            "strategies": _strategies(d["dispatch"]) if vector else None,
            "multiplier": d["multiplier"],
            "price": d["price"],
            "kkt_residual": d["kkt_residual"],
            "converged": d["converged"],
            "method": d["method"],
            "least_cost": None
            if least is None
            else {
                "dispatch": _entries(least["dispatch"]),
                "system_marginal_price": least["system_marginal_price"],
                "total_cost_per_h": least["total_cost_per_h"],
            },
            **_grid(result, d),
        }
    )


def _grid(result: Any, d: Mapping[str, Any]) -> dict[str, Any]:
    """LMPs and line flows of a grid case's equilibrium (nothing for a bare table)."""
    if d.get("lmp") is None or result.lmp_congestion is None:
        return {}
    congestion = result.lmp_congestion
    return {
        "line_limits": d["line_limits"],
        "lmp": [
            {"bus": int(b), "lmp": float(v), "congestion": float(congestion.loc[b])}
            for b, v in result.lmp.items()
        ],
        "energy_price": d["energy_price"],
        "congestion_rent_per_h": d["congestion_rent_per_h"],
        "line_flows": d["line_flows"],
    }


def simulation_payload(result: Any) -> dict[str, Any]:
    """The outcome of a simulation run (everything but the trajectories)."""
    d = result.to_dict()
    diagnostics = result.diagnostics()
    vector = isinstance(result.final_dispatch, pd.DataFrame)
    return jsonable(
        {
            "equilibrium": equilibrium_payload(result.equilibrium),
            "dispatch": [] if vector else _entries(d["dispatch"]),
            "strategies": _strategies(d["dispatch"]) if vector else None,
            "multiplier": d["multiplier"],
            "price": d["price"],
            "converged": d["converged"],
            "time_to_converge_s": d["time_to_converge_s"],
            "criterion": d["criterion"],
            "gains": d["gains"],
            "gains_source": d["gains_source"],
            "diagnostics": {
                "horizon_s": diagnostics["horizon_s"],
                "samples": diagnostics["samples"],
                "within_limits": diagnostics["within_limits"],
                "solver": diagnostics["solver"],
                "failure_reason": diagnostics["failure_reason"],
                "failure": diagnostics["failure"],
            },
            "stability": d["stability"],
            "physics": d.get("physics"),
            "plots": available_plots(result),
            "units": list(result.names),
            "variables": [c for c in result.trajectories.columns if c not in ("time_s", "unit")],
        }
    )


def encode_trajectories(frame: pd.DataFrame) -> bytes:
    """The tidy trajectories as a compressed ``.npz`` blob (exact floats, no pickle)."""
    arrays: dict[str, np.ndarray] = {"__columns__": np.asarray(list(frame.columns), dtype=str)}
    for k, column in enumerate(frame.columns):
        values = frame[column].to_numpy()
        arrays[f"c{k}"] = values.astype(str) if values.dtype == object else values
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def decode_trajectories(blob: bytes) -> pd.DataFrame:
    """Inverse of :func:`encode_trajectories`."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as data:
        columns = [str(c) for c in data["__columns__"]]
        return pd.DataFrame({c: data[f"c{k}"] for k, c in enumerate(columns)})
