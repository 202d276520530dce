"""Stability report: the paper's sufficient conditions and the linearized spectrum.

The paper's Theorems 1 (r = 2) and 2 (r ≥ 3) are evaluated as stated, but they
do not certify anything here: Theorem 2 needs ``G(s) = C̄(sI − H_i)⁻¹B̄`` to be
strictly positive real, which a transfer function of relative degree r ≥ 2
cannot be (``P·B̄ = C̄ᵀ`` forces ``P_rr = C̄B̄ = 0``, so P is not positive
definite). The verdict comes from the spectrum of the closed loop linearized
at the reference equilibrium, with the projections frozen to their active set
there and the conserved modes (``Σz``, ``Σw`` and any other linear invariant,
the left null space of the system matrix) set aside.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dispatch.control.estimator import boundary_layer_spectrum
from dispatch.control.graph import Digraph
from dispatch.control.normalize import criterion_scales
from dispatch.control.operator_radius import arpack_seed
from dispatch.control.rule import ClosedLoop, Gains
from dispatch.errors import StabilityError
from dispatch.options import get as option

__all__ = [
    "BASIS_LOCAL",
    "BASIS_SIMULATION",
    "DeferredStabilityReport",
    "StabilityReport",
    "horizon_for",
    "linearization",
    "stability_report_for_loop",
    "transient_estimate",
]

#: What a verdict from the linearization rests on.
BASIS_LOCAL = "local spectrum at the equilibrium, active set frozen"
#: Added to the basis once a simulation from the initial state confirmed or refuted it.
BASIS_SIMULATION = "simulation"
#: The verdict a run's failure class gives (:meth:`StabilityReport.confirmed_by`): a run
#: that blows up or keeps switching active sets does not converge whatever the spectrum;
#: one that flattens out above the tolerance sits on a neutral mode; one still decaying
#: at the end has not been shown to converge.
_VERDICT_OF_FAILURE = {
    "diverged": "diverges",
    "oscillating between active sets": "diverges",
    "stalled": "marginal",
    "horizon too short": "unconfirmed",
}
_PESSIMISM = ("converges", "unconfirmed", "marginal", "diverges")


@dataclass(frozen=True)
class StabilityReport:
    """What the theory and the linearization say about a closed loop.

    Attributes
    ----------
    gains : Gains
    paper : dict
        The paper's theorem for this order, each condition with its value and
        whether it holds, and whether all hold.
    eigenvalues : numpy.ndarray
        Spectrum of the linearized closed loop without the conserved modes
        (all of it for small systems; the rightmost ones for large).
    conserved_modes : int
        Linear invariants (``Σz``, ``Σw``, …) whose modes are set aside.
    neutral_modes : int
        Zero modes along a set of equilibria (non-unique multipliers), set aside.
    spectral_abscissa : float
        Largest real part among :attr:`eigenvalues` (1/s).
    boundary_layer_abscissa : float
        Largest real part of the aggregate estimator's boundary layer in its
        own time ``τ = t/ε`` (conserved mode excluded).
    frozen_limits : dict
        Units whose projection is active at the equilibrium, and on which side.
    verdict : str
        ``"converges"``, ``"diverges"`` or ``"marginal"`` from the spectrum; it
        certifies local convergence only (near the equilibrium, where the active
        set is that of the equilibrium). Once a simulation confirmed it
        (:meth:`confirmed_by`) also ``"unconfirmed"``: the spectrum says
        converges, the run was still approaching the equilibrium at its end.
    notes : list of str
        What the spectrum computation had to decide (which method produced the
        eigenvalues, a large system's partial spectrum, neutral modes, a Jordan
        block at zero) and what a confirming run showed.
    initial_error : float
        Largest initial distance to the reference (output, multiplier, balance),
        relative to the convergence criterion's scales
        (:func:`~dispatch.control.normalize.criterion_scales`).
    transient_s : float
        Estimated drift time of the multipliers while the units sit on their
        limits, before the linearized decay applies (dispatch games; 0 otherwise).
    basis : tuple of str
        What the verdict rests on: :data:`BASIS_LOCAL` and, once a run confirmed
        or refuted it, :data:`BASIS_SIMULATION`.
    simulation : dict or None
        The confirming run's outcome: ``converged``, ``failure_reason``,
        ``time_to_converge_s``, ``horizon_s``; None before confirmation.
    lambda2 : float
        Algebraic connectivity of the communication graph: the second smallest
        eigenvalue of the symmetric part ``(L + Lᵀ)/2`` of its Laplacian
        (:attr:`dispatch.control.graph.Digraph.lambda2`; 0 for one player).
    communication : dict or None
        Under periodic or event-triggered communication, the sampled-data
        certificate (:func:`dispatch.integrate.sampled.communication_certificate`):
        the largest stable period and the delay margin; None otherwise.
    """

    gains: Gains
    paper: dict[str, Any]
    eigenvalues: np.ndarray
    conserved_modes: int
    neutral_modes: int
    spectral_abscissa: float
    boundary_layer_abscissa: float
    frozen_limits: dict[str, str]
    verdict: str
    notes: list[str] = field(default_factory=list)
    initial_error: float = math.nan
    transient_s: float = 0.0
    basis: tuple[str, ...] = (BASIS_LOCAL,)
    simulation: dict[str, Any] | None = None
    lambda2: float = math.nan
    communication: dict[str, Any] | None = None

    @property
    def slowest_decay_rate(self) -> float:
        """``−max Re λ`` in 1/s (negative when a mode grows)."""
        return -self.spectral_abscissa

    @property
    def converges(self) -> bool:
        return self.verdict == "converges"

    @property
    def confirmed(self) -> bool:
        """Whether a simulation from the initial state stands behind the verdict."""
        return BASIS_SIMULATION in self.basis

    def confirmed_by(self, result: Any) -> StabilityReport:
        """A copy whose verdict also rests on a simulated run of the same loop.

        The spectrum speaks for the neighbourhood of the equilibrium only; a run
        from the initial state decides: it keeps ``"converges"`` only if the run
        converged. A run that did not converge gives the verdict of its failure
        class (``result.failure_reason``): ``"diverged"`` and ``"oscillating
        between active sets"`` give ``"diverges"``, ``"stalled"`` ``"marginal"``,
        ``"horizon too short"`` ``"unconfirmed"``, or the local verdict where
        that is worse (a growing local mode stays ``"diverges"``). A run that converged while
        the spectrum has a growing or neutral mode keeps the local verdict (the
        run would leave or drift later), with a note.

        Parameters
        ----------
        result : SimulationResult
            A run of the loop this report describes: anything with ``converged``,
            ``failure_reason``, ``time_to_converge_s`` and ``time_s``.

        Returns
        -------
        StabilityReport
            A new report with :data:`BASIS_SIMULATION` in its basis.

        Examples
        --------
        >>> import dispatch
        >>> run = dispatch.simulate(horizon_s=60, samples=61)
        >>> report = run.stability.confirmed_by(run)
        >>> report.verdict, report.basis[-1]
        ('converges', 'simulation')
        >>> short = dispatch.simulate(horizon_s=15, samples=151)
        >>> short.stability.confirmed_by(short).verdict
        'unconfirmed'
        """
        converged = bool(result.converged)
        reason = None if converged else result.failure_reason
        time_s = np.asarray(result.time_s, dtype=float)
        horizon = float(time_s[-1] - time_s[0]) if time_s.size else 0.0
        notes = list(self.notes)
        verdict = self.verdict
        if converged:
            if self.verdict != "converges":
                notes.append(
                    f"the run ended within tolerance after {horizon:g} s, but the spectrum is "
                    f"{self.verdict}: the verdict stays local"
                )
        else:
            # The more pessimistic of the two: a run that stalls far away does not
            # make a growing local mode marginal.
            verdict = max(
                _VERDICT_OF_FAILURE.get(str(reason), "diverges"),
                self.verdict,
                key=_PESSIMISM.index,
            )
            if self.verdict == "converges":
                notes.append(
                    f"the local spectrum says converges, but the run did not converge "
                    f"({reason}) within {horizon:g} s: the spectrum holds near the "
                    "equilibrium only"
                )
        body = {key: getattr(self, key) for key in _REPORT_FIELDS}
        body.update(
            verdict=verdict,
            notes=notes,
            basis=tuple(dict.fromkeys((*self.basis, BASIS_SIMULATION))),
            simulation={
                "converged": converged,
                "failure_reason": reason,
                "time_to_converge_s": result.time_to_converge_s,
                "horizon_s": horizon,
            },
        )
        return StabilityReport(**body)

    def suggested_horizon_s(self, decades: float | None = None, tolerance: float = 1e-4) -> float:
        """A horizon long enough to converge from the initial state (10 s to 10⁴ s).

        :attr:`transient_s` (the multipliers' drift while the units sit on their
        limits) plus the time for the slowest linearized mode to decay by
        ``10^-decades``; by default ``decades`` is the larger of 8 and
        ``log10(initial_error / tolerance) + 2``. The linearization holds near
        the equilibrium only, so this is an estimate, not a bound.

        Parameters
        ----------
        decades : float, optional
            Decades of decay asked of the slowest mode (default: see above).
        tolerance : float, default 1e-4
            The run's convergence tolerance (relative, as ``initial_error``), for
            the default ``decades``.

        Returns
        -------
        float
            The horizon in seconds, clipped to [10, ``MAX_HORIZON_S``]; 100 s when
            no mode decays.

        Examples
        --------
        >>> import dispatch
        >>> report = dispatch.stability_report()
        >>> 10.0 <= report.suggested_horizon_s() <= 1e4
        True
        """
        return horizon_for(
            self.slowest_decay_rate, self.transient_s, self.initial_error, tolerance, decades
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able report: verdict, rates, the 12 rightmost eigenvalues, the paper's conditions.

        Examples
        --------
        >>> import dispatch
        >>> body = dispatch.stability_report().to_dict()
        >>> body["verdict"], len(body["rightmost_eigenvalues"]) <= 12
        ('converges', True)
        >>> body["basis"]
        ['local spectrum at the equilibrium, active set frozen']
        """
        ev = self.eigenvalues[np.argsort(-self.eigenvalues.real)][:12]
        return {
            "verdict": self.verdict,
            "basis": list(self.basis),
            "simulation": self.simulation,
            "spectral_abscissa": self.spectral_abscissa,
            "slowest_decay_rate_per_s": self.slowest_decay_rate,
            "conserved_modes": self.conserved_modes,
            "neutral_modes": self.neutral_modes,
            "boundary_layer_abscissa": self.boundary_layer_abscissa,
            "rightmost_eigenvalues": [[float(z.real), float(z.imag)] for z in ev],
            "frozen_limits": self.frozen_limits,
            "initial_error": self.initial_error,
            "transient_s": self.transient_s,
            "lambda2": self.lambda2,
            "lambda2_of": "(L + L^T)/2",
            "paper": self.paper,
            "gains": self.gains.to_dict(),
            "notes": self.notes,
            "communication": self.communication,
        }

    def summary(self) -> str:
        """One line: the verdict, what it rests on and the slowest rate.

        Examples
        --------
        >>> import dispatch
        >>> dispatch.stability_report().summary()  # doctest: +ELLIPSIS
        'converges (basis: local spectrum at the equilibrium, active set frozen); slowest decay rate 0.2638 1/s'
        """
        return (
            f"{self.verdict} (basis: {' + '.join(self.basis)}); "
            f"slowest decay rate {self.slowest_decay_rate:.4f} 1/s"
        )


