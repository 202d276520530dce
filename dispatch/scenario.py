"""Scenarios: a generator table (or a formation), the market, plant, graph,
controller and simulation settings, and the shipped cases.

A scenario file is JSON that maps one-to-one onto the HTTP body of
``POST /v1/simulations``; both are declared once, in :mod:`dispatch.schema`::

    {"name": ..., "generators": [rows] | "table.csv", "market": {"p0", "a"},
     "plant": {...}, "graph": {...}, "controller": {...} | null,
     "simulation": {"horizon_s", "samples"}, "demand_mw": {name: MW},
     "events": [{"time_s", "unit", "demand_mw" | "p_min" | "p_max"}], "profile": {...},
     "network": {...}, "grid": {"name", "source", "case": {...}, "notes", "defaults_used"}}

In a file, ``"generators"`` and ``"profile"`` may name CSV tables beside it;
``"demand_mw"`` overrides single units' demand; ``"events"`` and ``"profile"``
make demand and limits move over time (:mod:`dispatch.events`). :meth:`Scenario.to_dict` gives the expanded
body. The shipped cases live in ``data/`` (installed as ``dispatch/_data``).

:func:`load_scenario` turns any source into a :class:`Scenario` without a
detour through JSON: a body is validated by the schema, a table (CSV, records,
DataFrame) by :func:`dispatch.model.table.validate_table`, and keyword
overrides are validated by the schema as a partial body and applied to the
scenario; the table is never serialised.

:class:`Scenario` is plain data. Its plant and simulation settings are the
schema's own section models (:class:`dispatch.schema.PlantOptions`,
:class:`dispatch.schema.SimulationOptions`: frozen, compared by value, their
fields the JSON keys, so a dataclass beside them would only repeat every
field); the price and the formation are built from their sections
(:class:`~dispatch.market.cournot.CournotPrice`, :class:`FormationSpec` with
numpy arrays), because the computation wants them in another form than JSON.
A grid case's body carries its ``"grid"`` section (:func:`grid_section`), read
back by the same mapping as the case itself.

Why one module: :class:`Scenario`, its body (:meth:`Scenario.to_dict`) and
:func:`load_scenario` of every source are one conversion seen both ways; kept
together, a new section is written and read in one place and the round trip
is tested against one file.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dispatch.control.builders import from_spec, grid_links
from dispatch.control.graph import Digraph
from dispatch.control.loop import agent_channels, integrator_channels
from dispatch.control.rule import Channels, Gains
from dispatch.errors import CaseError, GainError, ScenarioError
from dispatch.events import Conditions, Event, Profile, read_events, read_profile, schedule
from dispatch.io.cases import GridCase, grid_case_names, read_case
from dispatch.io.data import data_path, shipped_scenarios
from dispatch.io.dynamics import DYNAMIC_COLUMNS
from dispatch.market.calibration import default_price
from dispatch.market.cournot import CournotPrice, Market, market_from_table
from dispatch.market.game import Game, dispatch_game, formation_game
from dispatch.market.linerows import line_game
from dispatch.market.lines import Transmission, is_monitored
from dispatch.model.agent import AgentBatch, wrap_table
from dispatch.model.limits import PlantLimits
from dispatch.model.network import NetworkBlock, dc_network, single_area
from dispatch.model.table import (
    ALL_COLUMN_NAMES,
    float_columns,
    read_table,
    table_of_records,
    validate_table,
)
from dispatch.schema import (
    PLANT_OPTIONS,
    CommunicationSection,
    FormationSection,
    GridSection,
    MarketSection,
    NetworkSection,
    PlantOptions,
    ScenarioBody,
    ScenarioFile,
    SimulationOptions,
    validated,
)
from dispatch.validation import read_json_file

__all__ = [
    "FormationSpec",
    "PlantOptions",
    "Scenario",
    "SimulationOptions",
    "data_path",
    "grid_graph_spec",
    "grid_section",
    "load_scenario",
    "shipped_scenarios",
]

# Wrapping 2·10^4 units costs about 40 ms; beyond, plants are checked when simulated.
LOAD_CHECK_MAX_UNITS = 20_000


@dataclass(frozen=True)
class FormationSpec:
    """The formation game of Sec. V.A: N agents in R^n.

    Built from a validated :class:`dispatch.schema.FormationSection`
    (:meth:`from_section`), which checks the shapes.

    Attributes
    ----------
    agents : tuple of str
    landmarks : numpy.ndarray, shape (N, n)
        ``Q_i``.
    offsets : numpy.ndarray, shape (N, n)
        ``h_i``, the desired formation.
    beta : float
    box : (float, float)
        Every coordinate's interval.
    y0 : numpy.ndarray, shape (N, n)
        Initial positions.
    """

    agents: tuple[str, ...]
    landmarks: np.ndarray
    offsets: np.ndarray
    beta: float
    box: tuple[float, float]
    y0: np.ndarray

    @classmethod
    def from_section(cls, section: FormationSection) -> FormationSpec:
        """The formation of a validated section, as arrays.

        Parameters
        ----------
        section : FormationSection
            The scenario's ``"formation"`` section, validated by the schema.

        Returns
        -------
        FormationSpec
        """
        return cls(
            tuple(section.agents),
            np.asarray(section.landmarks, dtype=float),
            np.asarray(section.offsets, dtype=float),
            section.beta,
            section.box,
            np.asarray(section.y0, dtype=float),
        )

    def to_dict(self) -> dict[str, Any]:
        """The ``"formation"`` section of a scenario body (inverse of :meth:`from_section`).

        Examples
        --------
        >>> spec = load_scenario("formation").formation
        >>> from dispatch.schema import FormationSection
        >>> FormationSpec.from_section(FormationSection(**spec.to_dict())).agents == spec.agents
        True
        """
        return {
            "agents": list(self.agents),
            "landmarks": self.landmarks.tolist(),
            "offsets": self.offsets.tolist(),
            "beta": self.beta,
            "box": list(self.box),
            "y0": self.y0.tolist(),
        }


@dataclass(frozen=True)
class Scenario:
    """One case: the players, the price, the dynamics and the run settings.

    Build it with :func:`load_scenario`; derive variants with :meth:`replace`.

    Attributes
    ----------
    name, description : str
    kind : {"dispatch", "formation"}
    generators : pandas.DataFrame or None
        The validated generator table (dispatch scenarios).
    price : CournotPrice
        The inverse demand ``p(σ) = p0 − a·σ``: ``p0`` ($/MWh) and ``a`` ($/MWh
        per MW); the ``"market"`` section of the body. The market itself (costs,
        aggregator, price) is :meth:`market_model`.
    plant : PlantOptions
    graph : dict or None
        ``{"builder": "ring-plus-skip" | "directed-ring" | "complete" | "path" |
        "random-hamiltonian-cycles" | "grid", ...}`` or ``{"edges": [[i, j, w], ...]}``
        (``w_ij``: node i receives from node j); None: the default graph of a
        bare table (:func:`dispatch.control.builders.default_graph`). A grid
        case's scenario holds ``{"builder": "grid", "buses", "branches"}``
        (:func:`grid_graph_spec`).
    controller : dict or None
        Gains ``{"order", "k", "consensus_gain", "epsilon", "estimator"}``; None:
        chosen automatically from the stability report.
    simulation : SimulationOptions
    formation : FormationSpec or None
    grid : GridCase or None
        The grid case the scenario was read from (buses, branches, the notes on
        special units and every dynamic default used); None for a bare table.
    events : tuple of Event
        Changes of demand and limits at given times, sorted (:mod:`dispatch.events`).
    profile : Profile or None
        A demand profile (piecewise-constant local demands over time).
    network : NetworkSection
        The network swing model (``model`` None: :attr:`network_model` decides).
    line_limits : {"enforce", "ignore"} or None
        A grid case's ratings in the equilibrium; None: enforced if real (``market.lines``).
    communication : CommunicationSection
        When the units hear each other (``mode`` ``"continuous"``: at every instant).
    """

    name: str = "custom"
    description: str = ""
    kind: str = "dispatch"
    generators: pd.DataFrame | None = None
    price: CournotPrice = field(default_factory=CournotPrice)
    plant: PlantOptions = field(default_factory=PlantOptions)
    graph: dict[str, Any] | None = None
    controller: dict[str, Any] | None = None
    simulation: SimulationOptions = field(default_factory=SimulationOptions)
    formation: FormationSpec | None = None
    grid: GridCase | None = None
    events: tuple[Event, ...] = ()
    profile: Profile | None = None
    network: NetworkSection = field(default_factory=NetworkSection)
    line_limits: str | None = None
    communication: CommunicationSection = field(default_factory=CommunicationSection)

    @property
    def enforces_line_limits(self) -> bool:
        """Whether the grid's branch ratings constrain the equilibrium (see ``line_limits``)."""
        if self.grid is None or self.line_limits is not None:
            return self.line_limits == "enforce"
        branches = self.grid.branches
        return bool(is_monitored(branches["rate_a_mva"], branches["in_service"]).any())

    @property
    def network_model(self) -> str:
        """The network swing model in use: the section's, else ``"dc"`` for a case with
        branches and ``"single-area"`` for a bare table.

        Examples
        --------
        >>> load_scenario().network_model, load_scenario("case14").network_model
        ('single-area', 'dc')
        """
        if self.network.model is not None:
            return self.network.model
        if self.grid is not None and len(self.grid.branches) > 0:
            return "dc"
        return "single-area"

    @property
    def announced(self) -> bool:
        """Whether the units are told a demand change whose event or profile does not say.

        False on a grid case under a network model (``"single-area"`` or ``"dc"``): each
        unit then knows only what it measures (its output, its speed and acceleration,
        hence its terminal power) and what its neighbours send. True on a bare table
        (the seed's figures) and under the ``"paper"`` network, whose units have no
        system to measure.

        Examples
        --------
        >>> load_scenario().announced, load_scenario("case14").announced
        (True, False)
        """
        return self.grid is None or self.network_model == "paper"

    @property
    def wrapping(self) -> str:
        """The rule's wrapping where neither the controller section nor given gains name one.

        ``"set-point"`` on the cases whose demand changes are not announced
        (:attr:`announced` False: a grid case under ``"single-area"`` or ``"dc"``): each
        unit keeps its governor's droop and lags and the rule steers its load reference.
        ``"paper"`` (the exact linearization of the paper) on a bare table, whose
        figures it reproduces, and under the ``"paper"`` network, which has no shared
        frequency for a droop to answer.

        Examples
        --------
        >>> load_scenario().wrapping, load_scenario("case14").wrapping
        ('paper', 'set-point')
        """
        return "paper" if self.announced else "set-point"

    def network_block(self, demand_mw: np.ndarray | None = None) -> NetworkBlock:
        """The network model of the units (:mod:`dispatch.model.network`).

        Parameters
        ----------
        demand_mw : array_like, optional
            Local demands (MW) other than the table's (a segment between events).

        Returns
        -------
        NetworkBlock

        Raises
        ------
        ScenarioError
            ``"dc"`` without a grid, or a formation scenario.

        Examples
        --------
        >>> load_scenario().network_block().model
        'single-area'
        """
        if self.generators is None:
            raise ScenarioError("a formation scenario has no network", field="network")
        model, p = self.network_model, self.plant
        if model == "dc":
            if self.grid is None:
                raise ScenarioError(
                    "the dc network model needs a grid case (buses and branches); a bare "
                    "table has none: use 'single-area' or 'paper'", field="network.model",
                )  # fmt: skip
            block = dc_network(
                self.generators, self.grid, p.s_base_mva, p.w0_rad_s,
                self.network.transient_reactance_pu, self.network.damper_pu,
            )  # fmt: skip
        else:
            block = single_area(self.generators, p.s_base_mva, p.w0_rad_s, model)
        block = replace(block, plant_limits=PlantLimits.of_table(self.generators))
        return block if demand_mw is None else block.with_demand(demand_mw)

    @property
    def names(self) -> tuple[str, ...]:
        """The players' names."""
        if self.kind == "formation":
            assert self.formation is not None
            return self.formation.agents
        assert self.generators is not None
        return tuple(self.generators.index.tolist())

    @property
    def n_players(self) -> int:
        """The number of players."""
        if self.kind == "formation":
            assert self.formation is not None
            return len(self.formation.agents)
        assert self.generators is not None
        return len(self.generators)

    def replace(self, **changes: Any) -> Scenario:
        """A copy with fields replaced (see :func:`dataclasses.replace`).

        Parameters
        ----------
        **changes
            New values of fields (``name=``, ``generators=``, ``market=``, …),
            taken as given: unlike :func:`load_scenario`, nothing is re-checked.

        Returns
        -------
        Scenario

        Examples
        --------
        >>> s = load_scenario()
        >>> s.replace(name="variant").name, s.name
        ('variant', 'seed')
        """
        return replace(self, **changes)

    def agents(self, wrapping: str = "paper") -> AgentBatch:
        """Every unit's plant, wrapped as a multi-integrator agent (cached by content).

        Parameters
        ----------
        wrapping : {"paper", "set-point"}, default "paper"
            As in :func:`dispatch.model.agent.wrap_batch`.

        Raises
        ------
        ScenarioError
            A formation scenario has no plants.

        Examples
        --------
        >>> load_scenario().agents().order
        3
        """
        if self.generators is None:
            raise ScenarioError("a formation scenario has no plants", field="plant")
        p = self.plant
        return wrap_table(
            self.generators, p.model, p.s_base_mva, p.w0_rad_s, int(p.load_reference_motor),
            wrapping, p.family_options(),
        )  # fmt: skip

    def channels(
        self, order: int | None = None, plant: str = "physical", wrapping: str = "paper"
    ) -> Channels:
        """The players' channels: wrapped plants, or integrator chains (formation).

        Parameters
        ----------
        order : int, optional
            Chain length of formation agents (default 2); ignored for dispatch,
            where a unit's order comes from its model.
        plant : {"physical", "chain"}
            Dispatch only: ``"chain"`` replaces each unit's model by an
            integrator chain from the same ``ξ`` (see
            :func:`dispatch.control.loop.agent_channels`).
        wrapping : {"paper", "set-point"}, default "paper"
            Dispatch only: as in :meth:`agents`.

        Returns
        -------
        Channels

        Examples
        --------
        >>> load_scenario().channels(plant="chain").state_names
        ('xi1', 'xi2', 'xi3')
        >>> load_scenario("formation").channels().order
        2
        """
        if self.kind == "formation":
            assert self.formation is not None
            return integrator_channels(self.formation.y0, 2 if order is None else order)
        assert self.generators is not None
        return agent_channels(self.agents(wrapping), self.generators["d"].to_numpy(float), plant)

    def market_model(self) -> Market:
        """The quadratic-cost Cournot market of the generator table.

        Examples
        --------
        >>> load_scenario().market_model().price
        CournotPrice(p0=80.0, a=0.1)
        """
        if self.generators is None:
            raise ScenarioError("a formation scenario has no market", field="market")
        return market_from_table(self.generators, self.price.p0, self.price.a)

    def digraph(self) -> Digraph:
        """The communication digraph (:class:`dispatch.control.graph.Digraph`), checked.

        Examples
        --------
        >>> load_scenario().digraph()
        Digraph(n_nodes=6, n_edges=12)
        """
        return from_spec(self.graph, self.names)

    def game(self) -> Game:
        """The aggregative game (:class:`dispatch.market.game.Game`) of this scenario.

        Examples
        --------
        >>> load_scenario().game().kind, load_scenario("formation").game().n_strategy
        ('dispatch', 2)
        """
        if self.kind == "formation":
            assert self.formation is not None
            f = self.formation
            lap = self.digraph().laplacian.toarray()
            return formation_game(f.agents, lap, f.landmarks, f.offsets, f.beta, f.box)
        t = self.generators
        assert t is not None
        p_min, p_max, d = float_columns(t, ("p_min", "p_max", "d"))
        return dispatch_game(self.market_model(), p_min, p_max, d)

    def transmission(self) -> Transmission:
        """The DC grid of a grid case (:class:`dispatch.market.lines.Transmission`).

        The bus demands are the case's (``PD + GS``); after a ``demand_mw`` override,
        each unit's demand ``d`` sits at its own bus instead.

        Raises
        ------
        ScenarioError
            The scenario has no grid.

        Examples
        --------
        >>> load_scenario("pglib_opf_case5_pjm").transmission().n_branches
        6
        """
        if self.grid is None or self.generators is None:
            raise ScenarioError("a bare table has no grid", field="line_limits")
        net = Transmission.from_case(self.grid)
        d = self.generators["d"].to_numpy(float)
        if not np.array_equal(d, self.grid.generators["d"].to_numpy(float)):
            demand = np.bincount(net.unit_pos, weights=d, minlength=net.n_buses)
            net = replace(net, demand_mw=demand)
        return net

    def rule_game(self) -> Game:
        """The game the distributed rule runs: :meth:`game`, with line rows when enforced.

        A grid case whose ratings are enforced (:attr:`enforces_line_limits`) gets its
        monitored line directions as inequality rows
        (:func:`dispatch.market.linerows.line_game`); its equilibrium is then the one
        with limits. Other scenarios: :meth:`game`.

        Examples
        --------
        >>> load_scenario("pglib_opf_case5_pjm", a=0.01).rule_game().n_rows
        2
        >>> load_scenario("pglib_opf_case5_pjm", a=0.01, line_limits="ignore").rule_game().n_rows
        1
        """
        game = self.game()
        if self.kind != "dispatch" or self.grid is None or not self.enforces_line_limits:
            return game
        return line_game(game, self.transmission())

    def to_dict(self) -> dict[str, Any]:
        """The JSON body of this scenario (inverse of ``load_scenario(dict)``).

        Examples
        --------
        >>> s = load_scenario()
        >>> body = s.to_dict()
        >>> len(body["generators"]), load_scenario(body).generators.equals(s.generators)
        (6, True)
        """
        body: dict[str, Any] = {"name": self.name, "description": self.description}
        if self.kind != "dispatch":
            body["kind"] = self.kind
        if self.generators is not None:
            columns = [c for c in ALL_COLUMN_NAMES if c in self.generators.columns]
            body["generators"] = [
                {k: (v if k == "name" else float(v)) for k, v in row.items()}
                for row in self.generators[columns].to_dict(orient="records")
            ]
            body["market"] = {"p0": self.price.p0, "a": self.price.a}
            body["plant"] = self.plant.model_dump(exclude_none=True)
        if self.formation is not None:
            body["formation"] = self.formation.to_dict()
        body["graph"] = self.graph
        body["controller"] = self.controller
        # the protection threshold only when set: bodies written before it stay as they were
        unset = {"under_frequency_hz"} if self.simulation.under_frequency_hz is None else None
        body["simulation"] = self.simulation.model_dump(exclude=unset)
        if self.events:
            body["events"] = [ev.to_dict() for ev in self.events]
        if self.profile is not None:
            body["profile"] = self.profile.to_dict()
        if self.kind == "dispatch":
            body["network"] = self.network.model_dump(exclude_none=True)
        if self.line_limits is not None:
            body["line_limits"] = self.line_limits
        if self.communication.sampled:
            body["communication"] = self.communication.model_dump(exclude_none=True)
        if self.grid is not None:
            body["grid"] = grid_section(self.grid)
        return body

    @property
    def varies(self) -> bool:
        """Whether demand or limits move over time (events or a profile)."""
        return bool(self.events) or self.profile is not None


