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

from dispatch.control.loop import closed_loop
from dispatch.control.rule import Channels, Gains
from dispatch.control.stability import StabilityReport, stability_report_for_loop
from dispatch.errors import GainError
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.market.game import Game
from dispatch.options import (
    CANDIDATE_ALPHA,
    CANDIDATE_EPSILON,
    CANDIDATE_K,
    DENSE_MAX_STATES,
    TARGET_RATE,
)

__all__ = ["TARGET_RATE", "GainChoice", "frozen_limit_abscissa", "search_gains"]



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
    limits, is left out.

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


# Full reports per (k, ε) beyond the gentlest α that passes the frozen-limit test.
_ALPHA_STEPS = 3


@dataclass(frozen=True)
class GainChoice:
    """The automatic gains and the candidates tried.

    Attributes
    ----------
    gains : Gains
        The gains taken.
    report : StabilityReport
        Their stability report.
    tried : list of dict
        Every candidate in the order tried: its ``gains`` (as a dict), its
        ``rate_per_s`` (slowest linearized decay rate, 1/s; None when the
        frozen-limit test ruled it out before a report) and its
        ``frozen_limit_abscissa`` (1/s).
    """

    gains: Gains
    report: StabilityReport
    tried: list[dict[str, Any]]


def search_gains(
    game: Game, channels: Channels, laplacian: sp.csr_array, target_rate: float = TARGET_RATE
) -> GainChoice:
    """Gains whose linearized closed loop decays at ``target_rate`` (1/s) or faster.

    Candidates run from gentle to stiff: for each chain gain k (3, 5, 10; a
    better damped chain) and estimator time scale ε (0.1, 0.03, 0.01; a faster
    estimator), the consensus gains α from 1 to 3000 that pass the frozen-limit
    test are tried, the gentlest three of them. The frozen-limit test
    (:func:`frozen_limit_abscissa`) asks the closed loop with every unit on a
    limit to decay at ``target_rate`` too: weakly connected digraphs (a directed
    ring of 30 units has ``λ2 ≈ 0.02``) need α of order N there. Of the
    candidates that pass it, the first whose stability report says
    ``"converges"`` with a slowest decay rate of at least ``target_rate`` is
    taken, else the fastest converging one (some tables cannot reach the
    target: with many interior units and a steep price ``a`` the multiplier's
    mean mode decays at about ``1/(N·a)`` whatever the gains). Only when no
    candidate passes the test are the others considered.

    The stability report linearizes at the equilibrium, so it certifies local
    convergence only: from far away the trajectory crosses other active sets
    of the projections (the frozen-limit test covers the extreme one of them
    all clipped, not every mixture), and the simulation itself is the check of
    global convergence.

    Parameters
    ----------
    game : Game
        The aggregative game.
    channels : Channels
        The wrapped plants; their order fixes the gains' order.
    laplacian : scipy.sparse.csr_array
        Laplacian of the communication digraph (N × N).
    target_rate : float, default ``TARGET_RATE``
        Slowest decay rate asked of the linearized closed loop, in 1/s.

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
    >>> choice.report.converges
    True
    """
    order = channels.order
    reference = None
    lam = (
        scipy.linalg.eigvals(laplacian.toarray())
        if laplacian.shape[0] <= DENSE_MAX_STATES
        else np.zeros(0, dtype=complex)  # too large for a dense spectrum: the test is skipped
    )
    tried: list[dict[str, Any]] = []
    best: tuple[float, Gains, StabilityReport] | None = None
    fallback: tuple[float, Gains, StabilityReport] | None = None
    deferred: list[Gains] = []
    previous_best = -math.inf
    for k in CANDIDATE_K:
        for epsilon in CANDIDATE_EPSILON:
            steps = 0
            for alpha in CANDIDATE_ALPHA:
                gains = Gains(order, (k,) * (order - 1), alpha, epsilon, "transpose")
                frozen = frozen_limit_abscissa(lam, gains)
                if frozen > -target_rate:
                    tried.append({"gains": gains.to_dict(), "rate_per_s": None,
                                  "frozen_limit_abscissa": frozen})  # fmt: skip
                    if alpha <= 10.0:
                        deferred.append(gains)
                    continue
                loop = closed_loop(game, channels, laplacian, gains)
                if reference is None:
                    reference = equilibrium_of_game(loop.game)
                report = stability_report_for_loop(loop, reference)
                rate = report.slowest_decay_rate
                tried.append({"gains": gains.to_dict(), "rate_per_s": rate,
                              "frozen_limit_abscissa": frozen})  # fmt: skip
                # A stiffer candidate replaces a gentler one only for a clear gain.
                if report.converges and (best is None or rate > 1.05 * best[0]):
                    best = (rate, gains, report)
                if report.converges and rate >= target_rate:
                    return GainChoice(gains, report, tried)
                steps += 1
                if steps >= _ALPHA_STEPS:
                    break
        # A stiffer chain that gains nothing is not worth trying further.
        if best is not None and best[0] <= 1.05 * previous_best:
            break
        previous_best = best[0] if best is not None else previous_best
    if best is None:
        # No candidate passes the frozen-limit test and converges: fall back to the
        # local verdict alone for the gentle candidates.
        for gains in deferred:
            loop = closed_loop(game, channels, laplacian, gains)
            if reference is None:
                reference = equilibrium_of_game(loop.game)
            report = stability_report_for_loop(loop, reference)
            tried.append({"gains": gains.to_dict(), "rate_per_s": report.slowest_decay_rate,
                          "frozen_limit_abscissa": frozen_limit_abscissa(lam, gains)})  # fmt: skip
            if report.converges and (fallback is None or report.slowest_decay_rate > fallback[0]):
                fallback = (report.slowest_decay_rate, gains, report)
        best = fallback
    if best is None:
        raise GainError(
            "no candidate gains make the linearized closed loop converge; give gains explicitly",
            field="controller",
        )
    return GainChoice(best[1], best[2], tried)