def horizon_for(
    rate: float, transient_s: float, initial_error: float, tolerance: float = 1e-4,
    decades: float | None = None,
) -> float:  # fmt: skip
    """The horizon of :meth:`StabilityReport.suggested_horizon_s` from its ingredients.

    Parameters
    ----------
    rate : float
        The slowest linearized decay rate (1/s).
    transient_s : float
        The multipliers' drift time before the linearized decay applies (s).
    initial_error : float
        The initial distance to the reference (relative, as ``tolerance``).
    tolerance : float, default 1e-4
        The run's convergence tolerance.
    decades : float, optional
        Decades of decay asked of the slowest mode (default: the larger of 8 and
        ``log10(initial_error / tolerance) + 2``).

    Returns
    -------
    float
        Seconds, clipped to [10, ``MAX_HORIZON_S``]; 100 s when nothing decays.

    Examples
    --------
    >>> round(horizon_for(0.2, 5.0, 1.0), 2)
    97.1
    """
    if not rate > 0:
        return 100.0
    if decades is None:
        decades = 8.0
        if initial_error > 0 and tolerance > 0:
            decades = max(decades, math.log10(initial_error / tolerance) + 2.0)
    horizon = transient_s + decades * math.log(10.0) / rate
    return float(np.clip(horizon, 10.0, option("max_horizon_s")))


