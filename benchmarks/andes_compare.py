"""Primary frequency response of ``dispatch`` beside ANDES's on the stored reference events.

Run from the repository root::

    python -m benchmarks.andes_compare            # the four events, rule off
    python -m benchmarks.andes_compare --rule on  # with the rule (made-up costs, untuned)

Each event of ``data/andes/`` (IEEE 14 with TGOV1, IEEE 39 with TGOV1N; a +5 %
constant-power load step and a generator trip at t = 1 s) is rebuilt as a dispatch
scenario with ANDES's own machine and governor data: one ``"tgov1"`` unit per
machine (``T_e = T1``, ``T_m = T3``, ``T2 = 1 s``; ``H``, ``D``, ``R`` on the machine
base ``S_n``), the ``"single-area"`` network at 60 Hz on 100 MVA, the set-point
wrapping, and each unit's demand equal to its initial power so that the case starts
at rest. A load step is a demand event; a trip is the system without the tripped
machine (its power, inertia and governor gone) and a demand step of its power, which
is what the remaining machines see from the trip on. ANDES's centre-of-inertia
frequency is compared with the single-area frequency: nadir, its time after the
event, RoCoF over the first 0.5 s and the offset at the end.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import dispatch

DATA = Path(__file__).resolve().parents[1] / "data" / "andes"
EVENTS = ("ieee14_load", "ieee14_trip", "ieee39_load", "ieee39_trip")
T_EVENT_S = 1.0
HORIZON_S = 30.0


@dataclass(frozen=True)
class Figures:
    """What a frequency trajectory shows after an event (Hz, s, Hz/s)."""

    nadir_hz: float
    nadir_time_s: float
    rocof_hz_per_s: float
    settled_offset_hz: float


def figures(time_s: np.ndarray, df_hz: np.ndarray, t_event_s: float = T_EVENT_S) -> Figures:
    """Nadir, its time after the event, RoCoF over the first 0.5 s, mean of the last 2 s."""
    after = time_s >= t_event_s - 1e-9
    i = int(np.argmin(np.where(after, df_hz, np.inf)))
    f0 = float(np.interp(t_event_s, time_s, df_hz))
    f_half = float(np.interp(t_event_s + 0.5, time_s, df_hz))
    last = time_s >= time_s[-1] - 2.0
    return Figures(
        float(df_hz[i]),
        float(time_s[i] - t_event_s),
        (f_half - f0) / 0.5,
        float(np.mean(df_hz[last])),
    )


def reference(event: str) -> tuple[pd.DataFrame, dict[str, Any]]:
    """ANDES's trajectory and metadata of one stored event."""
    frame = pd.read_csv(DATA / f"{event}.csv")
    meta = json.loads((DATA / f"{event}.json").read_text())
    return frame, meta


def scenario(
    meta: dict[str, Any], *, rule: str = "off", wrapping: str = "set-point",
    t_m_scale: float = 1.0, r_scale: float = 1.0,
) -> tuple[Any, list[dict[str, Any]]]:  # fmt: skip
    """The dispatch scenario and events of a stored ANDES event (see the module notes).

    ``t_m_scale`` and ``r_scale`` multiply every unit's turbine lag and droop (for the
    sensitivity checks).
    """
    ev = meta["event"]
    gens = [g for g in meta["generators"] if g["gen"] != ev.get("tripped")]
    rows = []
    for g in gens:
        sn = g["S_n_mva"]
        rows.append({
            "name": g["gen"], "T_m": g["T3_s"] * t_m_scale, "T_e": g["T1_s"], "K_m": 1.0,
            "K_e": 1.0, "D": g["D"], "H": g["H_s"], "R": g["R"] * r_scale, "S_n": sn,
            # costs only matter to the rule; equal units share a change alike
            "alpha": 0.0, "beta": 20.0, "xi": 0.01 * 100.0 / sn,
            "P0": g["P0_mw"], "d": g["P0_mw"],
            "p_min": g["VMIN"] * sn, "p_max": g["VMAX"] * sn,
        })  # fmt: skip
    table = pd.DataFrame(rows)
    step_mw = ev["load_step_mw"] if ev["kind"] == "load" else ev["tripped_mw"]
    total = float(table["P0"].sum())
    events = [
        {"time_s": T_EVENT_S, "unit": r["name"], "demand_mw": r["d"] + step_mw * r["P0"] / total}
        for r in rows
    ]
    controller = {"order": 2, "k": [2.0], "wrapping": wrapping, "rule": rule}
    s = dispatch.load_scenario(
        table, model="tgov1", s_base_mva=meta["system_base_mva"],
        w0_rad_s=2 * math.pi * meta["frequency_hz"], network="single-area",
        controller=controller, p0=80.0, a=0.01,
    )  # fmt: skip
    return s, events


def simulated(event: str, **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(time_s, Δf_Hz)`` of dispatch on a stored event (``options`` as :func:`scenario`)."""
    _, meta = reference(event)
    s, events = scenario(meta, **options)
    r = dispatch.simulate(s, events=events, horizon_s=HORIZON_S, samples=3001)
    return np.asarray(r.time_s), np.asarray(r.frequency_hz)


def compare(event: str, **options: Any) -> tuple[Figures, Figures]:
    """ANDES's figures and dispatch's on one event."""
    frame, _ = reference(event)
    ours = figures(*simulated(event, **options))
    theirs = figures(frame["time_s"].to_numpy(), frame["df_coi_hz"].to_numpy())
    return theirs, ours


def main() -> int:
    """Print the table of figures for every stored event."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rule", choices=("on", "off"), default="off")
    args = parser.parse_args()
    print("| event | | nadir (Hz) | nadir time (s) | RoCoF 0.5 s (Hz/s) | offset (Hz) |")
    print("|---|---|---|---|---|---|")
    for event in EVENTS:
        theirs, ours = compare(event, rule=args.rule)
        for who, f in (("ANDES", theirs), ("dispatch", ours)):
            print(f"| {event} | {who} | {f.nadir_hz:+.4f} | {f.nadir_time_s:.2f} | "
                  f"{f.rocof_hz_per_s:+.4f} | {f.settled_offset_hz:+.4f} |")  # fmt: skip
        print(f"| {event} | ratio / diff | {ours.nadir_hz / theirs.nadir_hz:.3f} | "
              f"{ours.nadir_time_s - theirs.nadir_time_s:+.2f} | "
              f"{ours.rocof_hz_per_s / theirs.rocof_hz_per_s:.3f} | "
              f"{1000 * (ours.settled_offset_hz - theirs.settled_offset_hz):+.1f} mHz |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
