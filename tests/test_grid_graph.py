"""Default communication graphs: the grid graph of cases, random cycles for large
tables, the seed's ring plus skip ring, and λ2 against dense solvers."""

from __future__ import annotations

import json
from collections import deque

import networkx as nx
import numpy as np
import pandas as pd
import pytest
import scipy.linalg
from pypower import api as pypower_api

import dispatch
from dispatch.control import graph as graph_module
from dispatch.control.builders import (
    BUILDERS,
    default_graph,
    from_spec,
    grid_graph,
    grid_links,
    path,
    random_hamiltonian_cycles,
)
from dispatch.control.graph import Digraph
from dispatch.errors import GraphError
from dispatch.schema import BUILDER_OPTIONS, GraphSection, validated

# PYPOWER's column indices (pypower.idx_gen, pypower.idx_brch).
GEN_BUS, GEN_STATUS = 0, 7
F_BUS, T_BUS, BR_STATUS = 0, 1, 10


def reference_grid_edges(ppc: dict) -> set[tuple[int, int]]:
    """Unit pairs written from the rule in words, on PYPOWER's case dict.

    Each bus goes to its nearest unit bus by breadth-first hop count (ties to the
    lower bus number); units talk when on the same bus or when a branch joins
    their buses' regions. One breadth-first search per unit bus, in plain Python.
    """
    gen = ppc["gen"][ppc["gen"][:, GEN_STATUS] > 0]
    unit_bus = [int(b) for b in gen[:, GEN_BUS]]
    branch = ppc["branch"][ppc["branch"][:, BR_STATUS] > 0]
    adj: dict[int, set[int]] = {int(b): set() for b in ppc["bus"][:, 0]}
    for f, t in branch[:, [F_BUS, T_BUS]].astype(int):
        if f != t:
            adj[f].add(t)
            adj[t].add(f)
    dist: dict[int, dict[int, int]] = {}
    for g in set(unit_bus):
        seen = {g: 0}
        queue = deque([g])
        while queue:
            b = queue.popleft()
            for nb in adj[b]:
                if nb not in seen:
                    seen[nb] = seen[b] + 1
                    queue.append(nb)
        dist[g] = seen
    owner = {}
    for b in adj:
        cands = [(dist[g][b], g) for g in dist if b in dist[g]]
        if cands:
            owner[b] = min(cands)[1]
    edges = set()
    for i, bi in enumerate(unit_bus):
        for j, bj in enumerate(unit_bus):
            if i < j and bi == bj:
                edges.add((i, j))
    for f in adj:
        for t in adj[f]:
            a, b = owner.get(f), owner.get(t)
            if a is None or b is None or a == b:
                continue
            for i, bi in enumerate(unit_bus):
                for j, bj in enumerate(unit_bus):
                    if bi == a and bj == b:
                        edges.add((min(i, j), max(i, j)))
    return edges


def undirected_pairs(g: Digraph) -> set[tuple[int, int]]:
    W = g.weights.tocoo()
    return {(int(i), int(j)) for i, j in zip(W.row, W.col, strict=True) if i < j}


def dense_lambda2(g: Digraph) -> float:
    L = g.laplacian.toarray()
    return float(scipy.linalg.eigvalsh((L + L.T) / 2)[1])


@pytest.mark.parametrize("case", ["case14", "case118"])
def test_grid_graph_matches_an_independent_construction(case: str) -> None:
    ppc = getattr(pypower_api, case)()
    s = dispatch.load_scenario(case)
    gen = ppc["gen"][ppc["gen"][:, GEN_STATUS] > 0]
    assert s.graph["builder"] == "grid"
    assert s.graph["buses"] == gen[:, GEN_BUS].astype(int).tolist()
    g = s.digraph()
    assert undirected_pairs(g) == reference_grid_edges(ppc)
    W = g.weights.toarray()
    np.testing.assert_array_equal(W, W.T)  # undirected, hence balanced
    assert set(np.unique(W[W > 0])) == {1.0}
    assert g.is_balanced and g.is_strongly_connected
    assert nx.is_connected(nx.from_numpy_array(W))


