"""Automatic gains: a search over candidates, each certified by the stability report.

The search sees only the game, the wrapped plants (:class:`Channels`) and the
Laplacian; :func:`dispatch.simulate.choose_gains` calls it for a scenario.

Why one module: what a candidate is scored on (the local decay rate, the frozen-limit
and oscillation tests), how its steps are sized from the game (the multiplier step, the
aggregate's loop gain) and which games are refused before any candidate is tried (a
solution that is not unique) read the same equilibrium, active set and curvatures; apart,
each would recompute them and could disagree with the others on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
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
    dual_mode_curvatures,
    floored_curvatures,
    rule_curvatures,
)
from dispatch.control.operator_radius import arpack_seed
from dispatch.control.rule import Channels, ClosedLoop, Gains
from dispatch.control.sampled import sampled_rate
from dispatch.control.stability import (
    BASIS_LOCAL,
    DeferredStabilityReport,
    StabilityReport,
    linearization,
    stability_report_for_loop,
)
from dispatch.errors import GainError, NotMonotoneError
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.market.game import Game
from dispatch.market.linerows import MONITOR_MARGIN
from dispatch.options import get as option

__all__ = [
    "SWITCHED_RATE_SHARE",
    "GainChoice",
    "aggregate_loop_gain",
    "check_strictly_monotone",
    "check_unique_equilibrium",
    "frozen_limit_abscissa",
    "local_decay_rate",
    "multiplier_step_for",
    "near_rest_active_sets",
    "oscillation_abscissa",
    "period_gain_score",
    "proximal_multiplier_step",
    "search_gains",
    "search_gains_for_segments",
    "segment_certificate",
]


def frozen_limit_abscissa(laplacian_eigenvalues: np.ndarray, gains: Gains) -> float:
    """Largest real part of the closed loop while every projection is clipped (1/s).

    With every unit on a limit the outputs are constant, and the closed loop
    falls apart into blocks: the multiplier consensus ``μ' = −αLμ − z + c``,
    ``z' = β_z·αLμ``, whose characteristic polynomial is ``s² + αλ(s + β_z)`` for each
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
    disc = np.sqrt(c * c - 4.0 * gains.integral_gain * c)  # s² + c·s + β_z·c
    roots = np.concatenate([(-c + disc) / 2, (-c - disc) / 2])
    consensus = float(np.max(roots.real)) if roots.size else -math.inf
    chain = float(np.max(np.roots(np.concatenate([[1.0], gains.k[::-1], [1.0]])).real))
    return max(consensus, chain)


