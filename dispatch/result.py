"""The result of a simulation: trajectories, final dispatch and diagnostics.

Like python-control's ``TimeResponseData``: arrays indexed by time (``.time_s``,
``.states``), named views (``.y``, ``.mu``, ``.eta`` …) and ``.to_pandas()``;
like SciPy's result objects: ``.converged``, the criterion, solver statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

if TYPE_CHECKING:
    from dispatch.control.rule import ClosedLoop, Gains
    from dispatch.control.stability import StabilityReport
    from dispatch.market.equilibrium import EquilibriumResult
    from dispatch.scenario import Scenario

__all__ = ["SimulationResult"]

# Units of the plant states of the shipped families, for column names.
_STATE_UNITS = {
    "P": "mw", "X_e": "mw", "omega": "rad_s", "u": "mw", "u_dot": "mw_s",
    "P_hp": "mw", "P_rh": "mw", "P_lp": "mw", "X_h": "mw",
}  # fmt: skip


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Trajectories of a simulated run and whether they reached the equilibrium.

    Attributes
    ----------
    scenario : Scenario
        The scenario simulated.
    loop : ClosedLoop
        The closed loop integrated (its ``layout`` places each block of ``states``).
    time_s : numpy.ndarray, shape (T,)
        Sample times in seconds.
    states : numpy.ndarray, shape (T, n_states)
        The closed loop's state at each sample (layout: ``loop.layout``).
    equilibrium : EquilibriumResult
        The reference (variational GNE) computed centrally.
    gains : Gains
        The controller gains used.
    gains_source : {"scenario", "given", "automatic"}
        Whether the gains came from the scenario, the caller or the automatic choice.
    stability : StabilityReport
        The paper's conditions and the linearized spectrum, computed before the run.
    solver : dict
        Method and statistics (switches, matrix exponentials or function
        evaluations, wall time).
    tolerance : float
        The convergence tolerance (MW for outputs and balance, $/MWh for μ).

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.simulate(horizon_s=60, samples=61)
    >>> r.converged, r.time_s.shape, r.y.shape, r.gains_source
    (True, (61,), (61, 6, 1), 'scenario')
    >>> round(float(r.final_dispatch["G1"]), 4)
    24.9885
    """

    scenario: Scenario
    loop: ClosedLoop
    time_s: np.ndarray
    states: np.ndarray
    equilibrium: EquilibriumResult
    gains: Gains
    gains_source: str
    stability: StabilityReport
    solver: dict[str, Any] = field(default_factory=dict)
    tolerance: float = 1e-4

    # -- named views ----------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return self.loop.game.names

    @cached_property
    def _parts(self) -> dict[str, np.ndarray]:
        return self.loop.split(self.states)

    @cached_property
    def y(self) -> np.ndarray:
        """Strategies ``y(t)`` (MW for dispatch), shape (T, N, n)."""
        return self.loop.output(self.states)

    @property
    def mu(self) -> np.ndarray:
        """Multipliers ``μ_i(t)``, shape (T, N, l)."""
        return self._parts["mu"]

    @property
    def z(self) -> np.ndarray:
        return self._parts["z"]

    @property
    def eta(self) -> np.ndarray:
        """Aggregate estimates ``η_i(t)``, shape (T, N, m)."""
        return self._parts["eta"]

    @property
    def w(self) -> np.ndarray:
        return self._parts["w"]

    @property
    def plant_states(self) -> np.ndarray:
        """Plant states per channel, shape (T, C, nx), named by ``state_names``."""
        return self._parts["plant"]

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.loop.channels.state_names

    @cached_property
    def sigma(self) -> np.ndarray:
        """The true aggregate ``σ(y(t))``, shape (T, m)."""
        game = self.loop.game
        return np.stack([game.sigma(y) for y in self.y])

    @cached_property
    def imbalance(self) -> np.ndarray:
        """``Σ A_i y_i − Σ d_i`` over time, shape (T, l) (MW for dispatch)."""
        rows = self.loop.game.rows
        return np.einsum("iln,tin->tl", rows.A, self.y) - rows.rhs

    @cached_property
    def price(self) -> np.ndarray | None:
        """System price ``p(σ(t))`` in $/MWh (dispatch games), shape (T,)."""
        market = self.loop.game.market
        return None if market is None else market.price(self.sigma[:, 0])

    # -- outcome ---------------------------------------------------------------------
    @property
    def final_dispatch(self) -> pd.Series | pd.DataFrame:
        """``y`` at the last sample, shaped like ``equilibrium.dispatch``."""
        ref = self.equilibrium.dispatch
        last = self.y[-1]
        if isinstance(ref, pd.Series):
            return pd.Series(last[:, 0], index=ref.index, name="p_mw")
        return pd.DataFrame(last, index=ref.index, columns=ref.columns)

    @cached_property
    def errors(self) -> dict[str, np.ndarray]:
        """Distances to the reference over time: output, multiplier consensus, balance, estimate."""
        y_star = self.equilibrium.y
        mu_star = np.atleast_1d(self.equilibrium.multiplier)
        return {
            "output": np.max(np.abs(self.y - y_star), axis=(1, 2)),
            "multiplier": np.max(np.abs(self.mu - mu_star), axis=(1, 2)),
            "balance": np.max(np.abs(self.imbalance), axis=1),
            "estimate": np.max(np.abs(self.eta - self.sigma[:, None, :]), axis=(1, 2)),
        }

    @property
    def criterion(self) -> dict[str, Any]:
        """The convergence criterion and its values at the last sample."""
        e = self.errors
        return {
            "statement": (
                "converged when, at the last sample, max|y - y*| (MW), max|mu_i - mu*| "
                "($/MWh) and |sum y - sum d| (MW) are all at most the tolerance"
            ),
            "tolerance": self.tolerance,
            "output_error": float(e["output"][-1]),
            "multiplier_error": float(e["multiplier"][-1]),
            "balance_error": float(e["balance"][-1]),
            "estimate_error": float(e["estimate"][-1]),
        }

    @property
    def converged(self) -> bool:
        """Whether the run ends within ``tolerance`` of the reference (see :attr:`criterion`)."""
        if not np.all(np.isfinite(self.states[-1])):
            return False
        c = self.criterion
        return bool(
            max(c["output_error"], c["multiplier_error"], c["balance_error"]) <= self.tolerance
        )

    @property
    def time_to_converge_s(self) -> float | None:
        """First sample time from which all three errors stay within the tolerance."""
        e = self.errors
        worst = np.maximum(np.maximum(e["output"], e["multiplier"]), e["balance"])
        outside = np.flatnonzero(~(worst <= self.tolerance))
        if outside.size == 0:
            return float(self.time_s[0])
        if outside[-1] == worst.size - 1:
            return None
        return float(self.time_s[outside[-1] + 1])

    @property
    def within_limits(self) -> bool:
        """Whether every sampled ``y(t)`` lies in its box (it must, by the projection)."""
        box = self.loop.game.box
        return bool(np.all(self.y >= box.lower) and np.all(self.y <= box.upper))

    # -- tables ----------------------------------------------------------------------
    def to_pandas(self) -> pd.DataFrame:
        """Tidy trajectories: one row per (time, unit).

        Columns: ``time_s``, ``unit``, the plant states (``P_mw``, ``X_e_mw``,
        ``omega_rad_s``, ``u_mw`` for the seed's family), ``y_mw``, ``mu``, ``z``,
        ``eta_mw``, ``w`` (suffixed ``_1 … `` for vector strategies, rows or
        aggregates) and the system-wide ``price`` and ``imbalance_mw``.

        Examples
        --------
        >>> import dispatch
        >>> frame = dispatch.simulate(horizon_s=5, samples=6).to_pandas()
        >>> frame.shape, list(frame.columns[:5])
        ((36, 13), ['time_s', 'unit', 'P_mw', 'X_e_mw', 'omega_rad_s'])
        """
        T = self.time_s.size
        game = self.loop.game
        N, n = game.n_players, game.n_strategy
        dispatch = game.market is not None
        cols: dict[str, np.ndarray] = {
            "time_s": np.repeat(self.time_s, N),
            "unit": np.tile(np.asarray(self.names, dtype=object), T),
        }
        plant = self.plant_states.reshape(T, N, n, -1)
        for k, name in enumerate(self.state_names):
            unit = _STATE_UNITS.get(name)
            for j in range(n):
                label = f"{name}_{unit}" if (dispatch and unit) else name
                label = label if n == 1 else f"{label}_{j + 1}"
                cols[label] = plant[:, :, j, k].ravel()

        def put(label: str, arr: np.ndarray) -> None:
            width = arr.shape[-1]
            for j in range(width):
                cols[label if width == 1 else f"{label}_{j + 1}"] = arr[:, :, j].ravel()

        put("y_mw" if dispatch else "y", self.y)
        put("mu", self.mu)
        put("z", self.z)
        put("eta_mw" if dispatch else "eta", self.eta)
        put("w", self.w)
        if self.price is not None:
            cols["price"] = np.repeat(self.price, N)
            cols["imbalance_mw"] = np.repeat(self.imbalance[:, 0], N)
        return pd.DataFrame(cols)

    @cached_property
    def trajectories(self) -> pd.DataFrame:
        """The tidy trajectories (:meth:`to_pandas`), computed once."""
        return self.to_pandas()

    def to_csv(self, path: str | Path) -> Path:
        """Write the tidy trajectories as CSV and return the path.

        Parameters
        ----------
        path : str or pathlib.Path
            The file to write (its folder must exist).

        Returns
        -------
        pathlib.Path

        Examples
        --------
        >>> import tempfile, pathlib, pandas as pd, dispatch
        >>> r = dispatch.simulate(horizon_s=5, samples=6)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = r.to_csv(pathlib.Path(folder) / "trajectories.csv")
        ...     pd.read_csv(path).shape
        (36, 13)
        """
        path = Path(path)
        self.trajectories.to_csv(path, index=False, float_format="%.10g")
        return path

    def comparison(self) -> pd.DataFrame:
        """Reference equilibrium beside the simulated final dispatch, per unit.

        Examples
        --------
        >>> import dispatch
        >>> table = dispatch.simulate(horizon_s=60, samples=61).comparison()
        >>> list(table.columns), bool((table["error_mw"].abs() < 1e-4).all())
        (['equilibrium_mw', 'simulated_mw', 'error_mw', 'at_limit'], True)
        """
        ref = self.equilibrium.dispatch
        fin = self.final_dispatch
        if isinstance(ref, pd.Series):
            return pd.DataFrame(
                {"equilibrium_mw": ref, "simulated_mw": fin, "error_mw": fin - ref,
                 "at_limit": self.equilibrium.at_limit}
            )  # fmt: skip
        return ref.add_suffix("_equilibrium").join(fin.add_suffix("_simulated"))

    def diagnostics(self) -> dict[str, Any]:
        """JSON-able diagnostics: criterion, time to converge, gains, solver, stability.

        Computing them computes the stability report if it is still deferred.

        Examples
        --------
        >>> import dispatch
        >>> d = dispatch.simulate(horizon_s=60, samples=61).diagnostics()
        >>> d["converged"], d["samples"], d["stability"]["verdict"]
        (True, 61, 'converges')
        """
        return {
            "converged": self.converged,
            "criterion": self.criterion,
            "time_to_converge_s": self.time_to_converge_s,
            "horizon_s": float(self.time_s[-1]),
            "samples": int(self.time_s.size),
            "gains": self.gains.to_dict(),
            "gains_source": self.gains_source,
            "solver": {k: (float(v) if isinstance(v, (np.floating,)) else v) for k, v in self.solver.items()},
            "within_limits": self.within_limits,
            "stability": self.stability.to_dict(),
        }

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``dispatch simulate --json``.

        Examples
        --------
        >>> import json, dispatch
        >>> body = dispatch.simulate(horizon_s=60, samples=61).to_dict()
        >>> body["converged"], round(body["price"], 4), len(json.dumps(body)) > 0
        (True, 59.9, True)
        """
        eq = self.equilibrium.to_dict()
        fin = self.final_dispatch
        if isinstance(fin, pd.Series):
            final: dict[str, Any] = {k: float(v) for k, v in fin.items()}
            price = float(self.price[-1]) if self.price is not None else None
            multiplier: Any = float(np.mean(self.mu[-1]))
        else:
            final = {k: list(map(float, v)) for k, v in fin.iterrows()}
            price = None
            multiplier = np.mean(self.mu[-1], axis=0).tolist()
        return {
            "dispatch": final,
            "multiplier": multiplier,
            "price": price,
            "converged": self.converged,
            "equilibrium": {k: eq[k] for k in ("dispatch", "multiplier", "price", "kkt_residual")},
            **{k: v for k, v in self.diagnostics().items() if k != "converged"},
        }
