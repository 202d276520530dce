"""Regenerate the ANDES reference trajectories stored in ``data/andes/``.

ANDES (the CURENT power-system simulator, GPL-3) is installed from the registry
through the ``andes`` extra, preferably in a virtual environment of its own::

    python -m venv /tmp/venv-andes && /tmp/venv-andes/bin/pip install andes pandas
    /tmp/venv-andes/bin/python scripts/andes_reference.py

For each of ANDES's shipped IEEE 14 (GENROU + TGOV1) and IEEE 39 (GENROU + TGOV1N)
cases it runs two events, a +5 % step of every constant-power load and the trip of
one generator, both at ``t = 1 s``, and writes per event

- ``<case>_<event>.csv``: ``time_s``, the centre-of-inertia frequency deviation
  ``df_coi_hz`` and, per generator, its speed deviation ``df_<gen>_hz`` and its
  mechanical power ``pm_<gen>_mw``;
- ``<case>_<event>.json``: the ANDES version, case file, event, the generator and
  governor parameters used (on each machine's base and in MW on the 100 MVA system
  base) and the figures read off the trajectory (nadir, its time, RoCoF over the
  first 0.5 s, the offset at the end).

Only ANDES's outputs are stored (data, not ANDES code).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import andes
import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parents[1] / "data" / "andes"

#: Event time (s), end of the run (s) and the output step (s).
T_EVENT_S = 1.0
T_END_S = 30.0
STEP_S = 0.01

CASES = {
    "ieee14": {"file": "ieee14/ieee14_full.xlsx", "governor": "TGOV1", "trip": "GENROU_2"},
    "ieee39": {"file": "ieee39/ieee39_full.xlsx", "governor": "TGOV1N", "trip": "GENROU_1"},
}


def _system(case: str, trip: str | None) -> andes.System:
    """The case, its loads at constant power, its one toggle set to trip ``trip`` (or none)."""
    spec = CASES[case]
    path = andes.get_case(spec["file"])
    ss = andes.load(path, setup=False, no_output=True, default_config=True)
    if trip is not None:
        ss.add("Toggle", {"model": "GENROU", "dev": trip, "t": T_EVENT_S, "name": "trip"})
    ss.setup()
    ss.PQ.config.p2p = 1.0
    ss.PQ.config.q2q = 1.0
    ss.PQ.config.p2z = 0.0
    ss.PQ.config.q2z = 0.0
    for i, name in enumerate(ss.Toggle.name.v):
        if name != "trip":  # the case's own toggles (ieee39 trips GENROU_1 at 12 s) are off
            ss.Toggle.u.v[i] = 0.0
    ss.TDS.config.tstep = STEP_S
    ss.TDS.config.no_tqdm = 1
    # a tripped machine drifts apart in angle by design: no stop on angle separation
    ss.TDS.config.criteria = 0
    return ss


def _parameters(ss: andes.System, governor: str) -> list[dict]:
    """Generator and governor parameters as ANDES used them, one record per generator.

    ``H_s``, ``D``, ``R``, ``VMAX`` and ``VMIN`` are as the case file gives them, on
    the machine base ``S_n_mva``; ANDES converts them to the system base internally
    (``*_sys``, also stored). ``P0_mw`` is the machine's initial mechanical power.
    """
    gen, gov = ss.GENROU, getattr(ss, governor)
    s_base = float(ss.config.mva)
    rows = []
    for i, idx in enumerate(gen.idx.v):
        j = list(gov.syn.v).index(idx)
        rows.append(
            {
                "gen": idx,
                "bus": int(gen.bus.v[i]),
                "S_n_mva": float(gen.Sn.v[i]),
                "H_s": float(gen.M.vin[i]) / 2.0,
                "D": float(gen.D.vin[i]),
                "R": float(gov.R.vin[j]),
                "T1_s": float(gov.T1.v[j]),
                "T2_s": float(gov.T2.v[j]),
                "T3_s": float(gov.T3.v[j]),
                "VMAX": float(gov.VMAX.vin[j]),
                "VMIN": float(gov.VMIN.vin[j]),
                "Dt": float(gov.Dt.vin[j]),
                "H_sys_s": float(gen.M.v[i]) / 2.0,
                "R_sys": float(gov.R.v[j]),
                "VMAX_sys": float(gov.VMAX.v[j]),
                "VMIN_sys": float(gov.VMIN.v[j]),
                # tm0 is on the system base in ANDES's internal quantities
                "P0_mw": float(gen.tm0.v[i]) * s_base,
            }
        )
    return rows


def _metrics(t: np.ndarray, df: np.ndarray) -> dict[str, float]:
    """Nadir, its time after the event, RoCoF over the first 0.5 s and the final offset."""
    after = t >= T_EVENT_S - 1e-9
    i = int(np.argmin(np.where(after, df, np.inf)))
    f_event = float(np.interp(T_EVENT_S, t, df))
    f_half = float(np.interp(T_EVENT_S + 0.5, t, df))
    last = t >= t[-1] - 2.0
    return {
        "nadir_hz": float(df[i]),
        "nadir_time_s": float(t[i] - T_EVENT_S),
        "rocof_0p5s_hz_per_s": (f_half - f_event) / 0.5,
        "settled_offset_hz": float(np.mean(df[last])),
        "final_rate_hz_per_s": float(np.polyfit(t[last], df[last], 1)[0]),
    }


def run(case: str, event: str) -> tuple[pd.DataFrame, dict]:
    """One case and event through ANDES; the table of trajectories and its metadata."""
    spec = CASES[case]
    ss = _system(case, spec["trip"] if event == "trip" else None)
    ss.PFlow.run()
    ss.TDS.init()
    load_mw = float(np.sum(ss.PQ.Ppf.v)) * ss.config.mva
    step_mw = 0.0
    if event == "load":
        ss.TDS.config.tf = T_EVENT_S
        ss.TDS.run()
        step_mw = 0.05 * load_mw
        ss.PQ.Ppf.v[:] = ss.PQ.Ppf.v * 1.05
    ss.TDS.config.tf = T_END_S
    ss.TDS.run()
    ts = ss.dae.ts
    t = np.asarray(ts.t, dtype=float)
    gen = ss.GENROU
    omega = np.asarray(ts.x[:, gen.omega.a], dtype=float)
    fn = float(gen.fn.v[0])
    M = np.asarray(gen.M.v, dtype=float) * np.asarray(gen.Sn.v, dtype=float)
    # Toggle sets u = 0 on the tripped machine: it leaves the centre of inertia
    online = np.ones((t.size, gen.n))
    params = _parameters(ss, spec["governor"])
    tripped = None
    if event == "trip":
        tripped = spec["trip"]
        k = list(gen.idx.v).index(tripped)
        online[t >= T_EVENT_S, k] = 0.0
    weights = online * M
    coi = (omega * weights).sum(axis=1) / weights.sum(axis=1)
    table = {"time_s": t, "df_coi_hz": (coi - 1.0) * fn}
    tm = np.asarray(ts.y[:, gen.tm.a], dtype=float) * ss.config.mva
    for i, idx in enumerate(gen.idx.v):
        table[f"df_{idx}_hz"] = (omega[:, i] - 1.0) * fn
        table[f"pm_{idx}_mw"] = tm[:, i]
    frame = pd.DataFrame(table)
    # ANDES repeats the time of a discontinuity; keep the state after it
    frame = frame.drop_duplicates("time_s", keep="last").reset_index(drop=True)
    tripped_mw = None
    if tripped is not None:
        tripped_mw = next(p["P0_mw"] for p in params if p["gen"] == tripped)
    meta = {
        "source": "ANDES time-domain simulation (https://github.com/CURENT/andes)",
        "andes_version": andes.__version__,
        "licence": "ANDES is GPL-3.0; these files are its outputs (data), no ANDES code is "
        "copied. Regenerate with scripts/andes_reference.py.",
        "case": case,
        "case_file": spec["file"],
        "models": ["GENROU", spec["governor"]],
        "event": {
            "kind": event,
            "time_s": T_EVENT_S,
            "load_step": "every PQ load's P x 1.05 (constant power: p2p = 1)"
            if event == "load"
            else None,
            "load_step_mw": step_mw if event == "load" else None,
            "tripped": tripped,
            "tripped_mw": tripped_mw,
        },
        "system_base_mva": float(ss.config.mva),
        "frequency_hz": fn,
        "load_mw": load_mw,
        "end_s": T_END_S,
        "step_s": STEP_S,
        "frequency": "df_coi_hz: deviation of the centre of inertia (H·S_n-weighted "
        "speeds of the machines in service), Hz",
        "generators": params,
        "metrics": _metrics(frame["time_s"].to_numpy(), frame["df_coi_hz"].to_numpy()),
    }
    return frame, meta


def main() -> None:
    """Run every case and event and write ``data/andes/``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    andes.config_logger(stream_level=40)
    args.out.mkdir(parents=True, exist_ok=True)
    for case in CASES:
        for event in ("load", "trip"):
            frame, meta = run(case, event)
            stem = f"{case}_{event}"
            frame.to_csv(args.out / f"{stem}.csv", index=False, float_format="%.8g")
            (args.out / f"{stem}.json").write_text(json.dumps(meta, indent=2) + "\n")
            m = meta["metrics"]
            print(
                f"{stem}: nadir {m['nadir_hz']:+.4f} Hz at +{m['nadir_time_s']:.2f} s, "
                f"RoCoF(0.5 s) {m['rocof_0p5s_hz_per_s']:+.4f} Hz/s, "
                f"offset {m['settled_offset_hz']:+.4f} Hz "
                f"(drift {m['final_rate_hz_per_s']:+.1e} Hz/s)"
            )


if __name__ == "__main__":
    main()
