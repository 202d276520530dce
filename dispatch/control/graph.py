"""Weight-balanced communication digraphs for the strategy-updating rule.

The agents exchange Lagrange multipliers and aggregate estimates over a directed
graph with weight matrix ``W`` (N×N). The convention throughout is

* ``w_ij > 0`` when node *i* **receives** from node *j* (i listens to j);
* the Laplacian is ``L = diag(W·1) − W``, so ``L·1 = 0``;
* the graph is *weight-balanced* when every node's in-weight ``Σ_j w_ij``
  equals its out-weight ``Σ_j w_ji``, which is exactly ``1ᵀL = 0``.

The rule of the paper needs a weight-balanced, strongly connected digraph. This
module holds the immutable :class:`Digraph`, builders of such graphs (the
product's default is :func:`ring_plus_skip`), the two boundary-layer matrices of
the aggregate estimator and their spectra (design brief, section 2.3: the
estimator as printed in the paper is unstable on some balanced digraphs, the
transposed one of Freeman et al. is not).

Examples
--------
>>> from dispatch.control.graph import ring_plus_skip, boundary_layer_spectrum
>>> g = ring_plus_skip(6)
>>> g.is_balanced, g.is_strongly_connected
(True, True)
>>> boundary_layer_spectrum(g, "transpose").stable
True
>>> boundary_layer_spectrum(g, "paper").stable
False
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any, Literal, get_args

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, reverse_cuthill_mckee
from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, LinearOperator, eigsh

from dispatch.errors import GraphError, SolverError

__all__ = [
    "BALANCE_RTOL",
    "BUILDERS",
    "DENSE_EIGEN_LIMIT",
    "ESTIMATORS",
    "BoundaryLayerSpectrum",
    "Digraph",
    "Estimator",
    "boundary_layer_matrix",
    "boundary_layer_spectrum",
    "complete",
    "default_graph",
    "directed_ring",
    "paper_boundary_layer_matrix",
    "path",
    "random_hamiltonian_cycles",
    "ring_plus_skip",
    "transpose_boundary_layer_matrix",
    "undirected",
]

#: Largest graph whose λ2 is computed with a dense symmetric eigensolver; beyond
#: it the sparse path (banded shift-invert Lanczos) is used.
DENSE_EIGEN_LIMIT = 2000

#: Relative tolerance of the weight-balance test: node i is balanced when
#: ``|in_i − out_i| ≤ BALANCE_RTOL · max(in_i, out_i)``. Weights read from files
#: carry rounding, so exact equality would reject graphs that are balanced on paper.
BALANCE_RTOL = 1e-9

#: Names of the two aggregate estimators (design brief, section 2.3): the one
#: declaration, read by the rule, the scenario schema and the command line.
Estimator = Literal["transpose", "paper"]
ESTIMATORS: tuple[str, ...] = get_args(Estimator)

# Memory budget (in float64 entries) of the banded Cholesky factor used by the
# sparse λ2 path; ring- and path-like graphs fit easily, expander-like graphs do
# not and go to plain Lanczos, which converges fast on them anyway.
_BANDED_BUDGET = 10_000_000

# How many offending nodes or components an error message lists before it
# summarises the rest: a 10⁶-node graph must not produce a 10⁶-line message.
_MAX_LISTED = 10

# Relative shift below the Gershgorin bound for shift-invert on a matrix whose
# null vector is not known: large enough for a stable factorisation, small
# enough to keep the two smallest eigenvalues well separated after inversion.
_SHIFT_RTOL = 1e-8


# --------------------------------------------------------------------------- #
# Names and small validators
# --------------------------------------------------------------------------- #


def _default_names(n: int) -> tuple[str, ...]:
    return tuple(map(str, range(n)))


def _listing(items: Sequence[Any], limit: int = _MAX_LISTED) -> str:
    shown = ", ".join(repr(x) for x in items[:limit])
    rest = len(items) - limit
    return f"{shown} and {rest} more" if rest > 0 else shown


def _normalize_nodes(nodes: Iterable[str] | None, n: int | None) -> tuple[str, ...] | None:
    """Validate node names; ``None`` stands for the default names ``"0".."N−1"``.

    Default names are kept as ``None`` and materialised on demand, because
    building a million Python strings costs more than building the graph itself.
    """
    if nodes is None:
        return None
    if isinstance(nodes, str):
        raise GraphError(
            "node names must be a sequence of strings, not a single string",
            field="graph.nodes",
        )
    names = tuple(nodes)
    if n is not None and len(names) != n:
        raise GraphError(f"{len(names)} node names given for {n} nodes", field="graph.nodes")
    if not names:
        raise GraphError("a graph needs at least one node", field="graph.nodes")
    for k, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise GraphError(
                f"node names must be non-empty strings, got {name!r}", field=f"graph.nodes[{k}]"
            )
    if len(set(names)) != len(names):
        seen: set[str] = set()
        dups = [x for x in names if x in seen or seen.add(x)]
        raise GraphError(
            f"duplicate node name(s) {_listing(sorted(set(dups)))}",
            field="graph.nodes",
            generator=", ".join(sorted(set(dups))[:_MAX_LISTED]),
        )
    return names


def _check_count(n: Any, minimum: int, builder: str, hint: str = "") -> int:
    if isinstance(n, bool) or not isinstance(n, Integral):
        raise GraphError(f"{builder} needs an integer number of nodes, got {n!r}", field="n")
    if n < minimum:
        raise GraphError(f"{builder} needs at least {minimum} node(s), got {n}{hint}", field="n")
    return int(n)


def _positive(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise GraphError(f"a weight must be a number, got {value!r}", field=field)
    w = float(value)
    if not np.isfinite(w) or w <= 0.0:
        raise GraphError(f"a weight must be positive and finite, got {w!r}", field=field)
    return w


def _freeze(a: sp.csr_array) -> sp.csr_array:
    # A Digraph is immutable; read-only buffers turn accidental in-place edits
    # (e.g. ``g.weights.data *= 2``) into an error instead of a silent corruption
    # of every cached property.
    for arr in (a.data, a.indices, a.indptr):
        arr.flags.writeable = False
    return a


def _readonly(x: np.ndarray) -> np.ndarray:
    x.flags.writeable = False
    return x


# --------------------------------------------------------------------------- #
# Edge parsing (shared by from_edges, from_dict and undirected)
# --------------------------------------------------------------------------- #


def _resolve(x: Any, index: Mapping[str, int], names: Sequence[str], where: str, role: str) -> int:
    n = len(names)
    if isinstance(x, str):
        if x in index:
            return index[x]
        raise GraphError(
            f"edge names unknown node {x!r} as {role}; known nodes: {_listing(names)}",
            field=where,
            generator=x,
        )
    if isinstance(x, bool | np.bool_) or not isinstance(x, Integral):
        raise GraphError(
            f"the {role} of an edge must be a node name or an integer index, got {x!r}",
            field=where,
        )
    if not 0 <= int(x) < n:
        raise GraphError(
            f"edge names node index {int(x)} as {role}, out of range 0..{n - 1}", field=where
        )
    return int(x)


def _parse_edges(
    edges: Iterable[Any], names: Sequence[str], *, field: str, symmetric: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn (i, j, w) triples into validated index and weight arrays.

    Each problem is reported on the first edge that has it, with the edge's
    position in ``field`` so a user can find it in a file.
    """
    index = {name: k for k, name in enumerate(names)}
    rows: list[int] = []
    cols: list[int] = []
    weights: list[float] = []
    seen: dict[tuple[int, int], int] = {}
    if isinstance(edges, str | bytes | Mapping):
        raise GraphError("edges must be a list of (i, j, w) triples", field=field)
    try:
        iterator = iter(edges)
    except TypeError:
        raise GraphError("edges must be a list of (i, j, w) triples", field=field) from None
    for k, edge in enumerate(iterator):
        where = f"{field}[{k}]"
        if isinstance(edge, str | bytes):
            raise GraphError(f"an edge is a triple (i, j, w), got {edge!r}", field=where)
        try:
            i_raw, j_raw, w_raw = edge
        except (TypeError, ValueError):
            raise GraphError(f"an edge is a triple (i, j, w), got {edge!r}", field=where) from None
        i = _resolve(i_raw, index, names, where, "receiving node i")
        j = _resolve(j_raw, index, names, where, "sending node j")
        text = f"edge {names[i]!r} <- {names[j]!r}"
        pair = f"{names[i]}, {names[j]}"
        if isinstance(w_raw, bool) or not isinstance(w_raw, Real):
            raise GraphError(
                f"{text} has weight {w_raw!r}, which is not a number", field=where, generator=pair
            )
        w = float(w_raw)
        if not np.isfinite(w):
            raise GraphError(f"{text} has non-finite weight {w!r}", field=where, generator=pair)
        if w < 0.0:
            raise GraphError(
                f"{text} has negative weight {w!r}; weights must be positive",
                field=where,
                generator=pair,
            )
        if w == 0.0:
            raise GraphError(
                f"{text} has zero weight; leave the edge out instead", field=where, generator=pair
            )
        if i == j:
            raise GraphError(
                f"edge {names[i]!r} <- {names[i]!r} is a self-loop; a node does not listen to itself",
                field=where,
                generator=names[i],
            )
        key = (min(i, j), max(i, j)) if symmetric else (i, j)
        if key in seen:
            kind = "undirected edge" if symmetric else "edge"
            raise GraphError(
                f"duplicate {kind} {names[i]!r} <- {names[j]!r}: also given as {field}[{seen[key]}]",
                field=where,
                generator=pair,
            )
        seen[key] = k
        rows.append(i)
        cols.append(j)
        weights.append(w)
        if symmetric:
            rows.append(j)
            cols.append(i)
            weights.append(w)
    return (
        np.asarray(rows, dtype=np.int64),
        np.asarray(cols, dtype=np.int64),
        np.asarray(weights, dtype=float),
    )


