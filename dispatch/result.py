"""The result of a simulation: trajectories, final dispatch and diagnostics.

Like python-control's ``TimeResponseData``: arrays indexed by time (``.time_s``,
``.states``), named views (``.y``, ``.mu``, ``.eta`` …) and ``.to_pandas()``;
like SciPy's result objects: ``.converged``, the criterion, solver statistics.

Why one module: every view (trajectories, criterion, failure, physics, tracking
of events, files) is computed from the same stored states and shares their
cached decompositions; split up, each part would re-derive the layout and the
boxes, and the result's one JSON form would be assembled in several places.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from itertools import chain
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from dispatch.control.loop import under_frequency_threshold_hz
from dispatch.control.normalize import criterion_scales
from dispatch.events import Conditions, Segment, largest_unit_mw
from dispatch.failure import Failure, diagnose_failure
from dispatch.market.linerows import line_overload
from dispatch.model.agent import INTEGRATOR_STATE_UNITS
from dispatch.model.plant import FAMILY_SPECS

if TYPE_CHECKING:
    from dispatch.control.rule import ClosedLoop, Gains
    from dispatch.control.stability import StabilityReport
    from dispatch.market.equilibrium import EquilibriumResult
    from dispatch.scenario import Scenario

__all__ = ["PLOT_KINDS", "SimulationResult", "WarmStart", "available_plots", "jsonable"]

#: |Δf| (Hz) under which the frequency counts as settled in :attr:`SimulationResult.physics`.
SETTLED_HZ = 0.01

# Column-name units of the plant states ("rad/s" -> "rad_s"), as the families declare them.
_DECLARED_UNITS = chain(
    INTEGRATOR_STATE_UNITS.items(),
    *(zip(f.states, f.state_units, strict=True) for f in FAMILY_SPECS.values()),
)
_STATE_UNITS = {name: unit.lower().replace("/", "_") for name, unit in _DECLARED_UNITS}


def _settled_from(time_s: np.ndarray, ok: np.ndarray) -> float | None:
    """The first sample time from which ``ok`` holds to the end (None if not at the end)."""
    outside = np.flatnonzero(~ok)
    if outside.size == 0:
        return float(time_s[0])
    if outside[-1] == ok.size - 1:
        return None
    return float(time_s[outside[-1] + 1])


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
        The convergence tolerance, relative: output and balance errors are read
        against the largest unit (:attr:`scales`), the multiplier error against
        ``c_ref`` times it (see :attr:`criterion`).
    segments : tuple of Segment
        Runs with events or a profile (or warm-started): the intervals of
        constant demand and limits (:mod:`dispatch.events`); empty otherwise.
        ``equilibrium`` and ``loop`` are then the last segment's.
    segment_equilibria : tuple of EquilibriumResult
        The reference equilibrium of every segment.
    tracking_detail : dict or None
        Per segment, ``max_error_mw`` and ``reconverge_s`` measured on the exact
        stepper's grid (finer than the output samples), when it was used.
    communication : dict or None
        Runs under periodic or event-triggered communication
        (:func:`dispatch.integrate.sampled.integrate_sampled`): ``"messages"`` (link
        transmissions), ``"broadcasts"``, ``"messages_per_unit_per_s"``,
        ``"min_interval_s"``, the inter-event time quantiles and ``"instants"``
        (``time_s`` and ``unit`` index of every broadcast); None when continuous.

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
    segments: tuple[Segment, ...] = ()
    segment_equilibria: tuple[EquilibriumResult, ...] = ()
    tracking_detail: dict[str, np.ndarray] | None = None
    communication: dict[str, Any] | None = None

    # -- named views ----------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return self.loop.game.names

    @cached_property
    def _parts(self) -> dict[str, np.ndarray]:
        return self.loop.split(self.states)

    @cached_property
    def y(self) -> np.ndarray:
        """Strategies ``y(t)`` (MW for dispatch), shape (T, N, n), each in its segment's box."""
        if not self.segments:
            return self.loop.output(self.states)
        xi1 = np.einsum("ck,tck->tc", self.loop.channels.C, self._parts["plant"])
        lower, upper = self._boxes
        return np.clip(xi1.reshape(lower.shape), lower, upper)

    @cached_property
    def mu(self) -> np.ndarray:
        """Multipliers ``μ_i(t)``, shape (T, N, l) (``max(0, ζ)`` on inequality rows)."""
        return self.loop.game.rows.multipliers(self._parts["mu"])

    @property
    def dual(self) -> np.ndarray:
        """The μ block as the state holds it, shape (T, N, l): free duals ``ζ`` on inequality rows."""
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
        if game.affine:  # σ(y) = Σ_i (∂φ_i/∂y_i) y_i + σ(0): every sample in one product
            slope = game.phi_y(self.y[0])
            return np.einsum("imn,tin->tm", slope, self.y) + game.sigma(np.zeros_like(self.y[0]))
        return np.stack([game.sigma(y) for y in self.y])

    @cached_property
    def imbalance(self) -> np.ndarray:
        """``Σ A_i y_i − Σ d_i`` over time, shape (T, l) (MW for dispatch)."""
        rows = self.loop.game.rows
        return np.einsum("iln,tin->tl", rows.A, self.y) - self._demand_rhs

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
        y_star = self.reference_y
        mu_star = self.reference_multiplier[:, None, :]
        return {
            "output": np.max(np.abs(self.y - y_star), axis=(1, 2)),
            "multiplier": np.max(np.abs(self.mu - mu_star), axis=(1, 2)),
            "balance": np.max(np.abs(self.loop.game.rows.violation(self.imbalance)), axis=1),
            "estimate": np.max(np.abs(self.eta - self.sigma[:, None, :]), axis=(1, 2)),
        }

    @cached_property
    def scales(self) -> dict[str, float]:
        """The criterion's scales: the largest unit (MW) and ``c_ref`` times it ($/MWh).

        :func:`dispatch.control.normalize.criterion_scales`: errors divided by
        them are free of units, so a table in kW and cents converges at the same
        time as in MW and $.
        """
        largest = largest_unit_mw(self.segments) if self.segments else None
        power, multiplier = criterion_scales(self.loop.game, largest)
        return {"power": power, "multiplier": multiplier}

    @cached_property
    def _relative_worst(self) -> np.ndarray:
        """The largest of the three relative errors at every sample."""
        e, sc = self.errors, self.scales
        return np.maximum(
            np.maximum(e["output"], e["balance"]) / sc["power"], e["multiplier"] / sc["multiplier"]
        )

    @property
    def criterion(self) -> dict[str, Any]:
        """The convergence criterion and its values at the last sample.

        The errors are in their own units (MW, $/MWh); the tolerance is relative
        to :attr:`scales` (1e-4 of the largest unit by default).
        """
        e = self.errors
        return {
            "statement": (
                "converged when, at the last sample, max|y - y*| and |sum y - sum d| are at "
                "most tolerance x the largest unit's p_max (MW), and max|mu_i - mu*| at most "
                "tolerance x c_ref x that p_max ($/MWh; c_ref the harmonic mean cost curvature)"
            ),
            "tolerance": self.tolerance,
            "power_scale": self.scales["power"],
            "multiplier_scale": self.scales["multiplier"],
            "output_error": float(e["output"][-1]),
            "multiplier_error": float(e["multiplier"][-1]),
            "balance_error": float(e["balance"][-1]),
            "estimate_error": float(e["estimate"][-1]),
            "relative_error": float(self._relative_worst[-1]),
        }

    @property
    def converged(self) -> bool:
        """Whether the run ends within ``tolerance`` of the reference (see :attr:`criterion`)."""
        if not np.all(np.isfinite(self.states[-1])):
            return False
        return bool(self._relative_worst[-1] <= self.tolerance)

    @property
    def time_to_converge_s(self) -> float | None:
        """First sample time from which the relative error stays within the tolerance."""
        return _settled_from(self.time_s, self._relative_worst <= self.tolerance)

    @cached_property
    def under_frequency(self) -> dict[str, Any] | None:
        """Where the centre-of-inertia frequency first fell below the protection threshold.

        ``{"time_s", "frequency_hz", "threshold_hz", "message"}`` (absolute Hz), or None.
        The run stops there (load shedding would act; what follows is not modelled).
        Without a threshold in the scenario only set-point runs are protected
        (:func:`~dispatch.control.loop.under_frequency_threshold_hz`).
        """
        if self.scenario.kind != "dispatch" or "omega" not in self.state_names:
            return None
        w0 = self.scenario.plant.w0_rad_s
        threshold = under_frequency_threshold_hz(
            w0, self.scenario.simulation.under_frequency_hz, self.gains.wrapping
        )
        if threshold is None:
            return None
        f_hz = w0 / (2 * math.pi) + self.frequency_hz
        low = np.flatnonzero(f_hz < threshold)
        if low.size == 0:
            return None
        i = int(low[0])
        t = float(self.time_s[i])
        return {
            "time_s": t,
            "frequency_hz": float(f_hz[i]),
            "threshold_hz": threshold,
            "message": f"under-frequency: load shedding would act at t = {t:.3f} s "
            f"(frequency {f_hz[i]:.3f} Hz below {threshold:.3f} Hz)",
        }

    @cached_property
    def failure(self) -> Failure | None:
        """Why the run did not converge, with its evidence (:mod:`dispatch.failure`); None if it did.

        An under-frequency stop (:attr:`under_frequency`) comes first, as reason
        ``"under-frequency"``.
        """
        low = self.under_frequency
        if low is not None:
            details = {k: v for k, v in low.items() if k != "message"}
            return Failure("under-frequency", low["message"], details)
        if self.converged:
            return None
        lower, upper = self._boxes
        # The relative error, as the tolerance (:attr:`criterion`).
        return diagnose_failure(
            self.time_s,
            self._relative_worst,
            self.y,
            lower,
            upper,
            self.names,
            self.tolerance,
            self.states,
            stopped=self.solver.get("diverged"),
            active=self._projection_sides,
        )

    @cached_property
    def _projection_sides(self) -> np.ndarray:
        """Each projection's side of its segment's box at every sample (−1/0/+1), shape (T, C).

        The rule's own active set: a lagging plant swings on the clip of its
        set-point without its output reaching the limit.
        """
        lower, upper = self._boxes
        T = self.time_s.size
        arg = np.array([self.loop.projection_argument(x) for x in self.states]).reshape(T, -1)
        lo, hi = lower.reshape(T, -1), upper.reshape(T, -1)
        arg = arg[:, : lo.shape[1]]  # the channels' (line duals' projections follow them)
        return np.where(arg < lo, -1, np.where(arg > hi, 1, 0)).astype(np.int8)

    @property
    def failure_reason(self) -> str | None:
        """None when converged, else ``"diverged"``, ``"oscillating between active sets"``,
        ``"horizon too short"`` or ``"stalled"`` (:attr:`failure` says why).

        Examples
        --------
        >>> import dispatch
        >>> dispatch.simulate(horizon_s=60, samples=61).failure_reason is None
        True
        >>> short = dispatch.simulate(horizon_s=15, samples=151)
        >>> short.failure_reason
        'horizon too short'
        """
        failure = self.failure
        return None if failure is None else failure.reason

    @property
    def within_limits(self) -> bool:
        """Whether every sampled ``y(t)`` lies in its box (it must, by the projection)."""
        lower, upper = self._boxes
        return bool(np.all(self.y >= lower) and np.all(self.y <= upper))

    # -- physics: frequency, boxes, balance, line flows (DESIGN 8.4) -------------------
    @cached_property
    def physical_p_mw(self) -> np.ndarray:
        """Each unit's physical output ``P = C x`` (MW), shape (T, N); unlike ``y``, not clipped."""
        return np.einsum("ck,tck->tc", self.loop.channels.C, self._parts["plant"])

    @cached_property
    def _inertia(self) -> np.ndarray:
        network = getattr(self.loop, "network", None)
        return (network if network is not None else self.scenario.network_block()).h_s

    @cached_property
    def frequency_hz(self) -> np.ndarray:
        """Frequency deviation Δf (Hz) of the centre of inertia, ``Σ H_i ω_i / Σ H_i / 2π``."""
        omega = self._parts["plant"][:, :, self.state_names.index("omega")]
        return omega @ self._inertia / float(np.sum(self._inertia)) / (2 * math.pi)

    @cached_property
    def rocof_hz_s(self) -> np.ndarray:
        """d(Δf)/dt (Hz/s) at every sample: from the loop's right-hand side (its affine
        split, all samples at once), or by finite differences of the samples (runs with
        segments, whose earlier loops are not kept, and games that are not affine)."""
        if self.time_s.size < 2:
            return np.zeros(self.time_s.size)
        if self.segments or not self.loop.game.affine:
            return np.gradient(self.frequency_hz, self.time_s)
        lay, k = self.loop.layout, self.state_names.index("omega")
        dx = self.loop.affine_split.rhs(self.states)
        dw = dx[:, lay.plant].reshape(len(dx), lay.n_channels, -1)[:, :, k]
        return dw @ self._inertia / float(np.sum(self._inertia)) / (2 * math.pi)

    @cached_property
    def plant_limits(self) -> pd.DataFrame | None:
        """When the governors' valve and ramp limits bound (:mod:`dispatch.model.limits`):
        ``unit``, ``limit``, ``limit_mw``, ``start_s``, ``end_s`` at the samples; None for a
        table without limits."""
        binding = getattr(self.loop, "limits_binding", None)
        return None if binding is None else binding(self.time_s, self.states)

    @cached_property
    def physics(self) -> dict[str, Any] | None:
        """What a power engineer reads first (None for a formation game).

        ``model``; the frequency: ``nadir_hz`` (the deviation of largest magnitude,
        signed) at ``nadir_time_s``, ``max_rocof_hz_s`` (largest |d(Δf)/dt|),
        ``settle_time_s`` (from when |Δf| stays under 10 mHz; None if it does not by
        the end), ``final_abs_deviation_hz``, ``max_unit_deviation_hz`` (the largest
        |ω_i|/2π of any unit); ``box_excursion_mw`` (each unit's largest excursion of
        its physical P outside its box), ``start_box_excursion_mw`` and
        ``final_box_excursion_mw`` (the same at the first and last sample: a table may
        start a unit outside its box); ``physical_balance_mw`` (ΣP − Σd at the end)
        beside ``strategic_balance_mw`` (Σy − Σd); on ``"dc"``, ``lines``: the branch
        labels, ratings, final and largest |flows| (MW) and the lines over their rating.
        """
        if self.scenario.kind != "dispatch" or "omega" not in self.state_names:
            return None
        t, f = self.time_s, self.frequency_hz
        i = int(np.argmax(np.abs(f)))
        settle = _settled_from(t, np.abs(f) < SETTLED_HZ)
        P = self.physical_p_mw
        lower, upper = (b[:, :, 0] for b in self._boxes)
        beyond = np.maximum(np.maximum(P - upper, lower - P), 0.0)
        excursion = np.max(beyond, axis=0)
        omega = self._parts["plant"][:, :, self.state_names.index("omega")]
        network = getattr(self.loop, "network", None)
        model = network.model if network is not None else "paper"
        out: dict[str, Any] = {
            "model": model,
            "nadir_hz": float(f[i]),
            "nadir_time_s": float(t[i]),
            "max_rocof_hz_s": float(np.max(np.abs(self.rocof_hz_s))),
            "settle_time_s": settle,
            "settled_below_hz": SETTLED_HZ,
            "final_abs_deviation_hz": float(abs(f[-1])),
            "max_unit_deviation_hz": float(np.max(np.abs(omega[-1])) / (2 * math.pi)),
            "box_excursion_mw": {n: float(v) for n, v in zip(self.names, excursion, strict=True)},
            "start_box_excursion_mw": {n: float(v) for n, v in zip(self.names, beyond[0], strict=True)},
            "final_box_excursion_mw": {n: float(v) for n, v in zip(self.names, beyond[-1], strict=True)},
            "physical_balance_mw": float(P[-1].sum() - self._demand_rhs[-1, 0]),
            "strategic_balance_mw": float(self.imbalance[-1, 0]),
        }
        if model == "dc":
            out["lines"] = self._line_report(network)
        return out

    @cached_property
    def line_flows_mw(self) -> np.ndarray | None:
        """``"dc"``: every branch's flow (MW, from → to) at every sample, shape (T, n_branch).

        Each segment's samples with that segment's loads at the buses; None
        off the dc model.
        """
        network = getattr(self.loop, "network", None)
        if network is None or network.model != "dc":
            return None
        angles = self.states[:, self.loop.layout.network]
        if not self.segments:
            return network.line_flows_mw(angles)
        flows = np.empty((angles.shape[0], len(network.branch_names)))
        for k, seg in enumerate(self.segments):
            mask = self.segment_of_sample == k
            if mask.any():
                flows[mask] = network.with_demand(seg.demand_mw).line_flows_mw(angles[mask])
        return flows

    def _line_report(self, network: Any) -> dict[str, Any]:
        """Flows of the dc network over the whole run (:attr:`line_flows_mw`)."""
        flows = self.line_flows_mw
        assert flows is not None
        peak = np.max(np.abs(flows), axis=0)
        rate = network.rate_mva
        over = [
            {"branch": b, "rate_mva": float(r), "max_abs_flow_mw": float(m),
             "final_flow_mw": float(fl)}
            for b, r, m, fl in zip(network.branch_names, rate, peak, flows[-1], strict=True)
            # a binding line is held at its rating to the run's tolerance
            if math.isfinite(r) and r > 0 and m > r * (1.0 + self.tolerance)
        ]  # fmt: skip
        return {
            "branch": list(network.branch_names),
            "rate_mva": [float(r) if math.isfinite(r) else None for r in rate],
            "final_flow_mw": flows[-1].tolist(),
            "max_abs_flow_mw": peak.tolist(),
            "overloaded": over,
        }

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
        ((36, 14), ['time_s', 'unit', 'P_mw', 'X_e_mw', 'omega_rad_s'])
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
        if dispatch:
            put("reference_mw", self.reference_y)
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
        (36, 14)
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

    @cached_property
    def line_overload(self) -> pd.DataFrame | None:
        """Every branch's largest loading over the run, when, and its final loading.

        On the ``"dc"`` network model the flows of its rotor angles (:attr:`line_flows_mw`,
        the transient as the grid sees it), else the DC flows of the units' outputs
        (:func:`dispatch.market.linerows.line_overload`; ``in_rule`` marks the branches
        the rule constrained); None without a grid.
        """
        scenario = self.scenario
        if scenario.grid is None or scenario.kind != "dispatch":
            return None
        lines = self.loop.game.lines
        net = scenario.transmission() if lines is None else lines.net
        branches = () if lines is None else lines.branch
        physical = self.line_flows_mw
        flows = None
        if physical is not None:
            position = {str(k): j for j, k in enumerate(scenario.grid.branches.index)}
            flows = np.zeros((self.time_s.size, net.n_branches))
            names = self.loop.network.branch_names  # type: ignore[attr-defined]
            flows[:, [position[b] for b in names]] = physical
        return line_overload(net, self.time_s, self.y[:, :, 0], branches, flows)

    @cached_property
    def simulated_lmp(self) -> pd.DataFrame | None:
        """Each unit's multiplier-implied price at the last sample beside its bus's LMP.

        ``p0 − a·η_i − A_iᵀμ_i`` ($/MWh): where the unit's own marginal cost
        ``c_i′(y_i) + a·y_i`` rests inside its box; its bus's LMP at the equilibrium
        (``lmp_equilibrium``). None without a grid or LMPs.
        """
        eq, game = self.equilibrium, self.loop.game
        market = game.market
        if eq.lmp is None or market is None or self.scenario.grid is None:
            return None
        eta = self.eta[-1][:, 0]
        own = game.rows.transpose_times(self.mu[-1])[:, 0]
        simulated = market.price.p0 - market.price.a * eta - own
        bus = self.scenario.grid.generators["bus"].to_numpy()
        return pd.DataFrame(
            {"bus": bus, "lmp_simulated": simulated,
             "lmp_equilibrium": eq.lmp.reindex(bus).to_numpy(float)},
            index=pd.Index(self.names, name="unit"),
        )  # fmt: skip

    def _lines_summary(self) -> dict[str, Any] | None:
        """The line limits' part of :meth:`diagnostics` (a grid case's run)."""
        over = self.line_overload
        if over is None:
            return None
        rated = np.isfinite(over["rating_mw"].to_numpy(float))
        final = over["final_loading"].to_numpy(float)
        unmonitored = over.index[rated & ~over["in_rule"].to_numpy() & (final > 1.0 + 1e-4)]
        worst = int(over["max_overload_mw"].to_numpy(float).argmax())
        return {
            "line_limits": self.equilibrium.line_limits,
            "rule_branches": [int(b) for b in over.index[over["in_rule"].to_numpy()]],
            "worst_final_loading": float(final.max()) if final.size else 0.0,
            "largest_transient_overload_mw": float(over["max_overload_mw"].iloc[worst]),
            "largest_transient_overload_branch": int(over.index[worst]),
            "largest_transient_overload_time_s": float(over["time_of_max_s"].iloc[worst]),
            "unmonitored_over_rating": [int(b) for b in unmonitored],
        }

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
        failure = self.failure
        return {
            "converged": self.converged,
            "failure_reason": None if failure is None else failure.reason,
            "failure": None if failure is None else failure.to_dict(),
            "criterion": self.criterion,
            "time_to_converge_s": self.time_to_converge_s,
            "horizon_s": float(self.time_s[-1] - self.time_s[0]),
            "samples": int(self.time_s.size),
            "gains": self.gains.to_dict(),
            "gains_source": self.gains_source,
            "solver": {
                k: (float(v) if isinstance(v, (np.floating,)) else v)
                for k, v in self.solver.items()
            },
            "within_limits": self.within_limits,
            "stability": self.stability.to_dict(),
            **({} if (lines := self._lines_summary()) is None else {"lines": lines}),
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
            **self._varying_dict(),
            **({} if self.physics is None else {"physics": self.physics}),
            **({} if self.communication is None else {"communication": self.communication}),
        }

    # -- time-varying operation: segments, reference, tracking, warm start ------------
    @cached_property
    def segment_of_sample(self) -> np.ndarray:
        """Index of the segment each sample lies in (a sample at an event time: the new one)."""
        if not self.segments:
            return np.zeros(self.time_s.size, dtype=int)
        starts = np.array([seg.start_s for seg in self.segments])
        return np.clip(np.searchsorted(starts, self.time_s, side="right") - 1, 0, len(starts) - 1)

    def _per_sample(self, values: list[np.ndarray]) -> np.ndarray:
        return np.stack(values)[self.segment_of_sample]

    @cached_property
    def _boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Every unit's box at every sample, two arrays of shape (T, N, n)."""
        box = self.loop.game.box
        if not self.segments:
            T = self.time_s.size
            return (np.broadcast_to(box.lower, (T, *box.shape)),
                    np.broadcast_to(box.upper, (T, *box.shape)))  # fmt: skip
        lower = self._per_sample([seg.p_min[:, None] for seg in self.segments])
        upper = self._per_sample([seg.p_max[:, None] for seg in self.segments])
        return lower, upper

    @cached_property
    def _demand_rhs(self) -> np.ndarray:
        """The coupled rows' right-hand side at every sample, shape (T, l)."""
        if not self.segments:
            return np.broadcast_to(
                self.loop.game.rows.rhs, (self.time_s.size, self.loop.game.n_rows)
            )
        return self._per_sample([np.array([seg.demand_mw.sum()]) for seg in self.segments])

    @cached_property
    def reference_y(self) -> np.ndarray:
        """The reference trajectory: each sample's segment equilibrium ``y*``, shape (T, N, n)."""
        if not self.segments:
            return np.broadcast_to(
                self.equilibrium.y, (self.time_s.size, *self.equilibrium.y.shape)
            )
        return self._per_sample([eq.y for eq in self.segment_equilibria])

    @cached_property
    def reference_multiplier(self) -> np.ndarray:
        """Each sample's segment multiplier ``μ*``, shape (T, l)."""
        if not self.segments:
            mu = self.equilibrium.rule_multipliers
            return np.broadcast_to(mu, (self.time_s.size, mu.size))
        return self._per_sample([eq.rule_multipliers for eq in self.segment_equilibria])

    @cached_property
    def reference_price(self) -> np.ndarray | None:
        """Each sample's segment equilibrium price in $/MWh (dispatch games), shape (T,)."""
        if self.equilibrium.price is None:
            return None
        if not self.segments:
            return np.full(self.time_s.size, float(self.equilibrium.price))
        return np.array([float(eq.price) for eq in self.segment_equilibria])[self.segment_of_sample]

    @cached_property
    def profit_per_h(self) -> np.ndarray | None:
        """Each unit's simulated profit ``p(σ(t))·y_i − c_i(y_i)`` in $/h, shape (T, N)."""
        market = self.loop.game.market
        if market is None or self.price is None:
            return None
        y = self.y[:, :, 0]
        return self.price[:, None] * y - market.cost.value(y)

    @cached_property
    def tracking(self) -> pd.DataFrame:
        """The tracking error per segment and the time to re-converge after its start.

        One row per segment: ``start_s``, ``end_s``, ``cause`` (what started it),
        ``demand_mw`` (Σd), the segment's reference ``price`` (p(σ*), $/MWh),
        ``multiplier`` (μ*) and ``marginal_price`` (p − μ*, $/MWh), ``max_error_mw`` and ``rms_error_mw`` (of ``max_i |y_i − y_i*|`` over the
        segment's samples), ``final_error_mw`` (at its last sample) and
        ``reconverge_s``: time from the segment's start to the first sample from
        which output, multiplier and balance errors stay within the tolerance
        (relative, :attr:`criterion`) until the segment ends (NaN if they do not), at the resolution of the
        output samples.
        """
        segments = self.segments or (None,)
        eqs = self.segment_equilibria or (self.equilibrium,)
        e = self.errors
        worst = self._relative_worst
        rows = []
        for k, (seg, eq) in enumerate(zip(segments, eqs, strict=True)):
            mask = self.segment_of_sample == k
            idx = np.flatnonzero(mask)
            start = float(self.time_s[0]) if seg is None else seg.start_s
            end = float(self.time_s[-1]) if seg is None else seg.end_s
            demand = float(self._demand_rhs[0].sum()) if seg is None else float(seg.demand_mw.sum())
            row: dict[str, Any] = {
                "start_s": start, "end_s": end,
                "cause": "" if seg is None else ", ".join(seg.causes),
                "demand_mw": demand,
                "price": np.nan if eq.price is None else float(eq.price),
                "multiplier": float(np.mean(eq.multiplier)),
                # p − μ*: the system marginal price, which follows the segment even in a
                # price-taking market (a = 0), where p(σ) stays at p0.
                "marginal_price": (
                    np.nan if eq.price is None else float(eq.price - np.mean(eq.multiplier))
                ),
            }  # fmt: skip
            if idx.size:
                out = e["output"][idx]
                settled = _settled_from(self.time_s[idx], worst[idx] <= self.tolerance)
                reconverge = np.nan if settled is None else settled - start
                row.update(max_error_mw=float(out.max()), rms_error_mw=float(np.sqrt(np.mean(out**2))),
                           final_error_mw=float(out[-1]), reconverge_s=reconverge)  # fmt: skip
            else:
                row.update(max_error_mw=np.nan, rms_error_mw=np.nan, final_error_mw=np.nan,
                           reconverge_s=np.nan)  # fmt: skip
            rows.append(row)
        frame = pd.DataFrame(rows)
        detail = self.tracking_detail
        frame["resolution"] = "samples"
        if detail is not None and len(detail["reconverge_s"]) == len(frame):
            frame["max_error_mw"] = np.maximum(
                frame["max_error_mw"].fillna(0.0), detail["max_error_mw"]
            )
            frame["reconverge_s"] = detail["reconverge_s"]
            frame["resolution"] = "stepping grid"
        return frame

    @property
    def reference(self) -> pd.DataFrame:
        """Every segment's equilibrium dispatch (MW), one row per segment start, one column per unit."""
        eqs = self.segment_equilibria or (self.equilibrium,)
        starts = [seg.start_s for seg in self.segments] or [float(self.time_s[0])]
        frame = pd.DataFrame([eq.y[:, 0] for eq in eqs], columns=list(self.names))
        frame.index = pd.Index(starts, name="start_s")
        return frame

    @property
    def final_state(self) -> WarmStart:
        """What a later run needs to continue this one (``simulate(..., initial=result)``)."""
        conditions = self.segments[-1].conditions if self.segments else None
        if conditions is None and self.scenario.generators is not None:
            conditions = Conditions.of_table(self.scenario.generators)
        return WarmStart(
            time_s=float(self.time_s[-1]),
            state=np.array(self.states[-1], dtype=float),
            names=tuple(self.names),
            gains=self.gains.to_dict(),
            conditions=conditions,
        )

    def tracking_records(self) -> list[dict[str, Any]]:
        """:attr:`tracking` as JSON-able records (NaN as None); empty without segments."""
        if not self.segments:
            return []
        frame = self.tracking.astype(object).where(self.tracking.notna(), None)
        return [{k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in r.items()}
                for r in frame.to_dict(orient="records")]  # fmt: skip

    def _varying_dict(self) -> dict[str, Any]:
        records = self.tracking_records()
        return {"tracking": records} if records else {}


