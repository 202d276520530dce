"""The closed loop under discrete communication: held copies of what the units hear.

The rule's Laplacian terms (``(Lμ)_i``, ``(Lη)_i``, ``(Lw)_i``, ``(Lᵀη)_i``) are the
only places where a unit reads another's state. Under periodic or event-triggered
communication each receiver holds the last value it received (zero-order hold), and
each unit uses, in those same terms, its own last broadcast value: the values a
link's two ends use then agree, so that ``1ᵀL = 0`` still conserves ``Σz`` and
``Σw`` (with its own current value instead, ``Σz`` would drift by every
difference between a state and its broadcast, and the balance would be lost).
Everything else (plant, the unit's own μ, z, η, w in the rest of its rule) stays
continuous.

:class:`HeldLoop` appends the held copies to the state with zero derivative, so
that between communication instants the loop is again ``dx/dt = A0 x +
G·clip(C1 x + c1) + c0`` and the exact stepper integrates it unchanged; an instant
is a jump of some copies to the sender's current values. The Laplacian part is
found as the difference between the loop's linear part and that of the same loop
on an empty graph, so the wrapper holds for any rows the rule has.

The certificate of a periodic scheme is the sampled-data map of the linearization
(active set frozen at the equilibrium): over one period ``T`` with held values
taken at its start (and, with a fixed delay ``τ = qT + r``, arriving ``τ`` later),
the state maps linearly to the next period's; the scheme is locally stable when the
map's spectral radius, conserved sums set aside, is below 1
(:func:`sampled_spectral_radius`, :func:`largest_stable_period`, :func:`delay_margin`).
"""

from __future__ import annotations

import copy
import math
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from dispatch.control.normalize import criterion_scales
from dispatch.control.operator_radius import arpack_seed, operator_radius
from dispatch.control.rule import AffineSplit, Channels, ClosedLoop, StateLayout
from dispatch.errors import GainError
from dispatch.options import get as option

__all__ = [
    "COMMUNICATION_MODES",
    "PERIOD_GAIN_CANDIDATES",
    "PERIOD_GAIN_REFINED",
    "PERIOD_GAIN_STEPS",
    "HeldLoop",
    "delay_margin",
    "largest_stable_period",
    "sampled_rate",
    "sampled_spectral_radius",
]

#: ``"continuous"``: every unit hears its neighbours at every instant (the rule as it
#: is); ``"periodic"``: every unit broadcasts every ``period_s``; ``"event"``: each unit
#: broadcasts when its own triggering rule fires.
COMMUNICATION_MODES = ("continuous", "periodic", "event")

#: Longest period the certificate tries (s).
MAX_PERIOD_S = 100.0
#: Messages in flight at most in the delayed map (a delay of this many periods).
MAX_PIPELINE = 40

#: The candidates of a gain choice for a period: each varies the automatic gains'
#: estimator time scale ε (s), consensus gain α and multiplier step ρ by these factors.
PERIOD_GAIN_CANDIDATES = {
    "epsilon": (1.0, 10.0, 100.0, 1000.0),
    "consensus_gain": (1.0, 0.3, 0.1, 0.03, 0.01),
    "multiplier_step": (1.0, 0.3),
}
#: The gains the choice then refines from the best candidate, one at a time, and the
#: factors of its steps (each tried up and down, the step shrinking when none helps).
PERIOD_GAIN_REFINED = ("epsilon", "consensus_gain", "integral_gain", "multiplier_step")
PERIOD_GAIN_STEPS = (3.0, 1.7, 1.3)

# The slow continuous modes the operator's eigenvalues are also sought from.
_SLOW_MODES = 12

# Spectral radii within this of 1 count as unstable (the map's modes near 1 decay in
# thousands of periods at best).
_RADIUS_MARGIN = 1e-9


def _dense_linear(split: AffineSplit) -> np.ndarray:
    """``A0 + U V`` of a split as a dense array."""
    M = split.A0.toarray()
    if split.U is not None and split.V is not None:
        M = M + split.U.toarray() @ split.V.toarray()
    return M


