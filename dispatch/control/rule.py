"""The distributed strategy-updating rule (paper eqs. 8–10 for r = 2, eq. 17 for r ≥ 2).

Agent i drives the integrator chain ``ξ_i^(r) = ν_i`` of each strategy
coordinate with

    ν_i     = −K·ξ_i + P_Ωi(ξ_i1 − Γ_i(∇_{y_i}J_i(ξ_i1, η_i) + A_iᵀ μ_i)),  K = [1, k_1, …, k_(r−1)]
    μ_i'    = −α (Lμ)_i − z_i + κ(A_i ξ_i1 − d_i),             μ_i(0) = 0
    z_i'    =  β_z α (Lμ)_i,                                   z_i(0) = 0
    ε η_i'  = −η_i − (Lη)_i − (Lw)_i + N φ_i(ξ_i1)
    ε w_i'  =  (Lᵀη)_i   (``estimator="transpose"``, default)  or  (Lη)_i  (``"paper"``)

(an inequality row, such as a line limit, keeps a free dual ``ζ`` in μ's place: see
:class:`ClosedLoop`) in the in-box form (``output="in-box"``, the default): at rest ``ξ_i1 =
P_Ωi(ξ_i1 − Γ_i(∇J_i + A_iᵀμ_i))``, the variational GNE with every physical
output inside its box. The printed form (``output="paper"``) is

    ν_i     = −K·ξ_i + y_i − Γ_i(∇_{y_i}J_i(y_i, η_i) + A_iᵀ μ_i),   y_i = P_Ωi(ξ_i1)

with ``y_i`` in place of ``ξ_i1`` in the multiplier and estimator updates; with
``normalization="none"`` and γ = ρ = 1 (Γ_i = 1, κ = 1) it is the paper's rule.
Γ_i and κ come from :mod:`dispatch.control.normalize`.

The chain is not simulated on its own: each coordinate is a physical plant
whose exact linearizing feedback (:mod:`dispatch.model.agent`) turns ``ν`` into the
plant input. :class:`ClosedLoop` holds the whole system, vectorised over
agents, and for affine games assembles it as ``dx/dt = M_S x + b_S`` for each
pattern ``S`` of active projections, which the simulation core steps exactly.

Why one module: the gains, the state layout, the right-hand side and its affine
split are one definition of the rule seen four ways; kept together, a change to
the rule (the in-box form, the normalisation) changes all four at once, and the
tests that check them against each other read one file.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import gmres, splu

from dispatch.cache import BoundedCache
from dispatch.control.graph import ESTIMATORS
from dispatch.control.normalize import (
    anchor_rate_for,
    channel_curvatures,
    dual_mode_curvatures,
    normalization_gains,
    proximal_weights,
)
from dispatch.control.section import GAIN_DEFAULTS, GAIN_NAMES, GAIN_RANGE, ControllerSection
from dispatch.errors import GainError, GraphError
from dispatch.market.equilibrium import equilibrium_of_game
from dispatch.market.game import Game
from dispatch.options import get as option
from dispatch.validation import validated

__all__ = [
    "ESTIMATORS",
    "GAIN_RANGE",
    "AffineSplit",
    "Channels",
    "ClosedLoop",
    "Gains",
    "StateLayout",
]

#: The upper end of a line multiplier's projection ``clip(ζ, 0, DUAL_CEILING)``: finite, so
#: that the watched bounds and their tolerances stay numbers, and never reached.
DUAL_CEILING = 1e300

#: Affine splits of loops up to this many states are assembled as dense arrays
#: (converted to sparse once); larger ones entry lists in scipy.sparse.
DENSE_SPLIT_MAX_STATES = 400
# The constant matrices of small affine splits by content: loops that differ only in their
# affine terms (a price intercept, demand) assemble them once. Read-only once made.
_SPLIT_MATRICES: BoundedCache[tuple[Any, ...]] = BoundedCache(8, name="affine split matrices")


@dataclass(frozen=True)
class Gains:
    """Controller gains of the rule.

    Built from a scenario's controller section (:meth:`from_dict`) or directly;
    either way the values are checked by :class:`dispatch.control.section.ControllerSection`
    and a bad one raises :class:`~dispatch.errors.GainError` naming it
    (``controller.k[1]``).

    Parameters
    ----------
    order : int
        r ≥ 2, the order of each agent's integrator chain.
    k : tuple of float
        ``k_1 … k_(r−1)`` > 0 (``K_i = [1, k_1, …, k_(r−1)]``), shared by all agents.
    consensus_gain : float
        Gain α of the multiplier consensus (> 0); ``alpha`` in the paper and, as
        an alias, in a controller section.
    epsilon : float
        Time-scale separation of the aggregate estimator (> 0).
    estimator : {"transpose", "paper"}
        ``"transpose"``: ``ε w' = Lᵀη`` (stable on every balanced digraph);
        ``"paper"``: ``ε w' = Lη`` as printed.
    output : {"in-box", "paper"}
        ``"in-box"``: ``ν = −Kξ + P_Ω(ξ_1 − Γ(∇J(ξ_1, η) + Aᵀμ))``, the physical
        output ``ξ_1`` entering the gradient, the coupled rows and the aggregate
        (at rest ``ξ_1 ∈ Ω``); ``"paper"``: ``ν = −Kξ + y − Γ(∇J(y, η) + Aᵀμ)``
        with ``y = P_Ω(ξ_1)``, as printed (Γ = 1).
    gradient_gain : float
        γ in ``Γ_i = γ / c_i`` (``normalization="curvature"``) or ``Γ_i = γ``.
    multiplier_step : float
        ρ in the multiplier update's gain ``κ = ρ·c_ref`` (``"curvature"``) or ``κ = ρ``.
    normalization : {"curvature", "none"}
        How Γ and κ follow the agents' cost curvatures (:mod:`dispatch.control.normalize`).
    wrapping : {"paper", "set-point"}
        ``"paper"``: the exact linearization cancels the whole unit, droop included;
        ``"set-point"``: it acts on the load reference only and leaves the governor's
        droop to the speed (``docs/primary-response.md``).
    rule : {"on", "off"}
        ``"off"``: the load references stay where they start (primary response only).
    integral_gain : float
        β_z in ``z' = β_z·α·(Lμ)`` (> 0; 1 is the paper's rule).

    Examples
    --------
    >>> g = Gains.from_dict({"order": 3, "k": [3, 3], "alpha": 1, "epsilon": 0.1})
    >>> g.k, g.consensus_gain, g.output, g.normalization
    ((3.0, 3.0), 1.0, 'in-box', 'curvature')
    >>> Gains.from_dict(g.to_dict()) == g
    True
    >>> Gains(k=(3.0, 0.0))
    Traceback (most recent call last):
    ...
    dispatch.errors.GainError: field 'controller.k[1]': k[1] = 0 must be >= 1e-06
    """

    # The fields are the controller section's (dispatch.control.section), in its order and
    # with its defaults; a test checks that the two lists agree.
    order: int = GAIN_DEFAULTS["order"]
    k: tuple[float, ...] = (GAIN_DEFAULTS["k"],) * (GAIN_DEFAULTS["order"] - 1)
    consensus_gain: float = GAIN_DEFAULTS["consensus_gain"]
    epsilon: float = GAIN_DEFAULTS["epsilon"]
    estimator: str = GAIN_DEFAULTS["estimator"]
    output: str = GAIN_DEFAULTS["output"]
    gradient_gain: float = GAIN_DEFAULTS["gradient_gain"]
    multiplier_step: float = GAIN_DEFAULTS["multiplier_step"]
    normalization: str = GAIN_DEFAULTS["normalization"]
    wrapping: str = GAIN_DEFAULTS["wrapping"]
    rule: str = GAIN_DEFAULTS["rule"]
    integral_gain: float = GAIN_DEFAULTS["integral_gain"]

    def __post_init__(self) -> None:
        values = {name: getattr(self, name) for name in GAIN_NAMES}
        k = values["k"]
        if isinstance(k, (Sequence, np.ndarray)) and not isinstance(k, str):
            values["k"] = list(k)
        section = validated(ControllerSection, values, at=("controller",))
        for name, value in section.resolved().items():
            object.__setattr__(self, name, value)

    @property
    def K(self) -> np.ndarray:
        """The state-feedback row ``[1, k_1, …, k_(r−1)]``."""
        return np.concatenate([[1.0], self.k])

    @classmethod
    def from_dict(cls, body: Mapping[str, Any]) -> Gains:
        """Gains from a controller section; missing keys take the defaults for its order.

        Parameters
        ----------
        body : mapping
            The scenario's ``controller`` section
            (:class:`dispatch.control.section.ControllerSection`):
            ``order`` (default 3), ``k`` (``order − 1`` gains, or one number for
            all; default 3 each), ``consensus_gain`` (alias ``alpha``; default 1),
            ``epsilon`` (s, default 0.1), ``estimator`` (default ``"transpose"``),
            ``output`` (default ``"in-box"``), ``gradient_gain`` and
            ``multiplier_step`` (default 1 and 0.3), ``normalization`` (default ``"curvature"``).

        Returns
        -------
        Gains

        Raises
        ------
        GainError
            ``body`` is not a mapping, has an unknown key or a bad value.
        """
        return cls(**validated(ControllerSection, body, at=("controller",)).resolved())

    def to_dict(self) -> dict[str, Any]:
        """The controller body of these gains (inverse of :meth:`from_dict`)."""
        return {name: list(self.k) if name == "k" else getattr(self, name) for name in GAIN_NAMES}

    @classmethod
    def paper(cls, **changes: Any) -> Gains:
        """The rule exactly as printed: output ``"paper"``, no normalisation, γ = ρ = 1.

        Parameters
        ----------
        **changes
            Other fields (``k``, ``consensus_gain``, …).

        Returns
        -------
        Gains

        Examples
        --------
        >>> Gains.paper(consensus_gain=2.0).output
        'paper'
        """
        base = {"output": "paper", "normalization": "none", "gradient_gain": 1.0,
                "multiplier_step": 1.0}  # fmt: skip
        return cls(**{**base, **changes})

    def with_changes(self, **changes: Any) -> Gains:
        """A copy with some fields changed (checked like any other gains).

        Parameters
        ----------
        **changes
            Fields and their new values.

        Returns
        -------
        Gains

        Examples
        --------
        >>> Gains().with_changes(estimator="paper").estimator
        'paper'
        """
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Channels:
    """The wrapped plants of all strategy coordinates, stacked (one per channel).

    Channel ``c = i·n + j`` is coordinate j of agent i. Each is a linear SISO
    plant ``x' = A x + B v + E·dist`` of ``nx`` states whose output is
    ``ξ_1 = C x`` and whose exact linearizing feedback is
    ``v = (ν − f_x·x − f_d·dist)/g``; ``ξ = T x + t_d·dist``.

    Attributes
    ----------
    A, B, E, C : numpy.ndarray
        The plants, shapes (C, nx, nx) and (C, nx); ``C x`` is the physical power
        (``ξ_1`` itself under the paper's wrapping, which ``T[:, 0]`` always is).
    T, t_d : numpy.ndarray
        ``ξ = T x + t_d·dist``, shapes (C, r, nx) and (C, r).
    f_x, f_d, g : numpy.ndarray
        The linearizing feedback, shapes (C, nx), (C,) and (C,); ``g ≠ 0``.
    dist, x0 : numpy.ndarray
        The known constant disturbance (local demand, MW), shape (C,), and the
        initial plant states, shape (C, nx).
    state_names : tuple of str
        Names of the nx plant states.
    """

    A: np.ndarray  # (C, nx, nx)
    B: np.ndarray  # (C, nx)
    E: np.ndarray  # (C, nx)
    C: np.ndarray  # (C, nx)
    T: np.ndarray  # (C, r, nx)
    t_d: np.ndarray  # (C, r)
    f_x: np.ndarray  # (C, nx)
    f_d: np.ndarray  # (C,)
    g: np.ndarray  # (C,)
    dist: np.ndarray  # (C,) the known constant disturbance (local demand, MW)
    x0: np.ndarray  # (C, nx)
    state_names: tuple[str, ...]

    @property
    def n_channels(self) -> int:
        return self.A.shape[0]

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    @property
    def order(self) -> int:
        return self.T.shape[1]

    @classmethod
    def integrator_chains(cls, order: int, xi0: np.ndarray) -> Channels:
        """Pure chains ``ξ^(r) = ν`` (the paper's agents), from ``ξ(0) = xi0`` (C, r).

        Parameters
        ----------
        order : int
            Chain length r.
        xi0 : array_like, shape (C, r)
            Initial chain coordinates, one row per channel.

        Returns
        -------
        Channels
        """
        xi0 = np.atleast_2d(np.asarray(xi0, dtype=float))
        n_ch = xi0.shape[0]
        shift = np.eye(order, k=1)
        e_last = np.zeros(order)
        e_last[-1] = 1.0
        e_first = np.zeros(order)
        e_first[0] = 1.0
        return cls(
            A=np.broadcast_to(shift, (n_ch, order, order)).copy(),
            B=np.broadcast_to(e_last, (n_ch, order)).copy(),
            E=np.zeros((n_ch, order)),
            C=np.broadcast_to(e_first, (n_ch, order)).copy(),
            T=np.broadcast_to(np.eye(order), (n_ch, order, order)).copy(),
            t_d=np.zeros((n_ch, order)),
            f_x=np.zeros((n_ch, order)),
            f_d=np.zeros(n_ch),
            g=np.ones(n_ch),
            dist=np.zeros(n_ch),
            x0=xi0.copy(),
            state_names=tuple(f"xi{k + 1}" for k in range(order)),
        )

    @classmethod
    def from_agents(cls, agents: Any, demand: np.ndarray) -> Channels:
        """Channels of a batch of wrapped plants (:class:`dispatch.model.agent.AgentBatch`).

        Parameters
        ----------
        agents : AgentBatch
            The wrapped units, one channel each.
        demand : array_like, shape (C,)
            Each unit's local demand in MW (the known constant disturbance).

        Returns
        -------
        Channels
        """
        return cls(
            A=agents.A,
            B=agents.B,
            E=agents.E,
            C=agents.C,
            T=agents.T,
            t_d=agents.t_d,
            f_x=agents.feedback_state,
            f_d=np.asarray(agents.feedback_d, dtype=float),
            g=np.asarray(agents.hf_gain, dtype=float),
            dist=np.asarray(demand, dtype=float),
            x0=agents.x0,
            state_names=tuple(agents.state_names),
        )


@dataclass(frozen=True)
class StateLayout:
    """Where each block sits in the closed loop's state vector.

    Order: plant states of every channel (C·nx), then μ (N·l), z (N·l),
    η (N·m), w (N·m), the network model's own states (rotor angles) and the
    proximal anchors ``ŷ`` of the channels without curvature of their own (none in a
    strictly monotone game).

    Attributes
    ----------
    n_channels, n_states, n_players, n_rows, n_aggregate : int
        C = N·n channels of nx plant states each, N players, l coupled rows and
        an aggregate of dimension m.
    n_network : int
        States of the network model (:mod:`dispatch.model.network`; 0 but on ``"dc"``).
    n_anchor : int
        Proximal anchors, one per channel with a proximal weight
        (:attr:`ClosedLoop.anchor_channels`).
    """

    n_channels: int
    n_states: int
    n_players: int
    n_rows: int
    n_aggregate: int
    n_network: int = 0
    n_anchor: int = 0

    @property
    def plant(self) -> slice:
        return slice(0, self.n_channels * self.n_states)

    @property
    def mu(self) -> slice:
        s = self.plant.stop
        return slice(s, s + self.n_players * self.n_rows)

    @property
    def z(self) -> slice:
        s = self.mu.stop
        return slice(s, s + self.n_players * self.n_rows)

    @property
    def eta(self) -> slice:
        s = self.z.stop
        return slice(s, s + self.n_players * self.n_aggregate)

    @property
    def w(self) -> slice:
        s = self.eta.stop
        return slice(s, s + self.n_players * self.n_aggregate)

    @property
    def network(self) -> slice:
        s = self.w.stop
        return slice(s, s + self.n_network)

    @property
    def anchor(self) -> slice:
        s = self.network.stop
        return slice(s, s + self.n_anchor)

    @property
    def size(self) -> int:
        return self.anchor.stop

    @property
    def blocks(self) -> np.ndarray:
        """Each state's block, shape (size,): its plant state's index for the plant states
        (one block per kind of plant state, across channels), then one block each for μ,
        z, η, w, the network's states and the anchors (numbered on from ``n_states``)."""
        parts = (self.mu, self.z, self.eta, self.w, self.network, self.anchor)
        return np.concatenate(
            [np.tile(np.arange(self.n_states), self.n_channels)]
            + [np.full(s.stop - s.start, self.n_states + j) for j, s in enumerate(parts)]
        )


@dataclass(frozen=True, eq=False)
class AffineSplit:
    """``dx/dt = A0 x + U·(V x) + G·clip(C1 x + c1, lo, hi) + c0``, one projection per channel.

    Attributes
    ----------
    A0, G, C1 : scipy.sparse.csr_array
        The loop with every projection at zero, where each projection enters and
        the linear part of each channel's argument: shapes (size, size), (size, C)
        and (C, size).
    c0, lo, hi : numpy.ndarray
        The constant part, shape (size,), and each channel's interval, shape (C,).
    c1 : numpy.ndarray
        The constant part of each channel's argument, shape (C,) (0 for the
        printed form, whose argument is ``ξ_1``).
    U, V : scipy.sparse.csr_array or None
        A low-rank part of the linear term, shapes (size, k) and (k, size) (the
        single-area model's ΣP, which as a dense block would cost N² entries).
    H : scipy.sparse.csr_array or None
        Projections that read other projections, shape (P, P): the arguments are
        ``s = C1 x + c1 + H·clip(C1 x + c1, lo, hi)``. ``H`` reads only projections
        whose own row of ``H`` is zero (one level: the in-box channels read the
        clipped line multipliers ``max(0, ζ)``), so ``s`` takes two products.

    With inequality rows the projections are the C channels followed by one per
    agent and inequality row (``μ = clip(ζ, 0, ∞)``; :data:`DUAL_CEILING` for ∞).
    """

    A0: sp.csr_array  # (size, size)
    G: sp.csr_array  # (size, C)
    C1: sp.csr_array  # (C, size)
    c0: np.ndarray  # (size,)
    lo: np.ndarray  # (C,)
    hi: np.ndarray  # (C,)
    c1: np.ndarray  # (C,)
    U: sp.csr_array | None = None  # (size, k)
    V: sp.csr_array | None = None  # (k, size)
    H: sp.csr_array | None = None  # (P, P)

    @property
    def linear(self) -> sp.csr_array:
        """The whole linear part ``A0 + U V`` (sparse; dense in its low-rank block)."""
        if self.U is None or self.V is None:
            return self.A0
        return sp.csr_array(self.A0 + self.U @ self.V)

    def argument(self, x: np.ndarray) -> np.ndarray:
        """Each projection's argument ``C1 x + c1`` (C,).

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            The closed-loop state.

        Returns
        -------
        numpy.ndarray, shape (P,)
        """
        s = self.C1 @ x + self.c1
        if self.H is not None:
            s = s + self.H @ np.clip(s, self.lo, self.hi)
        return s

    def frozen(self, active: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        """The arguments as affine functions of ``x`` on an active set: ``(C1_S, c1_S, free, bound)``.

        ``s = C1_S x + c1_S`` while the set is ``active`` (−1/0/+1 per projection),
        and each projection passes ``free·s + bound``.

        Parameters
        ----------
        active : array_like of int, shape (P,)

        Returns
        -------
        (C1_S, c1_S, free, bound)
        """
        active = np.asarray(active)
        free = (active == 0).astype(float)
        bound = np.where(active < 0, self.lo, np.where(active > 0, self.hi, 0.0))
        if self.H is None:
            return self.C1, self.c1, free, bound
        HF = self.H @ sp.diags_array(free)
        C1 = sp.csr_array(self.C1 + HF @ self.C1)
        c1 = self.c1 + HF @ self.c1 + self.H @ bound
        return C1, c1, free, bound

    def rhs(self, x: np.ndarray) -> np.ndarray:
        """``dx/dt`` at the state ``x``, or at each of a stack of states (three sparse products).

        Parameters
        ----------
        x : numpy.ndarray, shape (size,) or (T, size)
            The closed-loop state, or T of them.

        Returns
        -------
        numpy.ndarray, same shape as ``x``
        """
        if x.ndim == 2:  # states as columns: one product per matrix for all of them
            return self._columns(x.T).T
        return self._columns(x)

    def _columns(self, x: np.ndarray) -> np.ndarray:
        c1, lo, hi, c0 = self.c1, self.lo, self.hi, self.c0
        if x.ndim == 2:
            c1, lo, hi, c0 = c1[:, None], lo[:, None], hi[:, None], c0[:, None]
        s = self.C1 @ x + c1
        if self.H is not None:
            s = s + self.H @ np.clip(s, lo, hi)
        out = self.A0 @ x + self.G @ np.clip(s, lo, hi) + c0
        if self.U is not None and self.V is not None:
            out += self.U @ (self.V @ x)
        return out


class ClosedLoop:
    """Plants, wrapping feedback and rule for all agents, as one dynamical system.

    An inequality row k of the game (``Σ_i A_ik y_i ≤ Σ_i d_ik``, a line limit) keeps
    a free dual ``ζ_ik`` in the μ block, its multiplier is ``μ_ik = max(0, ζ_ik)``
    and

        ζ_i' = −α (Lζ)_i − z_i + κ(A_i ξ_i1 − d_i) + c·(max(0, ζ_i) − ζ_i),   z_i' = β_z α (Lζ)_i

    with ``c = α`` (:attr:`dual_gain`). At rest ``Lζ = 0`` makes every ``ζ_ik`` equal
    (ζ̄), and the sum over agents with ``Σz = 0`` gives ``κ(Σ A y − Σ d) = c·N·min(0, ζ̄)``:
    either ζ̄ ≥ 0 and the row binds with ``μ = ζ̄``, or ζ̄ < 0, ``μ = 0`` and the row holds
    with slack ``c·N·ζ̄/κ``, which is complementarity. ``max(0, ζ)`` is one more
    projection of the piecewise-affine loop, so the exact stepper, the active sets and
    the linearization treat it as they treat the outputs'.

    Parameters
    ----------
    game : Game
        The aggregative game (boxes, coupled rows, gradients, aggregator).
    channels : Channels
        The wrapped plants, one per strategy coordinate (N·n of them).
    laplacian : scipy.sparse matrix
        ``L`` of the weight-balanced digraph, N × N.
    gains : Gains

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> loop.layout.size
    48
    """

    #: Whether the plants saturate beyond the rule's boxes (governor limits): then only
    #: :meth:`rhs` holds them, and ``affine_split`` is the loop with every limit slack.
    saturates = False

    def __init__(self, game: Game, channels: Channels, laplacian: Any, gains: Gains):
        N, n = game.n_players, game.n_strategy
        if channels.n_channels != N * n:
            raise GainError(
                f"{channels.n_channels} plant channels for {N} players of dimension {n}",
                field="plant",
            )
        if channels.order != gains.order:
            raise GainError(
                f"the wrapped plants have order r = {channels.order} but the controller "
                f"asks for order {gains.order}",
                field="controller.order",
            )
        L = sp.csr_array(laplacian, dtype=float)
        if L.shape != (N, N):
            raise GraphError(f"graph has {L.shape[0]} nodes for {N} players", field="graph")
        self.game = game
        self.channels = channels
        self.gains = gains
        self.L = L
        self.LT = sp.csr_array(L.T)
        curvature = channel_curvatures(game)
        weights = proximal_weights(game, curvature)
        #: The channels with a proximal anchor (no curvature of their own), their weights
        #: ε ($/MWh per MW for dispatch) and the anchors' rate β (1/s).
        self.anchor_channels = np.flatnonzero(weights > 0)
        self.proximal_weight = weights[self.anchor_channels]
        self.layout = StateLayout(
            channels.n_channels, channels.n_states, N, game.n_rows, game.n_aggregate,
            n_anchor=int(self.anchor_channels.size),
        )  # fmt: skip
        self._K = gains.K
        self._lo = game.box.lower.ravel()
        self._hi = game.box.upper.ravel()
        self.inbox = gains.output == "in-box"
        rows = game.rows
        assert rows.inequality is not None
        ineq = np.flatnonzero(rows.inequality)
        #: State positions of the free duals ζ of the inequality rows (agent-major), whose
        #: projections follow the channels'.
        self.dual_index = (
            self.layout.mu.start + np.arange(N)[:, None] * game.n_rows + ineq[None, :]
        ).ravel()
        #: ``c``, the rate at which a dual below zero returns when its row has slack (1/s).
        self.dual_gain = float(gains.consensus_gain)
        self._proj_lo = np.concatenate([self._lo, np.zeros(self.dual_index.size)])
        self._proj_hi = np.concatenate([self._hi, np.full(self.dual_index.size, DUAL_CEILING)])
        gamma, kappa = normalization_gains(
            curvature + weights, gains.gradient_gain, gains.multiplier_step,
            gains.normalization,
        )  # fmt: skip
        #: Per-channel gradient gains Γ and the multiplier update's gain κ on the imbalance.
        self.gradient_gains = gamma
        self.multiplier_gain = float(kappa)
        self.anchor_rate = float(option("anchor_rate"))
        if self.anchor_channels.size:
            # β from the slowest multiplier mode at the solution (a design constant, as κ)
            reference = game.lines.reference if game.lines is not None else None
            reference = equilibrium_of_game(game) if reference is None else reference
            self.anchor_rate = anchor_rate_for(
                dual_mode_curvatures(game, reference, curvature + weights), self.multiplier_gain, N
            )

    # -- state helpers ----------------------------------------------------------------
    def initial_state(self) -> np.ndarray:
        """Plants at rest from the table, ``μ(0) = z(0) = 0``; ``η(0) = w(0) = 0``."""
        x = np.zeros(self.layout.size)
        x[self.layout.plant] = self.channels.x0.ravel()
        if self.layout.n_anchor:  # each anchor starts at its unit's output
            x[self.layout.anchor] = self._anchored_output(x)
        return x

    def _anchored_output(self, x: np.ndarray) -> np.ndarray:
        """What the anchors follow: ``ξ_1`` (in-box) or ``y = P_Ω(ξ_1)`` (printed), theirs only."""
        ch, lay = self.channels, self.layout
        plant = x[lay.plant].reshape(lay.n_channels, lay.n_states)
        xi1 = np.einsum("ck,ck->c", ch.T[:, 0], plant) + ch.t_d[:, 0] * ch.dist
        q = xi1 if self.inbox else np.clip(xi1, self._lo, self._hi)
        return q[self.anchor_channels]

    def enter(self, x: np.ndarray) -> np.ndarray:
        """The state with which a segment of this loop starts, from the state reached.

        Continuous here (the state carries over); a loop with tripped units holds
        their plants at zero (:meth:`dispatch.control.loop.NetworkLoop.enter`).

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            The state at the end of the previous segment.

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        return x

    def split(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Views of one state (or of a (T, size) array of states) by block, shaped.

        Parameters
        ----------
        x : numpy.ndarray, shape (..., size)
            One state or a stack of states.

        Returns
        -------
        dict of str to numpy.ndarray
            ``"plant"`` (…, C, nx), ``"mu"`` and ``"z"`` (…, N, l), ``"eta"`` and
            ``"w"`` (…, N, m); with proximal anchors ``"anchor"`` (…, n_anchor).

        Examples
        --------
        >>> import dispatch
        >>> from dispatch.simulate import build_closed_loop
        >>> loop = build_closed_loop(dispatch.load_scenario())
        >>> {k: v.shape for k, v in loop.split(loop.initial_state()).items()}
        {'plant': (6, 4), 'mu': (6, 1), 'z': (6, 1), 'eta': (6, 1), 'w': (6, 1)}
        """
        lay, N = self.layout, self.layout.n_players
        lead = x.shape[:-1]
        parts = {
            "plant": x[..., lay.plant].reshape(*lead, lay.n_channels, lay.n_states),
            "mu": x[..., lay.mu].reshape(*lead, N, lay.n_rows),
            "z": x[..., lay.z].reshape(*lead, N, lay.n_rows),
            "eta": x[..., lay.eta].reshape(*lead, N, lay.n_aggregate),
            "w": x[..., lay.w].reshape(*lead, N, lay.n_aggregate),
        }
        if lay.n_anchor:
            parts["anchor"] = x[..., lay.anchor]
        return parts

    def chain_coordinates(self, plant: np.ndarray) -> np.ndarray:
        """Chain coordinates ``ξ`` (…, C, r) of plant states (…, C, nx).

        Parameters
        ----------
        plant : numpy.ndarray, shape (..., C, nx)
            Plant states per channel (the ``"plant"`` block of :meth:`split`).

        Returns
        -------
        numpy.ndarray, shape (..., C, r)
            ``ξ = T x + t_d·dist``; ``ξ_1`` is the output (MW for dispatch).
        """
        ch = self.channels
        return np.einsum("crk,...ck->...cr", ch.T, plant) + ch.t_d * ch.dist[:, None]

    def output(self, x: np.ndarray) -> np.ndarray:
        """The projected strategies ``y = P_Ω(ξ_1)``, shape (…, N, n).

        Parameters
        ----------
        x : numpy.ndarray, shape (..., size)
            One closed-loop state or a stack of states.

        Returns
        -------
        numpy.ndarray, shape (..., N, n)
            The strategies (MW for dispatch).
        """
        parts = self.split(x)
        # y = P_Ω(P) of the physical output (the set-point model's P̂ is the rule's own)
        xi1 = np.einsum("ck,...ck->...c", self.channels.C, parts["plant"])
        y = np.clip(xi1, self._lo, self._hi)
        return y.reshape(*x.shape[:-1], self.game.n_players, self.game.n_strategy)

    def projection_argument(self, x: np.ndarray) -> np.ndarray:
        """What each channel's projection acts on, shape (C,).

        ``ξ_1 − Γ(∇J(ξ_1, η) + Aᵀμ)`` in the in-box form, ``ξ_1`` in the printed one.

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            One closed-loop state.

        Returns
        -------
        numpy.ndarray, shape (P,)
            The C channels', then (with inequality rows) each free dual ζ
            (:attr:`dual_index`), whose projection is ``max(0, ζ)``.
        """
        game, lay = self.game, self.layout
        parts = self.split(x)
        xi1 = np.einsum("ck,ck->c", self.channels.T[:, 0], parts["plant"])
        xi1 = xi1 + self.channels.t_d[:, 0] * self.channels.dist
        duals = x[self.dual_index]
        if not self.inbox:
            return np.concatenate([xi1, duals])
        q = xi1.reshape(lay.n_players, game.n_strategy)
        mu = game.rows.multipliers(parts["mu"])
        grad = (game.grad(q, parts["eta"]) + game.rows.transpose_times(mu)).ravel()
        if lay.n_anchor:
            ac = self.anchor_channels
            grad[ac] += self.proximal_weight * (xi1[ac] - parts["anchor"])
        return np.concatenate([xi1 - self.gradient_gains * grad, duals])

    def multipliers(self, x: np.ndarray) -> np.ndarray:
        """The multipliers ``μ_i`` of a state or a stack of states, shape (…, N, l).

        ``max(0, ζ)`` on the inequality rows, the μ block as it is on the others.

        Parameters
        ----------
        x : numpy.ndarray, shape (..., size)

        Returns
        -------
        numpy.ndarray, shape (..., N, l)
        """
        return self.game.rows.multipliers(self.split(x)["mu"])

    def active_set(self, x: np.ndarray) -> np.ndarray:
        """−1 / 0 / +1 per channel: the projection's argument below, inside or above its box.

        Parameters
        ----------
        x : numpy.ndarray, shape (size,)
            One closed-loop state.

        Returns
        -------
        numpy.ndarray of int8, shape (P,)
            The C channels', then one per free dual (:attr:`dual_index`).
        """
        arg = self.projection_argument(x)
        lo, hi = self._proj_lo, self._proj_hi
        return np.where(arg < lo, -1, np.where(arg > hi, 1, 0)).astype(np.int8)

    # -- right-hand side --------------------------------------------------------------
    def rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        """``dx/dt``: plants under the linearizing feedback, multipliers, estimator.

        Parameters
        ----------
        t : float
            Time in seconds (the closed loop is autonomous: not used).
        x : numpy.ndarray, shape (size,)
            The closed-loop state.

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        game, ch, lay, g = self.game, self.channels, self.layout, self.gains
        N, n = lay.n_players, game.n_strategy
        parts = self.split(x)
        plant, mu, z, eta, w = parts["plant"], parts["mu"], parts["z"], parts["eta"], parts["w"]
        xi = self.chain_coordinates(plant)
        gamma = self.gradient_gains
        # mu holds the free duals ζ of inequality rows: their multipliers are max(0, ζ)
        mult = game.rows.multipliers(mu)
        if self.inbox:
            y = xi[:, 0].reshape(N, n)  # the physical output drives the rule
        else:
            y = np.clip(xi[:, 0], self._lo, self._hi).reshape(N, n)
        grad = (game.grad(y, eta) + game.rows.transpose_times(mult)).ravel()
        if lay.n_anchor:  # the proximal term ε(q − ŷ) of the units without curvature
            ac, anchor = self.anchor_channels, parts["anchor"]
            moved = y.ravel()[ac] - anchor
            grad[ac] += self.proximal_weight * moved
        if self.inbox:
            nu = -(xi @ self._K) + np.clip(xi[:, 0] - gamma * grad, self._lo, self._hi)
        else:
            nu = -(xi @ self._K) + y.ravel() - gamma * grad
        v = (nu - np.einsum("ck,ck->c", ch.f_x, plant) - ch.f_d * ch.dist) / ch.g
        dplant = np.einsum("cjk,ck->cj", ch.A, plant) + ch.B * v[:, None] + ch.E * ch.dist[:, None]
        Lmu = self.L @ mu
        Ay = np.einsum("iln,in->il", game.rows.A, y)
        dmu = -g.consensus_gain * Lmu - z + self.multiplier_gain * (Ay - game.rows.d)
        dmu = dmu + self.dual_gain * (mult - mu)  # 0 but where a dual is below zero
        dz = (g.consensus_gain * g.integral_gain) * Lmu
        deta = (-eta - self.L @ eta - self.L @ w + N * game.phi(y)) / g.epsilon
        coupling = self.LT if g.estimator == "transpose" else self.L
        dw = (coupling @ eta) / g.epsilon
        out = np.empty_like(x)
        out[lay.plant] = dplant.ravel()
        out[lay.mu] = dmu.ravel()
        out[lay.z] = dz.ravel()
        out[lay.eta] = deta.ravel()
        out[lay.w] = dw.ravel()
        if lay.n_anchor:
            out[lay.anchor] = self.anchor_rate * moved
        return out

    # -- affine assembly --------------------------------------------------------------
    @cached_property
    def affine_split(self) -> AffineSplit:
        """The closed loop as ``dx/dt = A0 x + G·clip(C1 x + c1, lo, hi) + c0`` (affine games only).

        Printed form: ``C1 x + c1 = ξ_1`` and the clipped outputs enter the
        plants, the multipliers and the estimator. In-box form: the argument is
        ``ξ_1 − Γ(∇J(ξ_1, η) + Aᵀμ)`` and its projection enters the plants only;
        ``ξ_1`` enters the rest linearly (in ``A0``). Only the projection
        depends on the active set, so every ``(M_S, b_S)`` follows from these
        constant parts by :meth:`affine_system`, and the right-hand side costs
        three sparse products (the fast path of the simulation core). Assembled
        entry by entry (one COO list per matrix), which for small systems is far
        cheaper than block-matrix algebra.
        """
        game, ch, lay, g = self.game, self.channels, self.layout, self.gains
        if not game.affine:
            raise GainError("the game is not affine", field="game")
        N, n, l, m = lay.n_players, game.n_strategy, lay.n_rows, lay.n_aggregate
        C, nx, size = lay.n_channels, lay.n_states, lay.size
        eps, kappa, gamma = g.epsilon, self.multiplier_gain, self.gradient_gains
        y0, e0 = np.zeros((N, n)), np.zeros((N, m))
        Gy = game.grad_y(y0, e0)  # (N, n, n)
        Ge = game.grad_eta(y0, e0)  # (N, n, m)
        Phi = game.phi_y(y0)  # (N, m, n)
        Arow = game.rows.A  # (N, l, n)
        ineq = np.asarray(game.rows.inequality, dtype=bool)
        # equality rows' multipliers enter the arguments linearly, inequality rows' clipped
        Arow_eq = Arow * (~ineq)[None, :, None]
        dual_index, c_dual = self.dual_index, self.dual_gain
        nd = dual_index.size
        bg = ch.B / ch.g[:, None]  # (C, nx): where the plant input enters, over g
        mu0, eta0, w0, z0 = lay.mu.start, lay.eta.start, lay.w.start, lay.z.start
        ci = np.arange(C)
        player, coord = ci // n, ci % n
        px = np.arange(nx)
        # plant row (c, p) of channel c; player i = c // n, coordinate j = c % n
        prow = ci[:, None] * nx + px[None, :]  # (C, nx)
        k_l, q_m, jn, ip = np.arange(l), np.arange(m), np.arange(n), np.arange(N)
        cols_i = player[:, None] * n + jn[None, :]  # channels of the same player
        mu_cols = mu0 + player[:, None] * l + k_l[None, :]  # (C, l): the player's μ
        eta_cols = eta0 + player[:, None] * m + q_m[None, :]  # (C, m): the player's η
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

        def put(r: np.ndarray, c: np.ndarray, v: np.ndarray) -> None:
            r, c, v = np.broadcast_arrays(r, c, v)
            parts.append((r.ravel(), c.ravel(), v.ravel()))

        # A small loop is assembled dense and converted once at the end: scipy.sparse's
        # per-call overhead (index checks, format changes) is most of its cost there.
        dense = size <= DENSE_SPLIT_MAX_STATES

        def assemble(shape: tuple[int, int]) -> Any:
            rows, cols, vals = (np.concatenate(a) for a in zip(*parts, strict=True))
            parts.clear()
            if dense:  # duplicates add up, in order, as sum_duplicates does
                flat = rows.astype(np.intp) * shape[1] + cols
                return np.bincount(flat, vals, shape[0] * shape[1]).reshape(shape)
            M = sp.csr_array(sp.coo_array((vals, (rows, cols)), shape=shape))
            M.sum_duplicates()
            return M

        # proximal anchors ŷ' = β(q − ŷ) and the term ε(q − ŷ) in their channels' gradients
        ac, eps_a, beta = self.anchor_channels, self.proximal_weight, self.anchor_rate
        na = ac.size
        a0 = lay.anchor.start + np.arange(na)

        def matrices() -> tuple[Any, ...]:
            """``A0``, ``G``, ``C1`` and the blocks the affine terms are made of."""
            # ξ_1 of each channel: Sel x + xi1_const
            # (ξ_1 = C x under the paper's wrapping; the set-point model's output under "set-point")
            put(ci[:, None], prow, ch.T[:, 0])
            sel = assemble((C, size))
            # Where the output q (ξ_1 in-box, y printed) enters the multipliers and the estimator.
            put((mu0 + ip[:, None, None] * l + k_l[None, :, None]), (ip[:, None, None] * n + jn[None, None, :]),
                kappa * Arow)  # fmt: skip
            put((eta0 + ip[:, None, None] * m + q_m[None, :, None]), (ip[:, None, None] * n + jn[None, None, :]),
                (N / eps) * Phi)  # fmt: skip
            if na:
                put(a0, ac, beta)
            rule_q = assemble((size, C))
            # Γ(∇J + Aᵀμ) per channel: its ξ_1/y part (C × C) and its μ, η part (C × size)
            put(ci[:, None], cols_i, gamma[:, None] * Gy[player, coord, :])
            if na:
                put(ac, ac, gamma[ac] * eps_a)
            grad_q = assemble((C, C))
            put(ci[:, None], mu_cols, gamma[:, None] * Arow_eq[player, :, coord])
            put(ci[:, None], eta_cols, gamma[:, None] * Ge[player, coord, :])
            if na:
                put(ac, a0, -gamma[ac] * eps_a)
            grad_x = assemble((C, size))
            # plants under the feedback: A_c − (B_c/g_c)(K·T_c + f_x,c), block diagonal
            KT = np.einsum("r,crk->ck", self._K, ch.T)
            blocks = ch.A - np.einsum("cp,ck->cpk", bg, KT + ch.f_x)
            put(prow[:, :, None], prow[:, None, :], blocks)
            # the rule: Laplacian blocks (L ⊗ I)
            Lc = self.L.tocoo()
            coupling = (self.LT if g.estimator == "transpose" else self.L).tocoo()

            def kron(base: int, col_base: int, A: Any, width: int, scale: float) -> None:
                k = np.arange(width)
                put(base + A.row[:, None] * width + k[None, :], col_base + A.col[:, None] * width + k[None, :],
                    scale * A.data[:, None])  # fmt: skip

            kron(mu0, mu0, Lc, l, -g.consensus_gain)
            put(mu0 + np.arange(N * l), z0 + np.arange(N * l), -1.0)
            kron(z0, mu0, Lc, l, g.consensus_gain * g.integral_gain)
            put(eta0 + np.arange(N * m), eta0 + np.arange(N * m), -1.0 / eps)
            kron(eta0, eta0, Lc, m, -1.0 / eps)
            kron(eta0, w0, Lc, m, -1.0 / eps)
            kron(w0, eta0, coupling, m, 1.0 / eps)
            if na:
                put(a0, a0, -beta)
            A0 = assemble((size, size))
            # the plant input per unit of ν: column c of B_S (C columns)
            put(prow, ci[:, None], bg)
            to_plant = assemble((size, C))
            if self.inbox:
                # ν = −Kξ + clip(ξ_1 − Γ(∇J(ξ_1, η) + Aᵀμ)); ξ_1 enters μ and η linearly.
                A0 = sp.csr_array(A0 + rule_q @ sel)
                C1 = sp.csr_array(sel - grad_q @ sel - grad_x)
                G = sp.csr_array(to_plant)
            else:
                # ν = −Kξ + y − Γ(∇J(y, η) + Aᵀμ), y = clip(ξ_1): y enters the plants, μ and η.
                eye = np.eye(C) if dense else sp.eye_array(C)
                A0 = sp.csr_array(A0 - to_plant @ grad_x)
                G = sp.csr_array(to_plant @ (eye - grad_q) + rule_q)
                C1 = sp.csr_array(sel)
            H = None
            if nd:
                # ζ's projections: max(0, ζ) enters ζ' as c·max(0, ζ) − c·ζ, and each unit's
                # gradient as Γ·A_iᵀμ_i (in the in-box form inside its channel's argument).
                jd = np.arange(nd)
                own = sp.csr_array((np.ones(nd), (jd, dual_index)), shape=(nd, size))
                leak = sp.csr_array((np.full(nd, c_dual), (dual_index, jd)), shape=(size, nd))
                A0 = sp.csr_array(A0 - sp.csr_array((np.full(nd, c_dual), (dual_index, dual_index)),
                                                    shape=(size, size)))  # fmt: skip
                k_in = np.flatnonzero(ineq)
                q = k_in.size
                # M[c, j]: Γ_c·A_i[k, coord(c)] for dual j = (i, k) of the channel's own player
                jcol = player[:, None] * q + np.arange(q)[None, :]  # (C, q)
                Mv = gamma[:, None] * Arow[player][:, k_in, :][ci, :, coord]
                Mgrad = sp.csr_array((Mv.ravel(), (np.repeat(ci, q), jcol.ravel())), shape=(C, nd))
                if self.inbox:
                    H = sp.csr_array(sp.bmat([[None, -Mgrad], [sp.csr_array((nd, C)), None]]))
                    G = sp.csr_array(sp.hstack([G, leak]))
                else:
                    G = sp.csr_array(sp.hstack([G, leak - sp.csr_array(to_plant) @ Mgrad]))
                C1 = sp.csr_array(sp.vstack([sp.csr_array(C1), own]))
            for M in (A0, G, C1):
                M.sum_duplicates()
            made = (A0, G, C1, rule_q, grad_q, to_plant, H)
            for M in made:  # shared by every split of equal content
                if M is not None:
                    (M if isinstance(M, np.ndarray) else M.data).flags.writeable = False
            return made

        if dense:
            # Shared by loops that differ only in their affine terms (a new price intercept,
            # demand): keyed by every array and number ``matrices`` reads.
            h = hashlib.blake2b(digest_size=20)
            h.update(repr((N, n, l, m, C, nx, size, eps, kappa, g.consensus_gain, g.estimator,
                           self.inbox, c_dual, g.integral_gain)).encode())  # fmt: skip
            for v in (Gy, Ge, Phi, Arow, gamma, bg, self._K, ch.T, ch.A, ch.f_x,
                      self.L.data, self.L.indices, self.L.indptr, ineq):  # fmt: skip
                a = np.ascontiguousarray(v)
                h.update(repr((a.dtype.str, a.shape)).encode())
                h.update(a.tobytes())
            if na:
                h.update(repr(("anchors", beta)).encode())
                h.update(np.ascontiguousarray(ac).tobytes() + np.ascontiguousarray(eps_a).tobytes())
            A0, G, C1, rule_q, grad_q, to_plant, H = _SPLIT_MATRICES.get_or_create(
                h.digest(), matrices
            )
        else:
            A0, G, C1, rule_q, grad_q, to_plant, H = matrices()
        # the terms' price-free part, for loops of a new price (with_game)
        self._price_free = self._price_free_terms(rule_q, grad_q)
        self._to_plant = to_plant
        c0, c1 = self._affine_terms(to_plant)
        return AffineSplit(A0, G, C1, c0, self._proj_lo, self._proj_hi, c1, H=H)

    def _price_free_terms(self, rule_q: Any, grad_q: Any) -> tuple[np.ndarray, np.ndarray, Any]:
        """What of ``c0`` and ``c1`` no gradient's constant (no price intercept) enters:
        ``(c0, c1)`` before it is added, and the block it enters ``c0`` through."""
        game, ch, lay, g = self.game, self.channels, self.layout, self.gains
        N, n = lay.n_players, game.n_strategy
        eps, kappa = g.epsilon, self.multiplier_gain
        phi0 = game.phi(np.zeros((N, n))).ravel()  # (N·m)
        bg = ch.B / ch.g[:, None]
        xi1_const = ch.t_d[:, 0] * ch.dist
        const_nu = -np.einsum("r,cr->c", self._K, ch.t_d) * ch.dist
        c0 = np.zeros(lay.size)
        c0[lay.plant] = (
            bg * const_nu[:, None] + ch.E * ch.dist[:, None] - bg * (ch.f_d * ch.dist)[:, None]
        ).ravel()
        c0[lay.mu] = -kappa * game.rows.d.ravel()
        c0[lay.eta] = (N / eps) * phi0
        if self.inbox:
            c1 = xi1_const - grad_q @ xi1_const
            c0 += rule_q @ xi1_const
        else:
            c1 = xi1_const
        c0.flags.writeable = False  # the in-box form's c0 itself, shared with its new-price loops
        return c0, c1

    def _affine_terms(self, to_plant: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(c0, c1)`` of :attr:`affine_split`: the price-free part with ``−Γ·∇J(0)``
        added (to the in-box form's arguments, to the printed form's ``c0``). In the in-box
        form ``c0`` is the price-free part itself (the same array)."""
        lay, gamma = self.layout, self.gradient_gains
        c0, c1 = self._price_free
        N, n, m = lay.n_players, self.game.n_strategy, lay.n_aggregate
        g0 = self.game.grad(np.zeros((N, n)), np.zeros((N, m))).ravel()  # (N·n)
        if self.inbox:
            c1 = c1 - gamma * g0
        else:
            c0 = c0 - to_plant @ (gamma * g0)
        c1 = np.concatenate([np.asarray(c1, dtype=float), np.zeros(self.dual_index.size)])
        return c0, c1

    def _with_terms(self, split: AffineSplit, to_plant: Any) -> AffineSplit:
        """``split`` (of a loop with this one's linear part) with this loop's affine terms."""
        c0, c1 = self._affine_terms(to_plant)
        return dataclasses.replace(split, c0=c0, c1=c1)

    def with_game(self, game: Game) -> ClosedLoop | None:
        """This loop for ``game`` when the two games differ in their gradients' constant alone.

        A new price intercept ``p0`` moves ``∇J(0)`` and nothing else of an affine
        dispatch game: the loop for it has this loop's channels, graph, gains and
        linear part (``A0``, ``G``, ``C1``, shared), only its affine terms ``c0``,
        ``c1`` are computed again, so nothing that reads no price is assembled,
        keyed or checked again (the zero dynamics of a network loop, whose linear
        part is this one's, included). Whether the games differ only there is
        checked on what the loop reads of them: their Jacobians, the aggregator at
        zero, the coupled rows and the boxes.

        Parameters
        ----------
        game : Game
            The new game.

        Returns
        -------
        ClosedLoop or None
            None when the games differ in more, or the loop has proximal anchors
            (whose rate reads the game's equilibrium): build the loop anew then.

        Examples
        --------
        >>> import dispatch
        >>> from dispatch.simulate import build_closed_loop
        >>> s = dispatch.load_scenario()
        >>> loop = build_closed_loop(s)
        >>> other = loop.with_game(s.replace(price=type(s.price)(81.0, s.price.a)).game())
        >>> other.affine_split.A0 is loop.affine_split.A0, other.game is not loop.game
        (True, True)
        >>> loop.with_game(s.replace(price=type(s.price)(81.0, 0.02)).game()) is None
        True
        """
        mine = self.game
        kind = type(self)
        if (
            # a loop whose split adds terms of its own must say how a new game's are added
            (
                kind.affine_split is not ClosedLoop.affine_split
                and kind._with_terms is ClosedLoop._with_terms
            )
            or self.layout.n_anchor
            or not (mine.affine and game.affine)
            or mine.names != game.names
            or mine.n_aggregate != game.n_aggregate
            or game.n_strategy != mine.n_strategy
            or game.n_rows != mine.n_rows
        ):
            return None
        N, n, m = self.layout.n_players, mine.n_strategy, mine.n_aggregate
        y0, e0 = np.zeros((N, n)), np.zeros((N, m))
        # an affine game is its Jacobians and its constants: all of them but ∇J(0) equal
        pairs = (
            (mine.grad_y(y0, e0), game.grad_y(y0, e0)),
            (mine.grad_eta(y0, e0), game.grad_eta(y0, e0)),
            (mine.phi_y(y0), game.phi_y(y0)),
            (mine.phi(y0), game.phi(y0)),
            (mine.rows.A, game.rows.A),
            (mine.rows.d, game.rows.d),
            (mine.rows.inequality, game.rows.inequality),
            (mine.box.lower, game.box.lower),
            (mine.box.upper, game.box.upper),
        )
        if not all(np.array_equal(a, b) for a, b in pairs):
            return None
        split = self.affine_split
        new = copy.copy(self)
        new.game = game
        # the affine split is the one property read from the game: the new game's terms
        new.__dict__["affine_split"] = new._with_terms(split, self._to_plant)
        return new

    def affine_system(self, active: np.ndarray) -> tuple[sp.csr_array, np.ndarray]:
        """``(M_S, b_S)`` with ``dx/dt = M_S x + b_S`` while the active set is ``S``.

        ``active`` (per channel, −1/0/+1) fixes which projections clip: a free
        channel passes its argument ``C1 x + c1``, a clipped one holds it at its bound.

        Parameters
        ----------
        active : array_like of int, shape (P,)
            The active set, as :meth:`active_set` gives it.

        Returns
        -------
        M_S : scipy.sparse.csr_array, shape (size, size)
        b_S : numpy.ndarray, shape (size,)

        Raises
        ------
        GainError
            The game is not affine.
        """
        split = self.affine_split
        C1, c1, free, bound = split.frozen(active)
        M = split.linear + split.G @ sp.diags_array(free) @ C1
        return sp.csr_array(M), split.c0 + split.G @ (bound + free * c1)

    def equilibrium_state(self, y_star: np.ndarray, mu_star: np.ndarray) -> np.ndarray:
        """The closed loop's equilibrium for a reference ``(y*, μ*)`` (Lemma 3).

        ``μ_i = μ*``, ``η_i = σ(y*)``; ``z`` and ``w`` solve the consensus
        balances with ``Σz = 0`` and ``Σw = 0`` (their conserved sums start at
        zero); the free dual of an inequality row with slack rests at
        ``ζ̄ = κ·(Σ A y* − Σ d)/(c·N) < 0`` (see the class notes); each plant rests where ``ξ = (ξ_1*, 0, …, 0)``: ``ξ_1* = y*`` in the
        in-box form; ``ξ_1* = y* − Γ(∇J(y*, σ*) + A_iᵀμ*)`` in the printed one,
        outside the box where a limit binds.

        Parameters
        ----------
        y_star : array_like, shape (N, n) or (N·n,)
            Equilibrium strategies (MW for dispatch).
        mu_star : array_like, shape (l,) or (N, l)
            Equilibrium multiplier ($/MWh for dispatch), the same for every agent
            (≥ 0 on inequality rows).

        Returns
        -------
        numpy.ndarray, shape (size,)

        Examples
        --------
        >>> import numpy as np, dispatch
        >>> from dispatch.simulate import build_closed_loop
        >>> loop = build_closed_loop(dispatch.load_scenario())
        >>> eq = dispatch.equilibrium()
        >>> x = loop.equilibrium_state(eq.y, [eq.multiplier])
        >>> bool(np.max(np.abs(loop.rhs(0.0, x))) < 1e-9)
        True
        """
        game, ch, lay = self.game, self.channels, self.layout
        N, n, l, m = lay.n_players, game.n_strategy, lay.n_rows, lay.n_aggregate
        y = np.asarray(y_star, dtype=float).reshape(N, n)
        mu = np.broadcast_to(np.atleast_1d(np.asarray(mu_star, dtype=float)), (N, l))
        sigma = game.sigma(y)
        eta = np.broadcast_to(sigma, (N, m))
        if self.inbox:
            xi1 = y.ravel().copy()
        else:
            grad = game.grad(y, eta) + game.rows.transpose_times(mu)
            xi1 = y.ravel() - self.gradient_gains * grad.ravel()
        # z_i = κ(A_i y_i − d_i) (μ in consensus); w from −η − Lw + Nφ = 0 with Σw = 0.
        z = self.multiplier_gain * (np.einsum("iln,in->il", game.rows.A, y) - game.rows.d)
        rows = game.rows
        dual = mu
        if rows.n_inequality:
            slack = np.minimum(rows.residual(y), 0.0)  # (l,)
            resting = rows.inequality & (mu[0] <= 0.0)
            dual = np.where(
                resting, self.multiplier_gain * slack / (self.dual_gain * N), np.maximum(mu, 0.0)
            )
            dual = np.where(rows.inequality, dual, mu)
            z = z + np.where(rows.inequality, self.dual_gain * (np.maximum(dual, 0.0) - dual), 0.0)
        rhs_w = N * game.phi(y) - eta
        w = _solve_laplacian(self.L, rhs_w)
        w = w - w.mean(axis=0)
        # Plant at rest with ξ = (ξ_1*, 0, …): [T; A] x = [ξ − t_d·d; −E·d] per channel
        # (consistent, so the pseudo-inverse gives the exact rest point).
        target = np.zeros((lay.n_channels, ch.order))
        target[:, 0] = xi1
        stacked = np.concatenate([ch.T, ch.A], axis=1)
        rhs = np.concatenate([target - ch.t_d * ch.dist[:, None], -ch.E * ch.dist[:, None]], axis=1)
        plant = np.einsum("ckj,cj->ck", np.linalg.pinv(stacked), rhs)
        x = np.empty(lay.size)
        x[lay.plant] = plant.ravel()
        x[lay.mu] = np.broadcast_to(dual, (N, l)).ravel()
        x[lay.z] = z.ravel()
        x[lay.eta] = eta.ravel()
        x[lay.w] = w.ravel()
        if lay.n_anchor:  # at rest each anchor is where its unit is: the term ε(q − ŷ) is 0
            x[lay.anchor] = self._anchored_output(x)
        return x


def _solve_laplacian(L: sp.csr_array, rhs: np.ndarray) -> np.ndarray:
    """Solve ``L w = rhs`` (columns of rhs sum to zero) with ``Σ w = 0``.

    ``L`` of a strongly connected balanced digraph has rank N − 1 with kernel
    ``1`` on both sides; the bordered system ``[[L, 1], [1ᵀ, 0]]`` is regular.
    """
    N = L.shape[0]
    ones = np.ones((N, 1))
    bordered = sp.bmat([[L, ones], [ones.T, None]], format="csc")
    full = np.vstack([rhs, np.zeros((1, rhs.shape[1]))])
    if N > 2000:
        # Sparse LU fills in on well-connected random graphs (10⁴ nodes: tens of
        # seconds); their Laplacians are well conditioned, so GMRES is fast.
        A = sp.csr_array(bordered)
        sols = []
        for b in full.T:
            scale = max(float(np.max(np.abs(b))), 1e-300)
            x, info = gmres(A, b / scale, rtol=1e-13, atol=0.0, restart=100, maxiter=50)
            x *= scale
            if info != 0 or np.max(np.abs(A @ x - b)) > 1e-9 * scale:
                break
            sols.append(x)
        else:
            return np.column_stack(sols)[:N]
    lu = splu(bordered)
    sol = lu.solve(full)
    return sol[:N]
