"""What every integrator of the closed loop shares: its result, its limits, its failures."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Diverged", "Integration", "Progress", "Stop"]

#: ``stop(t, X)``: index of the first row of ``X`` (states at times ``t``) at which
#: the run may stop (converged), or None.
Stop = Callable[[np.ndarray, np.ndarray], "int | None"]
#: ``progress(t_s)``: called after each output sample.
Progress = Callable[[float], None]


class Diverged(Exception):
    """The trajectory left every bounded region (or switches without end)."""


@dataclass
class Integration:
    """A trajectory of the closed loop at the output times, and the solver's counts.

    Attributes
    ----------
    time_s : numpy.ndarray, shape (k,)
        Output times reached (fewer than asked if the run stopped early or diverged).
    states : numpy.ndarray, shape (k, n)
        Closed-loop states at ``time_s``.
    stats : dict
        ``method`` and the method's own counts; ``diverged``: why it stopped, if it did.
    """

    time_s: np.ndarray
    states: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