def check_strictly_monotone(game: Game) -> None:
    """Refuse a game that is not strictly monotone, naming the players and the cure.

    The rule converges to the variational GNE when the pseudo-gradient is
    strictly monotone. For dispatch its Jacobian is ``diag(2ξ_i + a) + a·11ᵀ``:
    positive definite for any costs when ``a > 0``, and for ``a = 0`` only when
    every ``ξ_i > 0``. A unit with ``2ξ_i + a = 0`` (a linear cost in a
    price-taking market) has no restoring term: nothing fixes its share of the
    demand, and no gains help.

    Parameters
    ----------
    game : Game
        The aggregative game.

    Raises
    ------
    NotMonotoneError
        Some player's own curvature ``∂∇J_i/∂y_i`` is not positive.

    Examples
    --------
    >>> import dispatch
    >>> check_strictly_monotone(dispatch.load_scenario("case14").game())
    >>> t = dispatch.load_scenario("case14").generators.assign(xi=0.0)
    >>> check_strictly_monotone(dispatch.load_scenario(t, a=0.0).game())
    Traceback (most recent call last):
    ...
    dispatch.errors.NotMonotoneError: generator 'G1@bus1', field 'generators.xi': the game is not strictly monotone: 5 unit(s) (G1@bus1, G2@bus2, G3@bus3, G4@bus6, G5@bus8) have linear costs (xi = 0) in a price-taking market (a = 0), so nothing fixes their share of the demand; give them a cost curvature xi > 0 or the market a slope a > 0
    """
    curvature = channel_curvatures(game)
    flat = np.flatnonzero(~(curvature > 0))
    if not flat.size:
        return
    players = sorted({int(c) // game.n_strategy for c in flat})
    names = [game.names[i] for i in players]
    shown = ", ".join(names[:8]) + (f", … ({len(names) - 8} more)" if len(names) > 8 else "")
    if game.market is not None:
        raise NotMonotoneError(
            f"the game is not strictly monotone: {len(names)} unit(s) ({shown}) have linear "
            "costs (xi = 0) in a price-taking market (a = 0), so nothing fixes their share "
            "of the demand; give them a cost curvature xi > 0 or the market a slope a > 0",
            field="generators.xi", generator=names[0],
        )  # fmt: skip
    raise NotMonotoneError(
        f"the game is not strictly monotone: the cost of {len(names)} player(s) ({shown}) "
        "has no curvature in its own strategy; give each player a strictly convex cost",
        field="formation", generator=names[0],
    )  # fmt: skip


def check_unique_equilibrium(game: Game, reference: Any) -> None:
    """Refuse a game whose variational GNE is not one point: the rule has none to rest at.

    A strictly monotone game has a unique one. A game that is not (units with linear
    costs in a price-taking market: the dispatch is an LP) runs with the proximal
    term (:func:`dispatch.control.normalize.proximal_weights`), whose rest points are
    exactly the game's solutions; the rule converges when that solution is unique,
    and is refused here when it is not: when the pseudo-gradient's Jacobian is not
    positive definite on the directions that keep every row active at ``reference``
    (balance and binding lines) and move only units strictly inside their boxes.
    For dispatch that is two or more linear-cost units inside their boxes whose
    marginal costs the active rows cannot tell apart (equal costs at one bus, or more
    such units than binding rows): any split of their share is as cheap.

    Parameters
    ----------
    game : Game
        The aggregative game.
    reference : EquilibriumResult
        One of its solutions (the exact solver's: a vertex of an LP).

    Raises
    ------
    NotMonotoneError
        The solution is not unique; the message names the units that can trade
        output at no cost.

    Examples
    --------
    >>> import dispatch
    >>> t = dispatch.load_scenario("seed").generators.assign(xi=0.0)
    >>> g = dispatch.load_scenario(t, a=0.0).game()
    >>> check_unique_equilibrium(g, equilibrium_of_game(g))  # one marginal unit: unique
    >>> g = dispatch.load_scenario(t.assign(beta=20.0), a=0.0).game()
    >>> check_unique_equilibrium(g, equilibrium_of_game(g))
    Traceback (most recent call last):
    ...
    dispatch.errors.NotMonotoneError: generator 'G1', field 'generators.xi': the game is not strictly monotone and its solution is not unique: 6 unit(s) with linear costs in a price-taking market (G1, G2, G3, G4, G5, G6) are inside their boxes and can trade output at no cost under the binding rows; give them distinct costs, a cost curvature xi > 0 or the market a slope a > 0
    """
    curvature = channel_curvatures(game)
    if np.all(curvature > 0):
        return
    y = np.asarray(reference.y, dtype=float).ravel()
    power, _ = criterion_scales(game)
    lo, hi = game.box.lower.ravel(), game.box.upper.ravel()
    inside = np.flatnonzero((y > lo + 1e-7 * power) & (y < hi - 1e-7 * power))
    if not inside.size:
        return
    rows = game.rows
    residual = rows.residual(y)
    active = ~rows.inequality | (residual >= -1e-7 * power)
    A = rows.matrix[np.flatnonzero(active)][:, inside]
    Z = scipy.linalg.null_space(A) if A.size else np.eye(inside.size)
    if not Z.size:
        return
    J = game.pseudo_gradient_jacobian(y)[np.ix_(inside, inside)]
    H = Z.T @ (0.5 * (J + J.T)) @ Z
    scale = max(float(np.max(np.abs(curvature))), float(np.max(rule_curvatures(game))))
    w, V = np.linalg.eigh(H)
    if w[0] > 1e-9 * scale:
        return
    free = inside[np.abs(Z @ V[:, 0]) > 1e-6]
    players = sorted({int(c) // game.n_strategy for c in free})
    names = [game.names[i] for i in players]
    shown = ", ".join(names[:8]) + (f", … ({len(names) - 8} more)" if len(names) > 8 else "")
    kind = "with linear costs in a price-taking market " if game.market is not None else ""
    raise NotMonotoneError(
        f"the game is not strictly monotone and its solution is not unique: {len(names)} "
        f"unit(s) {kind}({shown}) are inside their boxes and can trade output at no cost "
        "under the binding rows; give them distinct costs, a cost curvature xi > 0 or the "
        "market a slope a > 0",
        field="generators.xi" if game.market is not None else "formation",
        generator=names[0] if names else None,
    )  # fmt: skip


# Points iω (rad/s) near which a large loop's growing oscillations are looked for.
_OSCILLATION_SHIFTS = (0.5, 2.0, 8.0)

# Local spectra per (k, ε) beyond the gentlest α that passes the frozen-limit test.
_ALPHA_STEPS = 3

#: The share of a gain candidate's rate at rest that each active set near rest beside it
#: must decay at, for periodic messages (:func:`period_gain_score`): those sets are
#: crossed, not stayed in, and need only contract with a margin (case39 on the complete
#: graph under 4-s messages: a share of 1 takes 126 s to converge, 0.3 136 s, 0.1 110 s,
#: 0.03 107 s, 0.01 106 s; ignoring them it oscillates).
SWITCHED_RATE_SHARE = 0.1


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


def local_decay_rate(loop: ClosedLoop, reference: Any, oscillations: bool = True) -> float | None:
    """The slowest decay rate of the closed loop linearized at its equilibrium (1/s).

    The linearization is the affine piece of the equilibrium's active set
    (sparse). Up to :data:`~dispatch.options.CANDIDATE_DENSE_MAX_STATES` states
    its eigenvalues are computed densely; beyond, the modes nearest the origin by
    shift-invert ARPACK (the slow ones: the decay of a well-damped fast mode
    does not limit convergence). The conserved sums' zero modes (one per
    coupled row and aggregate) and, under a network with rotor angles, the angles'
    reference mode are left out. A failure of ARPACK gives None
    (no rate; the run decides). Beyond the dense size, modes near a few points
    up the imaginary axis bound the rate too (:func:`oscillation_abscissa`)
    unless ``oscillations`` is False.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    reference : EquilibriumResult
        Its equilibrium.
    oscillations : bool, default True
        Look for growing oscillations away from the origin (large loops only).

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
    x_star = loop.equilibrium_state(reference.y, reference.rule_multipliers)
    M = linearization(loop, x_star)  # exact for affine games, differences otherwise
    n = M.shape[0]
    conserved = loop.layout.n_rows + loop.layout.n_aggregate
    # a network loop's rotor angles shifted together: exactly zero, changes no power
    conserved += 1 if loop.layout.n_network else 0
    if n <= option("candidate_dense_max_states"):
        ev = scipy.linalg.eigvals(M.toarray())
    else:
        k = min(n - 2, conserved + 12)
        try:
            ev = spla.eigs(
                sp.csc_array(M), k=k, sigma=option("arpack_shift"), which="LM",
                return_eigenvectors=False, tol=1e-8, maxiter=50 * k, **arpack_seed(),
            )  # fmt: skip
        except (spla.ArpackNoConvergence, spla.ArpackError, RuntimeError):
            return None
    order = np.argsort(np.abs(ev))
    ev = ev[order[conserved:]]
    rate = -float(np.max(ev.real)) if ev.size else math.inf
    if oscillations and n > option("candidate_dense_max_states"):
        rate = min(rate, -oscillation_abscissa(M))
    return rate


def oscillation_abscissa(M: Any) -> float:
    """The largest real part among the modes near a few points up the imaginary axis (1/s).

    The modes near 0 miss a fast oscillation that grows (a linear-cost table of
    20 units: 0.34 ± 1.98j beside a slowest decay of 0.24 1/s). ARPACK's
    ``which="LR"`` took minutes per candidate on a 394-unit grid (the right end
    of the spectrum is a cluster near 0, where plain Krylov converges slowly);
    shift-invert at ``iω`` for ω in 0.5, 2 and 8 rad/s finds the modes nearest
    each point in a few steps. Only the modes whose residual ``‖Mv − λv‖`` is
    below ``1e-3·max(1, |λ|)`` count (on that grid a loose Ritz value far
    from its shift came out at +0.4 + 1.3j), and those within 1e-3 of 0 (the
    conserved sums, the near-origin pass's) are left out. A shift where ARPACK
    fails is skipped. Like the near-origin pass it is local and not a bound:
    the run is the check.

    Parameters
    ----------
    M : scipy.sparse array, shape (n, n)
        The linearization.

    Returns
    -------
    float
        ``max Re λ`` over the modes found; ``-inf`` when none is.

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> M = sp.diags_array([-1.0] * 50).tolil()
    >>> M[0, 1], M[1, 0], M[0, 0], M[1, 1] = 2.0, -2.0, 0.1, 0.1  # 0.1 ± 2j, growing
    >>> round(oscillation_abscissa(sp.csc_array(M)), 6)
    0.1
    """
    A = sp.csc_array(M, dtype=complex)
    n = A.shape[0]
    worst = -math.inf
    for omega in _OSCILLATION_SHIFTS:
        try:
            ev, vec = spla.eigs(A, k=min(6, n - 2), sigma=1j * omega, which="LM",
                                ncv=min(n - 1, 40), tol=1e-3, maxiter=300,
                                **arpack_seed())  # fmt: skip
        except (spla.ArpackNoConvergence, spla.ArpackError, RuntimeError):
            continue
        vec = vec / np.linalg.norm(vec, axis=0)
        residual = np.linalg.norm(A @ vec - vec * ev, axis=0)
        keep = (residual <= 1e-3 * np.maximum(1.0, np.abs(ev))) & (np.abs(ev) > 1e-3)
        if keep.any():
            worst = max(worst, float(np.max(ev[keep].real)))
    return worst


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
    # The balance row alone sets the step (line rows after it are scaled to match it).
    extra = game.rows.inequality[1:] if game.n_rows > 1 else np.ones(0, dtype=bool)
    if game.n_strategy != 1 or game.n_aggregate != 1 or not np.all(extra):
        return float(rate)
    y = np.asarray(reference.y, dtype=float).reshape(game.n_players, 1)
    power, _ = criterion_scales(game)
    lo, hi = game.box.lower.reshape(y.shape), game.box.upper.reshape(y.shape)
    interior = ((y > lo + 1e-9 * power) & (y < hi - 1e-9 * power)).ravel()
    if not interior.any():
        return float(rate)
    curvature = rule_curvatures(game)
    c_all = floored_curvatures(curvature)
    c_ref = float(curvature_reference(curvature))
    eta = np.broadcast_to(game.sigma(y), (game.n_players, 1))
    u = game.grad_eta(y, eta).reshape(-1)[interior]  # ∂∇J_i/∂η
    v = game.phi_y(y).reshape(-1)[interior]  # ∂φ_i/∂y_i
    a_row = game.rows.A[:, 0, 0][interior]
    inv_c = 1.0 / c_all[interior]
    # Woodbury on J = diag(c) + u vᵀ over the interior units.
    g = float(np.sum(a_row * inv_c * a_row))
    g -= float(np.sum(a_row * inv_c * u) * np.sum(v * inv_c * a_row)) / (
        1.0 + float(np.sum(v * inv_c * u))
    )
    if not g > 0:
        return float(rate)
    factor = game.n_players / (c_ref * g)
    cap = option("multiplier_step_max_factor")
    return float(rate * min(max(factor, 1.0 / cap), cap))


def aggregate_loop_gain(game: Game, reference: Any) -> float:
    """The aggregate's share of the normalised gradient's stiffest mode at the equilibrium.

    Under ``normalization="curvature"`` each interior unit scales its gradient by
    ``Γ_i = γ/c_i``, so ``ΓJ`` over the interior units is ``γ(I + diag(1/c) u vᵀ)``
    (``J = diag(c) + u vᵀ``, ``u = ∂∇J/∂η``, ``v = ∂φ/∂y``): its eigenvalues are γ
    and ``γ(1 + vᵀ diag(1/c) u)``. This returns ``vᵀ diag(1/c) u`` (``a·Σ_interior
    1/c_i`` for dispatch, the number of interior units when every cost is
    linear). An interior chain ``s^r + k_(r−1)s^(r−1) + … + k_1 s + G`` then sees
    ``G`` from γ (units moving against each other) to ``γ(1 + g)`` (all together,
    through the price): for order 3, stable only if ``k_1 k_2 > γ(1 + g)``. A steep
    market over many linear costs makes ``g`` large. One strategy, aggregate
    and coupled row per unit only; otherwise, or without an interior unit, 0.

    Parameters
    ----------
    game : Game
        The aggregative game.
    reference : EquilibriumResult
        Its equilibrium (the interior units).

    Returns
    -------
    float
        ``g ≥ 0`` (free of units).

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario("case30", controller=None)  # price-taking: no aggregate term
    >>> aggregate_loop_gain(s.game(), equilibrium_of_game(s.game()))
    0.0
    """
    if game.n_strategy != 1 or game.n_aggregate != 1 or game.n_rows != 1:
        return 0.0
    y = np.asarray(reference.y, dtype=float).reshape(game.n_players, 1)
    power, _ = criterion_scales(game)
    lo, hi = game.box.lower.reshape(y.shape), game.box.upper.reshape(y.shape)
    interior = ((y > lo + 1e-9 * power) & (y < hi - 1e-9 * power)).ravel()
    if not interior.any():
        return 0.0
    c_all = floored_curvatures(rule_curvatures(game))
    eta = np.broadcast_to(game.sigma(y), (game.n_players, 1))
    u = game.grad_eta(y, eta).reshape(-1)[interior]
    v = game.phi_y(y).reshape(-1)[interior]
    return max(0.0, float(np.sum(v * u / c_all[interior])))


def _chain_gain_for(gamma: float, k: float, order: int, aggregate: float) -> float:
    """The design's chain gain, raised where the aggregate mode would be (nearly) unstable.

    For order 3 the interior chain ``s³ + k s² + k s + γ(1 + g)`` needs
    ``k² > γ(1 + g)`` (Routh); with a lagging estimate, twice that still leaves it
    poorly damped (a 20-unit table of linear costs, ``g = 8``, k = 5, γ = 2:
    0.027 1/s, a 1.9 rad/s estimator–price oscillation). Below ``2γ(1 + g)`` the
    gain is raised to ``√(3γ(1 + g))`` (the best of 1.5, 2, 3 and 4 on that table
    and on a 50-unit one); otherwise, and for other orders, ``k`` is kept.
    """
    need = gamma * (1.0 + aggregate)
    if order != 3 or k * k >= 2.0 * need:
        return k
    return math.sqrt(3.0 * need)


def _segment_steps(games: Sequence[Game], references: Sequence[Any], rate: float) -> list[float]:
    """The multiplier steps to try for a designed mean rate over several segments.

    Each segment's own step (:func:`multiplier_step_for`) sizes the mean mode for
    its interior units. Smallest first (a step above a segment's own can make that
    segment's loop unstable; below it only slows it), then the geometric mean of
    the extremes and the largest (faster where few units answer, when the others
    stay stable): the spectra decide.
    """
    steps = sorted(
        {multiplier_step_for(g, ref, rate) for g, ref in zip(games, references, strict=True)}
    )
    lo, hi = steps[0], steps[-1]
    proximal = [proximal_multiplier_step(g, ref) for g, ref in zip(games, references, strict=True)]
    if all(p is not None for p in proximal):
        # an LP's slow modes are the active rows' smallest; the step is sized by the
        # largest, as large as the chains follow (docs/linear-costs.md)
        return sorted({min(proximal), lo})[::-1]  # type: ignore[type-var]
    if hi <= 1.05 * lo:
        return [lo]
    return [lo, math.sqrt(lo * hi), hi]


#: The fastest multiplier mode (1/s) an LP's step is sized for: the interior chains
#: (``s³ + k s² + k s + γ``, k = 3 to 5) follow it (pglib case39 at a = 0: stable up to
#: about 3 1/s with k = 5, γ = 2; docs/linear-costs.md).
PROXIMAL_FAST_MODE = 3.0


def proximal_multiplier_step(game: Game, reference: Any) -> float | None:
    """ρ with the fastest multiplier mode of the active rows at :data:`PROXIMAL_FAST_MODE`.

    For a game with proximal units (:func:`dispatch.control.normalize.proximal_weights`)
    and more than one row active at ``reference``; None otherwise (the balance's own
    step, :func:`multiplier_step_for`, sizes it).

    Parameters
    ----------
    game : Game
        The aggregative game.
    reference : EquilibriumResult
        Its equilibrium.

    Returns
    -------
    float or None

    Examples
    --------
    >>> import dispatch
    >>> g = dispatch.load_scenario("pglib_opf_case5_pjm").rule_game()  # linear costs, a = 0
    >>> proximal_multiplier_step(g, equilibrium_of_game(g)) > 0
    True
    >>> proximal_multiplier_step(dispatch.load_scenario().game(), None) is None
    True
    """
    curvature = channel_curvatures(game)
    if np.all(curvature > 0):
        return None
    c = rule_curvatures(game)
    s = dual_mode_curvatures(game, reference, c)
    if s.size < 2 or not s[-1] > 0:  # the balance alone: its own step sizes it
        return None
    # a mode of eigenvalue s decays at κ·s/N, κ = ρ·c_ref
    return float(PROXIMAL_FAST_MODE * game.n_players / (float(curvature_reference(c)) * s[-1]))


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


def _without_growing_oscillations(
    candidates: tuple[Gains, ...], loop_of: Callable[[int, Gains], ClosedLoop],
    references: Sequence[Any], tried: list[dict[str, Any]],
) -> tuple[Gains, ...]:  # fmt: skip
    """The ranked candidates from the first without a growing oscillation at any segment.

    Each candidate in turn gets :func:`oscillation_abscissa` at every segment's
    equilibrium, on segment k's loop ``loop_of(k, gains)`` (the one it was scored
    on); one with a mode at or right of ``−margin`` is dropped (its ``tried``
    entry gets ``oscillation_abscissa``). The candidates after the
    first that passes keep the near-origin verdict only (the run checks them).

    Raises
    ------
    GainError
        Every candidate has a growing oscillation.
    """
    for i, gains in enumerate(candidates):
        worst = -math.inf
        for k, reference in enumerate(references):
            loop = loop_of(k, gains)
            x_star = loop.equilibrium_state(reference.y, reference.rule_multipliers)
            worst = max(worst, oscillation_abscissa(linearization(loop, x_star)))
            if worst >= -option("margin"):
                break
        entry = next(t for t in tried if t["gains"] == gains.to_dict())
        entry["oscillation_abscissa"] = worst
        if entry["rate_per_s"] is not None:
            entry["rate_per_s"] = min(entry["rate_per_s"], -worst)
        if worst < -option("margin"):
            return candidates[i:]
    raise GainError(
        "no candidate gains make the linearized closed loop converge (each has a growing "
        "oscillation); give gains explicitly",
        field="controller",
    )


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
    return search_gains_for_segments([game], [channels], laplacian, target_rate)


def search_gains_for_segments(
    games: Sequence[Game], channels: Sequence[Channels], laplacian: sp.csr_array,
    target_rate: float | None = None, first_at_rest: bool = False,
    build: Callable[[int, Gains], ClosedLoop] | None = None,
) -> GainChoice:  # fmt: skip
    """Gains certified at every equilibrium a run visits: one per segment's game.

    As :func:`search_gains`, with each candidate scored by its slowest local
    decay rate over the segments' equilibria (each with its own active set), so
    that the gains taken converge locally at every one of them. The multiplier
    step ρ of a design is the smallest that :func:`multiplier_step_for` gives
    over the segments: a step sized for few interior units (most capacity on
    limits) is too large where more units are interior and makes that segment's
    loop unstable (case14 with its largest unit tripped: ρ = 3.0 decays at
    0.25 1/s before the trip and grows at 0.29 1/s after it), while the smaller
    step is only slower where fewer units answer. Games of equal limits and
    demand may repeat; each distinct one is scored once.

    Parameters
    ----------
    games : sequence of Game
        Each segment's game (the first is the start's).
    channels : sequence of Channels
        Each segment's wrapped plants (same units and order).
    laplacian : scipy.sparse.csr_array
        Laplacian of the communication digraph (N × N).
    target_rate : float, optional
        Slowest decay rate asked at every segment's equilibrium, in 1/s.
    first_at_rest : bool, default False
        The run starts at rest at the first game's equilibrium (a steady start):
        there its loop must be stable, but its rate does not rank the candidates
        (nothing has to decay there).
    build : callable, optional
        ``build(k, gains)``: segment k's closed loop under candidate gains, when it is
        not the paper's loop of the game and channels (a set-point wrapping under its
        network, whose droop plants and swing modes the candidates must damp too);
        candidates take the wrapping of ``build(0, Gains(order=r))``.

    Returns
    -------
    GainChoice
        Its ``report`` is the first segment's; each ``tried`` entry adds
        ``segment_rates_per_s`` (one per distinct segment, in order).

    Raises
    ------
    NotMonotoneError
        A segment's game has more than one solution (:func:`check_unique_equilibrium`).
    GainError
        No candidate converges locally at every segment's equilibrium.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.market.game import dispatch_game
    >>> s = dispatch.load_scenario("case14", controller=None)
    >>> g = s.generators
    >>> p_min, p_max = g.p_min.to_numpy().copy(), g.p_max.to_numpy().copy()
    >>> p_min[0] = p_max[0] = 0.0  # G1, the largest unit, tripped
    >>> tripped = dispatch_game(s.market_model(), p_min, p_max, g.d.to_numpy())
    >>> choice = search_gains_for_segments([s.game(), tripped], [s.channels()] * 2,
    ...                                    s.digraph().laplacian)
    >>> min(choice.tried[-1]["segment_rates_per_s"]) > 0
    True
    """
    if not games or len(games) != len(channels):
        raise GainError(
            f"{len(games)} games for {len(channels)} sets of plants", field="controller"
        )
    order = channels[0].order
    references = [equilibrium_of_game(game) for game in games]
    for game, reference in zip(games, references, strict=True):
        check_unique_equilibrium(game, reference)
    lam = (
        scipy.linalg.eigvals(laplacian.toarray())
        if laplacian.shape[0] <= option("dense_max_states")
        else np.zeros(0, dtype=complex)  # too large for a dense spectrum: the test is skipped
    )
    tried: list[dict[str, Any]] = []
    scored: list[tuple[float, int, Gains]] = []
    deferred: list[Gains] = []

    def loop_of(k: int, gains: Gains) -> ClosedLoop:
        if build is None:
            return closed_loop(games[k], channels[k], laplacian, gains)
        return build(k, gains)

    probe = Gains(order=order, k=(1.0,) * (order - 1))
    kind = {} if build is None else {"wrapping": build(0, probe).gains.wrapping}
    # A large loop's candidates are scored by their modes near 0 alone; the ranked ones
    # are then checked for growing oscillations in turn (a few seconds each there).
    large = loop_of(0, Gains(order=order)).layout.size > option("candidate_dense_max_states")

    def score(gains: Gains, frozen: float) -> float | None:
        rates = []
        for k, reference in enumerate(references):
            rates.append(local_decay_rate(loop_of(k, gains), reference, oscillations=not large))
            if rates[-1] is None or rates[-1] <= option("margin"):
                break  # this candidate is out: the other segments need not be scored
        ranked = rates[1:] if (first_at_rest and len(rates) == len(games) > 1) else rates
        rate = None if any(r is None for r in rates) else min(ranked)  # type: ignore[type-var]
        if rate is not None and min(rates) <= option("margin"):  # type: ignore[type-var]
            rate = min(rates)  # type: ignore[type-var]
        tried.append({"gains": gains.to_dict(), "rate_per_s": rate,
                      "frozen_limit_abscissa": frozen, "segment_rates_per_s": rates})  # fmt: skip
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
    aggregate = max(aggregate_loop_gain(g, ref) for g, ref in zip(games, references, strict=True))
    designs = [(gamma, _chain_gain_for(gamma, k, order, aggregate), rho)
               for gamma, k, mean_rate in option("candidate_design")
               for rho in _segment_steps(games, references, mean_rate)]  # fmt: skip
    designs = list(dict.fromkeys(designs))  # raised gains may coincide
    for gamma, k, rho in designs:
        for epsilon in option("candidate_epsilon"):
            steps, prev = 0, -math.inf
            for alpha in option("candidate_alpha"):
                gains = Gains(order=order, k=(k,) * (order - 1), consensus_gain=alpha,
                              epsilon=epsilon, gradient_gain=gamma, multiplier_step=rho,
                              **kind)  # fmt: skip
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
    if large:
        candidates = _without_growing_oscillations(candidates, loop_of, references, tried)
    chosen = candidates[0]
    loop = loop_of(0, chosen)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, references[0]))
    return GainChoice(chosen, report, tried, candidates)


def segment_certificate(choice: GainChoice, search_wall_time_s: float) -> dict[str, Any]:
    """What a run's automatic gains rest on, segment by segment (JSON-able).

    Parameters
    ----------
    choice : GainChoice
        A choice of :func:`search_gains_for_segments`.
    search_wall_time_s : float
        The search's wall time (s).

    Returns
    -------
    dict
        ``basis`` (the report's basis), ``segment_rates_per_s`` (the chosen
        gains' slowest local decay rate at each distinct segment's equilibrium,
        1/s: positive at every one), ``candidates_scored`` and
        ``search_wall_time_s``.

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario("seed", controller=None)
    >>> choice = search_gains_for_segments([s.game()], [s.channels()], s.digraph().laplacian)
    >>> body = segment_certificate(choice, 0.0)
    >>> body["basis"] == [BASIS_LOCAL], all(r > 0 for r in body["segment_rates_per_s"])
    (True, True)
    """
    chosen = choice.gains.to_dict()
    rates = next((t.get("segment_rates_per_s") for t in choice.tried if t["gains"] == chosen), None)
    return {
        "basis": list(choice.basis),
        "segment_rates_per_s": [float(r) for r in rates] if rates else [],
        "candidates_scored": sum(t["rate_per_s"] is not None for t in choice.tried),
        "search_wall_time_s": float(search_wall_time_s),
    }


def near_rest_active_sets(loop: ClosedLoop, x_star: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The active set at rest and those a trajectory can switch to near rest.

    ``"rest"``: the rest state's own. Then, for each inequality row (a monitored line,
    :mod:`dispatch.market.linerows`: within :data:`~dispatch.market.linerows.MONITOR_MARGIN`
    of its rating at an equilibrium), ``"row k"``: every agent's dual of that row switched
    over (freed when the row has slack at rest, so that the line binds; clipped when it
    binds). The boxes likewise: each channel clipped at rest whose projection's argument is
    within that margin of its box's width from the bound, freed alone (``"unit NAME"``,
    the unit inside its box), and all of them at once (``"boxes"``). A run from elsewhere
    passes through these sets on its way to rest, while the linearization at rest sees
    only the first: on case39 under 4-s messages the line row 2–3 has slack at rest, and a
    unit's dual of it rising above zero makes the held loop unstable there. A free channel
    clipped is not among them (its unit at a limit: every unit there leaves nothing to
    feed the balance back, :func:`frozen_limit_abscissa`).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its rest state.

    Returns
    -------
    list of (str, numpy.ndarray)
        Each set's label and its active set (:meth:`ClosedLoop.active_set`'s form); sets
        equal to an earlier one are left out.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.control.start import steady_start
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario("pglib_opf_case5_pjm"))
    >>> x = steady_start(loop, equilibrium_of_game(loop.game))
    >>> [label for label, _ in near_rest_active_sets(loop, x)]  # G4 rests at 0 MW, barely
    ['rest', 'row 1', 'unit G4@bus4']
    """
    rest = loop.active_set(x_star)
    out = [("rest", rest)]
    C = loop.layout.n_channels
    rows = np.flatnonzero(loop.game.rows.inequality)
    for j, k in enumerate(rows):
        at = C + np.arange(loop.layout.n_players) * rows.size + j  # each agent's dual of k
        switched = rest.copy()
        switched[at] = np.where(rest[at] == 0, -1, 0)
        out.append((f"row {int(k)}", switched))
    lo, hi = loop.game.box.lower.ravel(), loop.game.box.upper.ravel()
    arg = loop.projection_argument(x_star)[:C]
    beyond = np.where(rest[:C] < 0, lo - arg, np.where(rest[:C] > 0, arg - hi, np.inf))
    near = np.flatnonzero(beyond <= MONITOR_MARGIN * (hi - lo))
    for c in near:
        freed = rest.copy()
        freed[c] = 0
        out.append((f"unit {loop.game.names[int(c) // loop.game.n_strategy]}", freed))
    if near.size > 1:
        freed = rest.copy()
        freed[near] = 0
        out.append(("boxes", freed))
    seen: list[np.ndarray] = []
    unique = []
    for label, active in out:
        if not any(np.array_equal(active, s) for s in seen):
            seen.append(active)
            unique.append((label, active))
    return unique


def period_gain_score(
    loop: ClosedLoop, x_star: np.ndarray, period_s: float, floor: float = -math.inf
) -> tuple[float, dict[str, float]]:
    """A gain candidate's score for periodic messages: its rate at rest, if the sets beside hold.

    :func:`~dispatch.control.sampled.sampled_rate` at ``period_s`` on each set of
    :func:`near_rest_active_sets`, the rest set first. The score is the rest set's rate,
    or :data:`SWITCHED_RATE_SHARE`'s multiple of a set beside whose rate is below that
    share of it: the trajectory ends on the rest set, whose rate sets the time to
    converge, but it crosses the sets beside on its way, and where one of them grows it
    is thrown back out each time (case39 on the complete graph under 4-s messages: the
    fastest map at rest grows once a unit's dual of the line row 2–3 rises above zero,
    and the run from the table's outputs settles into an oscillation through that set).
    The sets after the first are skipped once the score is at or below ``floor`` (a
    candidate scored against a better one is out whatever the others give).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its rest state.
    period_s : float
        The communication period (s).
    floor : float, default -inf
        Stop once the score is at or below this (1/s).

    Returns
    -------
    (float, dict)
        The score (1/s; negative: some set's map grows) and the rate of each set
        scored, by its label (NaN counts as −inf).

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.control.start import steady_start
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario("pglib_opf_case5_pjm"))
    >>> x = steady_start(loop, equilibrium_of_game(loop.game))
    >>> score, rates = period_gain_score(loop, x, 0.001)
    >>> list(rates), score == rates["rest"] == sampled_rate(loop, x, 0.001)
    (['rest', 'row 1', 'unit G4@bus4'], True)
    """
    score, rates = math.inf, {}
    for label, active in near_rest_active_sets(loop, x_star):
        rate = sampled_rate(loop, x_star, period_s, active)
        rates[label] = rate = -math.inf if math.isnan(rate) else rate
        score = min(score, rate if label == "rest" else rate / SWITCHED_RATE_SHARE)
        if score <= floor:
            break
    return score, rates
