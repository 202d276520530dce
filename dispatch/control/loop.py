"""Closed-loop assembly: the wrapped plants as channels, the rule, the graph.

The stability report, the automatic gains and the simulation all start from a
:class:`~dispatch.control.rule.ClosedLoop` built here from the game, the
channels and the Laplacian, so none of them needs another.

Why one module: the network loop's corrections (the swing model, trips, the measured
balance of unannounced load changes, the governors' limits) all rewrite the same rows
of the same split and right-hand side, and must stay consistent with each other and
with the rest state; apart, each would have to re-derive the others' rows.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from dispatch.cache import BoundedCache
from dispatch.control.normalize import criterion_scales
from dispatch.control.rule import (
    DENSE_SPLIT_MAX_STATES,
    AffineSplit,
    Channels,
    ClosedLoop,
    Gains,
    StateLayout,
)
from dispatch.errors import DispatchError, GainError, ModelError
from dispatch.market.game import Game
from dispatch.model.agent import ZERO_REAL_MAX, AgentBatch
from dispatch.model.network import OUT_OF_SERVICE_RATE_PER_S, NetworkBlock

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "PLANTS",
    "NetworkLoop",
    "agent_channels",
    "closed_loop",
    "convergence_check",
    "integrator_channels",
    "typical_state",
    "under_frequency_check",
    "under_frequency_threshold_hz",
]

#: Under-frequency protection acts this far below nominal by default (Hz): 49.0 on 50 Hz.
UNDER_FREQUENCY_MARGIN_HZ = 1.0

#: Loops up to this size check their zero dynamics with the network when built (dense).
ZERO_DYNAMICS_MAX_STATES = 2000

#: ``"physical"``: the wrapped plant models; ``"chain"``: bare integrator chains.
PLANTS = ("physical", "chain")

# By content, for loops that differ only in their affine terms (a new price intercept):
# the network's A0 on a shared base A0, and the zero dynamics' eigenvalues.
_NETWORK_A0: BoundedCache[tuple[sp.csr_array, sp.csr_array]] = BoundedCache(8, name="network A0")
_ZERO_DYNAMICS: BoundedCache[np.ndarray] = BoundedCache(8, name="zero dynamics")


def _digest(*arrays: np.ndarray) -> bytes:
    """A digest of the arrays' dtypes, shapes and bytes."""
    h = hashlib.blake2b(digest_size=20)
    for v in arrays:
        a = np.ascontiguousarray(v)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.digest()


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


def closed_loop(
    game: Game,
    channels: Channels,
    laplacian: sp.csr_array,
    gains: Gains,
    network: NetworkBlock | None = None,
    announced: bool = True,
) -> ClosedLoop:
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
    network : NetworkBlock, optional
        The network swing model (:mod:`dispatch.model.network`); None or
        ``"paper"``: each unit's own swing equation, the loop as it is.
    announced : bool, default True
        Whether the units are told their local demand (the rule's balance term
        ``y_i − d_i``); False: each unit uses the electrical power it measures at its
        terminals instead (:class:`NetworkLoop`). Under ``"paper"`` a unit's terminal
        power is its own local demand, so the two are the same loop.

    Returns
    -------
    ClosedLoop
        A :class:`NetworkLoop` under a ``"single-area"`` or ``"dc"`` network. With
        ``gains.rule == "off"`` the load-reference motors get no command (``B = 0``):
        the plants' own response, droop included, is all that acts.

    Raises
    ------
    GainError
        The gains' order differs from the channels'.
    ModelError
        A network model on channels without a speed state.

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
    if gains.rule == "off":
        channels = dataclasses.replace(channels, B=np.zeros_like(channels.B))
    if (
        gains.wrapping == "set-point"
        and "omega" in channels.state_names
        and (network is None or network.model == "paper")
    ):
        # each unit's own swing settles at its own imbalance, and its droop would hold
        # the unit off the equilibrium by that much
        raise ModelError(
            "the set-point wrapping needs units that share one frequency (network "
            "'single-area' or 'dc'); under 'paper' each unit's droop answers its own "
            "imbalance and keeps it off the equilibrium",
            field="controller.wrapping",
        )
    if network is None or network.model == "paper":
        return ClosedLoop(game, channels, laplacian, gains)
    return NetworkLoop(game, channels, laplacian, gains, network, announced)


