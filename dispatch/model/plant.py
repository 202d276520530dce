"""Generator models as python-control state-space systems.

Each *plant family* turns one row of the generator table (a mapping with the keys
``T_m, T_e, K_m, K_e, D, H, R, P0, d``) into a linear state-space model

.. math::

    \\dot x = A x + B u + E d, \\qquad P = C x,

with two inputs, the load reference ``u`` (MW) and the local demand ``d`` (MW, a
known constant disturbance), and one output, the mechanical power ``P`` (MW).

Three families are provided:

``"turbine-governor"`` (:func:`turbine_governor`)
    The seed model of DESIGN 2.1 (Guo, Hill and Wang 2000): governor, one
    non-reheat turbine lag and the swing equation.
``"reheat"`` (:func:`reheat_turbine`)
    A tandem-compound single-reheat steam unit (Kundur 1994, Sec. 9.2).
``"hydro"`` (:func:`hydro_turbine`)
    A hydro unit with the classic non-minimum-phase penstock (Kundur 1994,
    Sec. 9.1); it exists to show that :func:`dispatch.model.agent.wrap` refuses it.

For large tables, :func:`plant_matrices` builds the matrices of every unit at once
with numpy broadcasting instead of one python-control object per unit.

References
----------
.. [1] Y. Guo, D. J. Hill, Y. Wang, "Nonlinear decentralized control of
   large-scale power systems", Automatica 36 (2000).
.. [2] P. Kundur, *Power System Stability and Control*, McGraw-Hill, 1994,
   Ch. 9: Sec. 9.1 (hydraulic turbines, the penstock model) and Sec. 9.2
   (steam turbines, the tandem-compound single-reheat model).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
import pandas as pd

from dispatch.errors import ModelError

__all__ = [
    "PLANT_FAMILIES",
    "PLANT_PARAMETERS",
    "Plant",
    "PlantBatch",
    "build_plant",
    "hydro_turbine",
    "plant_matrices",
    "reheat_turbine",
    "turbine_governor",
]

#: Table columns every plant family reads (MW and seconds, see DESIGN 2.1).
PLANT_PARAMETERS: tuple[str, ...] = ("T_m", "T_e", "K_m", "K_e", "D", "H", "R", "P0", "d")

# Parameters that appear in a denominator (or, for K_m, in X_e(0) = P0/K_m); a
# zero or negative value would give a meaningless or singular model.
_POSITIVE: tuple[str, ...] = ("T_m", "T_e", "K_m", "H", "R")

_DEFAULT_S_BASE = 100.0
_DEFAULT_W0 = 2.0 * np.pi * 50.0


def _frozen(array: np.ndarray) -> np.ndarray:
    """Return a read-only float copy, so that frozen dataclasses stay immutable."""
    out = np.array(array, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Plant:
    """A generator model: a python-control state-space system and its rest state.

    Attributes
    ----------
    sys : control.StateSpace
        The model with inputs ``["u", "d"]`` and output ``["P"]`` (MW).
    x0 : numpy.ndarray
        Initial state, the unit at rest (shape ``(n_x,)``).
    u0 : float
        Initial load reference (MW) that holds ``x0`` at rest when ``d = P0``.
    family : str
        Name of the plant family that built the model.
    name : str or None
        Generator name, when the parameter row carried one.

    Notes
    -----
    ``eq=False``: the fields hold numpy arrays, for which the automatic
    field-by-field ``==`` would be ambiguous; plants compare by identity.

    Examples
    --------
    >>> p = turbine_governor(dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                           R=0.05, P0=30, d=30))
    >>> p.sys.state_labels
    ['P', 'X_e', 'omega']
    >>> p.A.shape, p.B.shape, p.C.shape
    ((3, 3), (3,), (3,))
    """

    sys: control.StateSpace
    x0: np.ndarray
    u0: float
    family: str = "turbine-governor"
    name: str | None = None

    @property
    def A(self) -> np.ndarray:
        """State matrix, shape ``(n_x, n_x)``.

        Examples
        --------
        >>> p = build_plant("turbine-governor", dict(T_m=0.35, T_e=0.1, K_m=1,
        ...     K_e=1, D=5, H=4, R=0.05, P0=30, d=30))
        >>> float(p.A[0, 0])
        -2.857142857142857
        """
        return np.asarray(self.sys.A, dtype=float)

    @property
    def B(self) -> np.ndarray:
        """Input column for the load reference ``u``, shape ``(n_x,)``.

        Examples
        --------
        >>> p = build_plant("turbine-governor", dict(T_m=0.35, T_e=0.1, K_m=1,
        ...     K_e=1, D=5, H=4, R=0.05, P0=30, d=30))
        >>> p.B.tolist()
        [0.0, 10.0, 0.0]
        """
        return np.asarray(self.sys.B, dtype=float)[:, 0]

    @property
    def E(self) -> np.ndarray:
        """Input column for the local demand ``d``, shape ``(n_x,)``.

        Examples
        --------
        >>> p = build_plant("turbine-governor", dict(T_m=0.35, T_e=0.1, K_m=1,
        ...     K_e=1, D=5, H=4, R=0.05, P0=30, d=30))
        >>> round(float(p.E[2]), 6)   # -w0 / (2 H S_base)
        -0.392699
        """
        return np.asarray(self.sys.B, dtype=float)[:, 1]

    @property
    def C(self) -> np.ndarray:
        """Output row giving ``P`` (MW), shape ``(n_x,)``.

        Examples
        --------
        >>> p = build_plant("turbine-governor", dict(T_m=0.35, T_e=0.1, K_m=1,
        ...     K_e=1, D=5, H=4, R=0.05, P0=30, d=30))
        >>> p.C.tolist()
        [1.0, 0.0, 0.0]
        """
        return np.asarray(self.sys.C, dtype=float)[0, :]

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the states, in order.

        Examples
        --------
        >>> p = build_plant("reheat", dict(T_m=0.3, T_e=0.1, K_m=1, K_e=1, D=5,
        ...     H=4, R=0.05, P0=30, d=30))
        >>> p.state_names
        ('P_ch', 'P_rh', 'X_e', 'omega')
        """
        return tuple(self.sys.state_labels)