def _with_demand(table: pd.DataFrame, demand_mw: Mapping[str, float]) -> pd.DataFrame:
    """The table with single units' demand replaced, checked again."""
    for unit in demand_mw:
        if unit not in table.index:
            raise ScenarioError("no such generator", field="demand_mw", generator=str(unit))
    if not demand_mw:
        return table
    table = table.copy()
    table.loc[list(demand_mw), "d"] = [float(v) for v in demand_mw.values()]
    return validate_table(table)


def _section_dict(section: Any) -> dict[str, Any] | None:
    """A graph or controller section as the scenario keeps it: plain JSON, nulls dropped."""
    return None if section is None else section.model_dump(mode="json", exclude_none=True)


def _from_body(body: ScenarioBody, base_dir: Path | None) -> Scenario:
    """The scenario of a validated body (a file's: ``base_dir`` is its folder)."""
    generators = None
    formation = None
    grid = None
    given = body.model_fields_set
    market = body.market or MarketSection()
    # A table without a market gets the calibrated one (dispatch.market.calibration); a
    # case its own (price-taking at the least-cost marginal price).
    calibrated = body.market is None
    graph = _section_dict(body.graph)
    name, description = body.name, body.description
    if body.kind == "dispatch" and body.generators is None:
        # a grid case alone: its table, market and graph, as load_scenario(case) gives them
        assert body.grid is not None  # the schema requires one of the two
        base = _from_case(_grid_of_section(body.grid, None))
        grid, generators = base.grid, base.generators
        assert generators is not None and grid is not None
        generators = _with_demand(generators, body.demand_mw or {})
        if body.market is None:
            market, calibrated = MarketSection(p0=base.price.p0, a=base.price.a), False
        if body.graph is None:
            graph = base.graph
        name = body.name if "name" in given else base.name
        description = body.description if "description" in given else base.description
    elif body.kind == "dispatch":
        source = body.generators
        assert source is not None
        if isinstance(source, str):
            if base_dir is None:
                raise ScenarioError(
                    f"{source!r} names a table beside a scenario file: load the file's path",
                    field="generators",
                )
            generators = read_table(base_dir / source)
        else:
            rows = [r.model_dump(exclude_none=True) for r in source]
            generators = table_of_records(rows)
        generators = _with_demand(generators, body.demand_mw or {})
    else:
        assert body.formation is not None
        formation = FormationSpec.from_section(body.formation)
    profile = None
    if body.profile is not None:
        if isinstance(body.profile, str) and base_dir is None:
            raise ScenarioError(
                f"{body.profile!r} names a profile beside a scenario file: load the file's path",
                field="profile",
            )
        profile = read_profile(body.profile, base_dir)
    if body.grid is not None and grid is None:
        assert generators is not None  # a grid belongs to a dispatch scenario
        grid = _grid_of_section(body.grid, generators)
    return Scenario(
        name=name,
        description=description,
        kind=body.kind,
        generators=generators,
        grid=grid,
        price=(
            default_price(generators)
            if calibrated and generators is not None
            else CournotPrice(market.p0, market.a)
        ),
        plant=body.plant or PlantOptions(),
        graph=graph,
        controller=_section_dict(body.controller),
        simulation=body.simulation or SimulationOptions(),
        formation=formation,
        events=read_events(body.events),
        profile=profile,
        network=body.network or NetworkSection(),
        line_limits=body.line_limits,
        communication=body.communication or CommunicationSection(),
    )