def _csr_from_arrays(rows: np.ndarray, cols: np.ndarray, w: np.ndarray, n: int) -> sp.csr_array:
    # COO → CSR sums repeated (i, j) pairs, which is what a union of cycles needs;
    # validated edge lists have no repeats, so for them it is a plain conversion.
    W = sp.coo_array((w, (rows, cols)), shape=(n, n)).tocsr()
    W.sum_duplicates()
    W.sort_indices()
    return W


# --------------------------------------------------------------------------- #
# Digraph
# --------------------------------------------------------------------------- #


class Digraph:
    """An immutable weighted digraph with named nodes.

    Parameters
    ----------
    weights : array_like or scipy sparse array, shape (N, N)
        Weight matrix; ``weights[i, j] > 0`` when node *i* receives from node *j*.
        Zero entries are absent edges (explicit zeros of a sparse input are
        dropped). Entries must be finite and non-negative with a zero diagonal.
    nodes : sequence of str, optional
        Unique node names (usually the generator names). Default ``"0".."N−1"``.

    Raises
    ------
    GraphError
        For a non-square or empty matrix, a non-finite or negative entry, a
        self-loop, or bad node names. Balance and strong connectivity are not
        required here; :meth:`check` tests them.

    Notes
    -----
    Construction validates the structure; :meth:`check` validates the two
    properties the strategy-updating rule needs. Derived quantities
    (``laplacian``, ``lambda2``, …) are computed once and cached, which is safe
    because the weights are stored in read-only buffers.

    Examples
    --------
    >>> g = Digraph([[0, 1], [2, 0]], nodes=["G1", "G2"])
    >>> g.in_weight.tolist(), g.out_weight.tolist()
    ([1.0, 2.0], [2.0, 1.0])
    >>> g.is_balanced
    False
    """

    __slots__ = ("_cache", "_nodes", "_weights")

    _weights: sp.csr_array
    _nodes: tuple[str, ...] | None
    _cache: dict[str, Any]

    def __init__(self, weights: Any, nodes: Iterable[str] | None = None) -> None:
        W = _matrix_shape_checked(weights)
        names = _normalize_nodes(nodes, W.shape[0])
        _check_matrix_entries(W, names)
        self._setup(W, names)

    # -- construction helpers ------------------------------------------------ #

    def _setup(self, W: sp.csr_array, names: tuple[str, ...] | None) -> None:
        object.__setattr__(self, "_weights", _freeze(W))
        object.__setattr__(self, "_nodes", names)
        object.__setattr__(self, "_cache", {})

    @classmethod
    def _trusted(cls, W: sp.csr_array, names: tuple[str, ...] | None) -> Digraph:
        # For builders whose output is valid by construction: skips the O(nnz)
        # entry checks and the name checks, which dominate at N = 10⁶.
        obj = object.__new__(cls)
        obj._setup(W, names)
        return obj

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("Digraph is immutable; build a new one instead")

    def __delattr__(self, name: str) -> None:
        raise AttributeError("Digraph is immutable")

    def __reduce__(self) -> tuple[Any, ...]:
        # Slots plus a blocking __setattr__ defeat the default pickle protocol;
        # rebuilding through the constructor also re-validates on load.
        return (Digraph, (self._weights.copy(), self._nodes))

    @classmethod
    def from_matrix(cls, W: Any, nodes: Iterable[str] | None = None) -> Digraph:
        """Build a digraph from a dense or sparse weight matrix.

        Parameters
        ----------
        W : array_like or scipy sparse array, shape (N, N)
            ``W[i, j] > 0`` when node *i* receives from node *j*.
        nodes : sequence of str, optional
            Node names, default ``"0".."N−1"``.

        Returns
        -------
        Digraph

        Raises
        ------
        GraphError
            As for the :class:`Digraph` constructor.

        Examples
        --------
        >>> import numpy as np
        >>> g = Digraph.from_matrix(np.array([[0, 1.0], [1.0, 0]]), nodes=["a", "b"])
        >>> g.edges()
        [('a', 'b', 1.0), ('b', 'a', 1.0)]
        """
        return cls(W, nodes)

    @classmethod
    def from_edges(cls, edges: Iterable[Any], nodes: Iterable[str] | int) -> Digraph:
        """Build a digraph from ``(i, j, w)`` triples meaning ``w_ij = w``.

        Parameters
        ----------
        edges : iterable of (i, j, w)
            Node *i* receives from node *j* with weight ``w > 0``. ``i`` and ``j``
            are node names (str) or integer indices into ``nodes``.
        nodes : sequence of str or int
            The node names, or the number of nodes (names ``"0".."N−1"``).

        Returns
        -------
        Digraph

        Raises
        ------
        GraphError
            Naming the edge (``field="graph.edges[k]"``) for an unknown node or an
            out-of-range index, a self-loop, a zero, negative, non-finite or
            non-numeric weight, or a repeated (i, j) pair.

        Examples
        --------
        >>> g = Digraph.from_edges([("a", "b", 1.0), (1, 0, 1.0)], ["a", "b"])
        >>> g.laplacian.toarray().tolist()
        [[1.0, -1.0], [-1.0, 1.0]]
        """
        names, full = _nodes_argument(nodes)
        rows, cols, w = _parse_edges(edges, full, field="graph.edges")
        return cls._trusted(_csr_from_arrays(rows, cols, w, len(full)), names)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], nodes: Iterable[str] | None = None) -> Digraph:
        """Build a digraph from the JSON form written by :meth:`to_dict`.

        Parameters
        ----------
        d : mapping
            ``{"nodes": [...], "edges": [[i, j, w], ...]}``: node *i* receives
            from node *j* with weight *w*; *i*, *j* are names or integer indices
            into ``d["nodes"]``. ``"nodes"`` may be left out when ``nodes`` is
            given.
        nodes : sequence of str, optional
            The node order of the result (e.g. the generator table's order). When
            ``d`` has its own ``"nodes"``, both must hold the same names; the
            result follows ``nodes``.

        Returns
        -------
        Digraph

        Raises
        ------
        GraphError
            For a malformed mapping, node lists that disagree, or any edge error
            of :meth:`from_edges`.

        Examples
        --------
        >>> d = {"nodes": ["a", "b"], "edges": [["a", "b", 2.0], ["b", "a", 2.0]]}
        >>> Digraph.from_dict(d).to_dict() == d
        True
        >>> Digraph.from_dict(d, nodes=["b", "a"]).nodes
        ('b', 'a')
        """
        if not isinstance(d, Mapping):
            raise GraphError(
                f"a graph is a mapping with 'nodes' and 'edges', got {type(d).__name__}",
                field="graph",
            )
        unknown = sorted(set(d) - {"nodes", "edges"})
        if unknown:
            raise GraphError(
                f"unknown key(s) {_listing(unknown)}; a graph has 'nodes' and 'edges'",
                field="graph",
            )
        if "edges" not in d:
            raise GraphError("a graph needs an 'edges' list", field="graph.edges")
        wanted = _normalize_nodes(nodes, None)
        own = _normalize_nodes(d["nodes"], None) if d.get("nodes") is not None else None
        if own is None and wanted is None:
            raise GraphError(
                "the graph gives no 'nodes' and none were passed in", field="graph.nodes"
            )
        names = own if own is not None else wanted
        assert names is not None
        graph = cls.from_edges(d["edges"], names)
        if own is not None and wanted is not None and own != wanted:
            missing = sorted(set(wanted) - set(own))
            extra = sorted(set(own) - set(wanted))
            if missing or extra:
                parts = []
                if missing:
                    parts.append(f"missing {_listing(missing)}")
                if extra:
                    parts.append(f"unexpected {_listing(extra)}")
                raise GraphError(
                    "the graph's nodes differ from the expected ones: " + "; ".join(parts),
                    field="graph.nodes",
                    generator=", ".join((missing + extra)[:_MAX_LISTED]),
                )
            graph = graph._permuted([own.index(x) for x in wanted])
        return graph

    def _permuted(self, order: Sequence[int]) -> Digraph:
        # New node k is old node order[k]; rows and columns move together.
        p = np.asarray(order, dtype=np.int64)
        W = sp.csr_array(self._weights[p][:, p])
        W.sum_duplicates()
        W.sort_indices()
        return Digraph._trusted(W, tuple(self.nodes[k] for k in p))

    # -- basic attributes ---------------------------------------------------- #

    @property
    def weights(self) -> sp.csr_array:
        """The weight matrix (read-only CSR), ``w_ij > 0`` when i receives from j.

        Examples
        --------
        >>> directed_ring(3).weights.toarray().tolist()
        [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
        """
        return self._weights

    @property
    def nodes(self) -> tuple[str, ...]:
        """The node names, in matrix order.

        Examples
        --------
        >>> path(3).nodes
        ('0', '1', '2')
        """
        if self._nodes is None:
            if "nodes" not in self._cache:
                self._cache["nodes"] = _default_names(self.n_nodes)
            return self._cache["nodes"]
        return self._nodes

    @property
    def n_nodes(self) -> int:
        """Number of nodes N.

        Examples
        --------
        >>> ring_plus_skip(6).n_nodes
        6
        """
        return int(self._weights.shape[0])

    @property
    def n_edges(self) -> int:
        """Number of directed edges (positive off-diagonal weights).

        Examples
        --------
        >>> ring_plus_skip(6).n_edges
        12
        """
        return int(self._weights.nnz)

    @property
    def in_weight(self) -> np.ndarray:
        """In-weights ``Σ_j w_ij`` (what node i receives), read-only array.

        Examples
        --------
        >>> ring_plus_skip(4).in_weight.tolist()
        [1.5, 1.5, 1.5, 1.5]
        """
        if "in" not in self._cache:
            self._cache["in"] = _readonly(self._weights @ np.ones(self.n_nodes))
        return self._cache["in"]

    @property
    def out_weight(self) -> np.ndarray:
        """Out-weights ``Σ_j w_ji`` (what listens to node i), read-only array.

        Examples
        --------
        >>> Digraph.from_edges([(0, 1, 2.0)], 2).out_weight.tolist()
        [0.0, 2.0]
        """
        if "out" not in self._cache:
            self._cache["out"] = _readonly(self._weights.T @ np.ones(self.n_nodes))
        return self._cache["out"]

    @property
    def laplacian(self) -> sp.csr_array:
        """The Laplacian ``L = diag(W·1) − W`` (read-only CSR, cached).

        Examples
        --------
        >>> directed_ring(3).laplacian.toarray().tolist()
        [[1.0, -1.0, 0.0], [0.0, 1.0, -1.0], [-1.0, 0.0, 1.0]]
        """
        if "L" not in self._cache:
            L = sp.csr_array(sp.diags_array(self.in_weight, format="csr") - self._weights)
            L.eliminate_zeros()
            L.sum_duplicates()
            L.sort_indices()
            self._cache["L"] = _freeze(L)
        return self._cache["L"]

    # -- balance and connectivity ------------------------------------------- #

    def _imbalanced(self, rtol: float) -> np.ndarray:
        inw, outw = self.in_weight, self.out_weight
        return np.flatnonzero(np.abs(inw - outw) > rtol * np.maximum(inw, outw))

    @property
    def is_balanced(self) -> bool:
        """Whether in-weight equals out-weight at every node (``1ᵀL = 0``).

        Equality is tested to the relative tolerance :data:`BALANCE_RTOL`.

        Examples
        --------
        >>> directed_ring(5).is_balanced
        True
        >>> Digraph.from_edges([(0, 1, 1.0)], 2).is_balanced
        False
        """
        return self._imbalanced(BALANCE_RTOL).size == 0

    def _components(self) -> tuple[int, np.ndarray]:
        if "scc" not in self._cache:
            self._cache["scc"] = connected_components(
                self._weights, directed=True, connection="strong"
            )
        return self._cache["scc"]

    @property
    def is_strongly_connected(self) -> bool:
        """Whether every node is reached from every other along directed edges.

        Examples
        --------
        >>> directed_ring(4).is_strongly_connected
        True
        >>> Digraph.from_edges([(0, 1, 1.0)], 2).is_strongly_connected
        False
        """
        return self._components()[0] == 1

    def check(
        self,
        require_balanced: bool = True,
        require_strong: bool = True,
        rtol: float = BALANCE_RTOL,
    ) -> Digraph:
        """Raise unless the graph is fit for the strategy-updating rule.

        Parameters
        ----------
        require_balanced : bool, default True
            Require in-weight = out-weight at every node.
        require_strong : bool, default True
            Require strong connectivity.
        rtol : float, default :data:`BALANCE_RTOL`
            Relative tolerance of the balance test.

        Returns
        -------
        Digraph
            ``self``, so that calls can be chained.

        Raises
        ------
        GraphError
            For imbalance: each offending node with its in- and out-weight. For
            lack of strong connectivity: the strongly connected components and a
            pair of them with no directed path between them.

        Examples
        --------
        >>> ring_plus_skip(6).check().n_nodes
        6
        >>> g = Digraph.from_edges([("G1", "G2", 1.5), ("G2", "G1", 2.0)], ["G1", "G2"])
        >>> g.check()
        Traceback (most recent call last):
        ...
        dispatch.errors.GraphError: generator 'G1, G2', field 'graph': node 'G1' is not weight-balanced: in-weight 1.5, out-weight 2.0; node 'G2' is not weight-balanced: in-weight 2.0, out-weight 1.5
        """
        if require_balanced:
            bad = self._imbalanced(rtol)
            if bad.size:
                names = self.nodes
                inw, outw = self.in_weight, self.out_weight
                parts = [
                    f"node {names[k]!r} is not weight-balanced: "
                    f"in-weight {float(inw[k])!r}, out-weight {float(outw[k])!r}"
                    for k in bad[:_MAX_LISTED]
                ]
                if bad.size > _MAX_LISTED:
                    parts.append(f"and {bad.size - _MAX_LISTED} more unbalanced nodes")
                raise GraphError(
                    "; ".join(parts),
                    field="graph",
                    generator=", ".join(names[k] for k in bad[:_MAX_LISTED]),
                )
        if require_strong:
            count, labels = self._components()
            if count > 1:
                raise self._disconnection_error(count, labels)
        return self

    def _disconnection_error(self, count: int, labels: np.ndarray) -> GraphError:
        names = self.nodes
        members = [np.flatnonzero(labels == c) for c in range(count)]

        def show(c: int) -> str:
            return "[" + _listing([names[k] for k in members[c]]) + "]"

        # Information flows j → i along w_ij > 0. A sink component of that flow
        # (no edge from it to any other component) never passes its values on, so
        # no node outside it ever hears from it: that is the pair to report.
        coo = self._weights.tocoo()
        cross = labels[coo.row] != labels[coo.col]
        has_outflow = np.zeros(count, dtype=bool)
        has_outflow[labels[coo.col[cross]]] = True
        sink = int(np.flatnonzero(~has_outflow)[0])
        other = next(c for c in range(count) if c != sink)
        listed = "; ".join(show(c) for c in range(min(count, _MAX_LISTED)))
        if count > _MAX_LISTED:
            listed += f"; and {count - _MAX_LISTED} more"
        reason = (
            f"the graph is not strongly connected: it has {count} strongly connected "
            f"components: {listed}. There is no directed path from {show(sink)} to "
            f"{show(other)}: the nodes of the second never receive anything from the "
            "first, directly or through other nodes"
        )
        shown = [names[k] for k in members[sink][:_MAX_LISTED]]
        return GraphError(reason, field="graph", generator=", ".join(shown))

    # -- spectra -------------------------------------------------------------- #

    @property
    def lambda2(self) -> float:
        """Second smallest eigenvalue of the symmetric part ``(L + Lᵀ)/2``.

        For a balanced graph this is the algebraic connectivity of the mirrored
        undirected graph and sets the consensus rate. Dense ``eigvalsh`` up to
        :data:`DENSE_EIGEN_LIMIT` nodes, sparse shift-invert Lanczos beyond. A
        single node has no second eigenvalue; by Fiedler's convention λ2 = 0.

        Raises
        ------
        SolverError
            If the sparse eigensolver does not converge (the cause is chained).
            Ring-, path- and expander-like graphs converge; a large graph that is
            both too wide-banded for a banded factor and slowly mixing may not.

        Examples
        --------
        >>> round(complete(4).lambda2, 12)
        4.0
        """
        if "lambda2" not in self._cache:
            self._cache["lambda2"] = _lambda2(self)
        return self._cache["lambda2"]

    def laplacian_eigenvalues(self, max_nodes: int = 5000) -> np.ndarray:
        """All eigenvalues of L (dense), sorted by real then imaginary part.

        Parameters
        ----------
        max_nodes : int, default 5000
            Refuse larger graphs: the dense eigensolver is O(N³) in time and
            O(N²) in memory.

        Returns
        -------
        numpy.ndarray of complex

        Raises
        ------
        GraphError
            If the graph has more than ``max_nodes`` nodes.

        Examples
        --------
        >>> ev = ring_plus_skip(6).laplacian_eigenvalues()
        >>> bool(abs(ev.imag).max() > 0)
        True
        """
        if self.n_nodes > max_nodes:
            raise GraphError(
                f"{self.n_nodes} nodes is too many for a dense eigendecomposition "
                f"(limit {max_nodes}); use lambda2 for the connectivity",
                field="graph",
            )
        ev = np.linalg.eigvals(self.laplacian.toarray()).astype(complex)
        return ev[np.lexsort((ev.imag, ev.real))]

    # -- views and conversions -------------------------------------------------- #

    def edges(self) -> list[tuple[str, str, float]]:
        """The edges as ``(i_name, j_name, w)``: node i receives from node j.

        Examples
        --------
        >>> directed_ring(3, nodes=["a", "b", "c"]).edges()
        [('a', 'b', 1.0), ('b', 'c', 1.0), ('c', 'a', 1.0)]
        """
        W = self._weights
        names = self.nodes
        rows = np.repeat(np.arange(self.n_nodes), np.diff(W.indptr))
        return [
            (names[i], names[j], w)
            for i, j, w in zip(rows.tolist(), W.indices.tolist(), W.data.tolist(), strict=True)
        ]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able ``{"nodes": [...], "edges": [[i, j, w], ...]}``.

        Edge ``[i, j, w]`` means node ``i`` receives from node ``j`` with weight w.

        Examples
        --------
        >>> directed_ring(2, nodes=["a", "b"]).to_dict()
        {'nodes': ['a', 'b'], 'edges': [['a', 'b', 1.0], ['b', 'a', 1.0]]}
        """
        return {"nodes": list(self.nodes), "edges": [list(e) for e in self.edges()]}

    def relabel(self, nodes: Iterable[str] | Mapping[str, str]) -> Digraph:
        """The same graph with new node names.

        Parameters
        ----------
        nodes : sequence of str or mapping
            Either all N new names in matrix order, or a mapping old → new
            (names it leaves out are kept).

        Returns
        -------
        Digraph

        Raises
        ------
        GraphError
            For a wrong count, an unknown old name, or names that are not unique.

        Examples
        --------
        >>> directed_ring(2).relabel(["G1", "G2"]).nodes
        ('G1', 'G2')
        >>> directed_ring(2).relabel({"1": "x"}).nodes
        ('0', 'x')
        """
        if isinstance(nodes, Mapping):
            unknown = sorted(set(nodes) - set(self.nodes))
            if unknown:
                raise GraphError(
                    f"relabel names unknown node(s) {_listing(unknown)}",
                    field="graph.nodes",
                    generator=", ".join(map(str, unknown[:_MAX_LISTED])),
                )
            new = [nodes.get(x, x) for x in self.nodes]
        else:
            new = list(nodes) if not isinstance(nodes, str) else nodes
        names = _normalize_nodes(new, self.n_nodes)
        obj = Digraph._trusted(self._weights, names)
        # Everything but the names carries over; reuse the cached numerics.
        obj._cache.update({k: v for k, v in self._cache.items() if k != "nodes"})
        return obj

    # -- dunder --------------------------------------------------------------- #

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Digraph):
            return NotImplemented
        a, b = self._weights, other._weights
        return (
            self.nodes == other.nodes
            and a.shape == b.shape
            and np.array_equal(a.indptr, b.indptr)
            and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.data, b.data)
        )

    def __hash__(self) -> int:
        if "hash" not in self._cache:
            W = self._weights
            self._cache["hash"] = hash(
                (
                    self.nodes,
                    W.data.tobytes(),
                    W.indices.astype(np.int64).tobytes(),
                    W.indptr.astype(np.int64).tobytes(),
                )
            )
        return self._cache["hash"]

    def __repr__(self) -> str:
        return f"Digraph(n_nodes={self.n_nodes}, n_edges={self.n_edges})"


def _nodes_argument(
    nodes: Iterable[str] | int,
) -> tuple[tuple[str, ...] | None, tuple[str, ...]]:
    """Names to store (None for defaults) and the full list, from names or a count."""
    if isinstance(nodes, Integral) and not isinstance(nodes, bool):
        n = _check_count(nodes, 1, "a graph")
        return None, _default_names(n)
    names = _normalize_nodes(nodes, None)
    if names is None:
        raise GraphError("the node names or their number are required", field="graph.nodes")
    return names, names


def _matrix_shape_checked(weights: Any) -> sp.csr_array:
    if sp.issparse(weights):
        try:
            W = sp.csr_array(weights, dtype=float, copy=True)
        except (TypeError, ValueError) as exc:
            raise GraphError("the weight matrix must be numeric", field="graph.weights") from exc
    else:
        try:
            A = np.asarray(weights, dtype=float)
        except (TypeError, ValueError) as exc:
            raise GraphError("the weight matrix must be numeric", field="graph.weights") from exc
        if A.ndim != 2:
            raise GraphError(
                f"the weight matrix must be 2-D, got {A.ndim} dimension(s)", field="graph.weights"
            )
        W = sp.csr_array(A)
    if W.shape[0] != W.shape[1]:
        raise GraphError(
            f"the weight matrix must be square, got shape {W.shape}", field="graph.weights"
        )
    if W.shape[0] == 0:
        raise GraphError("a graph needs at least one node", field="graph.weights")
    W.sum_duplicates()
    W.sort_indices()
    return W


def _check_matrix_entries(W: sp.csr_array, names: tuple[str, ...] | None) -> None:
    full = names if names is not None else _default_names(W.shape[0])

    def entry(k: int) -> tuple[int, int, str, str]:
        i = int(np.searchsorted(W.indptr, k, side="right") - 1)
        j = int(W.indices[k])
        return i, j, f"graph.weights[{i}][{j}]", f"edge {full[i]!r} <- {full[j]!r}"

    bad = np.flatnonzero(~np.isfinite(W.data))
    if bad.size:
        i, j, where, text = entry(int(bad[0]))
        raise GraphError(
            f"{text} has non-finite weight {float(W.data[bad[0]])!r}",
            field=where,
            generator=f"{full[i]}, {full[j]}",
        )
    bad = np.flatnonzero(W.data < 0)
    if bad.size:
        i, j, where, text = entry(int(bad[0]))
        raise GraphError(
            f"{text} has negative weight {float(W.data[bad[0]])!r}; weights must be positive",
            field=where,
            generator=f"{full[i]}, {full[j]}",
        )
    W.eliminate_zeros()
    loops = np.flatnonzero(W.diagonal() != 0)
    if loops.size:
        i = int(loops[0])
        raise GraphError(
            f"edge {full[i]!r} <- {full[i]!r} is a self-loop (weight "
            f"{float(W[i, i])!r}); a node does not listen to itself",
            field=f"graph.weights[{i}][{i}]",
            generator=full[i],
        )


# --------------------------------------------------------------------------- #
# λ2
# --------------------------------------------------------------------------- #


def _symmetric_part(g: Digraph) -> sp.csr_array:
    L = g.laplacian
    S = sp.csr_array((L + L.T) * 0.5)
    S.sum_duplicates()
    S.sort_indices()
    return S


def _lambda2(g: Digraph) -> float:
    if g.n_nodes == 1:
        return 0.0
    S = _symmetric_part(g)
    if g.n_nodes <= DENSE_EIGEN_LIMIT:
        return float(np.linalg.eigvalsh(S.toarray())[1])
    exact_laplacian = bool(np.all(g.in_weight == g.out_weight))
    return _sparse_lambda2(S, exact_laplacian)


def _banded_cholesky(A: sp.csr_array) -> Callable[[np.ndarray], np.ndarray] | None:
    """Solver for a symmetric positive definite banded matrix, or None if too wide."""
    n = A.shape[0]
    coo = A.tocoo()
    band = int(np.max(np.abs(coo.row - coo.col))) if coo.nnz else 0
    if (band + 1) * n > _BANDED_BUDGET:
        return None
    ab = np.zeros((band + 1, n))
    upper = coo.col >= coo.row
    # LAPACK upper banded storage: ab[band + i - j, j] = A[i, j] for i ≤ j.
    ab[band + coo.row[upper] - coo.col[upper], coo.col[upper]] = coo.data[upper]
    try:
        factor = scipy.linalg.cholesky_banded(ab, lower=False)
    except np.linalg.LinAlgError as exc:
        raise SolverError(
            "the shifted Laplacian is not positive definite; cannot compute lambda2",
            field="graph",
        ) from exc
    return lambda rhs: scipy.linalg.cho_solve_banded((factor, False), rhs)


def _sparse_lambda2(S: sp.csr_array, exact_laplacian: bool) -> float:
    n = S.shape[0]
    # Reverse Cuthill–McKee makes ring- and path-like graphs narrow-banded, so a
    # banded Cholesky factor is cheap and its memory is known in advance (a
    # general sparse LU can fill in catastrophically on expander-like graphs).
    perm = reverse_cuthill_mckee(S, symmetric_mode=True)
    Sp = sp.csr_array(S[perm][:, perm])
    v0 = np.random.default_rng(0).standard_normal(n)  # deterministic start vector
    try:
        if exact_laplacian:
            # S is then a true Laplacian with known null vector 1. Grounding one
            # node gives a positive definite matrix whose solve, projected on 1⊥,
            # is the pseudo-inverse S⁺: its largest eigenvalue is exactly 1/λ2,
            # with no shift to tune however small λ2 is.
            if connected_components(Sp, directed=False)[0] > 1:
                return 0.0
            solve = _banded_cholesky(sp.csr_array(Sp[1:, 1:]))
            if solve is not None:

                def pinv(x: np.ndarray) -> np.ndarray:
                    x = np.ravel(x)
                    y = np.zeros(n)
                    y[1:] = solve(x[1:] - x.mean())
                    return y - y.mean()

                op = LinearOperator((n, n), matvec=pinv, dtype=float)
                theta = eigsh(
                    op, k=1, which="LA", v0=v0 - v0.mean(), tol=0, return_eigenvectors=False
                )
                return float(1.0 / theta[0])
        else:
            # Shift just below the Gershgorin bound, so S − σI is positive
            # definite and the smallest eigenvalues become the largest of the
            # inverse.
            diag = Sp.diagonal()
            radius = np.asarray(abs(Sp).sum(axis=1)).ravel() - np.abs(diag)
            scale = max(float(np.abs(diag).max()), np.finfo(float).tiny)
            sigma = float(np.min(diag - radius)) - _SHIFT_RTOL * scale
            solve = _banded_cholesky(sp.csr_array(Sp - sigma * sp.eye_array(n, format="csr")))
            if solve is not None:
                op = LinearOperator((n, n), matvec=lambda x: solve(np.ravel(x)), dtype=float)
                theta = eigsh(op, k=2, which="LA", v0=v0, tol=0, return_eigenvectors=False)
                return float(np.sort(sigma + 1.0 / theta)[1])
        # Too wide for a banded factor: such graphs mix fast, λ2 is well separated
        # and plain Lanczos on the smallest eigenvalues converges quickly.
        # The iteration cap bounds the cost on the rare graph that is both wide-banded
        # and slowly mixing: it gets a SolverError rather than an endless run.
        ev = eigsh(
            Sp,
            k=2,
            which="SA",
            v0=v0,
            tol=0,
            ncv=min(n, 48),
            maxiter=1000,
            return_eigenvectors=False,
        )
        return float(np.sort(ev)[1])
    except (ArpackNoConvergence, ArpackError) as exc:
        raise SolverError(
            "the sparse eigensolver did not converge for lambda2", field="graph"
        ) from exc


# --------------------------------------------------------------------------- #
# Builders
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
    ``(i+2) mod n`` with ``skip_weight`` (design brief, section 3: Fig. 1(b) of
    the paper is empty, this is the deliberate replacement).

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

    * n ≥ 3: :func:`ring_plus_skip` (weights 1 and 0.5, design brief section 3);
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
        >>> boundary_layer_spectrum(path(4)).stable
        True
        """
        return self.max_real_part < 0.0

    @property
    def unstable_eigenvalues(self) -> np.ndarray:
        """The non-conserved eigenvalues with positive real part.

        Examples
        --------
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