@dataclass(frozen=True, eq=False)
class WarmStart:
    """The final state of a run, from which another continues with nothing reset.

    Attributes
    ----------
    time_s : float
        The clock at the end of the run (the next run starts there).
    state : numpy.ndarray
        The closed loop's state: plants, μ, z, η, w.
    names : tuple of str
        The units, in order.
    gains : dict
        The controller gains the run used (the next uses them unless told otherwise).
    conditions : Conditions or None
        Demand and limits in force at the end (dispatch games).

    Examples
    --------
    >>> import dispatch
    >>> first = dispatch.simulate(horizon_s=5, samples=6)
    >>> again = WarmStart.from_dict(first.final_state.to_dict())
    >>> again.time_s, bool((again.state == first.states[-1]).all())
    (5.0, True)
    """

    time_s: float
    state: np.ndarray
    names: tuple[str, ...]
    gains: dict[str, Any]
    conditions: Conditions | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (floats round-trip exactly through JSON)."""
        return {
            "time_s": self.time_s,
            "state": [float(v) for v in self.state],
            "names": list(self.names),
            "gains": dict(self.gains),
            "conditions": None if self.conditions is None else self.conditions.to_dict(self.names),
        }

    @classmethod
    def from_dict(cls, body: dict[str, Any]) -> WarmStart:
        """The warm start of a JSON form written by :meth:`to_dict`.

        Parameters
        ----------
        body : dict
            ``time_s`` (s), ``state`` (a list of floats), ``names``, ``gains``
            and ``conditions`` (None, or ``demand_mw``, ``p_min`` and ``p_max``,
            each a mapping of unit name to MW).

        Returns
        -------
        WarmStart

        Raises
        ------
        KeyError
            A key missing from ``body`` (or a unit from its conditions).
        """
        names = tuple(body["names"])
        cond = body.get("conditions")
        return cls(
            time_s=float(body["time_s"]),
            state=np.array(body["state"], dtype=float),
            names=names,
            gains=dict(body["gains"]),
            conditions=None if cond is None else Conditions.from_dict(cond, names),
        )


def jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays unpacked, NaN and ±inf as null.

    The one encoder of results for ``summary.json``, the command line and HTTP.

    Parameters
    ----------
    value : any
        A result's ``to_dict()`` or any part of it.

    Returns
    -------
    object
        Built of dict, list, str, int, float, bool and None only.

    Examples
    --------
    >>> import numpy as np
    >>> jsonable({"y": np.array([1.5, np.inf]), "ok": np.bool_(True)})
    {'y': [1.5, None], 'ok': True}
    """
    kind = type(value)  # the common leaves first: the abstract Mapping test costs more
    if kind is float:
        return value if math.isfinite(value) else None
    if kind is str:
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, complex):
        return [jsonable(value.real), jsonable(value.imag)]
    if value is None or isinstance(value, str):
        return None if value is None else str(value)
    return str(value)


#: The plots of a run, by kind: :data:`dispatch.plots.PLOTS` draws each, the command line
#: writes them, the HTTP service serves them. Declared here, where no plotting library
#: is loaded, so that the service knows them without matplotlib.
PLOT_KINDS: tuple[str, ...] = (
    "strategies", "multipliers", "frequency", "price", "formation", "lines", "communication",
)  # fmt: skip


def available_plots(result: Any) -> list[str]:
    """The plot kinds that apply to a result.

    Parameters
    ----------
    result : SimulationResult
        A simulated run.

    Returns
    -------
    list of str
        Kinds of :data:`PLOT_KINDS`.

    Examples
    --------
    >>> import dispatch
    >>> available_plots(dispatch.simulate(horizon_s=5.0, samples=6))
    ['strategies', 'multipliers', 'frequency', 'price']
    """
    kinds = ["strategies", "multipliers"]
    if "omega" in result.state_names and result.physics is not None:
        kinds.append("frequency")
        if "lines" in result.physics:
            kinds.append("lines")
    if result.price is not None:
        kinds.append("price")
    if result.y.shape[2] == 2:
        kinds.append("formation")
    if getattr(result, "communication", None) is not None:
        kinds.append("communication")
    return kinds
