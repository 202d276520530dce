"""Exact wrapping of a generator as a multi-integrator agent (the agents of the paper's Sec. IV).

A linear SISO plant ``ẋ = A x + B u + E d``, ``y = C x`` with a known constant
disturbance ``d`` is extended by ``q ≥ 0`` input integrators
(``u^(q) = v``; ``q = 1`` is the load-reference motor ``u̇ = v``). The extended
system ``(A_e, B_e, E_e, C_e)`` with state ``x_e = (x, u, u̇, …, u^(q−1))`` has
relative degree ``r = ρ + q``, where ``ρ`` is the plant's relative degree, the
smallest ``k`` with ``C A^(k−1) B ≠ 0``.

Coordinates
-----------
With ``ξ_1 = C_e x_e`` and, for ``2 ≤ k ≤ r``,

.. math::

    \\xi_k = C_e A_e^{k-1} x_e + C_e A_e^{k-2} E_e\\, d ,

one has ``ξ̇_k = ξ_(k+1)`` for ``k < r`` and

.. math::

    \\dot\\xi_r = C_e A_e^r x_e + C_e A_e^{r-1} E_e\\, d + C_e A_e^{r-1} B_e\\, v .

Derivation: since ``d`` is constant, ``d/dt (C_e A_e^(k−1) x_e) =
C_e A_e^k x_e + C_e A_e^(k−1) E_e d + C_e A_e^(k−1) B_e v`` and
``C_e A_e^(k−1) B_e = 0`` for ``k < r``. The disturbance term entering at step
``k`` is a constant, so it does not propagate to later derivatives: each
``ξ_k`` carries exactly one ``d`` term and **no** condition on ``E`` (such as
``C A^(k−1) E = 0``) is needed. The feedback

.. math::

    v = \\frac{\\nu - C_e A_e^r x_e - C_e A_e^{r-1} E_e\\, d}{C_e A_e^{r-1} B_e}

gives ``ξ^(r) = ν`` exactly, with ``ξ_1 = P``. The remaining ``n_x − ρ`` plant
states are the zero dynamics; their eigenvalues are the transmission zeros of
the plant from ``u`` to ``P`` (integrators add poles, not zeros). A plant whose
zeros are not in the open left half plane is refused with :class:`ModelError`.

:func:`wrap_batch` does this for a whole :class:`~dispatch.model.plant.PlantBatch`
with stacked numpy arrays; it is the only place where the wrapping is computed.
:func:`wrap` wraps one :class:`~dispatch.model.plant.Plant` as a batch of one and
adds the plant's transmission zeros computed by python-control (through the
plant's own system object), an independent check of the zero dynamics. Nothing
here imports python-control: the batched path never loads it.

Set-point wrapping
------------------
With ``wrapping="set-point"`` the rule no longer cancels the unit: the physical
plant ``x`` keeps its governor's droop and lags, and the unit's controller carries
a model ``x̂`` of its own set-point path (:func:`controller_model`: the plant without
the speed's entries, driven by the same load reference ``u``). The chain
coordinates and the feedback are those of the paper's wrapping applied to that
model, ``ξ = T x̂`` with ``ξ_1 = P̂``, so ``ξ^(r) = ν`` holds exactly and the rule
moves ``P̂`` as it moved ``P`` before. The physical output is ``P = C x`` (the
``C`` of the batch); ``P − P̂`` is the droop's response to the speed, which decays
once ``ω`` returns to 0. So the first seconds after a disturbance are set by inertia,
droop and lags, and every rest point with ``ω = 0`` is one of the paper's loop
(``docs/primary-response.md``). The speed mode of the model is decoupled from
``P̂`` (eigenvalue ``−D/(2H)``), so ``D = 0`` is accepted; a zero in the open
right half plane is still refused.

Why one module: both wrappings share the relative degree, the zero check and the
chain coordinates, which :func:`wrap_batch` computes once for each; split apart, the
single-unit :class:`Agent`, the batch and the set-point model could drift apart.
"""

from __future__ import annotations

import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from dispatch.cache import BoundedCache
from dispatch.errors import ModelError
from dispatch.model.plant import (
    FAMILY_SPECS,
    PLANT_PARAMETERS,
    Plant,
    PlantBatch,
    plant_columns,
    plant_matrices,
)
from dispatch.model.table import float_columns

__all__ = [
    "WRAPPINGS",
    "Agent",
    "AgentBatch",
    "controller_model",
    "wrap",
    "wrap_batch",
    "wrap_table",
    "wrapped_states",
]

#: ``"paper"``: exact linearization of the whole unit; ``"set-point"``: of the path
#: from the load reference, the droop left to the plant (see the module notes).
WRAPPINGS = ("paper", "set-point")

#: Relative tolerance for a Markov parameter ``C A^(k−1) B`` to count as non-zero.
MARKOV_RTOL = 1e-12

#: A transmission zero with real part at or above this (1/s) is refused: the
#: zero dynamics would be unstable or only marginally stable.
ZERO_REAL_MAX = -1e-9