@dataclass(frozen=True, eq=False)
class PlantBatch:
    """The matrices of many plants of one family, stacked along a leading axis.

    Attributes
    ----------
    A : numpy.ndarray
        State matrices, shape ``(N, n_x, n_x)``.
    B : numpy.ndarray
        Input columns for ``u``, shape ``(N, n_x)``.
    E : numpy.ndarray
        Input columns for ``d``, shape ``(N, n_x)``.
    C : numpy.ndarray
        Output rows, shape ``(N, n_x)``.
    x0 : numpy.ndarray
        Rest states, shape ``(N, n_x)``.
    u0 : numpy.ndarray
        Rest load references, shape ``(N,)``.
    state_names : tuple of str
        Names of the ``n_x`` states.
    family : str
        Plant family name.
    names : tuple of str or None
        Generator names (the table's ``name`` column), when available.

    Examples
    --------
    >>> import pandas as pd
    >>> t = pd.DataFrame([dict(name="G1", T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
    ...                        H=4, R=0.05, P0=30, d=30)])
    >>> b = plant_matrices(t)
    >>> b.A.shape, len(b)
    ((1, 3, 3), 1)
    """

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    state_names: tuple[str, ...]
    family: str = "turbine-governor"
    names: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return int(self.A.shape[0])


# --------------------------------------------------------------------------- #
# Parameter handling
# --------------------------------------------------------------------------- #


def _row_name(params: Mapping[str, Any] | pd.Series) -> str | None:
    """Generator name carried by a table row, if any."""
    try:
        name = params["name"]
    except (KeyError, IndexError, TypeError):
        return None
    return None if name is None else str(name)


