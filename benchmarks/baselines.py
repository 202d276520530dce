"""Lean baselines: the seed's closed loop and the equilibrium written as a user would.

Nothing here calls ``dispatch``: the table is read with pandas from the shipped
CSV and every equation is written out, so that the benchmark compares
``dispatch`` with what a user of python-control or SciPy gets without it.

Closed loop (``seed_closed_loop``)
    The paper's rule (eqs. 8–10 and 17, DESIGN 2.3; by default in its in-box form,
    see :func:`seed_closed_loop`) on the chain of each
    wrapped unit (DESIGN 2.2, r = 3: ``ξ1' = ξ2``, ``ξ2' = ξ3``, ``ξ3' = ν``,
    ``ξ1 = P``), with the transposed estimator ``ε w' = Lᵀη``, gains
    ``K = [1, 3, 3]``, consensus gain 1, ``ε = 0.1``, the default ring-plus-skip
    digraph (``w_(i,i+1) = 1``, ``w_(i,i+2) = 0.5``) and ``y = clip(ξ1, p_min,
    p_max)``. 42 states, ordered ``ξ1, ξ2, ξ3, μ, z, η, w`` (six each); the
    units start at rest (``ξ1 = P0``, ``ξ2 = ξ3 = 0``) with every other state 0.
    The zero dynamics (the rotor speed) do not feed back into ``y`` and are
    left out.

Equilibrium (``dual_bisection``)
    With ``σ* = Σd`` fixed, unit i's best output is ``clip((p0 − a·Σd − β_i −
    μ)/(2ξ_i + a), p_min_i, p_max_i)`` and μ* is the root of the clipped sum
    minus ``Σd``, found by ``scipy.optimize.brentq``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import control
import numpy as np
import pandas as pd
from scipy import integrate, optimize

SEED_TABLE = Path(__file__).resolve().parent.parent / "data" / "seed_table.csv"
SEED_P0, SEED_A = 80.0, 0.1  # the shipped scenario's assumed market (DESIGN 2.4)
RTOL = 1e-6


@dataclass(frozen=True)
class LeanLoop:
    """The seed's closed loop as plain arrays and one vectorised right-hand side.

    Attributes
    ----------
    rhs : callable
        ``rhs(t, x) -> dx/dt`` for ``x`` of shape (42,).
    x0 : numpy.ndarray
        The initial state.
    p_min, p_max : numpy.ndarray
        The units' limits in MW.
    n_units : int
    """

    rhs: Callable[[float, np.ndarray], np.ndarray]
    x0: np.ndarray
    p_min: np.ndarray
    p_max: np.ndarray
    n_units: int

    def dispatch(self, x: np.ndarray) -> np.ndarray:
        """``y = clip(ξ1, p_min, p_max)`` of states (…, 42), shape (…, N)."""
        x = np.asarray(x, dtype=float)
        return np.clip(x[..., : self.n_units], self.p_min, self.p_max)


def seed_table() -> pd.DataFrame:
    """The seed's generator table (Table 1 of the paper), read straight from the CSV."""
    return pd.read_csv(SEED_TABLE, comment="#")


def ring_plus_skip_laplacian(n: int) -> np.ndarray:
    """``L = D − W`` with ``w_(i,i+1) = 1`` and ``w_(i,i+2) = 0.5`` (indices mod n).

    Examples
    --------
    >>> ring_plus_skip_laplacian(4)[0].tolist()
    [1.5, -1.0, -0.5, 0.0]
    """
    W = np.zeros((n, n))
    idx = np.arange(n)
    W[idx, (idx + 1) % n] += 1.0
    W[idx, (idx + 2) % n] += 0.5
    return np.diag(W.sum(axis=1)) - W