_FIELD = "plant.model"


def _frozen(array: np.ndarray, dtype: type = float) -> np.ndarray:
    """Read-only copy, so that the frozen dataclasses below stay immutable."""
    out = np.array(array, dtype=dtype)
    out.setflags(write=False)
    return out


def _check_integrators(input_integrators: int) -> int:
    try:
        q = operator.index(input_integrators)
    except TypeError:
        raise ModelError(
            f"input_integrators must be a non-negative integer, got {input_integrators!r}",
            field="agent.input_integrators",
        ) from None
    if q < 0:
        raise ModelError(
            f"input_integrators must be a non-negative integer, got {q}",
            field="agent.input_integrators",
        )
    return q


#: Units of the load-reference integrators' states (``u_dot2`` and beyond: MW/s^k).
INTEGRATOR_STATE_UNITS = {"u": "MW", "u_dot": "MW/s"}


def _integrator_names(q: int) -> list[str]:
    """Names of the integrator states: ``u``, ``u_dot``, ``u_dot2``, …"""
    return [("u", "u_dot")[j] if j < 2 else f"u_dot{j}" for j in range(q)]


def _format_zero(z: complex) -> str:
    """A zero as ``+0.5`` or ``-0.1+2j`` (1/s), signs shown so RHP zeros stand out."""
    z = complex(z)
    if abs(z.imag) <= 1e-12 * max(1.0, abs(z)):
        return f"{z.real:+.6g}"
    return f"{z.real:+.6g}{z.imag:+.6g}j"


def _unstable_zero_error(zeros: np.ndarray, name: str | None) -> ModelError:
    """The refusal for zeros at or right of the imaginary axis, saying where and why."""
    bad = [z for z in zeros if z.real >= ZERO_REAL_MAX]
    where = ", ".join(f"{_format_zero(z)} 1/s" for z in bad)
    plural = "s" if len(bad) > 1 else ""
    if any(z.real > 1e-9 for z in bad):
        reason = (
            f"non-minimum-phase: transmission zero{plural} at {where}; the zero dynamics "
            "are unstable, so exact linearization would destabilise the unit"
        )
    else:
        reason = (
            f"marginal zero dynamics: transmission zero{plural} at {where} (on the "
            "imaginary axis); the zero dynamics are not asymptotically stable, so exact "
            "linearization would leave an undamped internal mode"
        )
    return ModelError(reason, field=_FIELD, generator=name)


def _no_relative_degree_error(n_x: int, name: str | None) -> ModelError:
    return ModelError(
        "zero high-frequency gain: C·A^(k−1)·B = 0 for every k = 1.."
        f"{n_x}, so the load reference u does not reach the output P and no "
        "relative degree exists; the unit cannot be wrapped as a multi-integrator agent",
        field=_FIELD,
        generator=name,
    )