def _read_params(params: Mapping[str, Any] | pd.Series) -> dict[str, float]:
    """Read and check the plant parameters of one table row.

    A missing, non-numeric or non-finite value, or a non-positive time constant,
    inertia, droop or turbine gain, raises :class:`ModelError` naming the field,
    so the caller sees which number is wrong rather than a ``ZeroDivisionError``.
    """
    name = _row_name(params)
    values: dict[str, float] = {}
    for key in PLANT_PARAMETERS:
        try:
            raw = params[key]
        except (KeyError, IndexError):
            raise ModelError(
                f"missing plant parameter {key!r}; a plant needs {', '.join(PLANT_PARAMETERS)}",
                field=key,
                generator=name,
            ) from None
        try:
            value = float(raw)
        except (TypeError, ValueError):
            raise ModelError(
                f"plant parameter {key!r} must be a number, got {raw!r}",
                field=key,
                generator=name,
            ) from None
        if not math.isfinite(value):
            raise ModelError(
                f"plant parameter {key!r} must be finite, got {value!r}",
                field=key,
                generator=name,
            )
        values[key] = value
    for key in _POSITIVE:
        if values[key] <= 0.0:
            raise ModelError(
                f"plant parameter {key!r} must be positive, got {values[key]!r}",
                field=key,
                generator=name,
            )
    return values


def _check_bases(s_base_mva: float, w0_rad_s: float) -> None:
    """Refuse a non-positive power base or synchronous speed."""
    for field, value in (("s_base_mva", s_base_mva), ("w0_rad_s", w0_rad_s)):
        if not (math.isfinite(float(value)) and float(value) > 0.0):
            raise ModelError(f"{field} must be a positive number, got {value!r}", field=field)


def _make_plant(
    A: np.ndarray,
    B: np.ndarray,
    E: np.ndarray,
    C: np.ndarray,
    states: list[str],
    x0: np.ndarray,
    u0: float,
    family: str,
    name: str | None,
) -> Plant:
    """Assemble a :class:`Plant` with named signals."""
    sys = control.ss(
        A,
        np.column_stack([B, E]),
        np.atleast_2d(C),
        np.zeros((1, 2)),
        states=states,
        inputs=["u", "d"],
        outputs=["P"],
        **({"name": name} if name is not None else {}),
    )
    return Plant(sys=sys, x0=_frozen(x0), u0=float(u0), family=family, name=name)


# --------------------------------------------------------------------------- #
# Families (per row, python-control)
# --------------------------------------------------------------------------- #


