"""The aggregate estimator's boundary layer on a digraph, as printed and transposed.

The estimator as printed in the paper (eq. 10, ``ε·dw/dt = Lη``) is unstable
on some weight-balanced digraphs; the proportional-integral estimator of
Freeman et al. (2006, cited by the paper; ``ε·dw/dt = Lᵀη``) is stable on every
balanced digraph (docs/model.md, "The model, and where it departs from the paper").

Examples
--------
>>> from dispatch.control.builders import ring_plus_skip
>>> g = ring_plus_skip(6)
>>> boundary_layer_spectrum(g, "transpose").stable
True
>>> boundary_layer_spectrum(g, "paper").stable
False
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from dispatch.control.graph import ESTIMATORS, Digraph, Estimator, _readonly
from dispatch.errors import GraphError

__all__ = [
    "BoundaryLayerSpectrum",
    "boundary_layer_matrix",
    "boundary_layer_spectrum",
    "paper_boundary_layer_matrix",
    "transpose_boundary_layer_matrix",
]

# --------------------------------------------------------------------------- #


def _estimator(estimator: Any) -> str:
    if estimator not in ESTIMATORS:
        raise GraphError(
            f"unknown estimator {estimator!r}; use {' or '.join(map(repr, ESTIMATORS))}",
            field="estimator",
        )
    return str(estimator)


def boundary_layer_matrix(graph: Digraph, estimator: Estimator = "transpose") -> sp.csr_array:
    """Boundary-layer matrix of the aggregate estimator on ``graph``.

    The fast subsystem ``ε·(η, w)' = M·(η, w) + …`` of the estimator has

    * ``"paper"``: ``M = [[−I−L, −L], [L, 0]]`` (eqs. 10/21 as printed);
    * ``"transpose"``: ``M = [[−I−L, −L], [Lᵀ, 0]]`` (Freeman et al., 2006).

    Parameters
    ----------
    graph : Digraph
    estimator : {"transpose", "paper"}, default "transpose"

    Returns
    -------
    scipy.sparse.csr_array, shape (2N, 2N)

    Raises
    ------
    GraphError
        For an unknown estimator name.

    Examples
    --------
    >>> from dispatch.control.builders import path
    >>> boundary_layer_matrix(path(2), "paper").toarray().tolist()
    [[-2.0, 1.0, -1.0, 1.0], [1.0, -2.0, 1.0, -1.0], [1.0, -1.0, 0.0, 0.0], [-1.0, 1.0, 0.0, 0.0]]
    """
    name = _estimator(estimator)
    L = graph.laplacian
    eye = sp.eye_array(graph.n_nodes, format="csr")
    lower = L if name == "paper" else L.T
    M = sp.csr_array(sp.block_array([[-eye - L, -L], [lower, None]], format="csr"))
    M.eliminate_zeros()
    return M


def paper_boundary_layer_matrix(graph: Digraph) -> sp.csr_array:
    """The printed estimator's matrix ``[[−I−L, −L], [L, 0]]`` (eqs. 10/21).

    Parameters
    ----------
    graph : Digraph

    Returns
    -------
    scipy.sparse.csr_array, shape (2N, 2N)

    Examples
    --------
    >>> from dispatch.control.builders import ring_plus_skip
    >>> paper_boundary_layer_matrix(ring_plus_skip(6)).shape
    (12, 12)
    """
    return boundary_layer_matrix(graph, "paper")


def transpose_boundary_layer_matrix(graph: Digraph) -> sp.csr_array:
    """The PI estimator's matrix ``[[−I−L, −L], [Lᵀ, 0]]`` (Freeman et al.).

    Parameters
    ----------
    graph : Digraph

    Returns
    -------
    scipy.sparse.csr_array, shape (2N, 2N)

    Examples
    --------
    >>> from dispatch.control.builders import path
    >>> g = path(3)  # undirected: L = Lᵀ, so both estimators coincide
    >>> (transpose_boundary_layer_matrix(g) != paper_boundary_layer_matrix(g)).nnz
    0
    """
    return boundary_layer_matrix(graph, "transpose")


@dataclass(frozen=True, eq=False)
class BoundaryLayerSpectrum:
    """Eigenvalues of a boundary-layer matrix, with the conserved mode set apart.

    Attributes
    ----------
    estimator : str
        ``"transpose"`` or ``"paper"``.
    eigenvalues : numpy.ndarray of complex
        The 2N − 1 eigenvalues other than the conserved zero mode, sorted by
        decreasing real part.
    conserved : numpy.ndarray of complex
        The excluded eigenvalue (≈ 0) of the conserved combination of w.
    max_real_part : float
        Largest real part among ``eigenvalues``: the fast modes evolve like
        ``exp(max_real_part · t / ε)``.

    Examples
    --------
    >>> from dispatch.control.builders import ring_plus_skip
    >>> s = boundary_layer_spectrum(ring_plus_skip(6))
    >>> s.eigenvalues.size, s.stable
    (11, True)
    """

    estimator: str
    eigenvalues: np.ndarray
    conserved: np.ndarray
    max_real_part: float

    @property
    def stable(self) -> bool:
        """Whether every non-conserved mode decays (``max_real_part < 0``).

        Examples
        --------
        >>> from dispatch.control.builders import path
        >>> boundary_layer_spectrum(path(4)).stable
        True
        """
        return self.max_real_part < 0.0

    @property
    def unstable_eigenvalues(self) -> np.ndarray:
        """The non-conserved eigenvalues with positive real part.

        Examples
        --------
        >>> from dispatch.control.builders import ring_plus_skip
        >>> boundary_layer_spectrum(ring_plus_skip(6), "paper").unstable_eigenvalues.size
        2
        """
        return self.eigenvalues[self.eigenvalues.real > 0.0]


def boundary_layer_spectrum(
    graph: Digraph, estimator: Estimator = "transpose", max_nodes: int = 2000
) -> BoundaryLayerSpectrum:
    """Spectrum of the estimator's boundary layer, without its conserved mode.

    Which sum is conserved: the w-rows read ``ε·w' = B·η`` with ``B = Lᵀ``
    (transpose) or ``B = L`` (paper). ``1ᵀLᵀ = (L·1)ᵀ = 0`` always, so the
    transposed estimator conserves ``Σ w`` on every graph; the printed one
    conserves ``Σ w`` only when ``1ᵀL = 0``, i.e. on a balanced graph (on any
    strongly connected graph it conserves ``vᵀw`` with ``vᵀL = 0``). On a
    strongly connected graph the corresponding zero eigenvalue is simple for
    both estimators, and it is the one excluded here.

    Parameters
    ----------
    graph : Digraph
        A strongly connected graph.
    estimator : {"transpose", "paper"}, default "transpose"
    max_nodes : int, default 2000
        Refuse larger graphs (dense eigensolver on a 2N × 2N matrix).

    Returns
    -------
    BoundaryLayerSpectrum

    Raises
    ------
    GraphError
        For a graph that is not strongly connected, is larger than
        ``max_nodes``, or an unknown estimator.

    Examples
    --------
    >>> from dispatch.control.builders import ring_plus_skip
    >>> g = ring_plus_skip(6)
    >>> round(boundary_layer_spectrum(g, "paper").max_real_part, 4)
    0.0999
    >>> boundary_layer_spectrum(g, "transpose").max_real_part < 0
    True
    """
    name = _estimator(estimator)
    graph.check(require_balanced=False, require_strong=True)
    if graph.n_nodes > max_nodes:
        raise GraphError(
            f"{graph.n_nodes} nodes is too many for a dense boundary-layer spectrum "
            f"(limit {max_nodes})",
            field="graph",
        )
    M = boundary_layer_matrix(graph, name).toarray()
    ev = np.linalg.eigvals(M).astype(complex)
    zero = int(np.argmin(np.abs(ev)))
    rest = np.delete(ev, zero)
    rest = rest[np.lexsort((-rest.imag, -rest.real))]
    return BoundaryLayerSpectrum(
        estimator=name,
        eigenvalues=_readonly(rest),
        conserved=_readonly(ev[[zero]]),
        max_real_part=float(rest.real.max()),
    )


