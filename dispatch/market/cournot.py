"""The Cournot market: price, generation costs, aggregator and pseudo-gradient.

Paper Sec. V.B. Unit i earns ``p(σ)·y_i`` and pays ``c_i(y_i)``; its net cost is
``J_i(y_i, σ) = c_i(y_i) − p(σ)·y_i`` with the inverse demand (price) function
``p(σ) = p0 − a·σ`` and the aggregator ``σ = Σ_j φ_j(y_j)`` (``φ_j(y) = y``).
Costs are any convex C¹ functions that give ``c``, ``c′`` and, where it exists,
``c″``; :class:`QuadraticCost` is the paper's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd
from pandas.api.types import infer_dtype
from scipy import optimize

from dispatch.errors import DispatchError
from dispatch.model.table import float_columns

__all__ = [
    "ConvexCost",
    "CostModel",
    "CournotPrice",
    "IdentityAggregator",
    "Market",
    "QuadraticCost",
    "market_from_table",
    "monotonicity_constants",
]

# The seed's table gives no p0 and no a. These assumed defaults put the Cournot price
# near the units' marginal cost at the seed's demand (docs/model.md, "Assumed values").
DEFAULT_P0 = 80.0  # $/MWh
DEFAULT_A = 0.1  # $/MWh per MW


@dataclass(frozen=True)
class CournotPrice:
    """Linear inverse demand ``p(σ) = p0 − a·σ``.

    Parameters
    ----------
    p0 : float
        Price intercept in $/MWh.
    a : float
        Price slope in $/MWh per MW (``a >= 0``; ``a = 0`` is a price taker's market).

    Examples
    --------
    >>> CournotPrice(80.0, 0.1)(201.0)
    59.9
    """

    p0: float = DEFAULT_P0
    a: float = DEFAULT_A

    def __post_init__(self) -> None:
        if not np.isfinite(self.p0):
            raise DispatchError(f"p0 = {self.p0!r} is not finite", field="market.p0")
        if not np.isfinite(self.a) or self.a < 0:
            raise DispatchError(
                f"a = {self.a!r} must be a finite number >= 0 ($/MWh per MW)", field="market.a"
            )

    def __call__(self, sigma_mw: float | np.ndarray) -> float | np.ndarray:
        """Price in $/MWh at aggregate output ``sigma_mw``."""
        return (
            self.p0 - self.a * np.asarray(sigma_mw)
            if np.ndim(sigma_mw)
            else float(self.p0 - self.a * sigma_mw)
        )

    def slope(self) -> float:
        """``dp/dσ`` in $/MWh per MW."""
        return -self.a


@runtime_checkable
class CostModel(Protocol):
    """What the market needs of a vector of convex C¹ generation costs.

    Each method maps outputs ``y`` (MW, one per unit) to one value per unit.
    ``curvature`` returns ``None`` where ``c″`` does not exist.
    """

    def value(self, y: np.ndarray) -> np.ndarray:
        """The costs ``c_i(y_i)``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/h.
        """

    def marginal(self, y: np.ndarray) -> np.ndarray:
        """The marginal costs ``c_i′(y_i)``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/MWh.
        """

    def curvature(self, y: np.ndarray) -> np.ndarray | None:
        """The second derivatives ``c_i″(y_i)``, or None where they do not exist.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray of shape (N,), or None
            In $/MW²h.
        """


@dataclass(frozen=True)
class QuadraticCost:
    """``c_i(y) = alpha_i + beta_i·y + xi_i·y²`` for every unit at once.

    Parameters
    ----------
    alpha, beta, xi : array_like
        Coefficients in $/h, $/MWh and $/MW²h (``xi >= 0``).

    Examples
    --------
    >>> cost = QuadraticCost([5.0], [12.0], [1.0])
    >>> cost.marginal(np.array([10.0]))
    array([32.])
    """

    alpha: np.ndarray
    beta: np.ndarray
    xi: np.ndarray

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "xi"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))

    def value(self, y: np.ndarray) -> np.ndarray:
        """``alpha + beta·y + xi·y²`` per unit.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/h.
        """
        return self.alpha + self.beta * y + self.xi * y * y

    def marginal(self, y: np.ndarray) -> np.ndarray:
        """``beta + 2·xi·y`` per unit.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/MWh.
        """
        return self.beta + 2.0 * self.xi * y

    def curvature(self, y: np.ndarray) -> np.ndarray:
        """``2·xi`` per unit, whatever ``y``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/MW²h.
        """
        return np.broadcast_to(2.0 * self.xi, np.shape(y)).copy()


@dataclass(frozen=True)
class ConvexCost:
    """Any convex C¹ cost given by vectorised callables.

    Parameters
    ----------
    value_fn, marginal_fn : callable
        ``c(y)`` and ``c′(y)`` mapping an array of outputs (MW) to $/h and $/MWh.
    curvature_fn : callable, optional
        ``c″(y)`` in $/MW²h; omit it where it does not exist.

    Examples
    --------
    >>> cost = ConvexCost(lambda y: y**4 / 4, lambda y: y**3, lambda y: 3 * y**2)
    >>> float(cost.marginal(np.array([2.0]))[0])
    8.0
    """

    value_fn: Callable[[np.ndarray], np.ndarray]
    marginal_fn: Callable[[np.ndarray], np.ndarray]
    curvature_fn: Callable[[np.ndarray], np.ndarray] | None = None

    def value(self, y: np.ndarray) -> np.ndarray:
        """``value_fn(y)`` as floats.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/h.
        """
        return np.asarray(self.value_fn(y), dtype=float)

    def marginal(self, y: np.ndarray) -> np.ndarray:
        """``marginal_fn(y)`` as floats.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In $/MWh.
        """
        return np.asarray(self.marginal_fn(y), dtype=float)

    def curvature(self, y: np.ndarray) -> np.ndarray | None:
        """``curvature_fn(y)`` as floats, or None without a ``curvature_fn``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray of shape (N,), or None
            In $/MW²h.
        """
        return None if self.curvature_fn is None else np.asarray(self.curvature_fn(y), float)


@dataclass(frozen=True)
class IdentityAggregator:
    """``φ_i(y_i) = y_i``: the aggregate is total output in MW."""

    def value(self, y: np.ndarray) -> np.ndarray:
        """``φ_i(y_i) = y_i``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            In MW.
        """
        return np.asarray(y, dtype=float)

    def derivative(self, y: np.ndarray) -> np.ndarray:
        """``φ_i′(y_i) = 1``.

        Parameters
        ----------
        y : numpy.ndarray, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
        """
        return np.ones_like(np.asarray(y, dtype=float))


@dataclass(frozen=True)
class Market:
    """A Cournot dispatch market: units' costs, the price and the aggregator.

    Parameters
    ----------
    names : tuple of str
        Unit names, in table order.
    cost : CostModel
        Generation costs of all units.
    price : CournotPrice
        Inverse demand.
    aggregator : IdentityAggregator
        ``φ``; the dispatch game aggregates output.

    Examples
    --------
    >>> import dispatch
    >>> market = market_from_table(dispatch.load_scenario().generators)
    >>> round(market.price(201.0), 6)
    59.9
    """

    names: tuple[str, ...]
    cost: CostModel
    price: CournotPrice = field(default_factory=CournotPrice)
    aggregator: IdentityAggregator = field(default_factory=IdentityAggregator)

    @property
    def n_units(self) -> int:
        return len(self.names)

    def gradient(self, y: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``∇_{y_i} J_i(y_i, η_i) = c_i′(y_i) − (p0 − a·η_i) + a·y_i`` in $/MWh.

        ``η_i`` is unit i's estimate of the aggregate ``σ`` (MW).

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.
        eta : array_like, shape (N,) or scalar
            Each unit's estimate of the aggregate ``σ`` in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            The gradients in $/MWh.

        Examples
        --------
        >>> m = Market(("A", "B"), QuadraticCost([0, 0], [10, 10], [1, 1]), CournotPrice(80, 0.1))
        >>> m.gradient(np.array([20.0, 30.0]), 50.0)
        array([-23.,  -2.])
        """
        y = np.asarray(y, dtype=float)
        return self.cost.marginal(y) - (self.price.p0 - self.price.a * eta) + self.price.a * y

    def pseudo_gradient(self, y: np.ndarray) -> np.ndarray:
        """``F(y)``: every unit's gradient at the true aggregate ``σ(y)``.

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            ``F(y)`` in $/MWh.
        """
        y = np.asarray(y, dtype=float)
        return self.gradient(y, np.sum(self.aggregator.value(y)))

    def pseudo_gradient_jacobian_parts(self, y: np.ndarray) -> tuple[np.ndarray, float]:
        """``∂F/∂y = diag(c″ + a) + a·11ᵀ`` as its diagonal and rank-one weight.

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        diagonal : numpy.ndarray, shape (N,)
            ``c_i″(y_i) + a`` in $/MWh per MW.
        weight : float
            ``a`` in $/MWh per MW.

        Raises
        ------
        DispatchError
            The cost model gives no second derivative.
        """
        curv = self.cost.curvature(np.asarray(y, dtype=float))
        if curv is None:
            raise DispatchError("the cost model gives no second derivative", field="cost")
        return curv + self.price.a, self.price.a

    def revenue(self, y: np.ndarray) -> np.ndarray:
        """Revenue ``p(σ)·y_i`` of each unit in $/h.

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            Revenue in $/h.
        """
        y = np.asarray(y, dtype=float)
        return self.price(float(np.sum(y))) * y

    def profit(self, y: np.ndarray) -> np.ndarray:
        """Profit ``p(σ)·y_i − c_i(y_i) = −J_i`` of each unit in $/h.

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        numpy.ndarray, shape (N,)
            Profit in $/h.
        """
        y = np.asarray(y, dtype=float)
        return self.revenue(y) - self.cost.value(y)

    def accounts(self, y: np.ndarray) -> pd.DataFrame:
        """Per-unit output, revenue, cost, profit and marginal cost, indexed by name.

        Parameters
        ----------
        y : array_like, shape (N,)
            Every unit's output in MW.

        Returns
        -------
        pandas.DataFrame
            Columns ``p_mw``, ``revenue_per_h``, ``cost_per_h``, ``profit_per_h`` ($/h)
            and ``marginal_cost_per_mwh`` ($/MWh), indexed by ``generator``.

        Examples
        --------
        >>> m = Market(("A", "B"), QuadraticCost([5, 5], [10, 10], [1, 1]), CournotPrice(80, 0.1))
        >>> m.accounts(np.array([20.0, 30.0]))["profit_per_h"].tolist()
        [895.0, 1045.0]
        """
        y = np.asarray(y, dtype=float)
        return pd.DataFrame(
            {
                "p_mw": y,
                "revenue_per_h": self.revenue(y),
                "cost_per_h": self.cost.value(y),
                "profit_per_h": self.profit(y),
                "marginal_cost_per_mwh": self.cost.marginal(y),
            },
            index=pd.Index(self.names, name="generator"),
        )


def market_from_table(table: pd.DataFrame, p0: float = DEFAULT_P0, a: float = DEFAULT_A) -> Market:
    """The quadratic-cost Cournot market of a validated generator table.

    Parameters
    ----------
    table : pandas.DataFrame
        A validated generator table, indexed by name (``alpha``, ``beta``, ``xi`` are used).
    p0 : float, default 80
        Price intercept in $/MWh (an assumed value: the paper gives none).
    a : float, default 0.1
        Price slope in $/MWh per MW (assumed, as ``p0``).

    Returns
    -------
    Market

    Examples
    --------
    >>> import dispatch
    >>> m = market_from_table(dispatch.load_scenario().generators, p0=80, a=0.1)
    >>> m.n_units
    6
    """
    alpha, beta, xi = float_columns(table, ("alpha", "beta", "xi"))
    cost = QuadraticCost(alpha, beta, xi)
    # A validated table's index already holds str, which astype(str) would keep after
    # a Python call per name (0.1 s for 10^6 units); infer_dtype checks in C.
    index = table.index
    text = index if infer_dtype(index, skipna=False) == "string" else index.astype(str)
    return Market(tuple(text.tolist()), cost, CournotPrice(float(p0), float(a)))


def _rank_one_extreme_eigenvalue(diag: np.ndarray, weight: float, largest: bool) -> float:
    """Extreme eigenvalue of ``diag(c) + w·11ᵀ`` (w ≥ 0) from the secular equation.

    The eigenvalues interlace with the sorted ``c``: ``c_(1) ≤ λ_1 ≤ c_(2)`` and
    ``c_(N) < λ_N ≤ c_(N) + N·w``, so each extreme root of
    ``1 + w·Σ 1/(c_i − λ) = 0`` is bracketed and found in O(N) per evaluation.
    """
    c = np.sort(np.asarray(diag, dtype=float))
    if weight == 0.0:
        return float(c[-1] if largest else c[0])
    if c.size == 1:
        return float(c[0] + weight)

    def secular(lam: float) -> float:
        # Entries and weights near the smallest subnormals: 1/(c − λ) may overflow to
        # ±inf, whose sign is still the secular function's.
        with np.errstate(over="ignore", divide="ignore"):
            return 1.0 + weight * float(np.sum(1.0 / (c - lam)))

    if largest:
        lo, hi = float(c[-1]), float(c[-1] + weight * c.size)
    else:
        lo, hi = float(c[0]), float(c[1])
        if hi == lo:  # a repeated smallest entry is itself an eigenvalue
            return lo
    # Step off the poles by a few ulps of the bracket so that brentq sees finite values.
    step = 8 * np.finfo(float).eps * max(abs(lo), abs(hi), hi - lo)
    # At least one ulp, which a subnormal bracket's relative step underflows below.
    left = max(lo + step, float(np.nextafter(lo, np.inf)))
    right = hi if largest else min(hi - step, float(np.nextafter(hi, -np.inf)))
    # The secular function increases on the bracket. When the root lies within a few
    # ulps of an end (a tiny weight, or equal entries whose root is exactly c + N·w),
    # rounding can give both ends one sign: that end is then the root.
    if left >= right:  # the bracket is narrower than rounding: either end is the root
        return float(hi if largest else lo)
    if secular(left) >= 0.0:
        return float(left)
    if secular(right) <= 0.0:
        return float(right)
    return float(optimize.brentq(secular, left, right, xtol=step))


def monotonicity_constants(market: Market, y: np.ndarray | None = None) -> tuple[float, float]:
    """Strong-monotonicity constant ω and Lipschitz constant θ of ``F``.

    For quadratic costs ``∂F/∂y = diag(2ξ + a) + a·11ᵀ`` is constant and
    symmetric, so ω is its smallest eigenvalue and θ its largest (spectral
    norm). Both are exact, from the secular equation, in O(N log N).

    Parameters
    ----------
    market : Market
    y : array_like, optional
        Where to evaluate ``c″`` for non-quadratic costs (default: zeros).

    Returns
    -------
    (omega, theta) : tuple of float, in $/MWh per MW

    Examples
    --------
    >>> m = Market(("A", "B"), QuadraticCost([0, 0], [0, 0], [0.5, 0.5]), CournotPrice(10, 1))
    >>> monotonicity_constants(m)
    (2.0, 4.0)
    """
    y = np.zeros(market.n_units) if y is None else np.asarray(y, float)
    diag, weight = market.pseudo_gradient_jacobian_parts(y)
    return (
        _rank_one_extreme_eigenvalue(diag, weight, largest=False),
        _rank_one_extreme_eigenvalue(diag, weight, largest=True),
    )