def turbine_governor(
    params: Mapping[str, Any] | pd.Series,
    s_base_mva: float = _DEFAULT_S_BASE,
    w0_rad_s: float = _DEFAULT_W0,
) -> Plant:
    """Turbine-governor-generator model of DESIGN 2.1 (the seed family).

    .. math::

        \\dot P       &= (-P + K_m X_e) / T_m \\\\
        \\dot X_e     &= (-X_e - K_e S_{base}\\,\\omega / (R w_0) + u) / T_e \\\\
        \\dot\\omega  &= -D/(2H)\\,\\omega + w_0/(2H)\\,(P - d)/S_{base}

    with states ``["P", "X_e", "omega"]`` (MW, MW, rad/s), inputs ``["u", "d"]``
    (MW) and output ``P`` (MW). ``S_base`` converts MW to per unit so that the
    speed deviation stays physically sized.

    Parameters
    ----------
    params : mapping or pandas.Series
        A table row with ``T_m, T_e, K_m, K_e, D, H, R, P0, d`` (and optionally
        ``name``).
    s_base_mva : float, default 100.0
        Power base (MVA).
    w0_rad_s : float, default 2π·50
        Synchronous speed (rad/s).

    Returns
    -------
    Plant
        Rest state ``P(0) = P0``, ``X_e(0) = P0/K_m``, ``ω(0) = 0`` and
        ``u(0) = X_e(0)``.

    Raises
    ------
    ModelError
        A parameter is missing, not finite, or a time constant, inertia, droop or
        ``K_m`` is not positive.

    Examples
    --------
    >>> p = turbine_governor(dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                           R=0.05, P0=30, d=30))
    >>> p.x0.tolist(), p.u0
    ([30.0, 30.0, 0.0], 30.0)
    """
    _check_bases(s_base_mva, w0_rad_s)
    v = _read_params(params)
    Tm, Te, Km, Ke, D, H, R = (v[k] for k in ("T_m", "T_e", "K_m", "K_e", "D", "H", "R"))
    S, w0 = float(s_base_mva), float(w0_rad_s)
    A = np.array(
        [
            [-1.0 / Tm, Km / Tm, 0.0],
            [0.0, -1.0 / Te, -Ke * S / (R * w0 * Te)],
            [w0 / (2.0 * H * S), 0.0, -D / (2.0 * H)],
        ]
    )
    B = np.array([0.0, 1.0 / Te, 0.0])
    E = np.array([0.0, 0.0, -w0 / (2.0 * H * S)])
    C = np.array([1.0, 0.0, 0.0])
    xe0 = v["P0"] / Km
    x0 = np.array([v["P0"], xe0, 0.0])
    return _make_plant(
        A, B, E, C, ["P", "X_e", "omega"], x0, xe0, "turbine-governor", _row_name(params)
    )


def _check_reheat_options(F_hp: float, T_rh: float) -> None:
    if not (math.isfinite(F_hp) and 0.0 <= F_hp <= 1.0):
        raise ModelError(f"F_hp must lie in [0, 1], got {F_hp!r}", field="plant.F_hp")
    if not (math.isfinite(T_rh) and T_rh > 0.0):
        raise ModelError(f"T_rh must be a positive time (s), got {T_rh!r}", field="plant.T_rh")


