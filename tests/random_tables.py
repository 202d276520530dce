"""Seeded random generator tables shared by the simulation and stability tests."""

from __future__ import annotations

import numpy as np
import pandas as pd


def random_table(n: int, seed: int, spread: float = 1.0) -> pd.DataFrame:
    """A seeded random generator table whose costs are spread wide enough that at
    least a third of the units end on a limit (checked by the tests that use it)."""
    rng = np.random.default_rng(seed)
    p_min = rng.uniform(10, 40, n).round(2)
    p_max = (p_min + rng.uniform(5, 30, n)).round(2)
    k = rng.uniform(0.8, 1.2, n).round(3)
    total = p_min.sum() + rng.uniform(0.3, 0.7) * (p_max - p_min).sum()
    share = rng.uniform(0.5, 1.5, n)
    d = (total * share / share.sum()).round(4)
    d[-1] = round(total - d[:-1].sum(), 4)
    return pd.DataFrame(
        {
            "name": [f"U{i + 1:02d}" for i in range(n)],
            "T_m": rng.uniform(0.2, 0.5, n).round(3),
            "T_e": rng.uniform(0.05, 0.9, n).round(3),
            "K_m": k,
            "K_e": k,
            "D": rng.uniform(2, 6, n).round(2),
            "H": rng.uniform(2.5, 5, n).round(2),
            "R": rng.uniform(0.03, 0.07, n).round(3),
            "alpha": rng.uniform(5, 10, n).round(2),
            "beta": rng.uniform(5, 5 + 40 * spread, n).round(3),
            "xi": rng.uniform(0.05, 1.5, n).round(3),
            "P0": rng.uniform(p_min, p_max).round(2),
            "d": d,
            "p_min": p_min,
            "p_max": p_max,
        }
    )