def _paper_conditions(loop: ClosedLoop, lambda2: float) -> dict[str, Any]:
    game, gains = loop.game, loop.gains
    omega, theta = game.monotonicity()
    A = game.rows.matrix
    norm_a2 = (
        float(np.linalg.norm(A, 2) ** 2)
        if A.size <= 4_000_000
        else float(spla.svds(sp.csr_array(A), k=1, return_singular_vectors=False)[0] ** 2)
    )
    conds: list[dict[str, Any]] = []
    if gains.order == 2:
        k = gains.k[0]
        a1_bound = 2.0 / math.sqrt(1.2)  # min over a1 > 0 of (a1 + 1)/sqrt(6 a1 / 5), at a1 = 1
        conds = [
            {"condition": "k_max < 3 k_min", "value": [k, 3 * k], "holds": k < 3 * k},
            {"condition": "k_min > (a1+1)/sqrt(6 a1/5) for some a1 > 0 (best a1 = 1)",
             "value": [k, a1_bound], "holds": k > a1_bound},
            {"condition": "||A||^2 < k_min (2 omega - theta^2) - 2 k_max",
             "value": [norm_a2, k * (2 * omega - theta**2) - 2 * k],
             "holds": norm_a2 < k * (2 * omega - theta**2) - 2 * k},
            {"condition": "alpha > (k_min ||A||^2 + 2) / lambda2",
             "value": [gains.consensus_gain, (k * norm_a2 + 2) / lambda2 if lambda2 > 0 else math.inf],
             "holds": lambda2 > 0 and gains.consensus_gain > (k * norm_a2 + 2) / lambda2},
        ]  # fmt: skip
        theorem = "Theorem 1 (r = 2)"
    else:
        need = 3.0 if omega >= norm_a2 / 2 else 3.0 + 2.0 * norm_a2
        conds = [
            {"condition": "G(s) = C(sI - H)^-1 B strictly positive real", "value": None,
             "holds": False,
             "reason": f"G(s) has relative degree r = {gains.order} >= 2; an SPR function has "
                       "relative degree 0 or 1, and P B = C^T forces P_rr = C B = 0"},
            {"condition": "lambda_min(P) > " + ("3" if omega >= norm_a2 / 2 else "3 + 2||A||^2"),
             "value": [None, need], "holds": False,
             "reason": "no positive definite P with P B = C^T exists"},
            {"condition": "alpha > (4 + ||A||^2) / (2 lambda2)",
             "value": [gains.consensus_gain, (4 + norm_a2) / (2 * lambda2) if lambda2 > 0 else math.inf],
             "holds": lambda2 > 0 and gains.consensus_gain > (4 + norm_a2) / (2 * lambda2)},
        ]  # fmt: skip
        theorem = "Theorem 2 (r >= 3)"
    return {
        "theorem": theorem,
        "omega": omega,
        "theta": theta,
        "norm_A_squared": norm_a2,
        "lambda2": lambda2,
        "conditions": conds,
        "all_hold": all(c["holds"] for c in conds),
        "epsilon_note": "the theorems also need epsilon below an unspecified epsilon*",
    }