def _check_sections(scenario: Scenario) -> None:
    """Validate graph, plants and controller now, so that errors surface at load time.

    Wrapping the plants checks their zero dynamics (a non-minimum-phase unit is
    refused here) and gives the order r that a given controller must match. Tables
    beyond ``LOAD_CHECK_MAX_UNITS`` units, which only large studies build, are
    wrapped (and so checked) when simulated, keeping their equilibrium fast.
    The default graph (no graph section) is valid by construction for any number
    of players with unique names: a dispatch scenario's table check ensures them,
    so its default graph is built only when a simulation needs it. A formation's
    agent names are checked by building it.
    """
    if scenario.graph is not None or scenario.kind != "dispatch":
        scenario.digraph()
    if scenario.line_limits == "enforce" and scenario.grid is None:
        raise ScenarioError("line limits need a grid case: a bare table has no branches",
                            field="line_limits")  # fmt: skip
    if scenario.kind == "dispatch" and scenario.network_model == "dc" and scenario.grid is None:
        raise ScenarioError(
            "the dc network model needs a grid case (buses and branches); a bare table has "
            "none: use 'single-area' or 'paper'", field="network.model",
        )  # fmt: skip
    if scenario.varies:
        if scenario.generators is None:
            raise ScenarioError("a formation scenario has no demand to vary", field="events")
        # Units, order and feasibility along the events from the table's conditions; the
        # times against the run are checked when it is simulated (a warm start moves it).
        schedule(scenario.names, Conditions.of_table(scenario.generators), scenario.events,
                 scenario.profile, 0.0, None)  # fmt: skip
    order = None
    gains = None if scenario.controller is None else Gains.from_dict(scenario.controller)
    if scenario.kind == "dispatch" and (
        scenario.n_players <= LOAD_CHECK_MAX_UNITS or scenario.controller is not None
    ):
        order = scenario.agents("paper" if gains is None else gains.wrapping).order
    if gains is not None:
        if order is not None and gains.order != order:
            motor = "with" if scenario.plant.load_reference_motor else "without"
            raise GainError(
                f"the units' models have order r = {order} ({scenario.plant.model} "
                f"{motor} the load-reference motor) but the controller asks for "
                f"order {gains.order}",
                field="controller.order",
            )


