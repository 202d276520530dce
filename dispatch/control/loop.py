"""Closed-loop assembly: the wrapped plants as channels, the rule, the graph.

The stability report, the automatic gains and the simulation all start from a
:class:`~dispatch.control.rule.ClosedLoop` built here from the game, the
channels and the Laplacian, so none of them needs another.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

from dispatch.control.normalize import criterion_scales
from dispatch.control.rule import Channels, ClosedLoop, Gains
from dispatch.errors import DispatchError, GainError
from dispatch.market.game import Game
from dispatch.model.agent import AgentBatch

__all__ = [
    "PLANTS",
    "agent_channels",
    "closed_loop",
    "convergence_check",
    "integrator_channels",
    "typical_state",
]

#: ``"physical"``: the wrapped plant models; ``"chain"``: bare integrator chains.
PLANTS = ("physical", "chain")


def agent_channels(agents: AgentBatch, demand_mw: np.ndarray, plant: str = "physical") -> Channels:
    """One channel per unit: its wrapped plant, or a bare integrator chain from the same ξ.

    Parameters
    ----------
    agents : AgentBatch
        The wrapped units (:func:`dispatch.model.agent.wrap_table`).
    demand_mw : numpy.ndarray, shape (N,)
        Each unit's local demand (it enters the chain coordinates).
    plant : {"physical", "chain"}
        ``"physical"``: each unit's model under exact linearization;
        ``"chain"``: integrator chains of the same order starting at the same
        ``ξ`` (the paper's agents), for checking that the wrapping is exact.

    Returns
    -------
    Channels

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario()
    >>> agent_channels(s.agents(), s.generators["d"].to_numpy()).order
    3
    """
    demand = np.asarray(demand_mw, dtype=float)
    if plant == "chain":
        return Channels.integrator_chains(agents.order, agents.chain_coordinates(agents.x0, demand))
    if plant != "physical":
        raise DispatchError(f"unknown plant {plant!r}; use physical or chain", field="plant")
    return Channels.from_agents(agents, demand)


def integrator_channels(y0: np.ndarray, order: int = 2) -> Channels:
    """Integrator chains of ``order`` starting at rest at the strategies ``y0``.

    Parameters
    ----------
    y0 : numpy.ndarray
        Initial strategies, any shape (flattened: one channel per coordinate).
    order : int, default 2
        Chain length r.

    Returns
    -------
    Channels

    Examples
    --------
    >>> integrator_channels(np.zeros((5, 2))).n_channels
    10
    """
    y = np.asarray(y0, dtype=float).ravel()
    xi0 = np.zeros((y.size, order))
    xi0[:, 0] = y
    return Channels.integrator_chains(order, xi0)


def closed_loop(game: Game, channels: Channels, laplacian: sp.csr_array, gains: Gains) -> ClosedLoop:
    """The closed loop of a game, its channels and a graph under given gains.

    Parameters
    ----------
    game : Game
        The aggregative game.
    channels : Channels
        One channel per strategy coordinate.
    laplacian : scipy.sparse.csr_array
        Laplacian of the communication digraph.
    gains : Gains
        The rule's gains; their order must be the channels'.

    Returns
    -------
    ClosedLoop

    Raises
    ------
    GainError
        The gains' order differs from the channels'.

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario()
    >>> closed_loop(s.game(), s.channels(), s.digraph().laplacian, Gains()).layout.size
    48
    """
    if channels.order != gains.order:
        raise GainError(
            f"the units' models have order r = {channels.order} (relative degree plus "
            f"load-reference motor) but the controller asks for order {gains.order}",
            field="controller.order",
        )
    return ClosedLoop(game, channels, laplacian, gains)


def typical_state(loop: ClosedLoop, y_star: np.ndarray, mu_star: np.ndarray) -> np.ndarray:
    """Typical magnitude of every state: the initial plant states and the rule's at equilibrium.

    Integrators scale their absolute tolerances with it.

    Parameters
    ----------
    loop : ClosedLoop
        The closed loop.
    y_star : numpy.ndarray, shape (N, n)
        Equilibrium strategies.
    mu_star : numpy.ndarray, shape (l,)
        Equilibrium multiplier.

    Returns
    -------
    numpy.ndarray, shape (loop.layout.size,)
    """
    lay, rows = loop.layout, loop.game.rows
    x_ref = loop.initial_state().copy()
    x_ref[lay.mu] = np.abs(np.broadcast_to(mu_star, (lay.n_players, lay.n_rows))).ravel()
    x_ref[lay.z] = np.abs(np.einsum("iln,in->il", rows.A, y_star) - rows.d).ravel()
    sigma = np.abs(loop.game.sigma(y_star))
    x_ref[lay.eta] = np.broadcast_to(sigma, (lay.n_players, lay.n_aggregate)).ravel()
    x_ref[lay.w] = x_ref[lay.eta]
    return x_ref


def convergence_check(
    loop: ClosedLoop, y_star: np.ndarray, mu_star: np.ndarray, tolerance: float
) -> Callable[[np.ndarray, np.ndarray], int | None]:
    """A stop test: the first state within ``0.1·tolerance`` of the equilibrium.

    Outputs and the coupled-constraint residual relative to the largest unit,
    multipliers relative to ``c_ref`` times it
    (:func:`~dispatch.control.normalize.criterion_scales`), must all be that
    close; the margin of 10 leaves room for the last samples.

    Parameters
    ----------
    loop : ClosedLoop
        The closed loop.
    y_star : numpy.ndarray
        Equilibrium strategies.
    mu_star : numpy.ndarray
        Equilibrium multiplier.
    tolerance : float
        The run's convergence tolerance (relative).

    Returns
    -------
    callable
        ``check(t, X) -> index or None`` over states ``X`` of shape (k, size).
    """
    power, price = criterion_scales(loop.game)
    lay, rows = loop.layout, loop.game.rows
    C1 = loop.channels.C
    lo, hi = loop._lo, loop._hi
    N, n, l = lay.n_players, loop.game.n_strategy, lay.n_rows
    y_flat = np.asarray(y_star).ravel()
    mu = np.atleast_1d(mu_star)

    def check(t: np.ndarray, X: np.ndarray) -> int | None:
        plant_x = X[:, lay.plant].reshape(X.shape[0], lay.n_channels, lay.n_states)
        y = np.clip(np.einsum("ck,tck->tc", C1, plant_x), lo, hi)
        m = X[:, lay.mu].reshape(X.shape[0], N, l)
        balance = np.einsum("iln,tin->tl", rows.A, y.reshape(-1, N, n)) - rows.rhs
        ok = (
            (np.max(np.abs(y - y_flat), axis=1) <= 0.1 * tolerance * power)
            & (np.max(np.abs(m - mu), axis=(1, 2)) <= 0.1 * tolerance * price)
            & (np.max(np.abs(balance), axis=1) <= 0.1 * tolerance * power)
        )
        return int(np.argmax(ok)) if ok.any() else None

    return check
