"""Declared plant parameters: unit, meaning, default and valid range, and the change of base.

A :class:`Parameter` is the plant-side view of a table column (declared once in
:data:`dispatch.model.table.COLUMNS`) or of a family option; it checks values
and words the error with the unit's name. :func:`to_system_base` converts the
per-unit constants from each unit's machine base to the system base.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dispatch.errors import ModelError
from dispatch.model.table import COLUMNS

__all__ = [
    "BASE_PARAMETERS",
    "MACHINE_BASE",
    "PLANT_PARAMETERS",
    "TABLE_PARAMETERS",
    "Parameter",
    "to_system_base",
]




@dataclass(frozen=True)
class Parameter:
    """One declared parameter of a plant: unit, meaning, default and valid range.

    Attributes
    ----------
    name : str
        Column or option name.
    unit : str
        Physical unit (``""`` for dimensionless).
    description : str
        What the value means.
    default : float or None
        Value when the caller gives none; ``None`` for a table column, which
        every row must carry (the machine base ``S_n`` documents its own default).
    lower, upper : float
        Bounds of the valid range.
    lower_strict : bool
        Whether ``lower`` itself is excluded (``upper`` is always included).
    kind : str
        ``"plant parameter"`` (a table column) or ``"plant option"``, for messages.
    field : str or None
        The field named in errors; defaults to ``name``.

    Examples
    --------
    >>> from dispatch.model.plant import FAMILY_SPECS
    >>> FAMILY_SPECS["reheat"].option("F_hp")
    Parameter(name='F_hp', unit='', description='high-pressure fraction of the turbine power', default=0.3, lower=0.0, upper=1.0, lower_strict=False, kind='plant option', field='plant.F_hp')
    >>> FAMILY_SPECS["reheat"].option("F_hp").valid_range
    '[0, 1]'
    """

    name: str
    unit: str
    description: str
    default: float | None = None
    lower: float = -math.inf
    upper: float = math.inf
    lower_strict: bool = False
    kind: str = "plant parameter"
    field: str | None = None

    @property
    def valid_range(self) -> str:
        """The valid range in interval notation."""
        if self.lower == -math.inf and self.upper == math.inf:
            return "any finite number"
        bracket = "(" if self.lower_strict or self.lower == -math.inf else "["
        upper = "inf)" if self.upper == math.inf else f"{self.upper:g}]"
        return f"{bracket}{self.lower:g}, {upper}"

    @property
    def requirement(self) -> str:
        """The range as words for a message: ``positive``, ``in [0, 1]``, …"""
        if self.upper == math.inf and self.lower == 0.0:
            return "positive" if self.lower_strict else "non-negative"
        if self.lower == -math.inf and self.upper == math.inf:
            return "finite"
        return f"in {self.valid_range}"

    def invalid(self, values: np.ndarray) -> np.ndarray:
        """Mask of the values that are not finite or lie outside the range.

        Parameters
        ----------
        values : numpy.ndarray of float
            Values in the parameter's unit.

        Returns
        -------
        numpy.ndarray of bool
            True where a value is invalid.

        Examples
        --------
        >>> import numpy as np
        >>> TABLE_PARAMETERS["H"].invalid(np.array([4.0, 0.0, np.nan]))
        array([False,  True,  True])
        """
        with np.errstate(invalid="ignore"):
            low = values <= self.lower if self.lower_strict else values < self.lower
            return ~np.isfinite(values) | low | (values > self.upper)

    def check(self, values: np.ndarray, names: Sequence[str] | None = None) -> None:
        """Raise :class:`ModelError` for the first invalid value, naming its generator.

        Parameters
        ----------
        values : numpy.ndarray of float
            Values in the parameter's unit, one per unit.
        names : sequence of str, optional
            The units' names, for the message.

        Raises
        ------
        ModelError
            A value is not finite or lies outside the range; the message counts
            the units affected.

        Examples
        --------
        >>> import numpy as np
        >>> TABLE_PARAMETERS["H"].check(np.array([4.0, 0.0, -1.0]), ("G1", "G2", "G3"))
        Traceback (most recent call last):
        ...
        dispatch.errors.ModelError: generator 'G2', field 'H': plant parameter 'H' (inertia constant) must be positive, got 0.0 (2 units affected)
        """
        bad = self.invalid(values)
        if not bad.any():
            return
        i = int(np.flatnonzero(bad)[0])
        value = float(values[i])
        need = "finite" if not math.isfinite(value) else self.requirement
        count = int(bad.sum())
        affected = f" ({count} units affected)" if count > 1 else ""
        raise ModelError(
            f"{self.kind} {self.name!r} ({self.description}) must be {need}, "
            f"got {value!r}{affected}",
            field=self.field or self.name,
            generator=_label(names, i),
        )


def _column_parameter(name: str) -> Parameter:
    """A table column as a plant parameter: its unit, meaning and range as declared."""
    col = next(c for c in COLUMNS if c.name == name)
    return Parameter(
        name=col.name,
        unit=col.unit,
        description=col.description,
        lower=col.lower,
        lower_strict=col.lower_strict,
    )


#: Name of the optional machine-base column (MVA); absent, the system base.
MACHINE_BASE = "S_n"

#: Table columns every plant family reads (units in :data:`dispatch.model.table.COLUMNS`).
PLANT_PARAMETERS: tuple[str, ...] = ("T_m", "T_e", "K_m", "K_e", "D", "H", "R", "P0", "d")

#: The table columns a plant reads, with the declaration of
#: :data:`dispatch.model.table.COLUMNS`: the nine of :data:`PLANT_PARAMETERS`, then
#: the optional machine base.
TABLE_PARAMETERS: dict[str, Parameter] = {
    name: _column_parameter(name) for name in (*PLANT_PARAMETERS, MACHINE_BASE)
}

_DEFAULT_S_BASE = 100.0
_DEFAULT_W0 = 2.0 * np.pi * 50.0

#: The power base and synchronous speed that every family takes.
BASE_PARAMETERS: dict[str, Parameter] = {
    "s_base_mva": Parameter(
        "s_base_mva", "MVA", "system power base", _DEFAULT_S_BASE, 0.0, lower_strict=True,
        kind="plant option",
    ),
    "w0_rad_s": Parameter(
        "w0_rad_s", "rad/s", "synchronous speed", _DEFAULT_W0, 0.0, lower_strict=True,
        kind="plant option",
    ),
}  # fmt: skip


def _label(names: Sequence[str] | None, i: int) -> str | None:
    return None if names is None else str(names[i])


def to_system_base(
    H: np.ndarray,
    D: np.ndarray,
    R: np.ndarray,
    s_n_mva: np.ndarray | None,
    s_base_mva: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inertia, damping and droop converted from the machine base to the system base.

    The swing equation of a unit, per unit on its own base ``S_n``, is

    .. math::

        2 H\\,\\dot\\omega = -D\\,\\omega + w_0\\,(P - d)/S_n .

    Multiplying by ``S_n/S_base`` gives the swing equation of
    :func:`~dispatch.model.plant.turbine_governor` on the system
    base, ``2 H_sys ω̇ = −D_sys ω + w0 (P − d)/S_base``, with

    .. math::

        H_{sys} = H\\,S_n/S_{base}, \\qquad D_{sys} = D\\,S_n/S_{base} .

    A droop ``R`` per unit on ``S_n`` moves the set-point by ``(1/R)·(ω/w0)``
    per unit of ``S_n``, that is ``S_n ω/(R w0)`` MW; the governor term of
    :func:`~dispatch.model.plant.turbine_governor`
    ``K_e S_base ω/(R_sys w0)`` is the same when

    .. math::

        1/R_{sys} = (1/R)\\,S_n/S_{base}, \\qquad R_{sys} = R\\,S_{base}/S_n .

    So ``D/(2H)`` (the swing pole, also a zero of the plant) does not depend on
    the base, the swing coefficient is ``w0/(2 H_sys S_base) = w0/(2 H S_n)`` and
    the droop gain ``K_e S_base/(R_sys w0) = K_e S_n/(R w0)``. With
    ``S_n = S_base`` the ratio is exactly 1, and so are the results, bit for bit.

    Parameters
    ----------
    H : numpy.ndarray
        Inertia constants (s, on ``S_n``).
    D : numpy.ndarray
        Damping constants (pu on ``S_n``).
    R : numpy.ndarray
        Speed-droop constants (pu on ``S_n``).
    s_n_mva : numpy.ndarray or None
        Machine bases (MVA); ``None`` means ``S_n = S_base`` for every unit.
    s_base_mva : float
        System base (MVA).

    Returns
    -------
    H_sys, D_sys, R_sys : numpy.ndarray
        The same constants on the system base.

    Examples
    --------
    >>> import numpy as np
    >>> H, D, R = to_system_base(np.array([4.0]), np.array([5.0]), np.array([0.05]),
    ...                          np.array([250.0]), 100.0)
    >>> float(H[0]), float(D[0]), float(R[0])
    (10.0, 12.5, 0.02)
    """
    if s_n_mva is None:
        return H, D, R
    ratio = s_n_mva / s_base_mva  # exactly 1.0 where S_n = S_base
    return H * ratio, D * ratio, R / ratio