def reheat_turbine(
    params: Mapping[str, Any] | pd.Series,
    s_base_mva: float = _DEFAULT_S_BASE,
    w0_rad_s: float = _DEFAULT_W0,
    F_hp: float = 0.3,
    T_rh: float = 7.0,
) -> Plant:
    """Tandem-compound single-reheat steam unit (Kundur 1994, Sec. 9.2).

    The governor is that of DESIGN 2.1; ``T_m`` is the steam-chest (inlet
    volume) time constant ``T_CH``, the high-pressure stage delivers the
    fraction ``F_hp`` of the power at once and the reheater, with time constant
    ``T_rh``, delivers the rest:

    .. math::

        \\dot P_{ch}  &= (-P_{ch} + K_m X_e) / T_m \\\\
        \\dot P_{rh}  &= (-P_{rh} + P_{ch}) / T_{rh} \\\\
        \\dot X_e     &= (-X_e - K_e S_{base}\\,\\omega / (R w_0) + u) / T_e \\\\
        \\dot\\omega  &= -D/(2H)\\,\\omega + w_0/(2H)\\,(P - d)/S_{base} \\\\
        P             &= F_{hp} P_{ch} + (1 - F_{hp}) P_{rh}

    States ``["P_ch", "P_rh", "X_e", "omega"]``; the output is the total
    mechanical power ``P`` (MW). From the valve to the power this is Kundur's
    transfer function ``K_m (1 + s F_hp T_rh) / ((1 + s T_m)(1 + s T_rh))``.
    From ``u`` to ``P`` the relative degree is 2 (``CAB = F_hp K_m/(T_m T_e)``)
    when ``F_hp > 0`` and the transmission zeros are ``−1/(F_hp T_rh)`` and
    ``−D/(2H)``: minimum phase for any positive data.

    Parameters
    ----------
    params : mapping or pandas.Series
        A table row with ``T_m, T_e, K_m, K_e, D, H, R, P0, d``.
    s_base_mva : float, default 100.0
        Power base (MVA).
    w0_rad_s : float, default 2π·50
        Synchronous speed (rad/s).
    F_hp : float, default 0.3
        High-pressure fraction of the turbine power, in ``[0, 1]`` (Kundur's
        typical value).
    T_rh : float, default 7.0
        Reheater time constant (s), typically 4–11 s.

    Returns
    -------
    Plant
        Rest state ``P_ch = P_rh = P0``, ``X_e = P0/K_m``, ``ω = 0`` and
        ``u(0) = X_e(0)``.

    Raises
    ------
    ModelError
        Bad parameters, ``F_hp`` outside ``[0, 1]`` or ``T_rh ≤ 0``.

    Examples
    --------
    >>> p = reheat_turbine(dict(T_m=0.3, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                         R=0.05, P0=30, d=30))
    >>> p.C.tolist()
    [0.3, 0.7, 0.0, 0.0]
    """
    _check_bases(s_base_mva, w0_rad_s)
    F_hp, T_rh = float(F_hp), float(T_rh)
    _check_reheat_options(F_hp, T_rh)
    v = _read_params(params)
    Tm, Te, Km, Ke, D, H, R = (v[k] for k in ("T_m", "T_e", "K_m", "K_e", "D", "H", "R"))
    S, w0 = float(s_base_mva), float(w0_rad_s)
    swing = w0 / (2.0 * H * S)
    A = np.array(
        [
            [-1.0 / Tm, 0.0, Km / Tm, 0.0],
            [1.0 / T_rh, -1.0 / T_rh, 0.0, 0.0],
            [0.0, 0.0, -1.0 / Te, -Ke * S / (R * w0 * Te)],
            # The swing equation sees the total power P = F_hp P_ch + (1 - F_hp) P_rh.
            [swing * F_hp, swing * (1.0 - F_hp), 0.0, -D / (2.0 * H)],
        ]
    )
    B = np.array([0.0, 0.0, 1.0 / Te, 0.0])
    E = np.array([0.0, 0.0, 0.0, -swing])
    C = np.array([F_hp, 1.0 - F_hp, 0.0, 0.0])
    xe0 = v["P0"] / Km
    x0 = np.array([v["P0"], v["P0"], xe0, 0.0])
    return _make_plant(
        A, B, E, C, ["P_ch", "P_rh", "X_e", "omega"], x0, xe0, "reheat", _row_name(params)
    )


def _check_hydro_options(T_w: float) -> None:
    if not (math.isfinite(T_w) and T_w > 0.0):
        raise ModelError(
            f"T_w must be a positive water starting time (s), got {T_w!r}", field="plant.T_w"
        )