def linearization(loop: ClosedLoop, x_star: np.ndarray) -> sp.csr_array:
    """The closed loop's Jacobian at the rest point ``x_star``, its active set frozen.

    Affine games: the exact ``M_S`` of :meth:`ClosedLoop.affine_system`; others:
    central differences of the right-hand side.

    Parameters
    ----------
    loop : ClosedLoop
        The closed loop.
    x_star : numpy.ndarray, shape (size,)
        Its equilibrium state.

    Returns
    -------
    scipy.sparse.csr_array, shape (size, size)
    """
    if loop.game.affine:
        return loop.affine_system(loop.active_set(x_star))[0]
    # Central differences of the right-hand side; the projections stay frozen for
    # a small enough step because the equilibrium is strictly inside each region.
    n = x_star.size
    jac = np.empty((n, n))
    for j in range(n):
        h = 1e-6 * max(1.0, abs(x_star[j]))
        e = np.zeros(n)
        e[j] = h
        jac[:, j] = (loop.rhs(0.0, x_star + e) - loop.rhs(0.0, x_star - e)) / (2 * h)
    return sp.csr_array(jac)


def _without_angle_reference(M: sp.csr_array, angles: slice) -> sp.csr_array:
    """``M`` in coordinates without the angle reference mode (relative angles ``δ_i − δ_last``).

    Shifting every rotor angle together changes no power (``M·1_δ = 0``), so with
    ``x̃ = L x`` (angles relative to the last one) and ``x = Q x̃`` (the last angle
    at zero), ``L Q = I`` and ``L 1_δ = 0`` give the exact quotient ``x̃' = L M Q x̃``.
    """
    n = M.shape[0]
    last = angles.stop - 1
    keep = np.delete(np.arange(n), last)
    Q = sp.csr_array((np.ones(n - 1), (keep, np.arange(n - 1))), shape=(n, n - 1))
    rows = np.arange(angles.start, last)
    L = sp.lil_array((n - 1, n))
    L[np.arange(n - 1), keep] = 1.0
    L[rows, np.full(rows.size, last)] = -1.0
    return sp.csr_array(sp.csr_array(L) @ M @ Q)