def _markov_nonzero(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Which Markov parameters ``C A^(k−1) B`` (k = 1..n_x) count as non-zero.

    Works on stacks: ``A (N, n, n)``, ``B, C (N, n)``; returns ``(N, n)`` booleans.
    The test ``|C A^(k−1) B| > rtol·‖C‖‖A‖^(k−1)‖B‖`` is scale-free, so MW-sized
    tables and per-unit models are judged alike; an exact zero (``B = 0``, ``C = 0``)
    always fails it.
    """
    n = A.shape[-1]
    norm_a = np.linalg.norm(A, axis=(-2, -1))  # Frobenius ≥ spectral: a safe bound
    norm_b = np.linalg.norm(B, axis=-1)
    norm_c = np.linalg.norm(C, axis=-1)
    out = np.zeros((*A.shape[:-2], n), dtype=bool)
    row = C.copy()  # C A^(k−1), built by repeated products
    for k in range(n):
        markov = np.einsum("...i,...i->...", row, B)
        out[..., k] = np.abs(markov) > MARKOV_RTOL * norm_c * norm_a**k * norm_b
        row = np.einsum("...i,...ij->...j", row, A)
    return out


def _relative_degree(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Relative degree of each unit of a stack, or 0 where none exists (≤ n_x)."""
    nonzero = _markov_nonzero(A, B, C)
    first = np.argmax(nonzero, axis=-1) + 1
    return np.where(nonzero.any(axis=-1), first, 0)


def _extend(
    A: np.ndarray, B: np.ndarray, E: np.ndarray, C: np.ndarray, q: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Append a chain of ``q`` input integrators (stack-aware).

    ``x_e = (x, u, u̇, …, u^(q−1))``: ``ẋ = A x + B u + E d``, each integrator
    state feeds the next, and the new input ``v`` drives the last one.
    """
    if q == 0:
        return A, B, E, C
    lead = A.shape[:-2]
    n = A.shape[-1]
    ne = n + q
    A_e = np.zeros((*lead, ne, ne))
    A_e[..., :n, :n] = A
    A_e[..., :n, n] = B
    for j in range(q - 1):  # loop over the chain (q is small), not over units
        A_e[..., n + j, n + j + 1] = 1.0
    B_e = np.zeros((*lead, ne))
    B_e[..., ne - 1] = 1.0
    pad = np.zeros((*lead, q))
    E_e = np.concatenate([E, pad], axis=-1)
    C_e = np.concatenate([C, pad], axis=-1)
    return A_e, B_e, E_e, C_e


def _zero_dynamics_batch(A: np.ndarray, B: np.ndarray, C: np.ndarray, rho: int) -> np.ndarray:
    """Eigenvalues of the zero dynamics of a stack of plants of relative degree ``rho``.

    Under the output-zeroing feedback ``u = −C A^ρ x / (C A^(ρ−1) B)`` the closed
    loop ``A_cl = A − B C A^ρ / (C A^(ρ−1) B)`` leaves ``ker [C; CA; …; CA^(ρ−1)]``
    invariant, and its restriction to that subspace is the zero dynamics. The
    kernel basis comes from a batched QR, so the ρ closed-loop eigenvalues at the
    origin never have to be told apart from genuine zeros near the origin.
    Returns ``(N, n_x − ρ)`` complex values, sorted (real part, then imaginary).
    """
    n = A.shape[-1]
    rows = [C]
    for _ in range(rho):
        rows.append(np.einsum("...i,...ij->...j", rows[-1], A))
    T_rho = np.stack(rows[:rho], axis=-2)  # (N, ρ, n)
    c_a_rho = rows[rho]  # C A^ρ
    hf = np.einsum("...i,...i->...", rows[rho - 1], B)
    A_cl = A - np.einsum("...i,...j->...ij", B, c_a_rho) / hf[..., None, None]
    if n == rho:
        return np.zeros((*A.shape[:-2], 0), dtype=complex)
    # Complete QR of T_ρᵀ: the last n − ρ columns of Q are an orthonormal basis
    # of ker T_ρ (T_ρ has full row rank when ρ exists); three times faster than
    # a stacked SVD for 10^6 small matrices.
    q_full, _ = np.linalg.qr(np.swapaxes(T_rho, -1, -2), mode="complete")
    basis = np.swapaxes(q_full[..., :, rho:], -1, -2)  # (N, n − ρ, n), orthonormal rows
    Z = basis @ A_cl @ np.swapaxes(basis, -1, -2)  # stacked matmul beats a 3-operand einsum
    return np.sort(np.linalg.eigvals(Z).astype(complex), axis=-1)


# --------------------------------------------------------------------------- #
# One unit
# --------------------------------------------------------------------------- #


@dataclass(frozen=True, eq=False)
class Agent:
    """A plant wrapped as a multi-integrator agent ``ξ^(r) = ν``.

    Attributes
    ----------
    name : str or None
        Generator name.
    order : int
        ``r = ρ + q``, the number of integrators seen from ``ν``.
    relative_degree : int
        ``ρ``, the plant's relative degree from ``u`` to ``P``.
    input_integrators : int
        ``q``, the number of input integrators appended.
    A, B, E, C : numpy.ndarray
        Extended system: ``ẋ_e = A x_e + B v + E d``, ``P = C x_e``.
    x0 : numpy.ndarray
        Extended rest state: the plant's, then ``u(0) = u0`` and zero
        derivatives of ``u``.
    state_names : tuple of str
        Plant states, then ``"u"``, ``"u_dot"``, ``"u_dot2"``, …
    T : numpy.ndarray
        ``(r, n_e)`` matrix with rows ``C A^(k−1)``; ``ξ = T x_e + t_d d``.
    t_d : numpy.ndarray
        ``(r,)`` disturbance column: ``0`` then ``C A^(k−2) E`` for ``k ≥ 2``.
    feedback_state : numpy.ndarray
        ``C A^r`` (row of length ``n_e``).
    feedback_d : float
        ``C A^(r−1) E``.
    hf_gain : float
        High-frequency gain ``C A^(r−1) B`` (non-zero).
    zeros : numpy.ndarray
        Transmission zeros of the plant from ``u`` to ``P`` (python-control),
        sorted; all have negative real part.
    zero_dynamics_eigenvalues : numpy.ndarray
        Eigenvalues of the zero dynamics, as :func:`wrap_batch` computes them
        with numpy (no python-control); they equal :attr:`zeros`.
    plant : Plant
        The plant that was wrapped.

    Examples
    --------
    >>> from dispatch.model.plant import turbine_governor
    >>> g1 = turbine_governor(dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                            R=0.05, P0=30, d=30))
    >>> a = wrap(g1, name="G1")
    >>> a.order, a.relative_degree, a.state_names
    (3, 2, ('P', 'X_e', 'omega', 'u'))
    """

    name: str | None
    order: int
    relative_degree: int
    input_integrators: int
    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray
    x0: np.ndarray
    state_names: tuple[str, ...]
    T: np.ndarray
    t_d: np.ndarray
    feedback_state: np.ndarray
    feedback_d: float
    hf_gain: float
    zeros: np.ndarray
    zero_dynamics_eigenvalues: np.ndarray
    plant: Plant

    def chain_coordinates(self, x: np.ndarray, d: float | np.ndarray) -> np.ndarray:
        """Integrator-chain coordinates ``ξ = T x + t_d d``.

        Parameters
        ----------
        x : array_like, shape ``(..., n_e)``
            Extended state(s), e.g. a trajectory with time along the first axis.
        d : float or array_like, shape ``(...)``
            Local demand (MW).

        Returns
        -------
        numpy.ndarray, shape ``(..., r)``
            ``ξ_1 = P``, ``ξ_2 = Ṗ``, …, ``ξ_r = P^(r−1)``.

        Examples
        --------
        >>> from dispatch.model.plant import turbine_governor
        >>> a = wrap(turbine_governor(dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
        ...          H=4, R=0.05, P0=30, d=30)))
        >>> a.chain_coordinates(a.x0, 30.0).round(12).tolist()   # at rest: P = 30, no motion
        [30.0, 0.0, 0.0]
        """
        x = np.asarray(x, dtype=float)
        d = np.asarray(d, dtype=float)
        return x @ self.T.T + d[..., None] * self.t_d

    def linearizing_input(
        self, x: np.ndarray, d: float | np.ndarray, nu: float | np.ndarray
    ) -> float | np.ndarray:
        """The input ``v`` that makes ``ξ^(r) = ν`` exactly.

        ``v = (ν − C A^r x_e − C A^(r−1) E d) / (C A^(r−1) B)``.

        Parameters
        ----------
        x : array_like, shape ``(..., n_e)``
            Extended state(s).
        d : float or array_like, shape ``(...)``
            Local demand (MW).
        nu : float or array_like, shape ``(...)``
            Desired ``r``-th derivative of ``P`` (MW/s^r).

        Returns
        -------
        float or numpy.ndarray, shape ``(...)``
            The command ``v`` (for ``q = 1``, the rate of the load reference in MW/s).

        Examples
        --------
        >>> from dispatch.model.plant import turbine_governor
        >>> a = wrap(turbine_governor(dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
        ...          H=4, R=0.05, P0=30, d=30)))
        >>> abs(a.linearizing_input(a.x0, 30.0, 0.0)) < 1e-9   # rest stays rest
        True
        """
        x = np.asarray(x, dtype=float)
        v = (
            np.asarray(nu, dtype=float)
            - x @ self.feedback_state
            - self.feedback_d * np.asarray(d, dtype=float)
        ) / (self.hf_gain)
        return float(v) if np.ndim(v) == 0 else v


def _plant_zeros(plant: Plant, rho: int) -> np.ndarray:
    """Transmission zeros from ``u`` to ``P`` by python-control, sorted.

    Without slycot, python-control solves the pencil ``[A B; C 0] − λ[I 0; 0 0]``
    by QZ and drops infinite eigenvalues; an infinite eigenvalue of multiplicity
    ``ρ ≥ 2`` can come out numerically finite but huge, so only the ``n_x − ρ``
    smallest in magnitude (the number of finite zeros of a SISO plant of
    relative degree ``ρ``) are kept.
    """
    z = np.asarray(plant.sys[0, 0].zeros(), dtype=complex)
    z = z[np.isfinite(z)]
    keep = plant.A.shape[0] - rho
    z = z[np.argsort(np.abs(z), kind="stable")][:keep]
    return np.sort(z)


def wrap(plant: Plant, input_integrators: int = 1, name: str | None = None) -> Agent:
    """Wrap a plant as a multi-integrator agent by exact feedback linearization.

    The plant is wrapped as a batch of one by :func:`wrap_batch` (the same
    checks, the same numbers); the agent adds the python-control zeros.

    Parameters
    ----------
    plant : Plant
        A SISO plant from ``u`` to ``P`` with the known constant disturbance ``d``.
    input_integrators : int, default 1
        ``q``: input integrators to append (1 = the load-reference motor
        ``u̇ = v``; 0 = drive ``u`` directly).
    name : str, optional
        Generator name used in errors; defaults to ``plant.name``.

    Returns
    -------
    Agent
        Order ``r = ρ + q``; for the seed family ``ρ = 2``.

    Raises
    ------
    ModelError
        ``field="plant.model"``, naming the generator, when the high-frequency
        gain is zero (``u`` does not reach ``P``), or a transmission zero has real
        part ``≥ −1e-9`` (the message gives where the zero is).

    Examples
    --------
    >>> from dispatch.model.plant import hydro_turbine, turbine_governor
    >>> row = dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4, R=0.05, P0=30, d=30)
    >>> a = wrap(turbine_governor(row), input_integrators=0)
    >>> a.order, round(a.hf_gain, 6), a.zeros.round(6).tolist()
    (2, 28.571429, [(-0.625+0j)])
    >>> wrap(hydro_turbine(row), name="G1")
    Traceback (most recent call last):
    ...
    dispatch.errors.ModelError: generator 'G1', field 'plant.model': non-minimum-phase: transmission zero at +0.5 1/s; the zero dynamics are unstable, so exact linearization would destabilise the unit
    """
    name = plant.name if name is None else name
    one = PlantBatch(
        A=plant.A[None],
        B=plant.B[None],
        E=plant.E[None],
        C=plant.C[None],
        x0=plant.x0[None],
        u0=np.array([plant.u0], dtype=float),
        state_names=plant.state_names,
        family=plant.family,
        names=None if name is None else (str(name),),
    )
    ab = wrap_batch(one, input_integrators=input_integrators)
    return Agent(
        name=name,
        order=ab.order,
        relative_degree=ab.relative_degree,
        input_integrators=ab.input_integrators,
        A=ab.A[0],
        B=ab.B[0],
        E=ab.E[0],
        C=ab.C[0],
        x0=ab.x0[0],
        state_names=ab.state_names,
        T=ab.T[0],
        t_d=ab.t_d[0],
        feedback_state=ab.feedback_state[0],
        feedback_d=float(ab.feedback_d[0]),
        hf_gain=float(ab.hf_gain[0]),
        zeros=_frozen(_plant_zeros(plant, ab.relative_degree), complex),
        zero_dynamics_eigenvalues=ab.zero_dynamics_eigenvalues[0],
        plant=plant,
    )


# --------------------------------------------------------------------------- #
# Many units
# --------------------------------------------------------------------------- #


@dataclass(frozen=True, eq=False)
class AgentBatch:
    """Many units wrapped at once; the quantities of :class:`Agent`, stacked.

    Attributes
    ----------
    names : tuple of str or None
        Generator names.
    order, relative_degree, input_integrators : int
        Common to all units (a batch has one family, hence one ``ρ``).
    A : numpy.ndarray
        ``(N, n_e, n_e)``.
    B, E, C, x0, feedback_state : numpy.ndarray
        ``(N, n_e)``.
    state_names : tuple of str
        Names of the ``n_e`` extended states.
    T : numpy.ndarray
        ``(N, r, n_e)``.
    t_d : numpy.ndarray
        ``(N, r)``.
    feedback_d, hf_gain : numpy.ndarray
        ``(N,)``.
    zero_dynamics_eigenvalues : numpy.ndarray
        ``(N, n_x − ρ)`` complex, sorted per unit (of the controller's model under
        ``"set-point"``).
    wrapping : {"paper", "set-point"}
        How ``T`` and the feedback were computed (see the module notes).

    Examples
    --------
    >>> import pandas as pd
    >>> from dispatch.model.plant import plant_matrices
    >>> t = pd.DataFrame([dict(name=f"G{i}", T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
    ...                        H=4, R=0.05, P0=30, d=30) for i in range(3)])
    >>> ab = wrap_batch(plant_matrices(t))
    >>> ab.T.shape, ab.order, len(ab)
    ((3, 3, 4), 3, 3)
    """

    names: tuple[str, ...] | None
    order: int
    relative_degree: int
    input_integrators: int
    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray
    x0: np.ndarray
    state_names: tuple[str, ...]
    T: np.ndarray
    t_d: np.ndarray
    feedback_state: np.ndarray
    feedback_d: np.ndarray
    hf_gain: np.ndarray
    zero_dynamics_eigenvalues: np.ndarray
    wrapping: str = "paper"

    def __len__(self) -> int:
        return int(self.A.shape[0])

    def chain_coordinates(self, x: np.ndarray, d: float | np.ndarray) -> np.ndarray:
        """Integrator-chain coordinates of every unit.

        Parameters
        ----------
        x : array_like, shape ``(..., N, n_e)``
            Extended states of the ``N`` units.
        d : float or array_like, shape ``(N,)`` or ``(..., N)``
            Local demands (MW).

        Returns
        -------
        numpy.ndarray, shape ``(..., N, r)``

        Examples
        --------
        >>> import pandas as pd
        >>> from dispatch.model.plant import plant_matrices
        >>> t = pd.DataFrame([dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
        ...                        R=0.05, P0=30, d=30)] * 2)
        >>> ab = wrap_batch(plant_matrices(t))
        >>> ab.chain_coordinates(ab.x0, [30.0, 30.0]).round(12).tolist()
        [[30.0, 0.0, 0.0], [30.0, 0.0, 0.0]]
        """
        x = np.asarray(x, dtype=float)
        d = np.asarray(d, dtype=float)
        return np.einsum("...ni,nki->...nk", x, self.T) + d[..., None] * self.t_d

    def linearizing_input(
        self, x: np.ndarray, d: float | np.ndarray, nu: float | np.ndarray
    ) -> np.ndarray:
        """The inputs ``v`` that make ``ξ_i^(r) = ν_i`` exactly for every unit.

        Parameters
        ----------
        x : array_like, shape ``(..., N, n_e)``
            Extended states.
        d : float or array_like, shape ``(N,)`` or ``(..., N)``
            Local demands (MW).
        nu : float or array_like, shape ``(N,)`` or ``(..., N)``
            Desired ``r``-th derivatives of the powers.

        Returns
        -------
        numpy.ndarray, shape ``(..., N)``

        Examples
        --------
        >>> import numpy as np, pandas as pd
        >>> from dispatch.model.plant import plant_matrices
        >>> t = pd.DataFrame([dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
        ...                        R=0.05, P0=30, d=30)] * 2)
        >>> ab = wrap_batch(plant_matrices(t))
        >>> bool(np.allclose(ab.linearizing_input(ab.x0, 30.0, 0.0), 0.0, atol=1e-9))
        True
        """
        x = np.asarray(x, dtype=float)
        fx = np.einsum("...ni,ni->...n", x, self.feedback_state)
        return (np.asarray(nu, dtype=float) - fx - self.feedback_d * np.asarray(d)) / self.hf_gain


def _unit_label(names: Sequence[str] | None, i: int) -> str | None:
    return None if names is None else str(names[i])


def controller_model(A: np.ndarray, state_names: Sequence[str]) -> np.ndarray:
    """The controller's model of a stack of units: the speed's entries removed but its own row.

    The set-point wrapping linearizes this model, so that the governor's droop
    (the speed entering the valve) is left to act in the physical plant.

    Parameters
    ----------
    A : numpy.ndarray, shape (N, n, n)
        State matrices of the units.
    state_names : sequence of str
        Their state names; one must be ``"omega"``.

    Returns
    -------
    numpy.ndarray, shape (N, n, n)
        A copy of ``A`` whose ``omega`` column is zero but on the ``omega`` row.

    Raises
    ------
    ModelError
        The units have no speed state.

    Examples
    --------
    >>> import pandas as pd
    >>> from dispatch.model.plant import plant_matrices
    >>> b = plant_matrices(pd.DataFrame([dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                                       R=0.05, P0=30, d=30)]))
    >>> round(float(b.A[0, 1, 2]), 4), float(controller_model(b.A, b.state_names)[0, 1, 2])
    (-63.662, 0.0)
    """
    names = tuple(state_names)
    if "omega" not in names:
        raise ModelError(
            f"the set-point wrapping needs a speed state (these units have {', '.join(names)})",
            field="controller.wrapping",
        )
    iw = names.index("omega")
    out = np.array(A, dtype=float)
    own = out[..., iw, iw].copy()
    out[..., :, iw] = 0.0
    out[..., iw, iw] = own
    return out


def _with_set_point_model(
    A: np.ndarray,
    B: np.ndarray,
    E: np.ndarray,
    C: np.ndarray,
    q: int,
    x0: np.ndarray,
    plant_names: Sequence[str],
) -> tuple[np.ndarray, ...]:
    """The physical unit beside the controller's model of its set-point path.

    State ``(x, u, …, x̂)``: the plant ``x`` with its droop, the input integrators,
    and ``x̂``, the plant's states but the speed as the controller's model
    (:func:`controller_model`) has them, driven by the same load reference. The rule
    reads ``P̂ = C x̂`` (returned as the chain's output row); ``P = C x`` is the
    physical power (returned as ``power``). Stack-aware.
    """
    names = tuple(plant_names)
    iw = names.index("omega")
    keep = [k for k in range(len(names)) if k != iw]
    A_x, B_x, E_x, C_x = _extend(A, B, E, C, q)
    N, n = A.shape[0], A.shape[-1]
    ne, m = n + q, n - 1
    size = ne + m
    A_f = np.zeros((N, size, size))
    A_f[:, :ne, :ne] = A_x
    model = controller_model(A, names)[:, keep][:, :, keep]
    A_f[:, ne:, ne:] = model
    B_f = np.zeros((N, size))
    B_f[:, :ne] = B_x
    if q:  # the model's input is the load reference, the first integrator's state
        A_f[:, ne:, n] = B[:, keep]
    else:
        B_f[:, ne:] = B[:, keep]
    E_f = np.concatenate([E_x, E[:, keep]], axis=1)
    C_model = np.concatenate([np.zeros((N, ne)), C[:, keep]], axis=1)
    power = np.concatenate([C_x, np.zeros((N, m))], axis=1)
    x0_f = np.concatenate([x0, x0[:, keep]], axis=1)
    state_names = names + tuple(_integrator_names(q)) + tuple(f"{names[k]}_set" for k in keep)
    return A_f, B_f, E_f, C_model, power, x0_f, state_names


def wrap_batch(
    batch: PlantBatch,
    input_integrators: int = 1,
    names: Sequence[str] | None = None,
    wrapping: str = "paper",
) -> AgentBatch:
    """Wrap every unit of a :class:`~dispatch.model.plant.PlantBatch` at once.

    Same quantities as :func:`wrap`, built with einsum and broadcasting over the
    leading unit axis (the only Python loops run over the chain length). The
    zero check uses the zero-dynamics eigenvalues computed in batch (kernel of
    ``[C; …; CA^(ρ−1)]`` by a stacked QR, then the output-zeroing closed loop
    restricted to it), which agree with python-control's ``zeros`` unit by unit.

    Parameters
    ----------
    batch : PlantBatch
        Stacked plant matrices, e.g. from :func:`dispatch.model.plant.plant_matrices`.
    input_integrators : int, default 1
        ``q``, as in :func:`wrap`.
    names : sequence of str, optional
        Generator names for errors; defaults to ``batch.names``.
    wrapping : {"paper", "set-point"}, default "paper"
        ``"set-point"``: ``T`` and the feedback come from :func:`controller_model`
        (the droop left to the plant); ``A`` stays the physical plant's.

    Returns
    -------
    AgentBatch

    Raises
    ------
    ModelError
        ``field="plant.model"``, naming the first offending generator (and how
        many are affected), for a zero high-frequency gain, a relative degree that
        differs between units, or a transmission zero with real part ``≥ −1e-9``
        (under ``"set-point"``: ``> 1e-9``, the decoupled speed mode of ``D = 0``
        being no zero of the path the rule drives).

    Examples
    --------
    >>> import pandas as pd
    >>> from dispatch.model.plant import plant_matrices
    >>> t = pd.DataFrame([dict(name="G1", T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
    ...                        H=4, R=0.05, P0=30, d=30)])
    >>> ab = wrap_batch(plant_matrices(t), input_integrators=0)
    >>> ab.order, ab.zero_dynamics_eigenvalues.round(6).tolist()
    (2, [[(-0.625+0j)]])
    >>> wrap_batch(plant_matrices(t, "hydro"))
    Traceback (most recent call last):
    ...
    dispatch.errors.ModelError: generator 'G1', field 'plant.model': non-minimum-phase: transmission zero at +0.5 1/s; the zero dynamics are unstable, so exact linearization would destabilise the unit
    >>> sp = wrap_batch(plant_matrices(t.assign(D=0.0)), wrapping="set-point")
    >>> sp.wrapping, float(sp.T[0, 2, 2])   # the speed does not enter ξ: the droop stays
    ('set-point', 0.0)
    """
    q = _check_integrators(input_integrators)
    if wrapping not in WRAPPINGS:
        raise ModelError(
            f"unknown wrapping {wrapping!r}; use 'paper' or 'set-point'",
            field="controller.wrapping",
        )
    names = batch.names if names is None else tuple(str(n) for n in names)
    A, B, E, C = batch.A, batch.B, batch.E, batch.C
    physical = A
    if wrapping == "set-point":
        A = controller_model(A, batch.state_names)
    N, n = A.shape[0], A.shape[-1]
    if names is not None and len(names) != N:
        raise ModelError(
            f"{len(names)} names given for {N} units", field="agent.names", generator=None
        )
    if N == 0:
        raise ModelError("the plant batch has no units", field=_FIELD)

    rho_all = _relative_degree(A, B, C)
    missing = np.flatnonzero(rho_all == 0)
    if missing.size:
        err = _no_relative_degree_error(n, _unit_label(names, int(missing[0])))
        if missing.size > 1:
            err = ModelError(
                f"{err.reason} ({missing.size} units affected)",
                field=_FIELD,
                generator=err.generator,
            )
        raise err
    rho = int(rho_all[0])
    differ = np.flatnonzero(rho_all != rho)
    if differ.size:
        i = int(differ[0])
        raise ModelError(
            f"relative degree {int(rho_all[i])} differs from the batch's {rho}; "
            "stacked agents need one common order (wrap such units separately)",
            field=_FIELD,
            generator=_unit_label(names, i),
        )

    zd = _zero_dynamics_batch(A, B, C, rho)
    limit = ZERO_REAL_MAX if wrapping == "paper" else -ZERO_REAL_MAX
    bad_units = np.flatnonzero((zd.real >= limit).any(axis=-1))
    if bad_units.size:
        i = int(bad_units[0])
        err = _unstable_zero_error(zd[i], _unit_label(names, i))
        if bad_units.size > 1:
            err = ModelError(
                f"{err.reason} ({bad_units.size} units affected)",
                field=_FIELD,
                generator=err.generator,
            )
        raise err

    r = rho + q
    A_e, B_e, E_e, C_e = _extend(A, B, E, C, q)
    x0 = batch.x0
    if q:
        x0 = np.concatenate([x0, batch.u0[:, None], np.zeros((N, q - 1))], axis=1)
    state_names = tuple(batch.state_names) + tuple(_integrator_names(q))
    power = C_e
    if wrapping == "set-point":
        A_e, B_e, E_e, C_e, power, x0, state_names = _with_set_point_model(
            physical, B, E, C, q, x0, batch.state_names
        )
    rows = [C_e]  # C_e A_e^k by repeated stacked products, k = 0..r
    for _ in range(r):
        rows.append(np.einsum("ni,nij->nj", rows[-1], A_e))
    T = np.stack(rows[:r], axis=1)
    t_d = np.zeros((N, r))
    for k in range(2, r + 1):  # loop over the chain, not over units
        t_d[:, k - 1] = np.einsum("ni,ni->n", rows[k - 2], E_e)
    return AgentBatch(
        names=names,
        order=r,
        relative_degree=rho,
        input_integrators=q,
        A=_frozen(A_e),
        B=_frozen(B_e),
        E=_frozen(E_e),
        C=_frozen(power),
        x0=_frozen(x0),
        state_names=state_names,
        T=_frozen(T),
        t_d=_frozen(t_d),
        feedback_state=_frozen(rows[r]),
        feedback_d=_frozen(np.einsum("ni,ni->n", rows[r - 1], E_e)),
        hf_gain=_frozen(np.einsum("ni,ni->n", rows[r - 1], B_e)),
        zero_dynamics_eigenvalues=_frozen(zd, complex),
        wrapping=wrapping,
    )


def wrapped_states(family: str, input_integrators: int = 1, wrapping: str = "paper") -> int:
    """States of one wrapped unit: its family's plant states and ``q`` input integrators.

    Under the set-point wrapping its controller's model of the set-point path adds one
    state per plant state but the speed.

    Parameters
    ----------
    family : str
        Plant family (:data:`dispatch.model.plant.FAMILY_SPECS`).
    input_integrators : int, default 1
        ``q``: 1 with the load-reference motor.
    wrapping : {"paper", "set-point"}, default "paper"
        The rule's wrapping.

    Returns
    -------
    int

    Examples
    --------
    >>> import dispatch
    >>> wrapped_states("turbine-governor"), dispatch.load_scenario().agents().A.shape[1]
    (4, 4)
    >>> wrapped_states("turbine-governor", wrapping="set-point")
    6
    """
    plant = len(FAMILY_SPECS[family].states)
    model = plant - 1 if wrapping == "set-point" else 0
    return plant + int(input_integrators) + model


# Wrapped plants (read-only arrays) by table content and plant options: repeated runs
# of one table (sweeps over demand, costs or gains) wrap the units once. Runs in
# threads (Dask, the HTTP service) share it, hence the lock.
_WRAPPED: BoundedCache[AgentBatch] = BoundedCache(8, name="wrapped plants")


def wrap_table(
    table: pd.DataFrame,
    family: str = "turbine-governor",
    s_base_mva: float = 100.0,
    w0_rad_s: float = 2 * np.pi * 50,
    input_integrators: int = 1,
    wrapping: str = "paper",
    options: Mapping[str, float] | None = None,
) -> AgentBatch:
    """Build and wrap every unit of a generator table, cached by content.

    Parameters
    ----------
    table : pandas.DataFrame
        Generator table indexed by name with the plant columns
        (:data:`dispatch.model.plant.PLANT_PARAMETERS`, and ``S_n`` if given).
    family : str, default "turbine-governor"
        Plant family (:func:`dispatch.model.plant.plant_matrices`).
    s_base_mva : float, default 100.0
        Power base (MVA).
    w0_rad_s : float, default 2π·50
        Synchronous speed (rad/s).
    input_integrators : int, default 1
        ``q``: 1 with the load-reference motor.
    wrapping : {"paper", "set-point"}, default "paper"
        As in :func:`wrap_batch`.
    options : mapping of str to float, optional
        The family's options (``F_hp``, ``T_rh``, ``T_w``); absent ones take the
        family's defaults.

    Returns
    -------
    AgentBatch
        Read-only; the same object for a table of the same content.

    Examples
    --------
    >>> import dispatch
    >>> table = dispatch.load_scenario().generators
    >>> wrap_table(table).order
    3
    >>> wrap_table(table) is wrap_table(table.copy())
    True
    """
    names = tuple(str(n) for n in table.index)
    opts = dict(options or {})
    if not set(PLANT_PARAMETERS) <= set(table.columns):  # plant_matrices names what is missing
        batch = plant_matrices(
            table, family=family, s_base_mva=s_base_mva, w0_rad_s=w0_rad_s, **opts
        )
        return wrap_batch(batch, input_integrators, names, wrapping)
    columns = plant_columns(table.columns)  # the nine, and the machine base when given
    values = tuple(v.tobytes() for v in float_columns(table, columns))
    key = (family, s_base_mva, w0_rad_s, input_integrators, wrapping, names, columns,
           values, tuple(sorted(opts.items())))  # fmt: skip
    agents = _WRAPPED.get(key)
    if agents is not None:
        return agents
    batch = plant_matrices(table, family=family, s_base_mva=s_base_mva, w0_rad_s=w0_rad_s, **opts)
    agents = wrap_batch(batch, input_integrators, names, wrapping)
    return _WRAPPED.setdefault(key, agents)