def hydro_turbine(
    params: Mapping[str, Any] | pd.Series,
    s_base_mva: float = _DEFAULT_S_BASE,
    w0_rad_s: float = _DEFAULT_W0,
    T_w: float = 2.0,
) -> Plant:
    """Hydro unit with the classic non-minimum-phase penstock (Kundur 1994, Sec. 9.1).

    The gate ``X_e`` follows the governor of DESIGN 2.1 and the ideal lossless
    penstock gives ``P = K_m (1 − T_w s)/(1 + 0.5 T_w s) · X_e``: opening the gate
    first *lowers* the power (water hammer). Written as
    ``0.5 T_w Ṗ = −P + K_m X_e − K_m T_w Ẋ_e`` with ``Ẋ_e`` substituted:

    .. math::

        \\dot P      &= \\frac{2}{T_w}\\Big(-P + K_m\\big(1 + \\tfrac{T_w}{T_e}\\big) X_e
                        + \\frac{K_m T_w K_e S_{base}}{T_e R w_0}\\,\\omega
                        - \\frac{K_m T_w}{T_e}\\,u\\Big) \\\\
        \\dot X_e    &= (-X_e - K_e S_{base}\\,\\omega / (R w_0) + u) / T_e \\\\
        \\dot\\omega &= -D/(2H)\\,\\omega + w_0/(2H)\\,(P - d)/S_{base}

    States ``["P", "X_e", "omega"]``; ``T_m`` is not used (a hydro unit has no
    steam chest, the penstock takes its place). The transient-droop compensation
    that real hydro governors add is left out on purpose, so that the only
    difference from the seed family is the penstock. From ``u`` to ``P`` the relative
    degree is 1 with a *negative* high-frequency gain ``−2 K_m/T_e``, and the
    transmission zeros are ``+1/T_w`` (right half plane) and ``−D/(2H)``, so
    :func:`dispatch.model.agent.wrap` refuses it.

    Parameters
    ----------
    params : mapping or pandas.Series
        A table row with ``T_m, T_e, K_m, K_e, D, H, R, P0, d``.
    s_base_mva : float, default 100.0
        Power base (MVA).
    w0_rad_s : float, default 2π·50
        Synchronous speed (rad/s).
    T_w : float, default 2.0
        Water starting time at full load (s), typically 0.5–4 s.

    Returns
    -------
    Plant
        Rest state ``P = P0``, ``X_e = P0/K_m``, ``ω = 0``, ``u(0) = X_e(0)``.

    Raises
    ------
    ModelError
        Bad parameters or ``T_w ≤ 0``.

    Examples
    --------
    >>> import control
    >>> p = hydro_turbine(dict(T_m=0.3, T_e=0.1, K_m=1, K_e=1, D=5, H=4,
    ...                        R=0.05, P0=30, d=30))
    >>> sorted(round(float(z.real), 6) for z in control.zeros(p.sys[0, 0]))
    [-0.625, 0.5]
    """
    _check_bases(s_base_mva, w0_rad_s)
    T_w = float(T_w)
    _check_hydro_options(T_w)
    v = _read_params(params)
    Te, Km, Ke, D, H, R = (v[k] for k in ("T_e", "K_m", "K_e", "D", "H", "R"))
    S, w0 = float(s_base_mva), float(w0_rad_s)
    droop = Ke * S / (R * w0)  # X_e loses droop·ω / T_e per second
    A = np.array(
        [
            [-2.0 / T_w, 2.0 * Km * (1.0 / T_w + 1.0 / Te), 2.0 * Km * droop / Te],
            [0.0, -1.0 / Te, -droop / Te],
            [w0 / (2.0 * H * S), 0.0, -D / (2.0 * H)],
        ]
    )
    B = np.array([-2.0 * Km / Te, 1.0 / Te, 0.0])
    E = np.array([0.0, 0.0, -w0 / (2.0 * H * S)])
    C = np.array([1.0, 0.0, 0.0])
    xe0 = v["P0"] / Km
    x0 = np.array([v["P0"], xe0, 0.0])
    return _make_plant(A, B, E, C, ["P", "X_e", "omega"], x0, xe0, "hydro", _row_name(params))


PLANT_FAMILIES: dict[str, Callable[..., Plant]] = {
    "turbine-governor": turbine_governor,
    "reheat": reheat_turbine,
    "hydro": hydro_turbine,
}


def _unknown_family(family: object) -> ModelError:
    known = ", ".join(repr(k) for k in PLANT_FAMILIES)
    return ModelError(
        f"unknown plant family {family!r}; known families are {known}", field="plant.model"
    )


