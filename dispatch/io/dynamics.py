"""Dynamic data of grid cases: textbook defaults and a table that overrides them.

A MATPOWER case holds no turbine-governor data. Each unit of a case therefore
gets the typical values of a thermal (steam) unit below, per unit on its **own
machine base** ``S_n`` (MVA), from

    P. Kundur, *Power System Stability and Control*, McGraw-Hill, 1994:

======  ==========  ===========================================================
column  default     source
======  ==========  ===========================================================
``H``   4.0 s       Table 3.2, typical inertia constants: thermal units 2.5 to
                    6.0 s (two-pole) and 4.0 to 10.0 s (four-pole), on the
                    machine's rating. 4.0 s lies in both ranges.
``T_m`` 0.3 s       Sec. 9.2, steam turbines: steam-chest time constant T_CH,
                    0.2 to 0.5 s (the model's single turbine lag).
``T_e`` 0.1 s       Sec. 9.2, governing systems of steam turbines: speed-relay
                    (governor) time constant of about 0.1 s.
``R``   0.05 pu     Sec. 11.1, speed governing: steady-state speed regulation
                    (droop) of 5 %, on the machine's rating.
``D``   2.0 pu      Sec. 11.1, load damping: 1 % to 2 % change of load per 1 %
                    change of frequency; the upper value, on the machine's rating.
``K_m`` 1.0         the model's turbine gain (Guo, Hill and Wang 2000): unity
                    when power is in MW at both ends.
``K_e`` 1.0         the model's governor gain, unity likewise.
======  ==========  ===========================================================

MATPOWER records no unit type, so every unit is a ``"steam"`` unit unless a
dynamic-data table says otherwise. That table (a DataFrame, records or a CSV
file) has a key column, ``name`` (the generator's name) or ``bus`` (every
generator at that bus), and any of ``T_m, T_e, K_m, K_e, D, H, R, S_n``; an
empty cell keeps the default. A row keyed by name wins over a row keyed by bus.
Every default that is used is listed, with its source, by :func:`apply_dynamics`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dispatch.errors import DynamicsError

__all__ = [
    "DYNAMIC_COLUMNS",
    "UNIT_DEFAULTS",
    "DefaultValue",
    "DynamicsError",
    "apply_dynamics",
    "read_dynamics",
]

#: The columns a dynamic-data table may set (``S_n`` is the machine base, MVA).
DYNAMIC_COLUMNS: tuple[str, ...] = ("T_m", "T_e", "K_m", "K_e", "D", "H", "R")
_SETTABLE: tuple[str, ...] = (*DYNAMIC_COLUMNS, "S_n")
_KUNDUR = "Kundur, Power System Stability and Control (1994)"


@dataclass(frozen=True)
class DefaultValue:
    """One default of a unit type: its value, unit and where it comes from.

    Attributes
    ----------
    value : float
        The default, in ``unit``.
    unit : str
        Its unit (``""`` for dimensionless; per unit values name their base).
    source : str
        Where the value comes from (a reference and what it gives).
    """

    value: float
    unit: str
    source: str


#: Defaults by unit type; per unit values are on the machine base ``S_n``.
UNIT_DEFAULTS: dict[str, dict[str, DefaultValue]] = {
    "steam": {
        "T_m": DefaultValue(0.3, "s", f"{_KUNDUR}, Sec. 9.2: steam-chest time constant 0.2-0.5 s"),
        "T_e": DefaultValue(0.1, "s", f"{_KUNDUR}, Sec. 9.2: governor speed relay, about 0.1 s"),
        "K_m": DefaultValue(1.0, "", "turbine gain of the model (Guo, Hill and Wang 2000): unity"),
        "K_e": DefaultValue(1.0, "", "governor gain of the model (Guo, Hill and Wang 2000): unity"),
        "D": DefaultValue(2.0, "pu on S_n", f"{_KUNDUR}, Sec. 11.1: load damping 1-2 pu"),
        "H": DefaultValue(4.0, "s on S_n", f"{_KUNDUR}, Table 3.2: thermal units 2.5-6 s / 4-10 s"),
        "R": DefaultValue(0.05, "pu on S_n", f"{_KUNDUR}, Sec. 11.1: 5 % speed droop"),
    },
}


def read_dynamics(source: Any) -> pd.DataFrame:
    """Read a dynamic-data table: a DataFrame, a list of records or a CSV file.

    Parameters
    ----------
    source : pandas.DataFrame, path or iterable of dict
        One row per generator (column ``name``) or per bus (column ``bus``),
        with any of ``T_m, T_e, K_m, K_e, D, H, R, S_n``.

    Returns
    -------
    pandas.DataFrame
        The table with its columns checked and its values as floats (NaN: not given).

    Raises
    ------
    DynamicsError
        No key column, an unknown column, a value that is not a number.

    Examples
    --------
    >>> read_dynamics([{"bus": 1, "H": 6.0}]).loc[0, "H"]
    np.float64(6.0)
    """
    if isinstance(source, pd.DataFrame):
        frame = source.copy()
    elif isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise DynamicsError(f"no such file: {path}", field="dynamics")
        try:
            frame = pd.read_csv(path, skipinitialspace=True, comment="#")
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise DynamicsError(f"cannot parse CSV: {exc}", field=str(path)) from exc
    elif isinstance(source, Iterable) and not isinstance(source, (bytes, Mapping)):
        records = list(source)
        if not all(isinstance(r, Mapping) for r in records):
            raise DynamicsError("dynamic data must be a list of objects", field="dynamics")
        frame = pd.DataFrame.from_records(records)
    else:
        raise DynamicsError(
            f"cannot read dynamic data from {type(source).__name__}", field="dynamics"
        )
    if "name" not in frame.columns and "bus" not in frame.columns:
        raise DynamicsError(
            "a dynamic-data table needs a column 'name' (generator) or 'bus'", field="dynamics"
        )
    unknown = [str(c) for c in frame.columns if c not in {"name", "bus", *_SETTABLE}]
    if unknown:
        raise DynamicsError(
            f"unknown column {unknown[0]!r}; known: name, bus, {', '.join(_SETTABLE)}",
            field=f"dynamics.{unknown[0]}",
        )
    out = frame.reset_index(drop=True)
    for col in _SETTABLE:
        if col not in out.columns:
            continue
        numeric = pd.to_numeric(out[col], errors="coerce")
        bad = numeric.isna() & out[col].notna()
        if bad.any():
            pos = int(np.flatnonzero(bad.to_numpy())[0])
            raise DynamicsError(
                f"{out[col].iloc[pos]!r} is not a number",
                field=f"dynamics.{col}",
                generator=_row_key(out, pos),
            )
        out[col] = numeric.astype(float)
    if "bus" in out.columns:
        numeric = pd.to_numeric(out["bus"], errors="coerce")
        if (out["bus"].notna() & numeric.isna()).any():
            pos = int(np.flatnonzero((out["bus"].notna() & numeric.isna()).to_numpy())[0])
            raise DynamicsError(f"bus {out['bus'].iloc[pos]!r} is not a bus number",
                                field="dynamics.bus")  # fmt: skip
        out["bus"] = numeric
    if "name" in out.columns:
        out["name"] = [None if _missing(v) else str(v).strip() for v in out["name"]]
    return out


def _missing(value: Any) -> bool:
    return (
        value is None
        or (isinstance(value, float) and math.isnan(value))
        or (isinstance(value, str) and not value.strip())
    )


def _row_key(frame: pd.DataFrame, pos: int) -> str:
    if "name" in frame.columns and not _missing(frame["name"].iloc[pos]):
        return str(frame["name"].iloc[pos])
    if "bus" in frame.columns and not _missing(frame["bus"].iloc[pos]):
        return f"bus {frame['bus'].iloc[pos]:g}"
    return f"row {pos + 1}"


def apply_dynamics(
    units: pd.DataFrame,
    dynamics: Any = None,
    unit_type: str = "steam",
    s_n_defaults: list[dict[str, Any]] | None = None,
) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """Fill the dynamic columns of a case's units: table values, else defaults.

    Parameters
    ----------
    units : pandas.DataFrame
        Indexed by generator name, with columns ``bus`` and ``S_n`` (MVA).
    dynamics : DataFrame, path, records or None
        A dynamic-data table (see :func:`read_dynamics`).
    unit_type : str
        The key of :data:`UNIT_DEFAULTS` used for every unit (``"steam"``).
    s_n_defaults : list of dict, optional
        Records of machine bases that the case did not give (``{"unit", "column":
        "S_n", "value", "source"}``); a unit's record is dropped where the table
        gives its ``S_n``.

    Returns
    -------
    (units, defaults_used)
        A copy of ``units`` with ``T_m, T_e, K_m, K_e, D, H, R`` (and ``S_n``
        where the table gives it) filled in, and one record ``{"unit",
        "column", "value", "source"}`` per default used.

    Raises
    ------
    DynamicsError
        An unknown generator or bus, a key given twice, an unknown unit type.

    Examples
    --------
    >>> units = pd.DataFrame({"bus": [1, 2], "S_n": [100.0, 50.0]}, index=["G1@bus1", "G2@bus2"])
    >>> filled, used = apply_dynamics(units, [{"name": "G1@bus1", "H": 6.0}])
    >>> filled.loc["G1@bus1", "H"], filled.loc["G2@bus2", "H"], len(used)
    (np.float64(6.0), np.float64(4.0), 13)
    """
    if unit_type not in UNIT_DEFAULTS:
        raise DynamicsError(
            f"unknown unit type {unit_type!r}; known: {', '.join(UNIT_DEFAULTS)}",
            field="unit_type",
        )
    defaults = UNIT_DEFAULTS[unit_type]
    out = units.copy()
    given = pd.DataFrame(np.nan, index=out.index, columns=list(_SETTABLE))
    if dynamics is not None:
        table = read_dynamics(dynamics)
        names = table["name"] if "name" in table.columns else pd.Series([None] * len(table))
        buses = table["bus"] if "bus" in table.columns else pd.Series([np.nan] * len(table))
        by_bus = [k for k in range(len(table)) if names.iloc[k] is None]
        by_name = [k for k in range(len(table)) if names.iloc[k] is not None]
        seen: set[Any] = set()
        for k in by_bus + by_name:  # name rows last: they win
            name = names.iloc[k]
            if name is not None:
                if name not in out.index:
                    raise DynamicsError("no such generator in the case", field="dynamics.name",
                                        generator=name)  # fmt: skip
                key: Any = ("name", name)
                rows = [name]
            else:
                bus = buses.iloc[k]
                if _missing(bus):
                    raise DynamicsError("row has neither a name nor a bus",
                                        field="dynamics", generator=f"row {k + 1}")  # fmt: skip
                rows = list(out.index[out["bus"].to_numpy(float) == float(bus)])
                if not rows:
                    raise DynamicsError(f"no in-service generator at bus {bus:g}",
                                        field="dynamics.bus")  # fmt: skip
                key = ("bus", float(bus))
            if key in seen:
                raise DynamicsError(
                    f"{key[0]} {key[1]!s} is given twice", field=f"dynamics.{key[0]}"
                )
            seen.add(key)
            for col in _SETTABLE:
                if col in table.columns and not math.isnan(table[col].iloc[k]):
                    given.loc[rows, col] = table[col].iloc[k]
    given_s_n = set(given.index[given["S_n"].notna()])
    used = [r for r in (s_n_defaults or []) if r["unit"] not in given_s_n]
    if given_s_n:
        out["S_n"] = given["S_n"].where(given["S_n"].notna(), out["S_n"])
    for col in DYNAMIC_COLUMNS:
        spec = defaults[col]
        missing = given[col].isna().to_numpy()
        out[col] = np.where(missing, spec.value, given[col].to_numpy(float))
        used.extend(
            {"unit": name, "column": col, "value": spec.value, "source": spec.source}
            for name in out.index[missing]
        )
    return out, used
