"""Closed loops shared by content: a scenario's loop, and the parts of it no price reads.

Runs of scenarios of equal content (a scenario run again, the service's requests of
equal bodies) share one closed loop, its reference equilibrium and its stability
report; a scenario that differs from an earlier one only in its price or gains shares
the loop's channels, Laplacian and network, and builds only the game, the rule and the
reference; one that differs in its price intercept ``p0`` alone gets the earlier loop
of the same parts and gains with its affine terms replaced
(:meth:`~dispatch.control.rule.ClosedLoop.with_game`), and builds only the game, those
terms and the reference. Each is keyed by the content of what it reads
(:data:`LOOP_INDEPENDENT` lists the scenario fields no loop reads), and kept for the
eight scenarios used last.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
import scipy.sparse as sp

from dispatch.cache import BoundedCache
from dispatch.control.loop import closed_loop
from dispatch.control.rule import Channels, ClosedLoop, Gains
from dispatch.control.stability import (
    DeferredStabilityReport,
    StabilityReport,
    stability_report_for_loop,
)
from dispatch.market.equilibrium import EquilibriumResult, equilibrium_of_game
from dispatch.model.network import NetworkBlock
from dispatch.options import get as option
from dispatch.scenario import Scenario

__all__ = ["LOOP_INDEPENDENT", "loop_parts", "network_of", "shared_loop"]

#: Scenario fields no closed loop reads (the others are in :func:`_parts_key` and
#: :func:`_loop_key`). A run takes its gains (from ``controller`` or given) separately;
#: events and profiles run through their own segments.
# communication: the sampled run wraps the same loop (held copies around it).
LOOP_INDEPENDENT = (
    "name", "description", "controller", "simulation", "events", "profile", "communication",
)  # fmt: skip
# Closed loops, reference equilibria and stability reports of small loops by content:
# repeated runs of one scenario, and the service's requests of equal bodies, assemble
# them once. Runs in threads share them (BoundedCache holds a lock).
_BUILT: BoundedCache[tuple[ClosedLoop, EquilibriumResult, StabilityReport]] = BoundedCache(
    8, name="closed loops"
)
# The parts of those loops that no price reads (channels, Laplacian, network), by content.
_PARTS: BoundedCache[tuple[Channels, sp.csr_array, NetworkBlock | None]] = BoundedCache(
    8, name="loop parts"
)
# The loop built last on those parts under given gains: a loop for a new price intercept
# is made from it by ClosedLoop.with_game (its affine terms alone are new).
_FAMILIES: BoundedCache[ClosedLoop] = BoundedCache(8, name="loops by their parts and gains")


def network_of(scenario: Scenario, plant: str = "physical") -> NetworkBlock | None:
    """The scenario's network model; None for formation games and bare integrator chains.

    Chains have no speeds: their strategies are the same under every model.

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    plant : {"physical", "chain"}
        The units' models, or bare integrator chains.

    Returns
    -------
    NetworkBlock or None

    Examples
    --------
    >>> import dispatch
    >>> network_of(dispatch.load_scenario("case14")).model
    'dc'
    >>> network_of(dispatch.load_scenario("case14"), "chain") is None
    True
    """
    if scenario.kind != "dispatch" or plant != "physical":
        return None
    return scenario.network_block()


def loop_parts(
    scenario: Scenario, gains: Gains, plant: str = "physical"
) -> tuple[Channels, sp.csr_array, NetworkBlock | None]:
    """The channels, the Laplacian and the network of a scenario's loop: all but the game.

    They read neither the price nor the gains other than their order and
    wrapping, so loops for a new price intercept can share them.

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    gains : Gains
        The rule's gains (their ``order`` and ``wrapping`` are read).
    plant : {"physical", "chain"}
        The units' models, or bare integrator chains.

    Returns
    -------
    tuple
        ``(channels, laplacian, network)``; ``network`` None as in :func:`network_of`.

    Examples
    --------
    >>> import dispatch
    >>> channels, laplacian, network = loop_parts(dispatch.load_scenario(), Gains())
    >>> channels.n_channels, laplacian.shape, network.model
    (6, (6, 6), 'single-area')
    """
    channels = scenario.channels(gains.order, plant, gains.wrapping)
    return channels, scenario.digraph().laplacian, network_of(scenario, plant)


def _parts_key(scenario: Scenario, gains: Gains, plant: str) -> bytes:
    """A digest of everything :func:`loop_parts` reads: what :func:`_loop_key` reads but
    the price and the gains other than their order and wrapping."""
    h = hashlib.blake2b(digest_size=20)

    def frame(t: Any) -> None:
        h.update(repr((tuple(t.index), tuple(t.columns))).encode())
        for column in t.columns:
            values = t[column].to_numpy()
            h.update(
                values.tobytes() if values.dtype.kind in "fiub" else repr(values.tolist()).encode()
            )

    def array(v: Any) -> None:
        a = np.asarray(v)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes() if a.dtype.kind in "fiub" else repr(a.tolist()).encode())

    h.update(
        repr((scenario.kind, gains.order, gains.wrapping, plant, scenario.network_model)).encode()
    )
    h.update(scenario.plant.model_dump_json().encode())
    h.update(scenario.network.model_dump_json().encode())
    h.update(
        json.dumps(
            scenario.graph, sort_keys=True, default=lambda o: np.asarray(o).tolist()
        ).encode()
    )
    if scenario.generators is not None:
        frame(scenario.generators)
    if scenario.grid is not None:
        g = scenario.grid
        h.update(repr(float(g.base_mva)).encode())
        for t in (g.generators, g.buses, g.branches):
            frame(t)
        for key in sorted(g.matpower):
            h.update(key.encode())
            array(g.matpower[key])
    if scenario.formation is not None:
        f = scenario.formation
        h.update(repr((f.agents, f.beta, f.box)).encode())
        for v in (f.landmarks, f.offsets, f.y0):
            array(v)
    return h.digest()


def _loop_key(parts_key: bytes, scenario: Scenario, gains: Gains) -> bytes:
    """A digest of everything a closed loop (:func:`shared_loop`) reads: the parts' (``parts_key``,
    :func:`_parts_key`), the price and the gains."""
    h = hashlib.blake2b(parts_key, digest_size=20)
    # the rule's game carries the monitored line rows when the ratings are enforced
    h.update(repr((scenario.price, gains, scenario.enforces_line_limits)).encode())
    return h.digest()


def _family_key(parts_key: bytes, scenario: Scenario, gains: Gains) -> bytes:
    """A digest of all :func:`_loop_key` reads but the price intercept: loops of one family
    differ in their games' ``p0`` alone (:meth:`ClosedLoop.with_game` checks it)."""
    h = hashlib.blake2b(parts_key, digest_size=20)
    h.update(repr((scenario.price.a, gains, scenario.enforces_line_limits)).encode())
    return h.digest()


