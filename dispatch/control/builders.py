"""Builders of weight-balanced digraphs, and the graph section of a scenario.

The product's default for N ≥ 3 units is :func:`ring_plus_skip` (Fig. 1 of the
paper is empty; see ``data/README.md``, "Gaps in the source"); :func:`from_spec`
turns a scenario's ``"graph"`` section into a :class:`~dispatch.control.graph.Digraph`.

Examples
--------
>>> g = ring_plus_skip(6)
>>> g.is_balanced, g.is_strongly_connected
(True, True)
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from numbers import Integral
from typing import Any

import numpy as np
import scipy.sparse as sp

from dispatch.control.graph import (
    Digraph,
    _check_count,
    _csr_from_arrays,
    _nodes_argument,
    _normalize_nodes,
    _parse_edges,
    _positive,
)
from dispatch.errors import GraphError

__all__ = [
    "BUILDERS",
    "complete",
    "default_graph",
    "directed_ring",
    "from_spec",
    "path",
    "random_hamiltonian_cycles",
    "ring_plus_skip",
    "undirected",
]

# --------------------------------------------------------------------------- #


def _single_node(nodes: Iterable[str] | None) -> Digraph:
    return Digraph._trusted(sp.csr_array((1, 1), dtype=float), _normalize_nodes(nodes, 1))


def ring_plus_skip(
    n: int,
    nodes: Iterable[str] | None = None,
    ring_weight: float = 1.0,
    skip_weight: float = 0.5,
) -> Digraph:
    """Directed ring plus skip ring: the product's default graph.

    Node i receives from ``(i+1) mod n`` with ``ring_weight`` and from
    ``(i+2) mod n`` with ``skip_weight`` (Fig. 1(b) of the paper is empty; this is
    the deliberate replacement, see ``data/README.md``, "Gaps in the source").

    Parameters
    ----------
    n : int
        Number of nodes, at least 3.
    nodes : sequence of str, optional
        Node names, default ``"0".."n−1"``.
    ring_weight, skip_weight : float, default 1.0 and 0.5
        Positive weights of the two rings.

    Returns
    -------
    Digraph
        Balanced (in = out = ring_weight + skip_weight at every node), strongly
        connected, with ``2n`` edges and, for n ≥ 4 with unequal weights,
        non-real Laplacian eigenvalues.

    Raises
    ------
    GraphError
        For ``n < 3`` (for n = 2 the skip ring would be a self-loop: use
        :func:`default_graph` or :func:`undirected`) or a non-positive weight.

    Notes
    -----
    For n = 3 the skip ring runs backwards, ``i + 2 ≡ i − 1``; every ordered pair
    then carries exactly one edge, and the graph stays balanced and loop-free.
    The two rings never meet on the same ordered pair for n ≥ 3 (that would need
    ``1 ≡ 2 mod n``); repeated pairs would be summed anyway, which keeps balance.

    Examples
    --------
    >>> g = ring_plus_skip(6)
    >>> g.edges()[:2]
    [('0', '1', 1.0), ('0', '2', 0.5)]
    >>> g.in_weight.tolist() == g.out_weight.tolist() == [1.5] * 6
    True
    """
    n = _check_count(
        n,
        3,
        "ring_plus_skip",
        "; for 2 nodes use default_graph(2) or undirected([(0, 1, 1.0)], 2), "
        "for 1 node default_graph(1)",
    )
    rw = _positive(ring_weight, "ring_weight")
    sw = _positive(skip_weight, "skip_weight")
    names = _normalize_nodes(nodes, n)
    i = np.arange(n)
    rows = np.concatenate([i, i])
    cols = np.concatenate([(i + 1) % n, (i + 2) % n])
    w = np.concatenate([np.full(n, rw), np.full(n, sw)])
    return Digraph._trusted(_csr_from_arrays(rows, cols, w, n), names).check()


def directed_ring(n: int, nodes: Iterable[str] | None = None, weight: float = 1.0) -> Digraph:
    """Directed ring: node i receives from ``(i+1) mod n``.

    Parameters
    ----------
    n : int
        Number of nodes, at least 2 (for n = 2 it is the single undirected edge).
    nodes : sequence of str, optional
        Node names, default ``"0".."n−1"``.
    weight : float, default 1.0
        Positive weight of every edge.

    Returns
    -------
    Digraph
        Balanced and strongly connected, with n edges.

    Raises
    ------
    GraphError
        For ``n < 2`` or a non-positive weight.

    Examples
    --------
    >>> directed_ring(4).edges()[0]
    ('0', '1', 1.0)
    """
    n = _check_count(n, 2, "directed_ring", "; for 1 node use default_graph(1)")
    w = _positive(weight, "weight")
    names = _normalize_nodes(nodes, n)
    i = np.arange(n)
    return Digraph._trusted(_csr_from_arrays(i, (i + 1) % n, np.full(n, w), n), names).check()


def undirected(edges: Iterable[Any], nodes: Iterable[str] | int) -> Digraph:
    """Undirected graph: each ``(i, j, w)`` adds ``w_ij = w_ji = w``.

    Parameters
    ----------
    edges : iterable of (i, j, w)
        Unordered pairs with positive weights; i, j are names or indices.
    nodes : sequence of str or int
        Node names, or their number.

    Returns
    -------
    Digraph
        Balanced (symmetric W) and checked to be connected.

    Raises
    ------
    GraphError
        For any edge error of :meth:`Digraph.from_edges` (a pair given twice, in
        either order, is a duplicate) or a disconnected graph.

    Examples
    --------
    >>> g = undirected([("a", "b", 2.0)], ["a", "b"])
    >>> g.edges()
    [('a', 'b', 2.0), ('b', 'a', 2.0)]
    """
    names, full = _nodes_argument(nodes)
    rows, cols, w = _parse_edges(edges, full, field="graph.edges", symmetric=True)
    return Digraph._trusted(_csr_from_arrays(rows, cols, w, len(full)), names).check()


def complete(n: int, nodes: Iterable[str] | None = None) -> Digraph:
    """Complete undirected graph K_n with unit weights (λ2 = n).

    Parameters
    ----------
    n : int
        Number of nodes, at least 1.
    nodes : sequence of str, optional
        Node names, default ``"0".."n−1"``.

    Returns
    -------
    Digraph

    Examples
    --------
    >>> complete(3).n_edges
    6
    """
    n = _check_count(n, 1, "complete")
    if n == 1:
        return _single_node(nodes)
    names = _normalize_nodes(nodes, n)
    rows, cols = np.nonzero(~np.eye(n, dtype=bool))
    return Digraph._trusted(_csr_from_arrays(rows, cols, np.ones(rows.size), n), names).check()


def path(n: int, nodes: Iterable[str] | None = None) -> Digraph:
    """Undirected path 0 – 1 – … – (n−1) with unit weights (λ2 = 2 − 2cos(π/n)).

    Parameters
    ----------
    n : int
        Number of nodes, at least 1.
    nodes : sequence of str, optional
        Node names, default ``"0".."n−1"``.

    Returns
    -------
    Digraph

    Examples
    --------
    >>> path(3).laplacian.toarray().tolist()
    [[1.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]]
    """
    n = _check_count(n, 1, "path")
    if n == 1:
        return _single_node(nodes)
    names = _normalize_nodes(nodes, n)
    i = np.arange(n - 1)
    rows = np.concatenate([i, i + 1])
    cols = np.concatenate([i + 1, i])
    return Digraph._trusted(_csr_from_arrays(rows, cols, np.ones(rows.size), n), names).check()


def random_hamiltonian_cycles(
    n: int,
    cycles: int = 3,
    seed: int | np.random.Generator | None = None,
    nodes: Iterable[str] | None = None,
) -> Digraph:
    """Union of random directed Hamiltonian cycles (weight 1 per cycle).

    Each cycle follows a random permutation ``p`` of the nodes: ``p[k]``
    receives from ``p[k+1]`` (cyclically). A cycle gives every node in-weight 1
    and out-weight 1, so the sum of ``cycles`` of them is balanced with in = out
    = ``cycles`` everywhere; where two cycles use the same ordered pair the
    weights add up. A cycle through all n ≥ 2 nodes never has a self-loop and is
    by itself strongly connected, so the union is too. This makes large
    balanced test graphs: N = 10⁶ builds in a fraction of a second.

    Parameters
    ----------
    n : int
        Number of nodes, at least 2.
    cycles : int, default 3
        Number of cycles, at least 1.
    seed : int or numpy.random.Generator, optional
        Seed of ``numpy.random.default_rng``; the same seed gives the same graph.
    nodes : sequence of str, optional
        Node names, default ``"0".."n−1"``.

    Returns
    -------
    Digraph

    Raises
    ------
    GraphError
        For ``n < 2`` or ``cycles < 1``.

    Examples
    --------
    >>> g = random_hamiltonian_cycles(50, cycles=3, seed=1)
    >>> g.is_balanced, g.is_strongly_connected, float(g.in_weight.max())
    (True, True, 3.0)
    >>> g == random_hamiltonian_cycles(50, cycles=3, seed=1)
    True
    """
    n = _check_count(n, 2, "random_hamiltonian_cycles", "; for 1 node use default_graph(1)")
    if isinstance(cycles, bool) or not isinstance(cycles, Integral) or cycles < 1:
        raise GraphError(f"cycles must be a positive integer, got {cycles!r}", field="cycles")
    cycles = int(cycles)
    names = _normalize_nodes(nodes, n)
    rng = np.random.default_rng(seed)
    idx = np.int32 if n < 2**31 else np.int64
    # source[i, c] = the node that i receives from in cycle c. Every row has
    # exactly `cycles` entries, so the CSR structure is written down directly
    # instead of going through a general COO sort.
    source = np.empty((n, cycles), dtype=idx)
    for c in range(cycles):  # a loop over cycles, not nodes
        p = rng.permutation(n).astype(idx)
        source[p, c] = np.roll(p, -1)
    source.sort(axis=1)
    W = sp.csr_array(
        (np.ones(n * cycles), source.ravel(), np.arange(0, n * cycles + 1, cycles, dtype=idx)),
        shape=(n, n),
    )
    W.sum_duplicates()  # repeated pairs from different cycles: weights add
    g = Digraph._trusted(W, names)
    # Strong connectivity holds by construction (each cycle alone visits every
    # node), so record it rather than spend a graph search on 10⁶ nodes;
    # balance is verified numerically, which is cheap.
    g._cache["scc"] = (1, np.zeros(n, dtype=np.int32))
    return g.check()


def default_graph(n: int, nodes: Iterable[str] | None = None) -> Digraph:
    """The communication graph used when a scenario gives none.

    * n ≥ 3: :func:`ring_plus_skip` (weights 1 and 0.5, as ``data/README.md`` states);
    * n = 2: the single undirected edge of weight 1;
    * n = 1: a single node without edges (L = 0; the rule needs no consensus).

    Parameters
    ----------
    n : int
        Number of agents, at least 1.
    nodes : sequence of str, optional
        Node names (the generator names), default ``"0".."n−1"``.

    Returns
    -------
    Digraph

    Examples
    --------
    >>> default_graph(6) == ring_plus_skip(6)
    True
    >>> default_graph(2).edges()
    [('0', '1', 1.0), ('1', '0', 1.0)]
    >>> default_graph(1, nodes=["G1"]).laplacian.toarray().tolist()
    [[0.0]]
    """
    n = _check_count(n, 1, "default_graph")
    if n >= 3:
        return ring_plus_skip(n, nodes)
    if n == 2:
        names = _normalize_nodes(nodes, 2)
        return undirected([(0, 1, 1.0)], names if names is not None else 2)
    return _single_node(nodes)


# --------------------------------------------------------------------------- #
# Boundary layer of the aggregate estimator


#: The graph builders a scenario's ``"graph"`` section can name; the options of
#: each are its keyword parameters beyond ``n`` and ``nodes``
#: (:data:`dispatch.schema.BUILDER_OPTIONS`).
BUILDERS: dict[str, Callable[..., Digraph]] = {
    "ring-plus-skip": ring_plus_skip,
    "directed-ring": directed_ring,
    "complete": complete,
    "path": path,
    "random-hamiltonian-cycles": random_hamiltonian_cycles,
}


def from_spec(spec: Mapping[str, Any] | None, nodes: Sequence[str]) -> Digraph:
    """The checked digraph a scenario's ``"graph"`` section describes.

    Parameters
    ----------
    spec : dict or None
        A graph section as :class:`dispatch.schema.GraphSection` validates it
        (keys, types and option ranges are checked there). None:
        :func:`default_graph`. ``{"builder": name, **options}`` with a name of
        :data:`BUILDERS`, ``{"edges": [[i, j, w], ...], "nodes": [...]}``
        (``w_ij``: i receives from j; nodes by name or index), or
        ``{"weights": N×N matrix}``.
    nodes : sequence of str
        The players' names, in order.

    Raises
    ------
    GraphError
        A graph that does not fit the players (size, node names), a builder
        that cannot build one for them, or a graph that is unbalanced or not
        strongly connected (naming the nodes).

    Examples
    --------
    >>> from_spec({"builder": "directed-ring"}, ["a", "b", "c"]).n_edges
    3
    """
    names = nodes if isinstance(nodes, tuple) else tuple(str(x) for x in nodes)
    if spec is None:
        return default_graph(len(names), nodes=names)  # checked as built
    if spec.get("builder") is not None:
        options = {k: v for k, v in spec.items() if k != "builder" and v is not None}
        return BUILDERS[spec["builder"]](len(names), nodes=names, **options)  # checked as built
    if spec.get("edges") is not None:
        listed = spec.get("nodes")
        if listed is not None and [str(x) for x in listed] != list(names):
            raise GraphError(
                f"graph.nodes lists {len(listed)} node(s) that differ from the {len(names)} "
                f"players {', '.join(names[:10])}{'…' if len(names) > 10 else ''}",
                field="graph.nodes",
            )
        graph = Digraph.from_edges(spec["edges"], names)
    else:
        W = np.asarray(spec["weights"], dtype=float)
        if W.shape != (len(names), len(names)):
            raise GraphError(
                f"weights of shape {W.shape} for {len(names)} players", field="graph.weights"
            )
        graph = Digraph.from_matrix(W, nodes=names)
    return graph.check()