def _spectrum(M: sp.csr_array, expected_conserved: int) -> tuple[np.ndarray, int, int, list[str]]:
    """Spectrum on the invariant subspace, without its neutral (equilibrium-set) modes.

    The left null space of M holds the linear invariants (``Σz``, ``Σw`` and, for
    rank-deficient coupled rows, more); the flow stays on the affine subspace
    they fix, whose tangent space ``V0`` is the range of M. M restricted to
    ``V0`` may still have zero eigenvalues: right null vectors inside ``V0`` are
    directions along a set of equilibria (a non-unique multiplier), harmless if
    semisimple. Returns the remaining eigenvalues, the number of invariants and
    the number of neutral modes; a Jordan block at zero is reported in the notes
    and kept (it would drift).
    """
    n = M.shape[0]
    notes = [f"eigenvalues by a dense solve ({n} states)"]
    if n > option("dense_max_states"):
        sparse = _sparse_spectrum(M, expected_conserved)
        if not isinstance(sparse, list):
            return sparse
        # Every ARPACK attempt failed; the dense solve is exact but O(n³).
        notes = [*(f"failed: {f}" for f in sparse),
                 f"eigenvalues by a dense solve ({n} states) after ARPACK failed"]  # fmt: skip
    try:
        return _dense_spectrum(M, notes)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise StabilityError(
            f"the dense spectrum of the linearized loop ({n} states) failed: {exc}",
            field="stability",
        ) from exc


