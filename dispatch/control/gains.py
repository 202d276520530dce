"""Automatic gains: a search over candidates, each certified by the stability report.

The search sees only the game, the wrapped plants (:class:`Channels`) and the
Laplacian; :func:`dispatch.simulate.choose_gains` calls it for a scenario.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dispatch.control.loop import closed_loop
from dispatch.control.normalize import (
    channel_curvatures,
    criterion_scales,
    curvature_reference,
    floored_curvatures,
)
from dispatch.control.rule import Channels, ClosedLoop, Gains
from dispatch.control.stability import (
    BASIS_LOCAL,
    DeferredStabilityReport,
    StabilityReport,
    linearization,
    stability_report_for_loop,
)
from dispatch.errors import GainError
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.market.game import Game
from dispatch.options import get as option

__all__ = [
    "GainChoice",
    "frozen_limit_abscissa",
    "local_decay_rate",
    "multiplier_step_for",
    "search_gains",
]



def frozen_limit_abscissa(laplacian_eigenvalues: np.ndarray, gains: Gains) -> float:
    """Largest real part of the closed loop while every projection is clipped (1/s).

    With every unit on a limit the outputs are constant, and the closed loop
    falls apart into blocks: the multiplier consensus ``μ' = −αLμ − z + c``,
    ``z' = αLμ``, whose characteristic polynomial is ``s² + αλ(s + 1)`` for each
    eigenvalue ``λ ≠ 0`` of ``L``; each unit's chain ``s^r + k_(r−1)s^(r−1) + … +
    k_1 s + 1`` driven by its multiplier; and the aggregate estimator (stable
    for ``"transpose"``). On a weakly connected digraph (a long directed ring,
    where ``L`` has eigenvalues close to 0 off the real axis) the consensus has
    roots in the right half plane unless ``α·|λ|`` is large enough. The
    linearization at the equilibrium does not see this when only some units sit
    on limits there, yet a trajectory far from the equilibrium passes through
    such states. The drift of ``Σμ`` (``λ = 0``), which moves the units off their
    limits, is left out. The same blocks hold for both output forms and every
    normalisation: with every projection clipped neither Γ nor κ enters them
    (in the in-box form the clipped argument holds ``ξ_1`` at its bound through
    ``K``'s first entry 1, as the printed form's clipped output does).

    Parameters
    ----------
    laplacian_eigenvalues : array_like of complex
        Eigenvalues of the communication digraph's Laplacian ``L``; the zero
        eigenvalue (and any within ``1e-9·max|λ|`` of it) is left out. Empty:
        only the chains count.
    gains : Gains
        The candidate gains (``alpha`` and ``k`` are used).

    Returns
    -------
    float
        The largest real part of the consensus and chain roots, in 1/s.

    Examples
    --------
    >>> import numpy as np
    >>> ring = 1 - np.exp(2j * np.pi * np.arange(30) / 30)  # directed ring of 30 nodes
    >>> frozen_limit_abscissa(ring, Gains(consensus_gain=1.0)) > 0
    True
    >>> frozen_limit_abscissa(ring, Gains(consensus_gain=100.0)) < 0
    True
    """
    lam = np.asarray(laplacian_eigenvalues, dtype=complex).ravel()
    scale = max(1.0, float(np.max(np.abs(lam)))) if lam.size else 1.0
    lam = lam[np.abs(lam) > 1e-9 * scale]
    c = gains.consensus_gain * lam
    disc = np.sqrt(c * c - 4.0 * c)
    roots = np.concatenate([(-c + disc) / 2, (-c - disc) / 2])
    consensus = float(np.max(roots.real)) if roots.size else -math.inf
    chain = float(np.max(np.roots(np.concatenate([[1.0], gains.k[::-1], [1.0]])).real))
    return max(consensus, chain)


# Local spectra per (k, ε) beyond the gentlest α that passes the frozen-limit test.
_ALPHA_STEPS = 3


@dataclass(frozen=True)
class GainChoice:
    """The automatic gains, the candidates behind them and what the choice rests on.

    Attributes
    ----------
    gains : Gains
        The gains taken.
    report : StabilityReport
        Their stability report (computed on first use).
    tried : list of dict
        Every candidate in the order tried: its ``gains`` (as a dict), its
        ``rate_per_s`` (slowest linearized decay rate, 1/s; None when the
        frozen-limit test ruled it out, or the spectrum could not be computed)
        and its ``frozen_limit_abscissa`` (1/s).
    candidates : tuple of Gains
        The converging candidates, best first (``gains`` is the first): a run
        that does not confirm one goes on with the next.
    basis : tuple of str
        What the choice rests on, as a report's basis: :data:`BASIS_LOCAL`
        here; a run that confirms it adds :data:`BASIS_SIMULATION`
        (:func:`dispatch.simulate.simulate`, ``result.solver["gain_choice"]``).
    """

    gains: Gains
    report: StabilityReport
    tried: list[dict[str, Any]]
    candidates: tuple[Gains, ...] = ()
    basis: tuple[str, ...] = (BASIS_LOCAL,)


def local_decay_rate(loop: ClosedLoop, reference: Any) -> float | None:
    """The slowest decay rate of the closed loop linearized at its equilibrium (1/s).

    The linearization is the affine piece of the equilibrium's active set
    (sparse). Up to :data:`~dispatch.options.CANDIDATE_DENSE_MAX_STATES` states
    its eigenvalues are computed densely; beyond, the modes nearest the origin by
    shift-invert ARPACK (the slow ones: the decay of a well-damped fast mode
    does not limit convergence). The conserved sums' zero modes (one per
    coupled row and aggregate) are left out. A failure of ARPACK gives None
    (no rate; the run decides).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    reference : EquilibriumResult
        Its equilibrium.

    Returns
    -------
    float or None
        ``−max Re λ``; negative when a mode grows.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> ref = equilibrium_of_game(loop.game)
    >>> round(local_decay_rate(loop, ref), 4) == round(dispatch.stability_report().slowest_decay_rate, 4)
    True
    """
    x_star = loop.equilibrium_state(reference.y, np.atleast_1d(reference.multiplier))
    M = linearization(loop, x_star)  # exact for affine games, differences otherwise
    n = M.shape[0]
    conserved = loop.layout.n_rows + loop.layout.n_aggregate
    if n <= option("candidate_dense_max_states"):
        ev = scipy.linalg.eigvals(M.toarray())
    else:
        k = min(n - 2, conserved + 12)
        try:
            ev = spla.eigs(
                sp.csc_array(M), k=k, sigma=option("arpack_shift"), which="LM",
                return_eigenvectors=False, tol=1e-8, maxiter=50 * k,
            )  # fmt: skip
        except (spla.ArpackNoConvergence, spla.ArpackError, RuntimeError):
            return None
    order = np.argsort(np.abs(ev))
    ev = ev[order[conserved:]]
    return -float(np.max(ev.real)) if ev.size else math.inf


def multiplier_step_for(game: Game, reference: Any, rate: float) -> float:
    """The multiplier step ρ at which the mean multiplier mode alone decays at ``rate`` (1/s).

    Under ``normalization="curvature"`` the mean multiplier integrates the
    imbalance with gain ``κ/N = ρ·c_ref/N``, and the interior units answer a
    multiplier change ``δμ`` at rest with ``δy = −J⁻¹Aᵀδμ`` (``J`` the pseudo-gradient's
    Jacobian over the units interior at the equilibrium; ``y_i = c_i⁻¹(…)`` and the
    price's slope through σ for dispatch). The mode's rate is therefore
    ``ρ·c_ref·g/N`` with ``g = A J⁻¹ Aᵀ`` (``S/(1 + a·S)``, ``S = Σ_interior 1/c_i``,
    for dispatch), and ``ρ = rate·N/(c_ref·g)``: units on limits do not answer, so
    a case with most of its capacity on limits needs a larger step. Like α it is
    a design constant, computed once from the game; each agent still uses only
    its own data and its neighbours' messages. The ratio is free of units. One
    strategy, aggregate and coupled row per unit only; otherwise, or without an
    interior unit, ``ρ = rate``. The correction is capped at
    :data:`~dispatch.options.MULTIPLIER_STEP_MAX_FACTOR`.

    Parameters
    ----------
    game : Game
        The aggregative game.
    reference : EquilibriumResult
        Its equilibrium (the interior units).
    rate : float
        The mean multiplier mode's designed rate (1/s).

    Returns
    -------
    float
        ρ (1/s).

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario("case30", controller=None)  # every unit interior
    >>> game = s.game()
    >>> round(multiplier_step_for(game, equilibrium_of_game(game), 0.25), 6)
    0.25
    """
    if game.n_strategy != 1 or game.n_aggregate != 1 or game.n_rows != 1:
        return float(rate)
    y = np.asarray(reference.y, dtype=float).reshape(game.n_players, 1)
    power, _ = criterion_scales(game)
    lo, hi = game.box.lower.reshape(y.shape), game.box.upper.reshape(y.shape)
    interior = ((y > lo + 1e-9 * power) & (y < hi - 1e-9 * power)).ravel()
    if not interior.any():
        return float(rate)
    curvature = channel_curvatures(game)
    c_all = floored_curvatures(curvature)
    c_ref = float(curvature_reference(curvature))
    eta = np.broadcast_to(game.sigma(y), (game.n_players, 1))
    u = game.grad_eta(y, eta).reshape(-1)[interior]  # ∂∇J_i/∂η
    v = game.phi_y(y).reshape(-1)[interior]  # ∂φ_i/∂y_i
    a_row = game.rows.A.reshape(-1)[interior]
    inv_c = 1.0 / c_all[interior]
    # Woodbury on J = diag(c) + u vᵀ over the interior units.
    g = float(np.sum(a_row * inv_c * a_row))
    g -= float(np.sum(a_row * inv_c * u) * np.sum(v * inv_c * a_row)) / (1.0 + float(np.sum(v * inv_c * u)))
    if not g > 0:
        return float(rate)
    factor = game.n_players / (c_ref * g)
    cap = option("multiplier_step_max_factor")
    return float(rate * min(max(factor, 1.0 / cap), cap))


def _rank(scored: list[tuple[float, int, Gains]], target_rate: float) -> list[Gains]:
    """Best first: the earliest candidate within 5 % of the fastest (rates capped at the target).

    A stiffer candidate (found later) ranks above a gentler one only for a clear
    gain; comparing with a relative margin keeps rounding (a table in other
    units has the same spectrum up to it) from reordering near-ties.
    """
    left = sorted(scored, key=lambda item: item[1])
    out: list[Gains] = []
    while left:
        best = max(min(r, target_rate) for r, _, _ in left)
        pick = next(i for i, (r, _, _) in enumerate(left) if min(r, target_rate) >= best / 1.05)
        out.append(left.pop(pick)[2])
    return out


def search_gains(
    game: Game, channels: Channels, laplacian: sp.csr_array, target_rate: float | None = None
) -> GainChoice:
    """Gains whose linearized closed loop decays at ``target_rate`` (1/s) or faster.

    The candidates are in normalised units (``normalization="curvature"``,
    in-box output): the gradient gain γ is a fraction of each agent's own
    curvature, so a table in kW and cents gets the same candidates, the same
    spectra and the same choice as in MW and $. For each design (γ, chain gain
    k, mean multiplier rate r) of :data:`~dispatch.options.CANDIDATE_DESIGN`
    the multiplier step ρ is set for r (:func:`multiplier_step_for`), and for
    each estimator time scale ε the consensus gains α from 1 up that pass the
    frozen-limit test are tried, the gentlest three of them (fewer when a
    stiffer α gains nothing). The frozen-limit test
    (:func:`frozen_limit_abscissa`) asks the closed loop with every unit on a
    limit to decay at ``target_rate`` too: weakly connected digraphs (a directed
    ring of 30 units has ``λ2 ≈ 0.02``) need α of order N there. Each candidate
    that passes is scored by its local decay rate (:func:`local_decay_rate`:
    sparse, no dense eigen-decomposition of a large loop). The search stops at
    the first candidate that reaches the target (or after
    :data:`~dispatch.options.GAIN_SEARCH_MAX_SCORED` converging ones); the
    converging ones are returned best first (a later one first only when it is
    clearly, 5 %, faster; rates compared relatively, so that rounding cannot
    reorder them), so that a run that does not confirm the first goes on with
    the next. Only when no candidate passes the frozen-limit test are the
    others considered.

    The rate is local: from far away the trajectory crosses other active sets
    of the projections (the frozen-limit test covers the extreme one of them
    all clipped, not every mixture), and the simulation itself is the check of
    global convergence (:attr:`GainChoice.basis`).

    Parameters
    ----------
    game : Game
        The aggregative game.
    channels : Channels
        The wrapped plants; their order fixes the gains' order.
    laplacian : scipy.sparse.csr_array
        Laplacian of the communication digraph (N × N).
    target_rate : float, optional
        Slowest decay rate asked of the linearized closed loop, in 1/s; default
        :data:`~dispatch.options.TARGET_RATE`, read when called.

    Returns
    -------
    GainChoice
        The gains taken, their stability report and every candidate tried.

    Raises
    ------
    GainError
        No candidate makes the linearized closed loop converge.

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario("seed", controller=None)
    >>> choice = search_gains(s.game(), s.channels(), s.digraph().laplacian)
    >>> choice.report.converges, choice.basis == (BASIS_LOCAL,)
    (True, True)
    """
    order = channels.order
    reference = equilibrium_of_game(game)
    lam = (
        scipy.linalg.eigvals(laplacian.toarray())
        if laplacian.shape[0] <= option("dense_max_states")
        else np.zeros(0, dtype=complex)  # too large for a dense spectrum: the test is skipped
    )
    tried: list[dict[str, Any]] = []
    scored: list[tuple[float, int, Gains]] = []
    deferred: list[Gains] = []

    def score(gains: Gains, frozen: float) -> float | None:
        loop = closed_loop(game, channels, laplacian, gains)
        rate = local_decay_rate(loop, reference)
        tried.append({"gains": gains.to_dict(), "rate_per_s": rate,
                      "frozen_limit_abscissa": frozen})  # fmt: skip
        if rate is not None and rate > option("margin"):
            scored.append((rate, len(scored), gains))
        return rate

    # Rates within this relative margin of the target count as reaching it (rounding).
    if target_rate is None:
        target_rate = option("target_rate")
    max_scored = option("gain_search_max_scored")
    margin = option("margin")
    reached = target_rate * (1.0 - 1e-9)
    done = False
    for gamma, k, mean_rate in option("candidate_design"):
        rho = multiplier_step_for(game, reference, mean_rate)
        for epsilon in option("candidate_epsilon"):
            steps, prev = 0, -math.inf
            for alpha in option("candidate_alpha"):
                gains = Gains(order, (k,) * (order - 1), alpha, epsilon, "transpose",
                              "in-box", gamma, rho, "curvature")  # fmt: skip
                frozen = frozen_limit_abscissa(lam, gains)
                if frozen > -reached:
                    tried.append({"gains": gains.to_dict(), "rate_per_s": None,
                                  "frozen_limit_abscissa": frozen})  # fmt: skip
                    if alpha <= 10.0:
                        deferred.append(gains)
                    continue
                rate = score(gains, frozen)
                steps += 1
                if len(scored) >= max_scored or len(tried) >= 4 * max_scored:
                    done = True
                elif rate is not None and rate >= reached:
                    done = True
                elif rate is not None and rate > margin and steps >= 2 and rate <= 1.05 * prev:
                    steps = _ALPHA_STEPS  # a stiffer consensus gains nothing here
                if done or steps >= _ALPHA_STEPS:
                    break
                prev = -math.inf if rate is None else rate
            if done:
                break
        if done:
            break
    if not scored:
        # No candidate passes the frozen-limit test and converges: fall back to the
        # local verdict alone for the gentle candidates.
        for gains in deferred:
            score(gains, frozen_limit_abscissa(lam, gains))
    if not scored:
        raise GainError(
            "no candidate gains make the linearized closed loop converge; give gains explicitly",
            field="controller",
        )
    candidates = tuple(_rank(scored, target_rate))
    chosen = candidates[0]
    loop = closed_loop(game, channels, laplacian, chosen)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    return GainChoice(chosen, report, tried, candidates)