def _owners(loop: ClosedLoop) -> np.ndarray:
    """The agent each state belongs to (plant channels, μ, z, η, w); −1 for the network's."""
    lay = loop.layout
    N = lay.n_players
    owner = np.full(lay.size, -1, dtype=np.intp)
    owner[lay.plant] = np.repeat(np.arange(lay.n_channels) // loop.game.n_strategy, lay.n_states)
    for block, width in ((lay.mu, lay.n_rows), (lay.z, lay.n_rows),
                         (lay.eta, lay.n_aggregate), (lay.w, lay.n_aggregate)):  # fmt: skip
        owner[block] = np.repeat(np.arange(N), width)
    owner[lay.anchor] = loop.anchor_channels // loop.game.n_strategy  # local, never sent
    return owner


@dataclass(frozen=True, eq=False)
class HeldLoop:
    """A closed loop with held copies of the broadcast quantities in its state.

    The state is ``[x, h]``: ``x`` the loop's own (plants, rule, network), ``h`` one
    entry per (receiver, state it hears): ``h_k`` is what unit ``receiver[k]`` holds of
    state ``column[k]`` (of unit ``sender[k]``; ``receiver == sender``: its own last
    broadcast). ``dh/dt = 0``; the loop's Laplacian part reads ``h`` instead of ``x``.
    Stepped like any closed loop (:attr:`affine_split`, :attr:`layout`, :attr:`channels`).

    With ``shared=True`` there is one copy per broadcast state, read by every unit that
    hears it (and by its sender): right when every message reaches all its receivers at
    one instant (no losses, a fixed delay), and far fewer states.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    shared : bool, default False
        One copy per broadcast state instead of one per (receiver, state).

    Examples
    --------
    >>> import numpy as np, dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> loop = build_closed_loop(dispatch.load_scenario())
    >>> held = HeldLoop(loop)
    >>> xa = held.augment(loop.initial_state())
    >>> bool(np.allclose(held.affine_split.rhs(xa)[: loop.layout.size],
    ...                  loop.affine_split.rhs(loop.initial_state())))
    True
    """

    loop: ClosedLoop
    shared: bool = False

    def __post_init__(self) -> None:
        if not self.loop.game.affine:
            raise GainError("discrete communication needs an affine game", field="communication")

    @cached_property
    def _parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The linear part, its Laplacian part D and the held copies (receiver, column)."""
        loop = self.loop
        full = loop.affine_split
        bare = copy.copy(loop)  # the same loop on an empty graph (nothing else rebuilt)
        empty = sp.csr_array(loop.L.shape, dtype=float)
        bare.L, bare.LT = empty, empty
        bare.__dict__.pop("affine_split", None)
        none = bare.affine_split
        for name in ("G", "C1", "H"):  # H: projections read by other projections
            a, b = getattr(full, name), getattr(none, name)
            if a is None and b is None:
                continue
            if (a is None or b is None) or (
                (a != b).nnz if sp.issparse(a) else not np.array_equal(a, b)
            ):
                raise GainError(f"the graph enters the split's {name}: cannot hold it",
                                field="communication")  # fmt: skip
        if not (np.array_equal(full.c0, none.c0) and np.array_equal(full.c1, none.c1)):
            raise GainError("the graph enters the split's constant terms", field="communication")
        linear = _dense_linear(full)
        D = linear - _dense_linear(none)
        D[np.abs(D) <= 1e-14 * max(1.0, float(np.max(np.abs(linear))))] = 0.0
        owner = _owners(loop)
        rows, cols = np.nonzero(D)
        if rows.size and (owner[rows].min() < 0 or owner[cols].min() < 0):
            raise GainError("the graph couples states no unit owns", field="communication")
        pairs = np.unique(np.stack([owner[rows], cols], axis=1), axis=0)
        return linear, D, pairs[:, 0].copy(), pairs[:, 1].copy(), owner

    @property
    def size(self) -> int:
        """States of the held loop: the loop's and one per held copy."""
        return self.loop.layout.size + self.receiver.size

    @property
    def held(self) -> slice:
        """Where the held copies sit in the state."""
        return slice(self.loop.layout.size, self.size)

    @property
    def hearing(self) -> tuple[np.ndarray, np.ndarray]:
        """``(unit, state)``: every unit and each state it hears (its own broadcast included)."""
        return self._parts[2], self._parts[3]

    @cached_property
    def _copies(self) -> tuple[np.ndarray, np.ndarray]:
        recv, col = self.hearing
        if not self.shared:
            return recv, col
        col = np.unique(col)
        return self._parts[4][col], col

    @property
    def receiver(self) -> np.ndarray:
        """The unit holding each copy (index into the players; shared: its sender)."""
        return self._copies[0]

    @property
    def column(self) -> np.ndarray:
        """The state of the loop each copy is of."""
        return self._copies[1]

    def copy_of(self, unit: int, state: int) -> int | None:
        """The copy that ``unit`` reads of ``state`` (None: it does not hear it).

        Parameters
        ----------
        unit : int
            A unit (index into the players).
        state : int
            A state of the loop.

        Returns
        -------
        int or None
        """
        return self._copy_index.get((int(unit), int(state)))

    @cached_property
    def _copy_index(self) -> dict[tuple[int, int], int]:
        recv, col = self.hearing
        if not self.shared:
            return {(int(r), int(c)): k for k, (r, c) in enumerate(zip(recv, col, strict=True))}
        where = {int(c): k for k, c in enumerate(self.column)}
        return {(int(r), int(c)): where[int(c)] for r, c in zip(recv, col, strict=True)}

    @property
    def sender(self) -> np.ndarray:
        """The unit each copy comes from."""
        return self._parts[4][self.column]

    @property
    def broadcast(self) -> np.ndarray:
        """The states some unit hears (sorted): what a message carries, by sender."""
        return np.unique(self.column)

    @property
    def layout(self) -> StateLayout:
        """The loop's :class:`~dispatch.control.rule.StateLayout` (plants first, as before)."""
        return self.loop.layout

    @property
    def channels(self) -> Channels:
        """The loop's channels."""
        return self.loop.channels

    @property
    def laplacian_part(self) -> np.ndarray:
        """``D``: the part of the loop's linear term that reads other units (dense)."""
        return self._parts[1]

    @cached_property
    def affine_split(self) -> AffineSplit:
        """``d[x, h]/dt``: the loop with its Laplacian part reading ``h``, and ``dh/dt = 0``."""
        linear, D, _, _, owner = self._parts
        recv, col = self.receiver, self.column
        n, size = self.loop.layout.size, self.size
        A = np.zeros((size, size))
        A[:n, :n] = linear - D
        # row r reads copy k when its unit holds it: D[r, column[k]] for owner[r] == receiver[k]
        # (a shared copy is read by every unit that hears its state)
        mine = owner[:n, None] == recv[None, :]
        A[:n, n:] = D[:, col] if self.shared else np.where(mine, D[:, col], 0.0)
        base = self.loop.affine_split
        C = base.C1.shape[0]
        G = sp.csr_array(sp.vstack([base.G, sp.csr_array((size - n, C))]))
        C1 = sp.csr_array(sp.hstack([base.C1, sp.csr_array((C, size - n))]))
        c0 = np.concatenate([base.c0, np.zeros(size - n)])
        # H maps projections to projections (the in-box channels read the line
        # multipliers): no state enters it, so it carries over unchanged
        return AffineSplit(sp.csr_array(A), G, C1, c0, base.lo, base.hi, base.c1, H=base.H)

    def augment(self, x: np.ndarray, held: np.ndarray | None = None) -> np.ndarray:
        """``[x, h]``: ``h`` given, or every copy equal to its state now (a message at start).

        Parameters
        ----------
        x : numpy.ndarray, shape (loop size,)
            The loop's state.
        held : numpy.ndarray, optional
            The held copies.

        Returns
        -------
        numpy.ndarray, shape (size,)
        """
        return np.concatenate([x, x[self.column] if held is None else held])

    @cached_property
    def scales(self) -> np.ndarray:
        """The unit of each loop state in a trigger's norm: multipliers by the multiplier
        scale, everything else by the power scale (:func:`criterion_scales`)."""
        power, price = criterion_scales(self.loop.game)
        out = np.full(self.loop.layout.size, power)
        lay = self.loop.layout
        out[lay.mu] = price
        out[lay.z] = price
        return out


# ------------------------------------------------------------------ the certificate
@dataclass(frozen=True, eq=False)
class _Deflation:
    """Coordinates without the angle reference, and the conserved sums in them.

    ``x̃ = L x`` (angles relative to the last one), ``x = Q x̃``; ``W`` an orthonormal
    basis of the left null space of ``R = L M Q`` (the linear invariants: ``Σz``,
    ``Σw``). Every held-loop map leaves the range of ``R`` (``W``'s complement)
    invariant and is the identity on the invariants, so the map's spectrum there is
    that of ``Bᵀ L F Q B`` for an orthonormal basis ``B`` of the range, or, with zeros
    added, of ``P L F Q P`` with the projector ``P = I − W Wᵀ``. ``B`` is given when the
    deflation was found by a dense SVD.
    """

    L: sp.csr_array
    Q: sp.csr_array
    W: np.ndarray
    B: np.ndarray | None

    def project(self, v: np.ndarray) -> np.ndarray:
        """``P v``: ``v`` without its conserved components."""
        return v - self.W @ (self.W.T @ v)


def _angle_reference(n: int, angles: slice | None) -> tuple[sp.csr_array, sp.csr_array]:
    """``(L, Q)``: angles relative to the last one, and back with the last at zero."""
    if angles is None or angles.stop <= angles.start:
        eye = sp.csr_array(sp.eye_array(n))
        return eye, eye
    last = angles.stop - 1
    keep = np.delete(np.arange(n), last)
    Q = sp.csr_array((np.ones(n - 1), (keep, np.arange(n - 1))), shape=(n, n - 1))
    rows = np.arange(angles.start, last)
    entries = np.concatenate([np.ones(n - 1), -np.ones(rows.size)])
    at_row = np.concatenate([np.arange(n - 1), rows])
    at_col = np.concatenate([keep, np.full(rows.size, last)])
    return sp.csr_array((entries, (at_row, at_col)), shape=(n - 1, n)), Q


def _deflation(M: sp.csr_array, angles: slice | None, expected: int, dense: bool) -> _Deflation:
    """The angle reference and the conserved sums of the linearization ``M``.

    Dense: an SVD of ``R = L M Q``, its rank counted above 1e-10 of the largest
    singular value (or 1). Sparse (large loops): the ``expected`` invariants solved
    for exactly with a bordered system ``[[Rᵀ, X], [Yᵀ, 0]]`` (random ``X``, ``Y`` of
    ``expected`` columns: nonsingular when ``Rᵀ`` has exactly that many null vectors,
    and then its solutions for ``[0; e_j]`` are null vectors), checked by their
    residuals.
    """
    L, Q = _angle_reference(M.shape[0], angles)
    R = sp.csr_array(L @ M @ Q)
    m = R.shape[0]
    if dense:
        U, sv, _ = scipy.linalg.svd(R.toarray())
        rank = int(np.sum(sv > 1e-10 * max(sv[0], 1.0)))
        return _Deflation(L, Q, U[:, rank:], U[:, :rank])
    if expected == 0:
        return _Deflation(L, Q, np.zeros((m, 0)), None)
    rng = np.random.default_rng(0)
    X, Y = rng.standard_normal((m, expected)), rng.standard_normal((m, expected))
    K = sp.csc_array(sp.block_array([[R.T, sp.csr_array(X)], [sp.csr_array(Y.T), None]]))
    rhs = np.zeros((m + expected, expected))
    rhs[m:, :] = np.eye(expected)
    try:
        sol = spla.splu(K).solve(rhs)
    except RuntimeError as exc:  # singular: more invariants than expected
        raise GainError(f"the linearization's conserved sums are not the {expected} expected: "
                        f"{exc}", field="communication") from exc  # fmt: skip
    W, _ = np.linalg.qr(sol[:m])
    scale = max(float(spla.norm(R, 1)), 1.0)
    residual = float(np.max(np.abs(R.T @ W))) if W.size else 0.0
    if not (np.all(np.isfinite(sol)) and residual <= 1e-10 * scale):
        raise GainError(f"the linearization's conserved sums are not the {expected} expected "
                        f"(residual {residual:.3g})", field="communication")  # fmt: skip
    return _Deflation(L, Q, W, None)


@dataclass(frozen=True, eq=False)
class _SampledLinearization:
    """The linearized loop at its equilibrium split as ``x' = (M − D) x + D_B h``.

    ``A_xx`` and ``A_xh`` dense when ``dense`` (the period map formed and its
    eigenvalues taken), sparse otherwise (the map applied as an operator).
    """

    A_xx: np.ndarray | sp.csr_array  # M − D
    A_xh: np.ndarray | sp.csr_array  # D restricted to the broadcast columns
    select: np.ndarray  # the broadcast columns of x
    deflation: _Deflation  # reduced coordinates (conserved sums, angle reference set aside)
    slow: np.ndarray | None = None  # operator path: the continuous loop's slowest modes (x̃)

    @property
    def dense(self) -> bool:
        """Whether the period map is formed (not applied as an operator)."""
        return self.deflation.B is not None


_HELD_PARTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_HELD_PARTS_LOCK = threading.Lock()


def _held_parts(loop: ClosedLoop) -> tuple[np.ndarray, np.ndarray]:
    """``HeldLoop(loop)``'s Laplacian part and broadcast columns, kept while it lives."""
    with _HELD_PARTS_LOCK:
        parts = _HELD_PARTS.get(loop)
    if parts is None:
        held = HeldLoop(loop)
        (D := held.laplacian_part).flags.writeable = False  # shared by each linearization
        with _HELD_PARTS_LOCK:
            parts = _HELD_PARTS.setdefault(loop, (D, held.broadcast))
    return parts


def _sampled_linearization(
    loop: ClosedLoop, x_star: np.ndarray, active: np.ndarray | None = None
) -> _SampledLinearization:
    M, _ = loop.affine_system(loop.active_set(x_star) if active is None else active)
    M = sp.csr_array(M)
    D, B = _held_parts(loop)
    angles = loop.layout.network if loop.layout.n_network else None
    # the one switch between the formed period map and the operator
    dense = M.shape[0] <= option("sampled_dense_max_states")
    expected = loop.layout.n_rows + loop.layout.n_aggregate
    deflation = _deflation(M, angles, expected, dense)
    if dense:
        return _SampledLinearization(M.toarray() - D, D[:, B], B, deflation)
    Ds = sp.csr_array(D)
    return _SampledLinearization(sp.csr_array(M - Ds), sp.csr_array(Ds[:, B]), B, deflation,
                                 _slow_modes(M, deflation))  # fmt: skip


def _slow_modes(M: sp.csr_array, deflation: _Deflation) -> np.ndarray:
    """An orthonormal basis of the continuous loop's slowest modes, conserved sums removed.

    The eigenvectors of ``R = L M Q`` nearest 0 (shift-invert ARPACK), their real and
    imaginary parts projected off the conserved sums.
    """
    R = sp.csc_array(deflation.L @ M @ deflation.Q)
    k = min(deflation.W.shape[1] + _SLOW_MODES, R.shape[0] - 2)
    try:
        _, U = spla.eigs(
            R, k=k, sigma=option("arpack_shift"), v0=np.ones(R.shape[0]), **arpack_seed()
        )
    except (spla.ArpackNoConvergence, RuntimeError):  # the ARPACK pass alone then
        return np.zeros((R.shape[0], 0))
    parts = deflation.project(np.hstack([U.real, U.imag]))
    Qb, rr, _ = scipy.linalg.qr(parts, mode="economic", pivoting=True)
    keep = np.abs(np.diag(rr)) > 1e-8 * max(abs(rr[0, 0]), 1e-300) if rr.size else []
    return Qb[:, : int(np.sum(keep))]


def _delay_split(period_s: float, delay_s: float) -> tuple[float, int, float]:
    """``(T, q, r)``: the delay ``τ = qT + r`` in whole periods and a remainder."""
    T = float(period_s)
    q = math.floor(delay_s / T + 1e-9)
    r = max(float(delay_s) - q * T, 0.0)
    if q > MAX_PIPELINE:
        raise GainError(f"a delay of {delay_s:g} s is more than {MAX_PIPELINE} periods of "
                        f"{T:g} s", field="communication.delay_s")  # fmt: skip
    return T, q, r


def _period_map(lin: _SampledLinearization, period_s: float, delay_s: float) -> np.ndarray:
    """One period's linear map on ``(x, h, p_1 … p_q)``, reduced (``p_k`` sent k periods ago).

    At each sample the broadcast states are sent; with a delay ``τ = qT + r`` the
    message sent ``q`` periods ago (this one if ``q = 0``) replaces the held values
    ``r`` seconds into the period.
    """
    n, b = lin.A_xx.shape[0], lin.select.size
    T, q, r = _delay_split(period_s, delay_s)
    h0, p0 = n, n + b  # offsets of h and of the pipeline in the extended state
    nw = n + b + q * b  # the message sent now
    ext = nw + b
    A = np.zeros((ext, ext))
    A[:n, :n] = lin.A_xx
    A[:n, h0:p0] = lin.A_xh
    embed = np.zeros((ext, nw))  # z -> extended: the sample
    embed[:nw, :nw] = np.eye(nw)
    embed[nw:, lin.select] = np.eye(b)
    arriving = slice(p0 + (q - 1) * b, p0 + q * b) if q else slice(nw, ext)
    jump = np.eye(ext)
    jump[h0:p0, :] = 0.0
    jump[h0:p0, arriving] = np.eye(b)
    shift = np.zeros((nw, ext))  # extended -> next z: the pipeline moves by one
    shift[: n + b, : n + b] = np.eye(n + b)
    if q:
        shift[p0 : p0 + b, nw:] = np.eye(b)
        for k in range(1, q):
            shift[p0 + k * b : p0 + (k + 1) * b, p0 + (k - 1) * b : p0 + k * b] = np.eye(b)
    first = scipy.linalg.expm(A * r) if r > 0 else np.eye(ext)
    rest = scipy.linalg.expm(A * (T - r))
    F = shift @ rest @ jump @ first @ embed
    extra = nw - n
    basis = lin.deflation.B
    left = scipy.linalg.block_diag(basis.T @ lin.deflation.L.toarray(), np.eye(extra))
    right = scipy.linalg.block_diag(lin.deflation.Q @ basis, np.eye(extra))
    return left @ F @ right


def _period_operator(
    lin: _SampledLinearization, period_s: float, delay_s: float
) -> spla.LinearOperator:
    """The period map of :func:`_period_map`, never formed: ``P L F Q P`` applied.

    The held loop's linear part over the period by ``expm_multiply`` (split where
    the delayed message arrives), then the held copies' reset; on the reduced
    coordinates ``(x̃, h, p_1 … p_q)`` without the conserved sums (``P``).
    """
    n, b = lin.A_xx.shape[0], lin.select.size
    T, q, r = _delay_split(period_s, delay_s)
    defl = lin.deflation
    m = defl.L.shape[0]
    # (x, h) between instants: h is held, the pipeline waits
    flow = sp.csr_array(sp.block_array([[lin.A_xx, lin.A_xh], [None, sp.csr_array((b, b))]]))
    trace = float(lin.A_xx.diagonal().sum())

    def advance(v: np.ndarray, dt: float) -> np.ndarray:
        if dt <= 0.0:
            return v
        return spla.expm_multiply(flow, v, start=0.0, stop=dt, num=2, endpoint=True,
                                  traceA=trace)[-1]  # fmt: skip

    def apply(z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float).ravel()
        x = defl.Q @ defl.project(z[:m])
        held, pipeline = z[m : m + b], z[m + b :].reshape(q, b)
        sent = x[lin.select]  # the message sent now
        xh = advance(np.concatenate([x, held]), r)
        xh[n:] = pipeline[q - 1] if q else sent  # the arriving message
        xh = advance(xh, T - r)
        moved = [sent, pipeline[: q - 1].ravel()] if q else []  # the pipeline moves by one
        return np.concatenate([defl.project(defl.L @ xh[:n]), xh[n:], *moved])

    size = m + b + q * b
    return spla.LinearOperator((size, size), matvec=apply, dtype=float)


def sampled_spectral_radius(
    loop: ClosedLoop, x_star: np.ndarray, period_s: float, delay_s: float = 0.0
) -> float:
    """Spectral radius of the periodic scheme's sampled-data map at the equilibrium.

    The linearization of the loop at ``x_star`` (active set frozen), every unit
    broadcasting every ``period_s`` and its messages held from their arrival,
    ``delay_s`` after sending; the conserved sums (``Σz``, ``Σw``) and the rotor
    angles' common mode set aside. Below 1: the scheme converges locally.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its equilibrium state (:meth:`ClosedLoop.equilibrium_state`).
    period_s : float
        The communication period (s), > 0.
    delay_s : float, default 0
        A fixed delay of every message (s).

    Returns
    -------
    float

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> s = dispatch.load_scenario()
    >>> loop, eq = build_closed_loop(s), dispatch.equilibrium(s)
    >>> x = loop.equilibrium_state(eq.y, [eq.multiplier])
    >>> sampled_spectral_radius(loop, x, 0.01) < 1
    True
    """
    return _radius(_sampled_linearization(loop, x_star), period_s, delay_s)


def _radius(lin: _SampledLinearization, period_s: float, delay_s: float) -> float:
    if not lin.dense:
        op = _period_operator(lin, period_s, delay_s)
        return _operator_radius(op, lin, _delay_split(period_s, delay_s)[1])
    F = _period_map(lin, period_s, delay_s)
    if not np.all(np.isfinite(F)):
        return math.inf
    return float(np.max(np.abs(scipy.linalg.eigvals(F)))) if F.size else 0.0


def _operator_radius(op: spla.LinearOperator, lin: _SampledLinearization, pipeline: int) -> float:
    """The largest modulus among the period operator's eigenvalues (:func:`operator_radius`).

    Its space also starts from the continuous loop's slowest modes (each held copy and
    message in flight equal to its state, as at rest): at short periods their eigenvalues
    (``exp(λT)``, ``λT`` small) crowd near +1, where ARPACK converges to the crowd's
    outer, oscillating members and may miss the top one (case118 at 1.7 ms: 0.999584
    by ARPACK, 0.999633 the formed map's radius).
    """
    start = None
    if lin.slow is not None and lin.slow.shape[1]:
        sent = (lin.deflation.Q @ lin.slow)[lin.select]
        start = np.vstack([lin.slow, *([sent] * (pipeline + 1))])  # (x̃, h, p_1 … p_q)
    return operator_radius(op, start)


def _first_unstable(
    radius: Callable[[float], float], grid: np.ndarray, stable_from: float | None
) -> float:
    """The first value of ``grid`` at which ``radius`` reaches 1, bisected down to 0.1 %
    from the last stable one (``stable_from``, a value known stable, before the grid);
    0 when the first value already does and nothing stable precedes it, inf when none does."""
    prev = stable_from
    for v in grid:
        if radius(float(v)) >= 1.0 - _RADIUS_MARGIN:
            if prev is None:  # nothing stable to bisect from
                return 0.0
            lo, hi = prev, float(v)
            while hi - lo > 1e-3 * hi:
                mid = 0.5 * (lo + hi)
                if radius(mid) >= 1.0 - _RADIUS_MARGIN:
                    hi = mid
                else:
                    lo = mid
            return lo
        prev = float(v)
    return math.inf


def largest_stable_period(
    loop: ClosedLoop, x_star: np.ndarray, max_period_s: float = MAX_PERIOD_S
) -> float:
    """The longest period below which every periodic scheme is locally stable (s).

    Periods on a logarithmic grid from 1 ms to ``max_period_s``, then bisection
    to 0.1 % between the last stable one and the first whose sampled-data map
    (:func:`sampled_spectral_radius`) has a radius of 1 or more.

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its equilibrium state.
    max_period_s : float
        Longest period tried (s).

    Returns
    -------
    float
        inf when every period tried is stable; 0 when even 1 ms is not.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> s = dispatch.load_scenario()
    >>> loop, eq = build_closed_loop(s), dispatch.equilibrium(s)
    >>> T = largest_stable_period(loop, loop.equilibrium_state(eq.y, [eq.multiplier]))
    >>> 0 < T < 100
    True
    """
    lin = _sampled_linearization(loop, x_star)
    grid = np.geomspace(1e-3, max_period_s, 49)
    # no period below the grid is evaluated: a loop unstable at 1 ms answers 0
    return _first_unstable(lambda T: _radius(lin, T, 0.0), grid, None)


def delay_margin(
    loop: ClosedLoop, x_star: np.ndarray, period_s: float, max_delay_s: float | None = None
) -> float:
    """The longest fixed delay below which the periodic scheme stays locally stable (s).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its equilibrium state.
    period_s : float
        The communication period (s).
    max_delay_s : float, optional
        Longest delay tried (default: ``MAX_PIPELINE`` periods, at most 60 s).

    Returns
    -------
    float
        inf when every delay tried is stable; 0 when the scheme is not stable
        without delay.

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> s = dispatch.load_scenario()
    >>> loop, eq = build_closed_loop(s), dispatch.equilibrium(s)
    >>> tau = delay_margin(loop, loop.equilibrium_state(eq.y, [eq.multiplier]), 0.02)
    >>> 0 < tau < 60
    True
    """
    lin = _sampled_linearization(loop, x_star)
    if _radius(lin, period_s, 0.0) >= 1.0 - _RADIUS_MARGIN:
        return 0.0
    top = min(MAX_PIPELINE * period_s, 60.0) if max_delay_s is None else float(max_delay_s)
    grid = np.linspace(top / 48, top, 48)
    # a zero delay is stable (checked above)
    return _first_unstable(lambda tau: _radius(lin, period_s, tau), grid, 0.0)


def sampled_rate(
    loop: ClosedLoop, x_star: np.ndarray, period_s: float, active: np.ndarray | None = None
) -> float:
    """The decay rate of the periodic scheme's map, ``−ln ρ / T`` (1/s; negative: unstable).

    The score of a gain choice for a period (:func:`dispatch.integrate.sampled.gains_for_period`),
    on each active set near rest (:func:`dispatch.control.gains.period_gain_score`).

    Parameters
    ----------
    loop : ClosedLoop
        An affine closed loop.
    x_star : numpy.ndarray
        Its equilibrium state.
    period_s : float
        The communication period (s).
    active : numpy.ndarray, optional
        The active set the map is linearized on (:meth:`ClosedLoop.active_set`'s form);
        default that of ``x_star``.

    Returns
    -------
    float

    Examples
    --------
    >>> import dispatch
    >>> from dispatch.simulate import build_closed_loop
    >>> s = dispatch.load_scenario()
    >>> loop, eq = build_closed_loop(s), dispatch.equilibrium(s)
    >>> round(sampled_rate(loop, loop.equilibrium_state(eq.y, [eq.multiplier]), 0.001), 3)
    0.264
    """
    rho = _radius(_sampled_linearization(loop, x_star, active), period_s, 0.0)
    if rho <= 0.0:
        return math.inf
    return -math.log(rho) / float(period_s) if math.isfinite(rho) else -math.inf