@pytest.mark.parametrize("case", ["case30", "case39", "case57", "case300"])
def test_every_shipped_case_defaults_to_a_connected_grid_graph(case: str) -> None:
    ppc = getattr(pypower_api, case)()
    g = dispatch.load_scenario(case).digraph()
    assert undirected_pairs(g) == reference_grid_edges(ppc)
    assert g.is_balanced and g.is_strongly_connected
    assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-9)


def test_an_island_is_joined_and_reported() -> None:
    ppc = pypower_api.case14()
    # Branch 7–8 is bus 8's only line: without it the unit at bus 8 is alone.
    k = int(np.flatnonzero((ppc["branch"][:, F_BUS] == 7) & (ppc["branch"][:, T_BUS] == 8))[0])
    ppc["branch"][k, BR_STATUS] = 0
    s = dispatch.load_scenario(ppc)
    names = list(s.names)
    g = s.digraph()
    assert g.is_strongly_connected
    # Components: {buses 1, 2, 3, 6} and {8}; the chain joins their lowest units.
    unit_bus = s.graph["buses"]
    lone = unit_bus.index(8)
    assert undirected_pairs(g) == reference_grid_edges(ppc) | {(0, lone)}
    notes = s.grid.notes
    row = notes[notes["what"].str.contains("connected components")]
    assert len(row) == 1 and f"{names[0]}–{names[lone]}" in row["action"].iloc[0]


def test_grid_links_rule_by_hand() -> None:
    # Units at buses 1, 3, 3, 7; bus 2 is as near to 1 as to 3 and goes to 1; bus 5
    # to 7; {1, 2, 3} and {5, 7} are two islands joined by their lowest units.
    links = grid_links([1, 3, 3, 7], [(1, 2), (2, 3), (5, 7), (4, 4)])
    assert links.pairs.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2]]
    assert links.joins.tolist() == [[0, 3]]
    assert links.components == 2
    # Three islands, listed out of bus order: the chain follows the lowest bus.
    chain = grid_links([9, 2, 5], [])
    assert chain.joins.tolist() == [[1, 2], [0, 2]] or chain.joins.tolist() == [[0, 2], [1, 2]]
    assert chain.components == 3
    g = grid_graph([9, 2, 5], [])
    assert undirected_pairs(g) == {(1, 2), (0, 2)}
    # A line of unit buses is the path graph.
    assert grid_graph([1, 2, 3, 4], [(1, 2), (2, 3), (3, 4)]) == path(4)


def test_grid_builder_errors_name_the_field() -> None:
    with pytest.raises(GraphError, match=r"graph\.buses"):
        from_spec({"builder": "grid", "branches": [[1, 2]]}, ["a", "b"])
    with pytest.raises(GraphError, match="3 buses given for 2 units"):
        from_spec({"builder": "grid", "buses": [1, 2, 3]}, ["a", "b"])
    with pytest.raises(GraphError, match=r"graph\.branches"):
        grid_graph([1, 2], [(1, 2, 3)])
    with pytest.raises(GraphError, match="integers"):
        grid_graph([1.5, 2], [])


def test_grid_builder_in_the_schema() -> None:
    assert "grid" in BUILDERS
    assert set(BUILDER_OPTIONS["grid"]) == {"buses", "branches"}
    section = validated(GraphSection, {"builder": "grid", "buses": [1, 2], "branches": [[1, 2]]})
    assert section.branches == [(1, 2)]
    with pytest.raises(GraphError, match=r"graph\.cycles"):
        validated(GraphSection, {"builder": "grid", "buses": [1, 2], "cycles": 3}, at=["graph"])