def build_plant(family: str, params: Mapping[str, Any] | pd.Series, **options: Any) -> Plant:
    """Build a plant of the named family.

    Parameters
    ----------
    family : str
        One of the keys of :data:`PLANT_FAMILIES`: ``"turbine-governor"``,
        ``"reheat"`` or ``"hydro"``.
    params : mapping or pandas.Series
        A table row (see :func:`turbine_governor`).
    **options
        Passed to the family: ``s_base_mva``, ``w0_rad_s`` and the family's own
        options (``F_hp``, ``T_rh`` for ``"reheat"``; ``T_w`` for ``"hydro"``).

    Returns
    -------
    Plant

    Raises
    ------
    ModelError
        ``field="plant.model"`` for an unknown family (the message lists the
        known ones); otherwise as raised by the family.

    Examples
    --------
    >>> row = dict(T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4, R=0.05, P0=30, d=30)
    >>> build_plant("reheat", row, T_rh=5.0).family
    'reheat'
    >>> build_plant("gas", row)
    Traceback (most recent call last):
    ...
    dispatch.errors.ModelError: field 'plant.model': unknown plant family 'gas'; known families are 'turbine-governor', 'reheat', 'hydro'
    """
    try:
        builder = PLANT_FAMILIES[family]
    except (KeyError, TypeError):
        raise _unknown_family(family) from None
    return builder(params, **options)


# --------------------------------------------------------------------------- #
# Vectorised batch builder
# --------------------------------------------------------------------------- #