def _arpack_attempts(n: int, k: int) -> list[tuple[str, dict[str, Any]]]:
    """ARPACK calls to try in turn: rightmost, then shift-invert, then more Lanczos vectors.

    ``which="LR"`` on a stiff loop can miss or fail to converge: the slow modes
    that decide the verdict sit in a cluster near 0 beside fast modes of size
    1/ε. Shift-invert around a small positive ``σ`` makes exactly those dominant
    (the eigenvalues nearest σ, the conserved zeros among them).
    """
    maxiter = max(1, n * option("arpack_maxiter_per_state"))
    base = {"k": k, "tol": 1e-10, "maxiter": maxiter, **arpack_seed()}  # one start everywhere
    ncv_more = min(n - 1, max(2 * k + 1, 4 * k + option("arpack_extra_vectors")))
    shift = f"ARPACK shift-invert around sigma = {option('arpack_shift'):g} 1/s"
    return [
        ("ARPACK, rightmost (which='LR')", {**base, "which": "LR"}),
        (shift, {**base, "sigma": option("arpack_shift"), "which": "LM"}),
        (f"{shift}, {ncv_more} Lanczos vectors",
         {**base, "sigma": option("arpack_shift"), "which": "LM", "ncv": ncv_more}),
    ]  # fmt: skip


def _sparse_spectrum(
    M: sp.csr_array, expected_conserved: int
) -> tuple[np.ndarray, int, int, list[str]] | list[str]:
    """The rightmost eigenvalues of a large loop by ARPACK, checked; else why each attempt failed.

    Each attempt's eigenpairs are checked by their residual ``|Mv − λv|``
    against ``ARPACK_RESIDUAL_TOL·(‖M‖₁ + |λ|)``: a partial or unconverged
    answer is never used. Raises :class:`~dispatch.errors.StabilityError` when
    every attempt failed and the loop is too large for a dense solve.
    """
    n = M.shape[0]
    k = min(n - 2, expected_conserved + 8)
    A = M.tocsc()
    scale = float(spla.norm(A, 1)) or 1.0
    failures: list[str] = []
    for method, options in _arpack_attempts(n, k):
        try:
            ev, vecs = spla.eigs(A, return_eigenvectors=True, **options)
        except (spla.ArpackNoConvergence, spla.ArpackError, np.linalg.LinAlgError,
                RuntimeError, ValueError) as exc:  # fmt: skip
            failures.append(f"{method}: {type(exc).__name__}: {exc}")
            continue
        residual = np.linalg.norm(A @ vecs - vecs * ev, axis=0)
        worst = float(np.max(residual / (scale + np.abs(ev)))) if ev.size else math.inf
        if not (np.all(np.isfinite(ev)) and worst <= option("arpack_residual_tol")):
            failures.append(f"{method}: relative residual {worst:.1e}")
            continue
        order = np.argsort(np.abs(ev))
        keep = np.ones(ev.size, dtype=bool)
        keep[order[:expected_conserved]] = False
        notes = [*(f"failed: {f}" for f in failures),
                 f"large system ({n} states): {k} eigenvalues by {method}, relative residual "
                 f"at most {worst:.1e}"]  # fmt: skip
        if "sigma" in options:
            notes.append("shift-invert gives the eigenvalues nearest sigma: the slow modes, "
                         "not a proof that no fast mode grows")  # fmt: skip
        return ev[keep], expected_conserved, 0, notes
    limit = option("dense_fallback_max_states")
    if n > limit:
        raise StabilityError(
            f"the spectrum of the linearized loop ({n} states) could not be computed: "
            + "; ".join(failures)
            + f"; a dense solve is limited to DENSE_FALLBACK_MAX_STATES = {limit}",
            field="stability",
        )
    return failures


