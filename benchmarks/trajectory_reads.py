"""Memory of parallel trajectory page reads on a long stored run.

Stores a made-up run of 100 units × 20,001 samples (the default limits' largest:
2,000,100 rows, the 14 columns of a simulation's trajectories, values rounded to
1/64 so that they compress quickly) in a fresh SQLite store, then sends 8
parallel ``GET /v1/simulations/{id}/trajectories?offset=…&limit=100`` through the
app (TestClient, thread executor) and prints the server's peak RSS before and
after the reads and, with ``--traced``, the peak of Python's traced allocations
during them.

Run alone: ``python -m benchmarks.trajectory_reads [--traced]`` (about a minute).
"""

from __future__ import annotations

import argparse
import gc
import resource
import tempfile
import threading
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from api.main import create_app
from api.results import encode_trajectories
from api.settings import Settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

VARIABLES = ("P_mw", "X_e_mw", "omega_rad_s", "u_mw", "y_mw", "reference_mw", "mu", "z",
             "eta_mw", "w", "price", "imbalance_mw")  # fmt: skip


def frame(units: int = 100, samples: int = 20_001) -> pd.DataFrame:
    """Tidy trajectories of made-up values, time-major."""
    rng = np.random.default_rng(0)
    data: dict[str, object] = {
        "time_s": np.repeat(np.linspace(0.0, 100.0, samples), units),
        "unit": np.tile(np.array([f"G{k}" for k in range(units)], dtype=object), samples),
    }
    for name in VARIABLES:
        data[name] = np.round(rng.standard_normal(units * samples) * 64.0) / 64.0
    return pd.DataFrame(data)


def _rss_mib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--traced", action="store_true", help="trace Python's allocations")
    parser.add_argument("--readers", type=int, default=8)
    args = parser.parse_args()
    table = frame()
    with tempfile.TemporaryDirectory() as folder:
        settings = Settings(data_dir=Path(folder), executor="thread", workers=2)
        with TestClient(create_app(settings)) as client:
            store = client.app.state.runtime.store
            record = store.create({}, {}, "long", 100)
            store.finish(record.id, result={"converged": True},
                         trajectories=encode_trajectories(table))  # fmt: skip
            del table
            gc.collect()
            before = _rss_mib()
            url = f"/v1/simulations/{record.id}/trajectories"
            rows: list[int] = []

            def read(k: int) -> None:
                page = client.get(url, params={"offset": 2_000 * k, "limit": 100})
                rows.append(page.json()["rows"])

            threads = [threading.Thread(target=read, args=(k,)) for k in range(args.readers)]
            if args.traced:
                tracemalloc.start()
            started = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            elapsed = time.perf_counter() - started
            peak = tracemalloc.get_traced_memory()[1] if args.traced else None
            tracemalloc.stop()
    print(f"{args.readers} pages of 100 samples, rows each: {sorted(set(rows))}")
    print(f"peak RSS before the reads {before} MiB, after {_rss_mib()} MiB; {elapsed:.1f} s")
    if peak is not None:
        print(f"peak traced allocations during the reads: {peak / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
