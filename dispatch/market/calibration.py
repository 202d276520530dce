"""The default market of a generator table that brings none.

The paper gives no price law. The seed's six units keep the assumed values
``p0 = 80`` $/MWh and ``a = 0.1`` $/MWh per MW (:data:`~dispatch.market.cournot.DEFAULT_P0`,
:data:`~dispatch.market.cournot.DEFAULT_A`), which put the Cournot price near the
least-cost marginal price at the seed's demand (59.9 against 61.3 $/MWh). Fixed
values do not carry over to other sizes: a 260-unit table of 1 $/MWh units
gets ``p0 − a·Σd = −7,226`` $/MWh. So any other table gets

    a  = 0.6 / N                     (the seed's a·N: each unit's weight in the price)
    p0 = λ_lc + a·Σd                  (so that p(Σd) = λ_lc)

with ``λ_lc`` the least-cost (price-taking) system marginal price at the table's
demand. The Cournot price ``p(σ*) = p0 − a·Σd`` is then ``λ_lc``, positive
wherever the marginal unit's cost is, and ``a > 0`` makes the game strictly
monotone whatever the costs (linear ones included).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from dispatch.market.cournot import DEFAULT_A, DEFAULT_P0, CournotPrice

__all__ = ["SEED_DEPTH", "SEED_UNITS", "default_price", "least_cost_price"]

#: ``a·N`` of the seed's assumed market (0.1 $/MWh per MW over six units).
SEED_DEPTH = DEFAULT_A * 6
#: Tables of at most this many units keep the seed's assumed values while they give a positive price.
SEED_UNITS = 6


def least_cost_price(table: pd.DataFrame) -> float:
    """The least-cost system marginal price λ at the table's total demand ($/MWh).

    Each unit supplies ``clip((λ − β_i)/(2ξ_i), p_min_i, p_max_i)`` (a step at
    ``β_i`` for a linear cost, ``ξ_i = 0``); λ is where the supply meets ``Σd``,
    found by bisection (the supply is nondecreasing in λ). At a step the
    price is that unit's ``β``.

    Parameters
    ----------
    table : pandas.DataFrame
        A validated generator table (``beta``, ``xi``, ``d``, ``p_min``, ``p_max``).

    Returns
    -------
    float
        λ in $/MWh; at the table's bound of marginal costs when ``Σd`` is
        ``Σp_min`` or ``Σp_max``.

    Examples
    --------
    >>> import dispatch
    >>> round(least_cost_price(dispatch.load_scenario().generators), 4)
    61.3128
    >>> linear = dispatch.load_scenario().generators.assign(xi=0.0)
    >>> float(least_cost_price(linear)) in set(linear.beta)
    True
    """
    beta = table["beta"].to_numpy(float)
    two_xi = 2.0 * table["xi"].to_numpy(float)
    lo, hi = table["p_min"].to_numpy(float), table["p_max"].to_numpy(float)
    demand = float(table["d"].to_numpy(float).sum())

    def supply(lam: float) -> float:
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.where(two_xi > 0, (lam - beta) / two_xi, np.where(lam > beta, np.inf, -np.inf))
        return float(np.clip(q, lo, hi).sum())

    low = float(np.min(beta))
    high = float(np.max(beta + two_xi * hi))
    for _ in range(200):
        mid = 0.5 * (low + high)
        if supply(mid) < demand:
            low = mid
        else:
            high = mid
        if high - low <= 1e-12 * max(1.0, abs(high)):
            break
    # A linear unit at the margin: its own cost is the price (bisection only nears it).
    at = np.flatnonzero((two_xi == 0) & (np.abs(beta - high) <= 1e-9 * max(1.0, abs(high))))
    return float(beta[at[0]]) if at.size else float(high)


def default_price(table: pd.DataFrame) -> CournotPrice:
    """The price law of a table without a market (the module's calibration).

    Parameters
    ----------
    table : pandas.DataFrame
        A validated generator table.

    Returns
    -------
    CournotPrice

    Examples
    --------
    >>> import dispatch
    >>> default_price(dispatch.load_scenario().generators)  # the seed: its assumed values
    CournotPrice(p0=80.0, a=0.1)
    >>> from dispatch.batch import random_table
    >>> t = dispatch.load_scenario(random_table(400, seed=3)).generators
    >>> law = default_price(t)
    >>> round(law.a * 400, 12), round(float(law.p0 - law.a * t.d.sum() - least_cost_price(t)), 9)
    (0.6, 0.0)
    """
    n = len(table)
    demand = float(table["d"].to_numpy(float).sum())
    if n <= SEED_UNITS and DEFAULT_P0 - DEFAULT_A * demand > 0:
        return CournotPrice(DEFAULT_P0, DEFAULT_A)
    a = SEED_DEPTH / max(n, 1)
    return CournotPrice(float(least_cost_price(table) + a * demand), float(a))