class NetworkLoop(ClosedLoop):
    """A closed loop whose rotor speeds follow a network model instead of each unit's own.

    The physics replaces channel c's ``ω'`` by ``ω'_net = ω'_paper + δ_c(x)``, with
    ``δ_c`` affine in the whole state. The unit's linearizing feedback cancels how
    ``ω'`` enters ``ξ_r'`` (``h_c = C A^(r−1) e_ω``; the unit measures its own speed
    and power, so this stays local): ``v = (ν − f_x x − f_d d − h_c δ_c)/g``. So the
    closed-loop rows of channel c gain ``(e_ω − (B_c/g_c) h_c)·δ_c(x)`` and nothing
    else changes: the chains ``ξ^(r) = ν`` and hence the strategies and multipliers
    are those of the paper's model; only the zero dynamics (the speeds, and on
    ``"dc"`` the rotor angles appended to the state) differ. This is a correction of
    the rule's ``rhs`` and ``affine_split``, kept apart from the rule's code.

    Parameters
    ----------
    game, channels, laplacian, gains
        As :class:`~dispatch.control.rule.ClosedLoop`.
    network : NetworkBlock
        A ``"single-area"`` or ``"dc"`` model of the same units.
    announced : bool, default True
        False: the balance row of each unit's multiplier reads ``y_i − P_e,i`` with
        ``P_e,i`` the electrical power the unit measures at its terminals
        (:meth:`NetworkBlock.terminal_power_mw`, affine in the state) instead of the
        announced ``y_i − d_i``: a load change the units are not told about reaches
        the rule through what each of them measures (``docs/primary-response.md``).

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> gains = {"order": 3, "k": [3, 3], "consensus_gain": 1, "epsilon": 0.1}
    >>> loop = build_closed_loop(dispatch.load_scenario("case14", controller=gains))
    >>> loop.network.model, loop.layout.n_network
    ('dc', 5)
    """

    def __init__(
        self, game: Game, channels: Channels, laplacian: sp.csr_array, gains: Gains,
        network: NetworkBlock, announced: bool = True,
    ):  # fmt: skip
        super().__init__(game, channels, laplacian, gains)
        self.announced = bool(announced)
        if "omega" not in channels.state_names:
            raise ModelError(
                f"the network model {network.model!r} needs plants with a speed state "
                f"(these have {', '.join(channels.state_names)})", field="network.model",
            )  # fmt: skip
        if game.n_strategy != 1 or network.n_units != game.n_players:
            raise ModelError(
                f"the network model has {network.n_units} units for {game.n_players} players "
                f"of dimension {game.n_strategy}", field="network.model",
            )  # fmt: skip
        self.network = network
        self._iw = channels.state_names.index("omega")
        self.saturates = network.plant_limits is not None
        if self.saturates and gains.wrapping != "set-point":
            raise ModelError(
                "valve and ramp limits act on the plant, which the paper's exact "
                "linearization cancels: they need 'wrapping': 'set-point'",
                field="controller.wrapping",
            )  # fmt: skip
        r = channels.order
        early = np.flatnonzero(np.any(channels.T[:, : r - 1, self._iw] != 0.0, axis=1))
        if early.size:
            raise ModelError(
                "the speed enters the chain before its last coordinate, so the feedback "
                "cannot cancel a network's coupling", field="network.model",
                generator=game.names[int(early[0])],
            )  # fmt: skip
        self._h = channels.T[:, r - 1, self._iw]
        bg = channels.B / channels.g[:, None]
        k = -bg * self._h[:, None]
        k[:, self._iw] += 1.0
        self._k = k  # (C, nx): where δ_c enters channel c's closed-loop rows
        lay = self.layout
        self.layout = StateLayout(
            lay.n_channels, lay.n_states, lay.n_players, lay.n_rows, lay.n_aggregate,
            network.n_states, lay.n_anchor,
        )  # fmt: skip
        # Under exact linearization the speeds are zero dynamics and are checked here;
        # with the droop left to the plant, or no rule, the loop's own eigenvalues
        # (the stability report) are what decide.
        exact = gains.wrapping == "paper" and gains.rule == "on"
        if exact and game.affine and self.layout.size <= ZERO_DYNAMICS_MAX_STATES:
            zeros = self.zero_dynamics()
            zeros = zeros[np.argsort(-zeros.real, kind="stable")]
            # the dc angle reference mode is exactly zero and harmless (no power changes)
            zeros = zeros[1:] if network.model == "dc" else zeros
            if zeros.size and zeros[0].real >= ZERO_REAL_MAX:
                raise ModelError(
                    f"the zero dynamics under the {network.model!r} network are not stable "
                    f"(eigenvalue {complex(zeros[0]):.4g})", field="network.model",
                )  # fmt: skip

    def initial_state(self) -> np.ndarray:
        """As the paper's loop; on ``"dc"`` the rotor angles of the initial power flow."""
        x = super().initial_state()
        if self.network.n_states:
            p0 = np.einsum("ck,ck->c", self.channels.C, self.channels.x0)
            x[self.layout.network] = self.network.initial_angles(p0)
        return x

    def enter(self, x: np.ndarray) -> np.ndarray:
        """The state reached, with every tripped unit's plant (and dc angle) at zero.

        A trip is an instant step: the unit's mechanical power, its output and its
        load reference leave at once (not through the lags), and so does its
        strategy; the loop holds them there (no input reaches a tripped plant once its
        chain is at zero inside its box ``[0, 0]``, and nothing drives its speed).

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            The state at the end of the previous segment.

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        out = self.network.live
        if out.all():
            return x
        lay = self.layout
        x = np.array(x, dtype=float, copy=True)
        plant = x[lay.plant].reshape(lay.n_channels, lay.n_states)
        plant[~out] = 0.0
        x[lay.plant] = plant.ravel()
        if lay.n_network:
            x[lay.network.start + np.flatnonzero(~out)] = 0.0
        return x

    def split(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The blocks of :meth:`ClosedLoop.split` and, on ``"dc"``, ``"network"`` (…, N).

        Parameters
        ----------
        x : numpy.ndarray, shape (..., size)
            One state or a stack of states.

        Returns
        -------
        dict of str to numpy.ndarray
        """
        parts = super().split(x)
        if self.layout.n_network:
            parts["network"] = x[..., self.layout.network]
        return parts

    def _delta(self, x: np.ndarray) -> np.ndarray:
        """``δ_c(x) = ω'_net − ω'_paper`` for every channel, shape (C,)."""
        ch, lay = self.channels, self.layout
        plant = x[lay.plant].reshape(lay.n_channels, lay.n_states)
        p = np.einsum("ck,ck->c", ch.C, plant)
        omega = plant[:, self._iw]
        angles = x[lay.network] if lay.n_network else None
        paper = np.einsum("ck,ck->c", ch.A[:, self._iw, :], plant) + ch.E[:, self._iw] * ch.dist
        return self.network.omega_rate(p, omega, angles) - paper

    @property
    def _ixe(self) -> int:
        return self.channels.state_names.index("X_e")

    def limits_binding(self, time_s: np.ndarray, states: np.ndarray) -> pd.DataFrame | None:
        """When the governors' valve and ramp limits bind over a run (None: no limits).

        Parameters
        ----------
        time_s : numpy.ndarray, shape (T,)
            Sample times (s).
        states : numpy.ndarray, shape (T, size)
            The states at those times.

        Returns
        -------
        pandas.DataFrame or None
            As :meth:`dispatch.model.limits.PlantLimits.binding`: which unit, which
            limit, from when to when.
        """
        limits = self.network.plant_limits
        if limits is None:
            return None
        lay = self.layout
        plant = states[:, lay.plant].reshape(len(states), lay.n_channels, lay.n_states)
        # the valve's own row (its lag, the droop, the load reference): no input, no demand
        rate = np.einsum("ck,tck->tc", self.channels.A[:, self._ixe, :], plant)
        return limits.binding(time_s, plant[:, :, self._ixe], rate)

    def _balance_rows(self) -> np.ndarray:
        """Each player's balance multiplier in the state (row 0 of its coupled rows)."""
        return self.layout.mu.start + np.arange(self.layout.n_players) * self.layout.n_rows

    def terminal_power_mw(self, x: np.ndarray) -> np.ndarray:
        """Each unit's electrical output as it measures it (MW), shape (N,)
        (:meth:`NetworkBlock.terminal_power_mw` at the state ``x``).

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            The closed-loop state.

        Returns
        -------
        numpy.ndarray, shape (N,)
        """
        ch, lay = self.channels, self.layout
        plant = x[lay.plant].reshape(lay.n_channels, lay.n_states)
        p = np.einsum("ck,ck->c", ch.C, plant)
        angles = x[lay.network] if lay.n_network else None
        return self.network.terminal_power_mw(p, plant[:, self._iw], angles)

    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        """``dx/dt`` of the paper's loop corrected by the network (and ``δ' = ω``).

        Parameters
        ----------
        t : float
            Time in seconds (not used).
        x : numpy.ndarray, shape (size,)
            The closed-loop state.

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        lay = self.layout
        out = super().rhs(t, x)
        out[lay.plant] += (self._k * self._delta(x)[:, None]).ravel()
        limits = self.network.plant_limits
        if limits is not None:  # the valve's stops and its rate limit, in the plant itself
            ixe = lay.plant.start + np.arange(lay.n_channels) * lay.n_states + self._ixe
            out[ixe] = limits.valve_rate(x[ixe], out[ixe])
        if not self.announced:  # the measured terminal power replaces the announced demand
            rows = self._balance_rows()
            out[rows] += self.multiplier_gain * (self.game.rows.d[:, 0] - self.terminal_power_mw(x))
        if lay.n_network:
            live = self.network.live
            omega = x[lay.plant].reshape(lay.n_channels, lay.n_states)[:, self._iw]
            out[lay.network] = np.where(live, omega, -OUT_OF_SERVICE_RATE_PER_S * x[lay.network])
        return out

    @cached_property
    def affine_split(self) -> AffineSplit:
        """The paper's split plus the network's affine correction (see the class notes).

        On one area the ΣP coupling is kept as a rank-one term (``U``, ``V``), so
        that the split stays O(N) for the explicit path.
        """
        base = super().affine_split
        ch, lay, net = self.channels, self.layout, self.network
        C, nx, size = lay.n_channels, lay.n_states, lay.size
        iw = self._iw
        ci = np.arange(C)
        prow = ci[:, None] * nx + np.arange(nx)[None, :]  # (C, nx)
        a, b = net.a, net.b
        # δ_c on its own channel: a_c ω_c − (paper's ω row), and b_c P_c on "dc"
        own = -ch.A[:, iw, :].copy()
        own[:, iw] += a
        if net.model == "dc":
            own += b[:, None] * ch.C
        rows = np.repeat(prow[:, :, None], nx, axis=2)  # row (c, p), column (c, q)
        cols = np.repeat(prow[:, None, :], nx, axis=1)
        vals = self._k[:, :, None] * own[:, None, :]
        parts = [(rows.ravel(), cols.ravel(), vals.ravel())]
        const = -ch.E[:, iw] * ch.dist
        U = V = None
        if net.model == "single-area":
            const = const - b * float(np.sum(net.demand_mw))
            U = sp.csr_array(
                ((self._k * b[:, None]).ravel(), (prow.ravel(), np.zeros(C * nx, dtype=int))),
                shape=(size, 1),
            )
            # a tripped unit's power has left the balance
            V = sp.csr_array(
                ((ch.C * net.live[:, None]).ravel(), (np.zeros(C * nx, dtype=int), prow.ravel())),
                shape=(1, size),
            )
        else:  # "dc": −b_c·S·B_red δ on the angles, δ_i' = ω_i
            assert net.b_red is not None and net.p_e0_mw is not None
            const = const - b * net.p_e0_mw
            coupling = -(b * net.s_base_mva)[:, None] * net.b_red  # (C, N)
            n0 = lay.network.start
            rr = np.repeat(prow[:, :, None], C, axis=2)
            cc = np.broadcast_to(n0 + np.arange(C)[None, None, :], (C, nx, C))
            vv = self._k[:, :, None] * coupling[:, None, :]
            keep = vv != 0.0
            parts.append((rr[keep], cc[keep], vv[keep]))
            damper = net.speed_coupling  # (N, N): the damper windings' (K ω)_c on ω_c'
            if damper is not None:
                rr = np.repeat(prow[:, :, None], C, axis=2)
                cc = np.broadcast_to(prow[None, None, :, iw], (C, nx, C))
                vv = self._k[:, :, None] * damper[:, None, :]
                keep = vv != 0.0
                parts.append((rr[keep], cc[keep], vv[keep]))
            live = net.live
            parts.append((n0 + ci[live], prow[live, iw], np.ones(int(live.sum()))))
            if not live.all():  # a tripped machine's angle: decoupled, decaying
                gone = ci[~live]
                parts.append((n0 + gone, n0 + gone, np.full(gone.size, -OUT_OF_SERVICE_RATE_PER_S)))
        # the network's additions to c0, none of which reads the price: kept, so that a
        # loop for a new price (with_game) adds them to its own c0 in the same order
        steps: list[tuple[slice | np.ndarray, np.ndarray]] = []
        if not self.announced:
            U = self._terminal_rows(parts, steps, U)
        r_, c_, v_ = (np.concatenate(p) for p in zip(*parts, strict=True))
        steps.append((lay.plant, (self._k * const[:, None]).ravel()))
        self._c0_steps = steps
        c0 = self._network_c0(base.c0)
        if size <= DENSE_SPLIT_MAX_STATES:  # as the base split: dense, one conversion
            # base.A0 is shared by splits of equal content (kept alive by the entry, so
            # its identity cannot be reused): equal corrections on it give the same A0.
            key = _digest(np.array([size]), r_, c_, v_) + repr(id(base.A0)).encode()
            hit = _NETWORK_A0.get(key)
            if hit is not None and hit[0] is base.A0:
                A0 = hit[1]
            else:
                flat = r_.astype(np.intp) * size + c_
                correction = np.bincount(flat, v_, size * size).reshape(size, size)
                A0 = sp.csr_array(base.A0.toarray() + correction)
                A0.sum_duplicates()
                A0.data.flags.writeable = False
                _NETWORK_A0.setdefault(key, (base.A0, A0))
        else:
            correction = sp.csr_array(sp.coo_array((v_, (r_, c_)), shape=(size, size)))
            A0 = sp.csr_array(base.A0 + correction)
        A0.sum_duplicates()
        return AffineSplit(A0, base.G, base.C1, c0, base.lo, base.hi, base.c1, U, V, base.H)

    def _network_c0(self, c0: np.ndarray) -> np.ndarray:
        """The paper's constant term ``c0`` with the network's additions (``_c0_steps``)."""
        c0 = c0.copy()
        for where, added in self._c0_steps:
            c0[where] += added
        return c0

    def _with_terms(self, split: AffineSplit, to_plant: Any) -> AffineSplit:
        c0, c1 = self._affine_terms(to_plant)
        # the in-box form's c0 reads no price: the earlier loop's, network terms and all
        same = c0 is self._price_free[0]
        return dataclasses.replace(split, c0=split.c0 if same else self._network_c0(c0), c1=c1)

    def _terminal_rows(
        self, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
        steps: list[tuple[slice | np.ndarray, np.ndarray]], U: sp.csr_array | None,
    ) -> sp.csr_array | None:  # fmt: skip
        """The balance rows' ``κ(d_i − P_e,i(x))`` added to the split's parts, ``c0``
        (as ``steps``: where, what) and ``U``.

        ``P_e,i = P_i + q_i ω_i + r_i·(imbalance seen by ω_i')`` with ``q_i = −(S/w0)(2H_i a_i
        + D_i)`` and ``r_i = −(S/w0)·2H_i b_i``: on one area the imbalance is the rank-one
        ``ΣP − Σd`` (``U``), on dc ``P_i − S·B_red δ − P_e0`` (the damper windings'
        torque is left out, as ``D``'s: :meth:`NetworkBlock.terminal_power_mw`).
        """
        ch, lay, net = self.channels, self.layout, self.network
        C, nx = lay.n_channels, lay.n_states
        kappa = self.multiplier_gain
        rows = self._balance_rows()
        prow = np.arange(C)[:, None] * nx + np.arange(nx)[None, :]
        scale = net.s_base_mva / net.w0_rad_s
        q = -scale * (2.0 * net.h_s * net.a + net.d_pu)
        r = -scale * 2.0 * net.h_s * net.b
        live = net.live
        steps.append((rows, kappa * self.game.rows.d[:, 0]))
        own = ch.C * live[:, None]
        own[:, self._iw] += q
        if net.model == "single-area":
            steps.append((rows, kappa * r * float(np.sum(net.demand_mw))))
            extra = sp.csr_array((-kappa * r, (rows, np.zeros(C, dtype=int))), shape=(lay.size, 1))
            U = extra if U is None else sp.csr_array(U + extra)
        else:
            assert net.b_red is not None and net.p_e0_mw is not None
            own = own + r[:, None] * ch.C
            steps.append((rows, kappa * r * net.p_e0_mw))
            n0 = lay.network.start
            coupling = kappa * r[:, None] * net.s_base_mva * net.b_red
            rr, cc = np.nonzero(coupling)
            parts.append((rows[rr], n0 + cc, coupling[rr, cc]))

        parts.append((np.repeat(rows, nx), prow.ravel(), (-kappa * own).ravel()))
        return U

    def equilibrium_state(self, y_star: np.ndarray, mu_star: np.ndarray) -> np.ndarray:
        """The paper's rule blocks at ``(y*, μ*)`` with the plants at rest under the network.

        With ``ΣP* ≠ Σd`` (a unit held beyond its box) every speed rests at the
        common ``ω*`` of :meth:`NetworkBlock.rest`; on ``"dc"`` the angles then
        turn together and the state returned is that of the flow at ω*.

        Parameters
        ----------
        y_star : array_like
            Equilibrium strategies (MW).
        mu_star : array_like
            Equilibrium multiplier ($/MWh).

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        ch, lay = self.channels, self.layout
        x = super().equilibrium_state(y_star, mu_star)
        plant = x[lay.plant].reshape(lay.n_channels, lay.n_states)
        xi1 = self.chain_coordinates(plant)[:, 0]
        p_star = np.einsum("ck,ck->c", ch.C, plant)
        omega, angles = self.network.rest(p_star)
        # per channel: ξ = (ξ_1*, 0, …), every row but ω's at rest, ω = ω*
        target = np.zeros((lay.n_channels, ch.order))
        target[:, 0] = xi1
        A = ch.A.copy()
        A[:, self._iw, :] = 0.0
        A[:, self._iw, self._iw] = 1.0
        rest = -ch.E * ch.dist[:, None]
        rest[:, self._iw] = omega
        stacked = np.concatenate([ch.T, A], axis=1)
        rhs = np.concatenate([target - ch.t_d * ch.dist[:, None], rest], axis=1)
        x[lay.plant] = np.einsum("ckj,cj->ck", np.linalg.pinv(stacked), rhs).ravel()
        if lay.n_network:
            x[lay.network] = angles
        if self.gains.wrapping == "set-point" and self.game.affine:
            x = self._rest_of_plants(x, xi1)
        if not self.announced:  # z rests at κ(y − P_e), with P_e what each unit measures
            z_rows = self._balance_rows() - lay.mu.start + lay.z.start
            x[z_rows] = self.multiplier_gain * (xi1 - self.terminal_power_mw(x))
        return x

    def _rest_of_plants(self, x: np.ndarray, xi1: np.ndarray) -> np.ndarray:
        """The plants' (and angles') rest with the rule's blocks of ``x`` held, from the loop.

        Under the set-point wrapping the chain reads the controller's model, not the
        plant, so the per-channel rest above (chain and plant rows of one unit) leaves
        the droop plants off their rest: solve ``dx/dt = 0`` on the plant and network
        rows of the loop at the equilibrium's active set with ``T x = (ξ_1*, 0, …)``
        (and mean-zero angles on dc), by least squares on a consistent system.
        """
        lay, ch = self.layout, self.channels
        if lay.size > ZERO_DYNAMICS_MAX_STATES:
            return x
        M, b = self.affine_system(self.active_set(x))
        M = M.toarray()
        P = np.r_[
            np.arange(lay.plant.start, lay.plant.stop),
            np.arange(lay.network.start, lay.network.stop),
        ]
        R = np.setdiff1d(np.arange(lay.size), P)
        C, nx, r = lay.n_channels, lay.n_states, ch.order
        T = np.zeros((C * r, P.size))
        for c in range(C):
            T[c * r : (c + 1) * r, c * nx : (c + 1) * nx] = ch.T[c]
        target = np.zeros((C, r))
        target[:, 0] = xi1
        rows = [M[np.ix_(P, P)], T]
        rhs = [-(M[np.ix_(P, R)] @ x[R]) - b[P], (target - ch.t_d * ch.dist[:, None]).ravel()]
        if lay.n_network:
            mean = np.zeros((1, P.size))
            mean[0, C * nx :] = 1.0
            rows.append(mean)
            rhs.append(np.zeros(1))
        sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        out = x.copy()
        out[P] = sol
        return out

    def zero_dynamics(self) -> np.ndarray:
        """Eigenvalues of the zero dynamics with the network (outputs held, ``ξ ≡ 0``).

        The plant and network block of the loop, restricted to ``{T x = 0}`` (an
        invariant subspace once ``ν = 0``): the speeds (and angles) of the network
        model together with each unit's other zero dynamics. On ``"dc"`` one
        eigenvalue is the angle reference mode, exactly zero.

        Returns
        -------
        numpy.ndarray of complex
        """
        ch, lay = self.channels, self.layout
        nx, r, C = lay.n_states, ch.order, lay.n_channels
        idx = np.concatenate([np.arange(C * nx), np.arange(lay.network.start, lay.network.stop)])
        split = self.affine_split
        if split.U is not None and split.V is not None:  # the rank-one ΣP term, dense here
            M = split.A0.toarray()[np.ix_(idx, idx)]
            M += split.U.toarray()[idx] @ split.V.toarray()[:, idx]
        else:
            M = split.A0.toarray()[np.ix_(idx, idx)]
        # they read nothing but T and M: loops that differ in their affine terms share them
        key = _digest(np.array([nx, r, C]), ch.T, M)
        hit = _ZERO_DYNAMICS.get(key)
        if hit is not None:
            return hit.copy()
        # a basis of ker T_c per channel, then the angles
        bases = [np.linalg.svd(ch.T[c])[2][r:].T for c in range(C)]  # (nx, nx − r) each
        nz = nx - r
        n_net = lay.n_network
        W = np.zeros((C * nx + n_net, C * nz + n_net))
        for c in range(C):
            W[c * nx : (c + 1) * nx, c * nz : (c + 1) * nz] = bases[c]
        W[C * nx :, C * nz :] = np.eye(n_net)
        # ν = 0 there: undo −(B/g)·(K·T) of the rule (zero on ker T anyway)
        Z = np.linalg.pinv(W) @ M @ W
        zeros = np.linalg.eigvals(Z)
        _ZERO_DYNAMICS.setdefault(key, zeros.copy())
        return zeros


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
    if lay.n_anchor:  # the proximal anchors rest at their units' outputs
        x_ref[lay.anchor] = np.abs(np.asarray(y_star, dtype=float).ravel()[loop.anchor_channels])
    return x_ref


def convergence_check(
    loop: ClosedLoop, y_star: np.ndarray, mu_star: np.ndarray, tolerance: float,
    scales: tuple[float, float] | None = None,
) -> Callable[[np.ndarray, np.ndarray], int | None]:  # fmt: skip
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
    scales : (float, float), optional
        The criterion's power and multiplier scales (default: the loop's game's;
        a run with events passes those over all its segments).

    Returns
    -------
    callable
        ``check(t, X) -> index or None`` over states ``X`` of shape (k, size).
    """
    power, price = criterion_scales(loop.game) if scales is None else scales
    lay, rows = loop.layout, loop.game.rows
    C1 = loop.channels.C
    lo, hi = loop._lo, loop._hi
    N, n, l = lay.n_players, loop.game.n_strategy, lay.n_rows
    y_flat = np.asarray(y_star).ravel()
    mu = np.atleast_1d(mu_star)

    def check(t: np.ndarray, X: np.ndarray) -> int | None:
        plant_x = X[:, lay.plant].reshape(X.shape[0], lay.n_channels, lay.n_states)
        y = np.clip(np.einsum("ck,tck->tc", C1, plant_x), lo, hi)
        m = rows.multipliers(X[:, lay.mu].reshape(X.shape[0], N, l))
        balance = rows.violation(np.einsum("iln,tin->tl", rows.A, y.reshape(-1, N, n)) - rows.rhs)
        ok = (
            (np.max(np.abs(y - y_flat), axis=1) <= 0.1 * tolerance * power)
            & (np.max(np.abs(m - mu), axis=(1, 2)) <= 0.1 * tolerance * price)
            & (np.max(np.abs(balance), axis=1) <= 0.1 * tolerance * power)
        )
        return int(np.argmax(ok)) if ok.any() else None

    return check


def under_frequency_threshold_hz(
    w0_rad_s: float, threshold_hz: float | None = None, wrapping: str = "set-point"
) -> float | None:
    """The frequency below which load shedding would act (Hz), or None for no protection.

    Given, it is used as it is; otherwise 1 Hz below nominal under the set-point
    wrapping, and none under the paper's, whose frequency is a by-product of the rule
    rather than the plant's (so that its runs stay what they were).

    Parameters
    ----------
    w0_rad_s : float
        Synchronous speed (rad/s).
    threshold_hz : float, optional
        The threshold set in the scenario (``simulation.under_frequency_hz``).
    wrapping : {"set-point", "paper"}, default "set-point"
        The run's wrapping.

    Returns
    -------
    float or None

    Examples
    --------
    >>> under_frequency_threshold_hz(2 * np.pi * 60), under_frequency_threshold_hz(2 * np.pi * 50)
    (59.0, 49.0)
    >>> under_frequency_threshold_hz(2 * np.pi * 50, wrapping="paper") is None
    True
    """
    if threshold_hz is not None:
        return float(threshold_hz)
    if wrapping == "paper":
        return None
    return round(w0_rad_s / (2 * np.pi), 9) - UNDER_FREQUENCY_MARGIN_HZ


def under_frequency_check(
    loop: ClosedLoop, inertia_s: np.ndarray, w0_rad_s: float, threshold_hz: float
) -> Callable[[np.ndarray, np.ndarray], int | None] | None:
    """A stop test: the first state whose centre-of-inertia frequency is below ``threshold_hz``.

    Parameters
    ----------
    loop : ClosedLoop
        The closed loop (its plants must have a speed state; otherwise None).
    inertia_s : numpy.ndarray, shape (N,)
        The weights of the centre of inertia (each unit's H on the system base).
    w0_rad_s : float
        Synchronous speed (rad/s).
    threshold_hz : float
        The absolute frequency (Hz) at which load shedding would act.

    Returns
    -------
    callable or None
        ``check(t, X) -> index or None`` over states ``X`` of shape (k, size); None
        when the loop has no speeds (formation games, bare chains).
    """
    names = loop.channels.state_names
    if "omega" not in names or loop.game.n_strategy != 1:
        return None
    lay = loop.layout
    iw = names.index("omega")
    weights = np.asarray(inertia_s, dtype=float) / float(np.sum(inertia_s))
    limit = 2 * np.pi * (threshold_hz - w0_rad_s / (2 * np.pi))  # as a speed deviation

    def check(t: np.ndarray, X: np.ndarray) -> int | None:
        omega = X[:, lay.plant].reshape(X.shape[0], lay.n_channels, lay.n_states)[:, :, iw]
        low = omega @ weights < limit
        return int(np.argmax(low)) if low.any() else None

    return check