def test_a_case_scenario_written_and_read_back_keeps_its_graph(tmp_path) -> None:
    s = dispatch.load_scenario("case118")
    file = tmp_path / "case118.json"
    file.write_text(json.dumps(s.to_dict()), encoding="utf-8")
    back = dispatch.load_scenario(file)
    assert back.graph == s.graph
    assert back.digraph() == s.digraph()
    # graph=None resets a case to its grid graph, not to a bare table's default.
    assert dispatch.load_scenario("case118", graph=None).digraph() == s.digraph()


def test_default_graph_per_source() -> None:
    seed = dispatch.load_scenario("seed")
    assert seed.graph == {"builder": "ring-plus-skip"}
    assert seed.replace(graph=None).digraph() == seed.digraph()
    # The seed's graph, written from data/README.md: w_(i,i+1) = 1, w_(i,i+2) = 0.5.
    W = np.zeros((6, 6))
    for i in range(6):
        W[i, (i + 1) % 6] = 1.0
        W[i, (i + 2) % 6] = 0.5
    np.testing.assert_array_equal(seed.digraph().weights.toarray(), W)
    assert seed.digraph().nodes == seed.names

    table = pd.concat([seed.generators.reset_index(drop=True)] * 9, ignore_index=True).iloc[:50]
    table["name"] = [f"U{k}" for k in range(50)]
    bare = dispatch.load_scenario(table)
    assert bare.graph is None
    expected = random_hamiltonian_cycles(50, cycles=3, seed=0, nodes=bare.names)
    assert bare.digraph() == expected
    assert float(bare.digraph().in_weight.max()) == 3.0

    twelve = dispatch.load_scenario(table.iloc[:12])
    assert twelve.digraph().n_edges == 24  # still the ring plus skip ring

    assert dispatch.load_scenario("case14").graph["builder"] == "grid"


def test_default_bare_graph_lambda2_does_not_shrink() -> None:
    base = default_graph(100).lambda2
    assert base == pytest.approx(dense_lambda2(default_graph(100)), rel=1e-10)
    for n in (1000, 10_000):
        value = default_graph(n).lambda2
        assert base / 2 <= value <= 2 * base
    # The ring it replaces falls like 1/N²: 30 units already an order below.
    assert default_graph(12).lambda2 > 5 * path(30).lambda2


@pytest.mark.parametrize(
    ("graph", "max_width"),
    [
        (lambda: random_hamiltonian_cycles(400, cycles=3, seed=5), 8),  # deflated Lanczos
        (lambda: default_graph(400), 256),  # banded factor of a wide band
        (lambda: path(400), 256),  # banded factor, λ2 ≈ 6e-5
        (lambda: dispatch.load_scenario("case300").digraph(), 256),
    ],
)
def test_sparse_lambda2_against_dense_eigvalsh(graph, max_width, monkeypatch) -> None:
    # The sparse paths on graphs small enough for a dense reference.
    monkeypatch.setattr(graph_module, "DENSE_EIGEN_LIMIT", 10)
    monkeypatch.setattr(graph_module, "_BANDED_MAX_WIDTH", max_width)
    g = graph()
    assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-8, abs=1e-12)


def test_lambda2_falls_back_to_lobpcg(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise graph_module.ArpackNoConvergence("no", np.zeros(0), np.zeros((0, 0)))

    monkeypatch.setattr(graph_module, "DENSE_EIGEN_LIMIT", 10)
    monkeypatch.setattr(graph_module, "eigsh", refuse)
    g = random_hamiltonian_cycles(300, cycles=3, seed=2)
    assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-6)


def test_lambda2_in_the_stability_report() -> None:
    s = dispatch.load_scenario("seed")
    body = dispatch.stability_report(s).to_dict()
    assert body["lambda2"] == pytest.approx(dense_lambda2(s.digraph()), rel=1e-12)
    assert body["lambda2_of"] == "(L + L^T)/2"