def _table_columns(table: pd.DataFrame, names: tuple[str, ...] | None) -> dict[str, np.ndarray]:
    """Plant columns of a table as float arrays, checked like :func:`_read_params`."""
    missing = [k for k in PLANT_PARAMETERS if k not in table.columns]
    if missing:
        raise ModelError(
            f"missing plant parameter column(s) {', '.join(map(repr, missing))}",
            field=missing[0],
        )
    cols: dict[str, np.ndarray] = {}
    for key in PLANT_PARAMETERS:
        try:
            col = pd.to_numeric(table[key], errors="raise").to_numpy(dtype=float)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"plant parameter {key!r} must be numeric: {exc}", field=key) from None
        bad = ~np.isfinite(col)
        if key in _POSITIVE:
            bad |= ~(col > 0.0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            need = "positive and finite" if key in _POSITIVE else "finite"
            raise ModelError(
                f"plant parameter {key!r} must be {need}, got {col[i]!r} "
                f"({int(bad.sum())} unit(s) affected)",
                field=key,
                generator=None if names is None else names[i],
            )
        cols[key] = col
    return cols


def plant_matrices(
    table: pd.DataFrame,
    family: str = "turbine-governor",
    s_base_mva: float = _DEFAULT_S_BASE,
    w0_rad_s: float = _DEFAULT_W0,
    **options: Any,
) -> PlantBatch:
    """Matrices of every unit of a table at once (numpy broadcasting, no row loop).

    Building one python-control object per unit costs tens of microseconds
    each; for tables of 10^4–10^6 units the stacked arrays are built in a few
    vectorised operations instead. The result equals, unit by unit, what the
    per-row builders of :data:`PLANT_FAMILIES` give.

    Parameters
    ----------
    table : pandas.DataFrame
        One row per unit with the columns ``T_m, T_e, K_m, K_e, D, H, R, P0, d``
        (a ``name`` column, if present, names the units in errors).
    family : str, default "turbine-governor"
        Plant family, as in :func:`build_plant`.
    s_base_mva : float, default 100.0
        Power base (MVA).
    w0_rad_s : float, default 2π·50
        Synchronous speed (rad/s).
    **options
        Family options: ``F_hp``, ``T_rh`` (reheat), ``T_w`` (hydro).

    Returns
    -------
    PlantBatch

    Raises
    ------
    ModelError
        Unknown family, unknown option, a missing column or a bad value (naming
        the first offending unit).

    Examples
    --------
    >>> import pandas as pd
    >>> t = pd.DataFrame([dict(name="G1", T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5,
    ...                        H=4, R=0.05, P0=30, d=30)] * 4)
    >>> b = plant_matrices(t, "reheat")
    >>> b.A.shape, b.state_names
    ((4, 4, 4), ('P_ch', 'P_rh', 'X_e', 'omega'))
    """
    if family not in PLANT_FAMILIES:
        raise _unknown_family(family)
    allowed = {"reheat": {"F_hp", "T_rh"}, "hydro": {"T_w"}}.get(family, set())
    extra = set(options) - allowed
    if extra:
        raise ModelError(
            f"option(s) {', '.join(sorted(extra))} do not apply to the {family!r} family",
            field="plant.options",
        )
    _check_bases(s_base_mva, w0_rad_s)
    names = tuple(str(n) for n in table["name"]) if "name" in table.columns else None
    p = _table_columns(table, names)
    S, w0 = float(s_base_mva), float(w0_rad_s)
    n = len(table)
    Tm, Te, Km, Ke, D, H, R = (p[k] for k in ("T_m", "T_e", "K_m", "K_e", "D", "H", "R"))
    zeros, ones = np.zeros(n), np.ones(n)
    droop = Ke * S / (R * w0)
    swing = w0 / (2.0 * H * S)
    xe0 = p["P0"] / Km

    if family == "turbine-governor":
        states = ("P", "X_e", "omega")
        # Rows of A as (n,)-arrays, stacked to (n, 3, 3): one vectorised pass.
        A = np.stack(
            [
                np.stack([-1.0 / Tm, Km / Tm, zeros], axis=-1),
                np.stack([zeros, -1.0 / Te, -droop / Te], axis=-1),
                np.stack([swing, zeros, -D / (2.0 * H)], axis=-1),
            ],
            axis=1,
        )
        B = np.stack([zeros, 1.0 / Te, zeros], axis=-1)
        E = np.stack([zeros, zeros, -swing], axis=-1)
        C = np.stack([ones, zeros, zeros], axis=-1)
        x0 = np.stack([p["P0"], xe0, zeros], axis=-1)
    elif family == "reheat":
        F_hp = float(options.get("F_hp", 0.3))
        T_rh = float(options.get("T_rh", 7.0))
        _check_reheat_options(F_hp, T_rh)
        states = ("P_ch", "P_rh", "X_e", "omega")
        A = np.stack(
            [
                np.stack([-1.0 / Tm, zeros, Km / Tm, zeros], axis=-1),
                np.stack([ones / T_rh, -ones / T_rh, zeros, zeros], axis=-1),
                np.stack([zeros, zeros, -1.0 / Te, -droop / Te], axis=-1),
                np.stack([swing * F_hp, swing * (1.0 - F_hp), zeros, -D / (2.0 * H)], axis=-1),
            ],
            axis=1,
        )
        B = np.stack([zeros, zeros, 1.0 / Te, zeros], axis=-1)
        E = np.stack([zeros, zeros, zeros, -swing], axis=-1)
        C = np.stack([F_hp * ones, (1.0 - F_hp) * ones, zeros, zeros], axis=-1)
        x0 = np.stack([p["P0"], p["P0"], xe0, zeros], axis=-1)
    else:  # hydro
        T_w = float(options.get("T_w", 2.0))
        _check_hydro_options(T_w)
        states = ("P", "X_e", "omega")
        A = np.stack(
            [
                np.stack(
                    [-2.0 / T_w * ones, 2.0 * Km * (1.0 / T_w + 1.0 / Te), 2.0 * Km * droop / Te],
                    axis=-1,
                ),
                np.stack([zeros, -1.0 / Te, -droop / Te], axis=-1),
                np.stack([swing, zeros, -D / (2.0 * H)], axis=-1),
            ],
            axis=1,
        )
        B = np.stack([-2.0 * Km / Te, 1.0 / Te, zeros], axis=-1)
        E = np.stack([zeros, zeros, -swing], axis=-1)
        C = np.stack([ones, zeros, zeros], axis=-1)
        x0 = np.stack([p["P0"], xe0, zeros], axis=-1)

    return PlantBatch(
        A=_frozen(A),
        B=_frozen(B),
        E=_frozen(E),
        C=_frozen(C),
        x0=_frozen(x0),
        u0=_frozen(xe0),
        state_names=states,
        family=family,
        names=names,
    )