#: The keyword overrides of :func:`load_scenario`: the body section and key each sets.
OVERRIDES: dict[str, tuple[str | None, str]] = {
    "p0": ("market", "p0"),
    "a": ("market", "a"),
    "horizon_s": ("simulation", "horizon_s"),
    "horizon": ("simulation", "horizon_s"),
    "samples": ("simulation", "samples"),
    "under_frequency_hz": ("simulation", "under_frequency_hz"),
    "s_base_mva": ("plant", "s_base_mva"),
    "w0_rad_s": ("plant", "w0_rad_s"),
    "model": ("plant", "model"),
    "load_reference_motor": ("plant", "load_reference_motor"),
    "graph": (None, "graph"),
    "controller": (None, "controller"),
    "name": (None, "name"),
    "demand_mw": (None, "demand_mw"),
    "events": (None, "events"),
    "profile": (None, "profile"),
    "network": ("network", "model"),
    "transient_reactance_pu": ("network", "transient_reactance_pu"),
    "damper_pu": ("network", "damper_pu"),
    "line_limits": (None, "line_limits"),
    "communication": (None, "communication"),
    # each plant family's own options (F_hp, T_rh, T_w), as they are declared
    **{name: ("plant", name) for name in PLANT_OPTIONS},
}


def _apply_overrides(scenario: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """The scenario with keyword overrides applied, checked by the schema as a partial body."""
    patch: dict[str, Any] = {}
    varying: dict[str, Any] = {}
    if "events" in overrides:
        varying["events"] = read_events(overrides["events"])
    if "profile" in overrides:
        varying["profile"] = (
            None if overrides["profile"] is None else read_profile(overrides["profile"])
        )
    for key, value in overrides.items():
        if key in ("events", "profile"):
            continue
        if value is None and key not in ("graph", "controller"):
            continue
        section, name = OVERRIDES[key]
        if section is None:
            patch[name] = value
        else:
            patch.setdefault(section, {})[name] = value
    # A section's other keys keep the scenario's values.
    if "market" in patch:
        patch["market"] = {"p0": scenario.price.p0, "a": scenario.price.a, **patch["market"]}
    for section in ("plant", "simulation", "network"):
        if section in patch:
            patch[section] = {**getattr(scenario, section).model_dump(), **patch[section]}
    body = validated(ScenarioBody, patch, partial=True)
    changes: dict[str, Any] = {}
    for key in body.model_fields_set:
        value = getattr(body, key)
        if key == "market":
            changes["price"] = CournotPrice(value.p0, value.a)
        elif key == "graph" and value is None and scenario.grid is not None:
            changes[key] = grid_graph_spec(scenario.grid)  # a case's default graph
        elif key in ("graph", "controller"):
            changes[key] = _section_dict(value)
        elif key == "demand_mw":
            if scenario.generators is None:
                raise ScenarioError("a formation scenario has no generators", field="demand_mw")
            changes["generators"] = _with_demand(scenario.generators, value)
        else:
            changes[key] = value
    return scenario.replace(**changes, **varying)


def load_scenario(source: Any = None, **overrides: Any) -> Scenario:
    """Load a scenario: a shipped case, a file, a table, or a JSON body.

    Parameters
    ----------
    source : None, str, path, pandas.DataFrame, dict, ScenarioBody or Scenario
        None or ``"seed"``: Table 1 of the paper as printed (d_5 = 33 MW);
        ``"seed-text-demand"``: the demand of the paper's text (d_5 = 23 MW);
        ``"formation"``: Sec. V.A. A grid case: a shipped name (``"case14"``,
        ``"case30"``, ``"case39"``, ``"case57"``, ``"case118"``, ``"case300"``), a
        MATPOWER ``.m`` file, a PYPOWER case dict or a pandapower network
        (:func:`dispatch.io.cases.read_case`: in-service units, costs, machine
        bases, textbook dynamics, price-taking market at the least-cost price).
        A path to a scenario ``.json`` or a generator
        table (``.csv``, or ``.json`` records); a DataFrame with the table's
        columns; a dict in the scenario body format (or the body already
        validated, a :class:`dispatch.schema.ScenarioBody`). A bare table gets the
        default market (p0 = 80 $/MWh, a = 0.1 $/MWh per MW: assumed values,
        the paper gives none), the default graph and automatic gains.
    **overrides
        ``p0``, ``a``, ``horizon_s`` (or ``horizon``), ``samples``, ``s_base_mva``,
        ``w0_rad_s``, ``model``, ``load_reference_motor``, ``graph``,
        ``controller``, ``name``, ``demand_mw``, ``events`` (a list of event dicts
        or a JSON file), ``profile`` (a CSV file, a DataFrame or a profile
        section), ``line_limits`` (``"enforce"``, ``"ignore"``: a grid case's
        ratings; default: enforced if real), ``communication`` (a communication
        section: ``{"mode": "periodic", "period_s": 1.0}``). None leaves a value as it is (``graph=None``,
        ``controller=None`` and ``profile=None`` reset to the defaults).

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError, TableError, GraphError, GainError, ModelError
        An unknown name or key, an unreadable file, a bad value (the error
        names its field: ``market.a``, ``controller.k[1]``, ``generators[3].H``),
        a graph unfit for the players, a controller unfit for the plants.

    Examples
    --------
    >>> s = load_scenario()
    >>> s.name, s.n_players, s.price.p0
    ('seed', 6, 80.0)
    >>> load_scenario("seed", a=0.2).price.a
    0.2
    >>> load_scenario("case14").n_players, load_scenario("case14").price.a
    (5, 0.0)
    >>> load_scenario("seed", controller={"k": [3.0, -1.0]})
    Traceback (most recent call last):
    ...
    dispatch.errors.GainError: field 'controller.k[1]': k[1] = -1 must be >= 1e-06
    """
    unknown = sorted(set(overrides) - set(OVERRIDES))
    if unknown:
        raise ScenarioError(
            f"unknown override {unknown[0]!r}; known: {', '.join(sorted(OVERRIDES))}",
            field=unknown[0],
        )
    scenario = _resolve(source)
    if overrides:
        scenario = _apply_overrides(scenario, overrides)
    _check_sections(scenario)
    return scenario


def _is_case(source: Any) -> bool:
    """A grid case: a shipped case name, a ``.m`` file, a PYPOWER dict, a pandapower net."""
    if type(source).__name__ == "pandapowerNet":  # a Mapping too, with other tables
        return True
    if isinstance(source, str) and source in grid_case_names():
        return True
    if isinstance(source, (str, Path)):
        return Path(source).suffix.lower() == ".m"
    if isinstance(source, Mapping):
        return {"bus", "gen", "branch"} <= set(source)
    return False


def grid_graph_spec(case: GridCase) -> dict[str, Any]:
    """The ``"grid"`` graph section of a case: each unit's bus and the in-service branches.

    Plain JSON, so that a scenario written to a file and read back builds the
    same graph (:func:`dispatch.control.builders.grid_graph`) without the case.

    Parameters
    ----------
    case : GridCase
        The case read by :func:`dispatch.io.cases.read_case`.

    Returns
    -------
    dict

    Examples
    --------
    >>> spec = grid_graph_spec(load_scenario("case14").grid)
    >>> spec["builder"], spec["buses"], spec["branches"][:2]
    ('grid', [1, 2, 3, 6, 8], [[1, 2], [1, 5]])
    """
    br = case.branches[case.branches["in_service"].to_numpy(bool)]
    pairs = np.stack([br["from_bus"].to_numpy(np.int64), br["to_bus"].to_numpy(np.int64)], axis=1)
    return {
        "builder": "grid",
        "buses": case.generators["bus"].to_numpy(np.int64).tolist(),
        "branches": pairs.tolist(),
    }


def grid_section(case: GridCase) -> dict[str, Any]:
    """The ``"grid"`` section of a scenario body: the case as parsed and its reading's record.

    Plain JSON (:class:`dispatch.schema.GridSection`): the MATPOWER matrices the
    case was read from (buses, branches with reactance, rating ``RATE_A`` and
    taps, the units' buses and costs) and the notes and defaults of that reading.
    Loading the body reads the matrices again by the same mapping
    (:func:`dispatch.io.cases.read_case`), which is deterministic, so the grid,
    each unit's bus and its share of the case's demand come back as they were.

    Parameters
    ----------
    case : GridCase
        The case read by :func:`dispatch.io.cases.read_case`.

    Returns
    -------
    dict

    Examples
    --------
    >>> section = grid_section(load_scenario("case14").grid)
    >>> section["name"], len(section["case"]["bus"]), len(section["case"]["branch"])
    ('case14', 14, 20)
    """
    matrices: dict[str, Any] = {"baseMVA": float(case.matpower["baseMVA"])}
    for key in ("bus", "gen", "branch", "gencost"):
        rows = np.asarray(case.matpower[key], dtype=float)
        # JSON has no NaN: a value the case leaves out is written as null
        matrices[key] = np.where(np.isfinite(rows), rows, None).tolist()
    return {
        "name": case.name,
        "source": case.source,
        "case": matrices,
        "notes": case.notes.to_dict(orient="records"),
        "defaults_used": [
            {k: (v if isinstance(v, str) else float(v)) for k, v in row.items()}
            for row in case.defaults_used.to_dict(orient="records")
        ],
    }


def _grid_of_section(section: GridSection, table: pd.DataFrame | None) -> GridCase:
    """The grid case of a body's ``"grid"`` section, for the body's generator table.

    The matrices are read again; the table's dynamic columns and machine bases
    replace the case's defaults (so the case's units agree with the players), and
    the notes and defaults are those of the first reading, which knew where each
    came from (when the section carries them; else this reading's). Without a
    table (a body that carries only the case), the case's own table is the players'.
    """
    try:
        matrices = {
            key: value if key == "baseMVA" else np.array(value, dtype=float)  # None -> NaN
            for key, value in section.case.model_dump().items()
        }
        case = read_case(matrices, name=section.name)
    except CaseError as exc:  # located in the body: the matrix is grid.case.<name>
        raise type(exc)(
            exc.reason, field=f"grid.case.{exc.field}" if exc.field else "grid.case",
            generator=exc.generator,
        ) from exc  # fmt: skip
    notes = case.notes if section.notes is None else pd.DataFrame(
        [n.model_dump() for n in section.notes], columns=["unit", "what", "action"]
    )  # fmt: skip
    defaults = case.defaults_used if section.defaults_used is None else pd.DataFrame(
        [d.model_dump() for d in section.defaults_used],
        columns=["unit", "column", "value", "source"],
    )  # fmt: skip
    case = replace(case, source=section.source or case.source, notes=notes,
                   defaults_used=defaults)  # fmt: skip
    if table is None:
        return case
    names = list(case.generators.index)
    if sorted(names) != sorted(table.index):
        missing = [n for n in names if n not in table.index]
        extra = [n for n in table.index if n not in names]
        what = (f"the case's unit {missing[0]!r} is not in the table" if missing
                else f"{extra[0]!r} is not an in-service unit of the case")  # fmt: skip
        raise ScenarioError(
            f"the generator table and the grid disagree: {what}", field="grid",
            generator=str((missing or extra)[0]),
        )  # fmt: skip
    generators = case.generators.copy()
    settable = [c for c in (*DYNAMIC_COLUMNS, "S_n") if c in table.columns]
    generators[settable] = table.loc[generators.index, settable].to_numpy(float)
    return replace(case, generators=generators)


def _from_case(case: GridCase) -> Scenario:
    """The scenario of a grid case: its table (with machine bases), market and grid graph.

    When the in-service grid falls apart, the note of how the graph joined its
    pieces goes to the case's notes.
    """
    table = case.generators.drop(columns=["bus"])
    spec = grid_graph_spec(case)
    links = grid_links(spec["buses"], spec["branches"])
    if links.joins.size:
        names = case.generators.index
        joined = ", ".join(f"{names[i]}–{names[j]}" for i, j in links.joins.tolist())
        note = {
            "unit": "",
            "what": f"the units' grid graph has {links.components} connected components",
            "action": f"communication graph made connected by the links {joined} "
            "(components chained by their lowest unit bus number)",
        }
        case = replace(case, notes=pd.concat([case.notes, pd.DataFrame([note])], ignore_index=True))
    return Scenario(
        name=case.name,
        description=case.description,
        generators=validate_table(table),
        price=CournotPrice(case.market["p0"], case.market["a"]),
        graph=spec,
        grid=case,
    )


def _table_scenario(name: str, table: pd.DataFrame) -> Scenario:
    """A bare table's scenario, with the calibrated default market."""
    return Scenario(name=name, generators=table, price=default_price(table))


def _resolve(source: Any) -> Scenario:
    """Turn any accepted source into a scenario (validated, not yet checked as a whole)."""
    if source is None:
        source = "seed"
    if isinstance(source, Scenario):
        return source
    if isinstance(source, ScenarioBody):
        return _from_body(source, None)
    if isinstance(source, pd.DataFrame):
        return _table_scenario("custom", read_table(source))
    if _is_case(source):
        return _from_case(read_case(source))
    if isinstance(source, Mapping):
        return _from_body(validated(ScenarioBody, source), None)
    if isinstance(source, (str, Path)):
        text = str(source)
        if isinstance(source, str) and text in shipped_scenarios():
            path = data_path(f"{text}.json")
        else:
            path = Path(source)
            if not path.is_file():
                raise ScenarioError(
                    f"no shipped scenario or file named {text!r}; shipped: "
                    f"{', '.join(shipped_scenarios() + grid_case_names())}",
                    field="scenario",
                )
        if path.suffix.lower() == ".json":
            body = read_json_file(path, ScenarioError)
            if isinstance(body, list):  # a table as JSON records
                return _table_scenario(path.stem, read_table(body))
            return _from_body(validated(ScenarioFile, body), path.parent)
        return _table_scenario(path.stem, read_table(path))
    raise ScenarioError(f"cannot load a scenario from {type(source).__name__}", field="scenario")