def _dense_spectrum(M: sp.csr_array, notes: list[str]) -> tuple[np.ndarray, int, int, list[str]]:
    """The whole spectrum on the invariant subspace by dense SVD and eigenvalue solves."""
    n = M.shape[0]
    dense = M.toarray()
    U, sv, _ = scipy.linalg.svd(dense)
    tol = 1e-10 * max(sv[0], 1.0)
    rank = int(np.sum(sv > tol))
    Q0 = U[:, :rank]  # orthonormal basis of range(M) = V0
    reduced = Q0.T @ dense @ Q0
    ev = scipy.linalg.eigvals(reduced)
    sv_r = scipy.linalg.svdvals(reduced)
    neutral = int(np.sum(sv_r <= 1e-10 * max(sv_r[0], 1.0)))
    if neutral:
        sq = scipy.linalg.svdvals(reduced @ reduced)
        if int(np.sum(sq <= 1e-10 * max(sq[0], 1.0))) != neutral:
            notes.append("a Jordan block at zero on the invariant subspace: a mode drifts")
            neutral = 0
    order = np.argsort(np.abs(ev))
    keep = np.ones(ev.size, dtype=bool)
    keep[order[:neutral]] = False
    if neutral:
        notes.append(
            f"{neutral} neutral mode(s) along a set of equilibria (a non-unique multiplier)"
        )
    return ev[keep], n - rank, neutral, notes


