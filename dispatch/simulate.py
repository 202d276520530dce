"""Simulating the physical plants under the wrapped strategy-updating rule.

For affine games (quadratic costs, affine aggregator: both shipped games) the
closed loop is piecewise affine, ``dx/dt = M_S x + b_S``, where ``S`` is the
pattern of clipped projections. :class:`PiecewiseAffineStepper` advances it
exactly with the matrix exponential between switches and locates each switch
of a projection by root finding on the exact flow; this is both the most
accurate and the fastest method at the sizes of a single dispatch study. Large
or non-affine systems are integrated with ``scipy.integrate.solve_ivp``: an
implicit method given the sparse Jacobian ``M_S`` (``"Radau"``, ``"BDF"``), or
an explicit one.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy import integrate, optimize

from .errors import DispatchError, GainError
from .result import SimulationResult
from .rule import Channels, ClosedLoop, Gains
from .scenario import Scenario, load_scenario

__all__ = ["PiecewiseAffineStepper", "build_closed_loop", "resolve_gains", "simulate"]

METHODS = ("auto", "exact", "Radau", "BDF", "LSODA", "RK45", "DOP853")
# Dense exact stepping costs O(n³) per distinct propagator; beyond this size the
# sparse ODE path is cheaper.
EXACT_MAX_STATES = 1500


def channels_for(scenario: Scenario, order: int | None = None, plant: str = "physical") -> Channels:
    """The wrapped plants of a scenario, one channel per strategy coordinate.

    ``plant="physical"``: each unit's turbine-governor model (with the
    load-reference motor if the scenario says so) under exact linearization;
    ``plant="chain"``: bare integrator chains of ``order`` from the same initial
    ``ξ`` (the paper's agents), for checking that the wrapping is exact.
    """
    from .agent import wrap_batch
    from .plant import plant_matrices

    if scenario.kind == "formation":
        f = scenario.formation
        assert f is not None
        r = 2 if order is None else order
        xi0 = np.zeros((f.y0.size, r))
        xi0[:, 0] = f.y0.ravel()
        return Channels.integrator_chains(r, xi0)
    table = scenario.generators
    assert table is not None
    q = 1 if scenario.plant.load_reference_motor else 0
    batch = plant_matrices(
        table,
        family=scenario.plant.model,
        s_base_mva=scenario.plant.s_base_mva,
        w0_rad_s=scenario.plant.w0_rad_s,
    )
    agents = wrap_batch(batch, input_integrators=q, names=tuple(table.index))
    channels = Channels.from_agents(agents, table["d"].to_numpy(float))
    if plant == "chain":
        xi0 = agents.xi(agents.x0, table["d"].to_numpy(float))
        return Channels.integrator_chains(agents.order, xi0)
    if plant != "physical":
        raise DispatchError(f"unknown plant {plant!r}; use physical or chain", field="plant")
    return channels


def natural_order(scenario: Scenario) -> int:
    """The order r of the scenario's agents (plant relative degree + motor)."""
    if scenario.kind == "formation":
        return int((scenario.controller or {}).get("order", 2))
    return channels_for(scenario).order


def resolve_gains(scenario: Scenario, gains: Gains | dict[str, Any] | None = None) -> tuple[Gains, str]:
    """The gains to use and where they came from (``"scenario"``, ``"given"``, ``"automatic"``)."""
    if isinstance(gains, Gains):
        return gains, "given"
    if isinstance(gains, dict):
        return Gains.from_dict(gains, scenario.n_players), "given"
    if scenario.controller is not None:
        return Gains.from_dict(scenario.controller, scenario.n_players), "scenario"
    from .stability import choose_gains

    return choose_gains(scenario).gains, "automatic"


def build_closed_loop(
    scenario: Scenario | None = None, gains: Gains | None = None, plant: str = "physical"
) -> ClosedLoop:
    """The closed loop (plants, wrapping, rule) of a scenario.

    Examples
    --------
    >>> import dispatch
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> loop.gains.order, loop.layout.n_channels
    (3, 6)
    """
    scenario = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    if gains is None:
        gains, _ = resolve_gains(scenario)
    channels = channels_for(scenario, gains.order, plant)
    if channels.order != gains.order:
        raise GainError(
            f"the units' models have order r = {channels.order} (relative degree plus "
            f"load-reference motor) but the controller asks for order {gains.order}",
            field="controller.order",
        )
    return ClosedLoop(scenario.game(), channels, scenario.digraph().laplacian, gains)


class _Diverged(Exception):
    """The trajectory left every bounded region (or switches without end)."""


# A state this many times larger than the initial one has left the equilibrium for good.
BLOW_UP = 1e8


class PiecewiseAffineStepper:
    """Exact stepping of ``dx/dt = M_S x + b_S`` with located projection switches.

    Between switches the flow is ``x(t+h) = e^{M h} x + ∫_0^h e^{M s} ds · b``,
    evaluated as one exponential of the augmented matrix ``[[M, b], [0, 0]]``
    (exact also for the singular ``M`` of the conserved sums). When the active
    set at the end of a step differs from that at its start, the earliest
    crossing ``ξ_1 = bound`` is found by Brent's method on the exact flow, and
    the step restarts there under the new set.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    max_step_s : float
        Longest step taken without looking for a switch; bounds the chance of
        missing a projection that leaves and re-enters within one step.
    """

    def __init__(self, loop: ClosedLoop, max_step_s: float = 0.05):
        self.loop = loop
        self.max_step_s = float(max_step_s)
        self._systems: dict[bytes, np.ndarray] = {}
        self._props: dict[tuple[bytes, float], np.ndarray] = {}
        self.n_switches = 0
        self.n_expm = 0
        self._C = loop.channels.C
        lay = loop.layout
        self._plant = lay.plant
        self._nch = lay.n_channels
        self._lo = loop._lo
        self._hi = loop._hi

    def _augmented(self, key: bytes, active: np.ndarray) -> np.ndarray:
        aug = self._systems.get(key)
        if aug is None:
            M, b = self.loop.affine_system(active)
            n = M.shape[0]
            aug = np.zeros((n + 1, n + 1))
            aug[:n, :n] = M.toarray()
            aug[:n, n] = b
            self._systems[key] = aug
        return aug

    def _flow(self, key: bytes, active: np.ndarray, x: np.ndarray, h: float, cache: bool) -> np.ndarray:
        prop = self._props.get((key, h)) if cache else None
        if prop is None:
            prop = scipy.linalg.expm(self._augmented(key, active) * h)
            self.n_expm += 1
            if cache:
                self._props[(key, h)] = prop
        return prop[:-1, :-1] @ x + prop[:-1, -1]

    def xi1(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("ck,ck->c", self._C, x[self._plant].reshape(self._nch, -1))

    def active(self, x: np.ndarray) -> np.ndarray:
        """The active set the flow enters from ``x``.

        Strictly outside the box a channel is clipped. Exactly on a bound (as at
        a switch, or when a unit starts at its limit) the side is the one the
        flow moves to: the sign of the first non-zero derivative ``ξ_2 … ξ_r``,
        then ``ν = ξ_r'``, which the clipped output fixes at that instant.
        """
        xi1 = self.xi1(x)
        act = np.where(xi1 < self._lo, -1, np.where(xi1 > self._hi, 1, 0)).astype(np.int8)
        scale = 1e-13 * np.maximum(1.0, np.abs(xi1))
        on_lo = np.abs(xi1 - self._lo) <= scale
        on_hi = np.abs(xi1 - self._hi) <= scale
        edge = np.flatnonzero(on_lo | on_hi)
        if edge.size:
            loop = self.loop
            plant = x[self._plant].reshape(self._nch, -1)
            xi = loop.xi(plant)[edge]
            dplant = loop.rhs(0.0, x)[self._plant].reshape(self._nch, -1)[edge]
            nu = np.einsum("ck,ck->c", loop.channels.T[edge, -1, :], dplant)
            derivs = np.column_stack([xi[:, 1:], nu])
            tiny = 1e-12 * np.maximum(1.0, np.abs(derivs))
            first = np.argmax(np.abs(derivs) > tiny, axis=1)
            direction = np.sign(derivs[np.arange(edge.size), first])
            up = on_hi[edge] & (direction > 0)
            down = on_lo[edge] & (direction < 0)
            act[edge] = np.where(up, 1, np.where(down, -1, 0))
        return act

    def advance(self, x: np.ndarray, h: float) -> np.ndarray:
        """The state after ``h`` seconds from ``x``, switches included."""
        remaining = h
        for _ in range(10_000):
            if remaining <= 0.0:
                return x
            act = self.active(x)
            key = act.tobytes()
            # Steps of the full length reuse a cached propagator; remainders do not.
            step = remaining
            x_new = self._flow(key, act, x, step, cache=(step == h))
            act_new = self.active(x_new)
            changed = np.flatnonzero(act_new != act)
            if changed.size == 0:
                return x_new
            tau = self._first_crossing(key, act, x, step, changed, act_new)
            # Step just past the crossing so that the new active set is read off the flow.
            nudge = min(step, tau + 1e-12 * max(step, 1.0))
            x = self._flow(key, act, x, nudge, cache=False)
            remaining -= nudge
            self.n_switches += 1
        raise _Diverged("the projections switch without end within one step")

    def _first_crossing(
        self, key: bytes, act: np.ndarray, x: np.ndarray, h: float, changed: np.ndarray,
        act_new: np.ndarray,
    ) -> float:
        """Earliest time in (0, h] at which a changed channel meets its bound."""
        best = h
        for c in changed:
            # Which bound is crossed first: from inside towards the new side, or from
            # a clipped side back towards (or across) the box.
            bound = self._hi[c] if (act[c] == 1 or (act[c] == 0 and act_new[c] == 1)) else self._lo[c]

            def gap(t: float, c: int = c, bound: float = bound) -> float:
                return float(self.xi1(self._flow(key, act, x, t, cache=False))[c] - bound)

            g0, g1 = gap(0.0), gap(best)
            if g0 == 0.0 or np.sign(g0) == np.sign(g1):
                # Starting on the bound: ``active`` already chose the side.
                continue  # crosses only after the earliest switch found so far
            best = optimize.brentq(gap, 0.0, best, xtol=1e-13 * max(h, 1.0), rtol=1e-15)
        return best


def _integrate_exact(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, max_step_s: float,
    stop: Callable[[float, np.ndarray], bool] | None, progress: Callable[[float], None] | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    stepper = PiecewiseAffineStepper(loop, max_step_s)
    states = np.empty((t_eval.size, x0.size))
    states[0] = x0
    x = x0
    n_done = 1
    limit = BLOW_UP * (1.0 + float(np.max(np.abs(x0))))
    diverged = None
    for k in range(1, t_eval.size):
        dt = t_eval[k] - t_eval[k - 1]
        sub = max(1, int(np.ceil(dt / stepper.max_step_s - 1e-9)))
        h = dt / sub
        try:
            for _ in range(sub):
                x = stepper.advance(x, h)
                if not np.all(np.abs(x) < limit):
                    raise _Diverged(f"the state exceeded {limit:.3g} in magnitude")
        except _Diverged as exc:
            diverged = f"stopped at t = {t_eval[k - 1]:.6g} s: {exc}"
            break
        states[k] = x
        n_done = k + 1
        if progress is not None:
            progress(float(t_eval[k]))
        if stop is not None and stop(float(t_eval[k]), x):
            break
    stats = {
        "method": "exact",
        "switches": stepper.n_switches,
        "matrix_exponentials": stepper.n_expm,
        "active_sets": len(stepper._systems),
    }
    if diverged is not None:
        stats["diverged"] = diverged
    return t_eval[:n_done], states[:n_done], stats


def _integrate_ode(
    loop: ClosedLoop, x0: np.ndarray, t_eval: np.ndarray, method: str, rtol: float, atol: float,
    stop: Callable[[float, np.ndarray], bool] | None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    kwargs: dict[str, Any] = {}
    if method in {"Radau", "BDF", "LSODA"}:
        if loop.game.affine:
            cache: dict[bytes, sp.csr_array] = {}

            def jac(t: float, x: np.ndarray) -> sp.csr_array:
                act = loop.active_set(x)
                key = act.tobytes()
                if key not in cache:
                    cache[key] = sp.csc_matrix(loop.affine_system(act)[0])
                return cache[key]

            kwargs["jac"] = jac if method != "LSODA" else (lambda t, x: jac(t, x).toarray())
    events = None
    if stop is not None:
        def converged_event(t: float, x: np.ndarray) -> float:
            return -1.0 if stop(t, x) else 1.0

        converged_event.terminal = True  # type: ignore[attr-defined]
        events = converged_event
    sol = integrate.solve_ivp(
        loop.rhs, (float(t_eval[0]), float(t_eval[-1])), x0, method=method, t_eval=t_eval,
        rtol=rtol, atol=atol, events=events, **kwargs,
    )  # fmt: skip
    if sol.status < 0:
        raise DispatchError(f"the ODE solver failed: {sol.message}", field="simulation.method")
    stats = {"method": method, "nfev": int(sol.nfev), "njev": int(sol.njev), "nlu": int(sol.nlu)}
    return sol.t, sol.y.T, stats


def simulate(
    scenario: Any = None,
    *,
    horizon_s: float | None = None,
    samples: int | None = None,
    estimator: str | None = None,
    gains: Gains | dict[str, Any] | None = None,
    method: str = "auto",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_step_s: float = 0.05,
    stop_early: bool = False,
    tolerance: float = 1e-4,
    plant: str = "physical",
    progress: Callable[[float, float], None] | None = None,
    **overrides: Any,
) -> SimulationResult:
    """Simulate the units under the distributed strategy-updating rule.

    Parameters
    ----------
    scenario : Scenario, str, path, DataFrame or None
        Anything :func:`dispatch.load_scenario` accepts (None: the seed case).
    horizon_s : float, optional
        Simulated time; default: the scenario's, else the stability report's
        :meth:`~dispatch.stability.StabilityReport.suggested_horizon_s`.
    samples : int, optional
        Output samples, evenly spaced from 0 to the horizon (default 1001).
    estimator : {"transpose", "paper"}, optional
        Overrides the controller's aggregate estimator.
    gains : Gains or dict, optional
        Overrides the scenario's controller; without either, gains are chosen
        automatically (:func:`dispatch.stability.choose_gains`).
    method : {"auto", "exact", "Radau", "BDF", "LSODA", "RK45", "DOP853"}
        ``"exact"``: piecewise matrix exponentials (affine games); the others
        are ``scipy.integrate.solve_ivp`` methods. ``"auto"`` takes ``"exact"``
        for affine games of up to 1500 states and ``"BDF"`` beyond.
    rtol, atol : float
        Tolerances of the ODE methods (the exact method needs none).
    max_step_s : float
        Longest exact step without a switch check.
    stop_early : bool
        Stop once converged (see ``tolerance``).
    tolerance : float
        Convergence criterion: ``max|y(T) − y*|``, ``max|μ_i(T) − μ*|`` and
        ``|Σy − Σd|`` all at most this (MW, $/MWh, MW).
    plant : {"physical", "chain"}
        Simulate the physical plants (default) or bare integrator chains.
    progress : callable, optional
        Called as ``progress(t_s, horizon_s)`` after each output sample.
    **overrides
        Scenario overrides (``p0=``, ``a=``, …).

    Returns
    -------
    SimulationResult

    Examples
    --------
    >>> import dispatch
    >>> r = dispatch.simulate(horizon_s=60, samples=61)
    >>> r.converged
    True
    """
    if method not in METHODS:
        raise DispatchError(f"unknown method {method!r}; use one of {', '.join(METHODS)}", field="method")
    if not isinstance(scenario, Scenario) or overrides:
        scenario = load_scenario(scenario, **overrides)
    from .equilibrium import equilibrium_of_game

    gains_used, source = resolve_gains(scenario, gains)
    if estimator is not None:
        gains_used = Gains(gains_used.order, gains_used.k, gains_used.alpha, gains_used.epsilon, estimator)
    loop = build_closed_loop(scenario, gains_used, plant)
    reference = equilibrium_of_game(loop.game)
    from .stability import stability_report_for_loop

    report = stability_report_for_loop(loop, reference)
    horizon = horizon_s if horizon_s is not None else scenario.simulation.horizon_s
    if horizon is None:
        horizon = report.suggested_horizon_s(tolerance=tolerance)
    n_samples = samples if samples is not None else scenario.simulation.samples or 1001
    for name, value in (("horizon_s", horizon), ("samples", n_samples)):
        if not np.isfinite(value) or value <= 0 or (name == "samples" and value < 2):
            raise DispatchError(f"{value!r} is not a valid {name}", field=f"simulation.{name}")
    t_eval = np.linspace(0.0, float(horizon), int(n_samples))
    x0 = loop.initial_state()
    y_star = reference.y.ravel()
    mu_star = np.atleast_1d(reference.multiplier)

    def is_converged(t: float, x: np.ndarray) -> bool:
        y = loop.output(x).ravel()
        mu = loop.split(x)["mu"]
        balance = loop.game.rows.residual(loop.output(x))
        return bool(
            np.max(np.abs(y - y_star)) <= 0.1 * tolerance
            and np.max(np.abs(mu - mu_star)) <= 0.1 * tolerance
            and np.max(np.abs(balance)) <= 0.1 * tolerance
        )

    chosen = method
    if method == "auto":
        chosen = "exact" if loop.game.affine and loop.layout.size <= EXACT_MAX_STATES else "BDF"
    if chosen == "exact" and not loop.game.affine:
        raise DispatchError("the exact method needs an affine game", field="method")
    started = _time.perf_counter()
    report_progress = None if progress is None else (lambda t: progress(t, float(horizon)))
    stop = is_converged if stop_early else None
    if chosen == "exact":
        t, states, stats = _integrate_exact(loop, x0, t_eval, max_step_s, stop, report_progress)
    else:
        t, states, stats = _integrate_ode(loop, x0, t_eval, chosen, rtol, atol, stop)
    stats["wall_time_s"] = _time.perf_counter() - started
    stats["states"] = loop.layout.size
    return SimulationResult(
        scenario=scenario,
        loop=loop,
        time_s=t,
        states=states,
        equilibrium=reference,
        gains=gains_used,
        gains_source=source,
        stability=report,
        solver=stats,
        tolerance=tolerance,
    )