def shared_loop(
    scenario: Scenario, gains: Gains, plant: str = "physical"
) -> tuple[ClosedLoop, EquilibriumResult, StabilityReport]:
    """The closed loop, its reference equilibrium and its (deferred) stability report.

    Shared by the runs of scenarios of equal content while the loop is small (at
    most ``exact_max_states`` states, :mod:`dispatch.options`): all three are
    read-only for a run. A scenario whose units, graph and network are those of
    an earlier one gets a new loop on that one's channels, Laplacian and network.

    Parameters
    ----------
    scenario : Scenario
        A loaded scenario.
    gains : Gains
        The rule's gains.
    plant : {"physical", "chain"}
        The units' models, or bare integrator chains.

    Returns
    -------
    tuple
        ``(loop, reference, report)``.

    Examples
    --------
    >>> import dispatch
    >>> s = dispatch.load_scenario()
    >>> loop, reference, report = shared_loop(s, Gains())
    >>> shared_loop(dispatch.load_scenario(), Gains())[0] is loop
    True
    >>> other = shared_loop(s.replace(price=type(s.price)(81.0, s.price.a)), Gains())[0]
    >>> other is loop, other.channels is loop.channels
    (False, True)
    """
    # Every player adds at least four states (its chain, μ, z, η, w): a larger table is
    # never kept, so its digest (a pass over the whole table) is not worth taking.
    small = option("exact_max_states")
    if 4 * scenario.n_players > small:
        channels, laplacian, network = loop_parts(scenario, gains, plant)
        loop = closed_loop(scenario.rule_game(), channels, laplacian, gains, network)
        reference = equilibrium_of_game(loop.game)
        return (
            loop,
            reference,
            DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference)),
        )
    parts_key = _parts_key(scenario, gains, plant)
    key = _loop_key(parts_key, scenario, gains)
    hit = _BUILT.get(key)
    if hit is not None:
        return hit
    # A new price intercept on known units, graph, network and gains: the loop of the
    # same parts and gains with the new game's affine terms (None: it differs in more).
    family = _family_key(parts_key, scenario, gains)
    game = scenario.rule_game()
    sibling = _FAMILIES.get(family)
    loop = None if sibling is None else sibling.with_game(game)
    if loop is None:
        # new gains (or slope, limits, demand) on known parts: only the game, the rule
        # and the reference are new
        parts = _PARTS.get(parts_key)
        if parts is None:
            parts = loop_parts(scenario, gains, plant)
        loop = closed_loop(game, parts[0], parts[1], gains, parts[2])
        if loop.layout.size <= small:
            _PARTS.setdefault(parts_key, parts)
            _FAMILIES.setdefault(family, loop)
    reference = equilibrium_of_game(loop.game)
    report = DeferredStabilityReport(lambda: stability_report_for_loop(loop, reference))
    built = (loop, reference, report)
    if loop.layout.size <= small:
        return _BUILT.setdefault(key, built)  # a thread that built it first wins
    return built