def stability_report_for_loop(loop: ClosedLoop, reference: Any) -> StabilityReport:
    """The stability report of a built closed loop at its reference equilibrium.

    Parameters
    ----------
    loop : ClosedLoop
        The assembled closed loop.
    reference : EquilibriumResult
        Its reference equilibrium (:func:`dispatch.market.equilibrium.equilibrium_of_game`).

    Returns
    -------
    StabilityReport
    """
    x_star = loop.equilibrium_state(reference.y, reference.rule_multipliers)
    digraph = Digraph.from_matrix(
        sp.csr_array(sp.diags(loop.L.diagonal()) - loop.L), nodes=loop.game.names
    )
    lambda2 = float(digraph.lambda2) if loop.layout.n_players > 1 else 0.0
    paper = _paper_conditions(loop, lambda2)
    M = linearization(loop, x_star)
    expected = loop.layout.n_rows + loop.layout.n_aggregate
    if loop.layout.n_network:
        M = _without_angle_reference(M, loop.layout.network)
    ev, conserved, neutral, notes = _spectrum(M, expected)
    if loop.layout.n_network:
        notes.append("the rotor angles' reference mode (all shifted together) set aside")
    abscissa = float(np.max(ev.real)) if ev.size else -math.inf
    if loop.layout.n_players <= option("dense_max_states") // 2:
        bl = boundary_layer_spectrum(digraph, loop.gains.estimator)
        bl_abscissa = float(bl.max_real_part)
    else:
        bl_abscissa = math.nan
    act = loop.active_set(x_star)
    frozen = {}
    for c in np.flatnonzero(act[: loop.layout.n_channels]):  # the line duals follow
        unit = loop.game.names[c // loop.game.n_strategy]
        frozen[unit] = "upper" if act[c] > 0 else "lower"
    margin = option("margin")
    verdict = (
        "converges" if abscissa < -margin else ("diverges" if abscissa > margin else "marginal")
    )
    return StabilityReport(
        gains=loop.gains,
        paper=paper,
        eigenvalues=ev,
        conserved_modes=conserved,
        neutral_modes=neutral,
        spectral_abscissa=abscissa,
        boundary_layer_abscissa=bl_abscissa,
        frozen_limits=frozen,
        verdict=verdict,
        notes=notes,
        lambda2=lambda2,
        **transient_estimate(loop, reference),
    )


def transient_estimate(loop: ClosedLoop, reference: Any) -> dict[str, float]:
    """The initial distance to the reference and the multipliers' drift time.

    From ``μ(0) = 0`` the mean multiplier integrates the imbalance,
    ``d(mean μ)/dt = κ(Σy − Σd)/N``. Far from the equilibrium of a dispatch game
    every unit sits on the limit on the side of ``μ*`` (all low when ``μ* < 0``),
    so the drift to ``μ*`` takes about ``N·|μ*| / (κ·|Σ limit − Σd|)`` seconds
    before the linearized decay sets in (hundreds of seconds for a steep price
    ``a`` under the paper's κ = 1). The drift is that of the ``"paper"`` start;
    a ``"steady"`` or ``"table"`` start (:mod:`dispatch.control.start`) has
    none, and then the report's time (:meth:`StabilityReport.suggested_horizon_s`)
    overestimates. Beyond the drift the figure is local: the slowest linearized
    rate at the equilibrium's active set (on the random family of
    ``benchmarks/operation.py --part random``, N = 5 to 50, ``ln(e0/tol)/rate``
    came within 0.70 to 1.35 times the simulated time of every converged run).

    Parameters
    ----------
    loop : ClosedLoop
        The closed loop.
    reference : EquilibriumResult
        Its equilibrium.

    Returns
    -------
    dict
        ``initial_error`` (relative to the criterion's scales) and
        ``transient_s`` (s).
    """
    game = loop.game
    y_star = np.asarray(reference.y, dtype=float)
    mu_star = reference.rule_multipliers
    y0 = loop.output(loop.initial_state())
    power, price = criterion_scales(game)
    initial = max(
        float(np.max(np.abs(y0 - y_star))) / power,
        float(np.max(np.abs(mu_star))) / price,
        float(np.max(np.abs(game.rows.residual(y0)))) / power,
    )
    drift = 0.0
    if game.market is not None and mu_star.size == 1:
        side = game.box.lower if mu_star[0] < 0 else game.box.upper
        gap = float(abs(np.sum(side) - np.sum(game.rows.rhs)))
        if gap > 0:
            drift = loop.layout.n_players * abs(float(mu_star[0])) / (gap * loop.multiplier_gain)
    return {"initial_error": initial, "transient_s": min(drift, option("max_horizon_s"))}


_REPORT_FIELDS = tuple(f.name for f in fields(StabilityReport))
# Fields with a default are class attributes, which __getattr__ never sees.
_DEFAULTED = frozenset(
    f.name for f in fields(StabilityReport) if f.default is not MISSING or f.default_factory is not MISSING
)


class DeferredStabilityReport(StabilityReport):
    """A :class:`~dispatch.control.stability.StabilityReport` computed on first use.

    For small systems the report (a dense SVD and eigenvalue problem) costs
    more than the run itself, for large ones far more; a simulation result
    carries it deferred and the first attribute read computes it.

    Parameters
    ----------
    compute : callable
        ``compute() -> StabilityReport``, called once, on first use.
    """

    def __init__(self, compute: Callable[[], StabilityReport]):  # not the dataclass __init__
        object.__setattr__(self, "_compute", compute)
        object.__setattr__(self, "_lock", threading.Lock())

    def __getattribute__(self, name: str) -> Any:
        if name in _DEFAULTED and "_compute" in object.__getattribute__(self, "__dict__"):
            object.__getattribute__(self, "_fill")()
        return object.__getattribute__(self, name)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_compute", "_lock", "_fill"):
            raise AttributeError(name)
        if "_compute" not in self.__dict__:
            raise AttributeError(name)
        self._fill()
        return object.__getattribute__(self, name)

    def _fill(self) -> None:
        """Compute the report once; threads that read it meanwhile wait for it.

        ``_compute`` goes only after every field is set, so that a reader who no
        longer finds it reads the computed fields, never a class default; a
        computation that raises leaves it for the next read to try again.
        """
        d = object.__getattribute__(self, "__dict__")
        with d["_lock"]:
            compute = d.get("_compute")
            if compute is None:  # another thread computed it while this one waited
                return
            report = compute()
            for key in _REPORT_FIELDS:
                object.__setattr__(self, key, getattr(report, key))
            del d["_compute"]

    @property
    def computed(self) -> bool:
        """Whether the report has been computed yet."""
        return "_compute" not in self.__dict__

    def __reduce__(self) -> tuple[Any, ...]:
        return (StabilityReport, tuple(getattr(self, key) for key in _REPORT_FIELDS))

    def __repr__(self) -> str:
        if not self.computed:
            return "StabilityReport(<computed on first use>)"
        return StabilityReport.__repr__(self)