def seed_closed_loop(
    table: pd.DataFrame | None = None,
    p0: float = SEED_P0,
    a: float = SEED_A,
    k: tuple[float, float] = (3.0, 3.0),
    consensus_gain: float = 1.0,
    epsilon: float = 0.1,
    output: str = "in-box",
) -> LeanLoop:
    """The closed loop of the module docstring, for the seed's table by default.

    ``output="in-box"`` (the shipped scenario's form): ``ν = −K·ξ + clip(ξ1 −
    (∇J(ξ1, η) + μ), p_min, p_max)`` with ``ξ1`` in the multiplier and estimator
    updates; ``"paper"``: the printed form above, ``y = clip(ξ1)`` everywhere.

    Examples
    --------
    >>> loop = seed_closed_loop()
    >>> loop.x0.size, loop.rhs(0.0, loop.x0).shape
    (42, (42,))
    """
    t = seed_table() if table is None else table
    beta, xi = t["beta"].to_numpy(float), t["xi"].to_numpy(float)
    p_min, p_max = t["p_min"].to_numpy(float), t["p_max"].to_numpy(float)
    d = t["d"].to_numpy(float)
    N = len(t)
    L = ring_plus_skip_laplacian(N)
    LT = L.T.copy()
    k1, k2 = k
    alpha, inv_eps = consensus_gain, 1.0 / epsilon

    in_box = output == "in-box"

    def rhs(t_s: float, x: np.ndarray) -> np.ndarray:
        xi1, xi2, xi3, mu, z, eta, w = x.reshape(7, N)
        y = xi1 if in_box else np.clip(xi1, p_min, p_max)
        grad = beta + 2.0 * xi * y - (p0 - a * eta) + a * y  # ∇_{y_i} J_i(y_i, η_i)
        if in_box:
            nu = -(xi1 + k1 * xi2 + k2 * xi3) + np.clip(xi1 - grad - mu, p_min, p_max)
        else:
            nu = -(xi1 + k1 * xi2 + k2 * xi3) + y - grad - mu
        Lmu = L @ mu
        return np.concatenate(
            [
                xi2,
                xi3,
                nu,
                -alpha * Lmu - z + y - d,
                alpha * Lmu,
                (-eta - L @ eta - L @ w + N * y) * inv_eps,
                (LT @ eta) * inv_eps,
            ]
        )

    x0 = np.zeros(7 * N)
    x0[:N] = t["P0"].to_numpy(float)
    return LeanLoop(rhs, x0, p_min, p_max, N)


def python_control_run(loop: LeanLoop, time_s: np.ndarray, rtol: float = RTOL) -> np.ndarray:
    """``control.nlsys`` + ``control.input_output_response``; the states, shape (T, 42)."""
    rhs = loop.rhs
    system = control.nlsys(
        lambda t, x, u, params: rhs(t, x),
        None,
        states=loop.x0.size,
        inputs=0,
        outputs=loop.x0.size,
        name="seed_closed_loop",
    )
    response = control.input_output_response(
        system, time_s, 0, X0=loop.x0, solve_ivp_kwargs={"rtol": rtol}
    )
    return np.asarray(response.states).T


def solve_ivp_run(loop: LeanLoop, time_s: np.ndarray, rtol: float = RTOL) -> np.ndarray:
    """``scipy.integrate.solve_ivp`` with RK45; the states, shape (T, 42)."""
    sol = integrate.solve_ivp(
        loop.rhs, (time_s[0], time_s[-1]), loop.x0, method="RK45", t_eval=time_s, rtol=rtol
    )
    if not sol.success:
        raise RuntimeError(sol.message)
    return sol.y.T


def dual_bisection(
    beta: np.ndarray,
    xi: np.ndarray,
    p_min: np.ndarray,
    p_max: np.ndarray,
    d: np.ndarray,
    p0: float,
    a: float,
) -> tuple[np.ndarray, float]:
    """The equilibrium ``(y MW, μ $/MWh)`` by ``brentq`` on the clipped sum (strictly convex units).

    Examples
    --------
    >>> t = seed_table()
    >>> y, mu = dual_bisection(*(t[c].to_numpy(float) for c in ("beta", "xi", "p_min", "p_max", "d")),
    ...                        SEED_P0, SEED_A)
    >>> round(mu, 6)
    -4.57593
    """
    total = float(np.sum(d))
    c = p0 - a * total - beta
    s = 2.0 * xi + a
    inv = 1.0 / s

    def excess(mu: float) -> float:
        return float(np.sum(np.clip((c - mu) * inv, p_min, p_max))) - total

    # Below every unit's upper breakpoint all sit on p_max; above every lower one on p_min.
    left = float(np.min(c - s * p_max))
    right = float(np.max(c - s * p_min))
    mu = optimize.brentq(excess, left, right)
    return np.clip((c - mu) * inv, p_min, p_max), float(mu)
