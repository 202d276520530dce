"""Regenerate the shipped day profiles from BDEW's standard load profile H0.

    pip install demandlib==0.2.2 && python data/profiles/make_profiles.py

demandlib (MIT licence, oemof developer group) implements the BDEW standard
load profiles; it is needed only here, not by ``dispatch``. The shape is H0
(households) on Wednesday 17 January 2024 (a winter working day), BDEW's 96
quarter-hour values linearly interpolated to 288 five-minute steps (the value
at each step's start; the last quarter hour towards the next midnight's
value). It is written as ``h0-winter-weekday.csv`` (time_s, load_factor: the
shape over its peak), and scaled to each case by
:func:`dispatch.events.profile_from_shape` (see README.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from demandlib import bdew

import dispatch
from dispatch.events import profile_from_shape

HERE = Path(__file__).resolve().parent
DAY = "2024-01-17"
STEP_S = 300.0


def h0_shape() -> tuple[np.ndarray, np.ndarray]:
    """Start times (s) and the H0 load factor (peak 1) at 5-minute steps."""
    slp = bdew.ElecSlp(2024).get_scaled_power_profiles({"h0": 1.0})["h0"]
    quarter = slp.loc[DAY:"2024-01-18 00:00"].to_numpy(float)  # 97 values: the day and the next midnight
    t_quarter = np.arange(quarter.size) * 900.0
    t = np.arange(0.0, 86_400.0, STEP_S)
    f = np.interp(t, t_quarter, quarter)
    return t, f / f.max()


def main() -> None:
    t, f = h0_shape()
    pd.DataFrame({"time_s": t, "load_factor": f}).to_csv(
        HERE / "h0-winter-weekday.csv", index=False, float_format="%.8f"
    )
    for case in ("seed", "case39"):
        table = dispatch.load_scenario(case).generators
        profile = profile_from_shape(table, t, f)
        frame = profile.demand_mw.copy()
        frame.insert(0, "time_s", t)
        frame.to_csv(HERE / f"{case}-day.csv", index=False, float_format="%.6f")


if __name__ == "__main__":
    main()
