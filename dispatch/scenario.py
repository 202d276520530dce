"""Scenarios: a generator table (or a formation), the market, plant, graph,
controller and simulation settings, and the shipped cases.

A scenario file is JSON that maps one-to-one onto the HTTP body of
``POST /v1/simulations``::

    {"name": ..., "generators": [rows] | "table.csv", "market": {"p0", "a"},
     "plant": {...}, "graph": {...}, "controller": {...} | null,
     "simulation": {"horizon_s", "samples"}, "demand_mw": {name: MW}}

In a file, ``"generators"`` may name a CSV table beside it; ``"demand_mw"``
overrides single units' demand. :meth:`Scenario.to_dict` gives the expanded
body. The shipped cases live in ``data/`` (installed as ``dispatch/_data``).
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dispatch.control.builders import from_spec
from dispatch.control.loop import agent_channels, integrator_channels
from dispatch.control.rule import Channels, Gains
from dispatch.errors import DispatchError, GainError, ScenarioError
from dispatch.io.data import data_path, shipped_scenarios
from dispatch.market.cournot import DEFAULT_A, DEFAULT_P0, CournotPrice, Market, market_from_table
from dispatch.market.game import dispatch_game, formation_game
from dispatch.model.agent import AgentBatch, wrap_table
from dispatch.model.table import COLUMN_NAMES, read_table, validate_table

__all__ = [
    "FormationSpec",
    "PlantOptions",
    "Scenario",
    "SimulationOptions",
    "data_path",
    "load_scenario",
    "shipped_scenarios",
]

KINDS = ("dispatch", "formation")
# Wrapping 2·10^4 units costs about 40 ms; beyond, plants are checked when simulated.
LOAD_CHECK_MAX_UNITS = 20_000


@dataclass(frozen=True)
class PlantOptions:
    """How each unit's turbine-governor-generator model is built.

    Attributes
    ----------
    model : str
        Plant family (``"turbine-governor"``; see :mod:`dispatch.model.plant`).
    s_base_mva : float
        Power base converting MW to per unit in the swing equation.
    w0_rad_s : float
        Synchronous speed in rad/s (2π·50 by default).
    load_reference_motor : bool
        Whether the load reference is driven by an integrating motor
        (``du/dt = v``), adding one integrator: r = 3 for the seed's units.
    """

    model: str = "turbine-governor"
    s_base_mva: float = 100.0
    w0_rad_s: float = 2 * math.pi * 50
    load_reference_motor: bool = True

    def __post_init__(self) -> None:
        for name in ("s_base_mva", "w0_rad_s"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ScenarioError(f"{value!r} must be a finite number > 0", field=f"plant.{name}")


@dataclass(frozen=True)
class SimulationOptions:
    """Horizon and output sampling of a simulation (None: chosen automatically)."""

    horizon_s: float | None = None
    samples: int | None = None

    def __post_init__(self) -> None:
        h = self.horizon_s
        if h is not None and (not isinstance(h, (int, float)) or not math.isfinite(h) or h <= 0):
            raise ScenarioError(f"{h!r} must be a finite number > 0", field="simulation.horizon_s")
        n = self.samples
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 2):
            raise ScenarioError(f"{n!r} must be an integer >= 2", field="simulation.samples")


@dataclass(frozen=True)
class FormationSpec:
    """The formation game of Sec. V.A: N agents in R^n.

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
    def from_dict(cls, body: Mapping[str, Any]) -> FormationSpec:
        """The formation of a scenario body's ``"formation"`` section.

        Parameters
        ----------
        body : mapping
            ``agents``, ``landmarks``, ``offsets`` and ``y0`` (N rows of n
            numbers each), ``beta`` and ``box`` ``[low, high]``.

        Returns
        -------
        FormationSpec

        Raises
        ------
        ScenarioError
            A key is missing, an array is malformed or not finite, the
            dimensions differ, or the box is empty.
        """
        try:
            agents = tuple(str(a) for a in body["agents"])
            arrays = {k: np.asarray(body[k], dtype=float) for k in ("landmarks", "offsets", "y0")}
            beta = float(body["beta"])
            box = (float(body["box"][0]), float(body["box"][1]))
        except KeyError as exc:
            raise ScenarioError(f"missing key {exc.args[0]!r}", field="formation") from exc
        except (TypeError, ValueError, IndexError) as exc:
            raise ScenarioError(f"malformed formation: {exc}", field="formation") from exc
        N = len(agents)
        for key, arr in arrays.items():
            if arr.ndim != 2 or arr.shape[0] != N or not np.all(np.isfinite(arr)):
                raise ScenarioError(
                    f"needs {N} finite rows of equal length, got shape {arr.shape}",
                    field=f"formation.{key}",
                )
        if len({a.shape[1] for a in arrays.values()}) != 1:
            raise ScenarioError("landmarks, offsets and y0 differ in dimension", field="formation")
        if not box[0] < box[1]:
            raise ScenarioError(f"box {box} is empty", field="formation.box")
        return cls(agents, arrays["landmarks"], arrays["offsets"], beta, box, arrays["y0"])

    def to_dict(self) -> dict[str, Any]:
        """The ``"formation"`` section of a scenario body (inverse of :meth:`from_dict`).

        Examples
        --------
        >>> spec = load_scenario("formation").formation
        >>> FormationSpec.from_dict(spec.to_dict()).agents == spec.agents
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
    """One case: the players, the market, the dynamics and the run settings.

    Build it with :func:`load_scenario`; derive variants with :meth:`replace`.

    Attributes
    ----------
    name, description : str
    kind : {"dispatch", "formation"}
    generators : pandas.DataFrame or None
        The validated generator table (dispatch scenarios).
    market : CournotPrice
        ``p0`` ($/MWh) and ``a`` ($/MWh per MW).
    plant : PlantOptions
    graph : dict or None
        ``{"builder": "ring-plus-skip" | "directed-ring" | "complete" | "path" |
        "random-hamiltonian-cycles", ...}`` or ``{"edges": [[i, j, w], ...]}``
        (``w_ij``: node i receives from node j); None: the default graph.
    controller : dict or None
        Gains ``{"order", "k", "alpha", "epsilon", "estimator"}``; None:
        chosen automatically from the stability report.
    simulation : SimulationOptions
    formation : FormationSpec or None
    """

    name: str = "custom"
    description: str = ""
    kind: str = "dispatch"
    generators: pd.DataFrame | None = None
    market: CournotPrice = field(default_factory=CournotPrice)
    plant: PlantOptions = field(default_factory=PlantOptions)
    graph: dict[str, Any] | None = None
    controller: dict[str, Any] | None = None
    simulation: SimulationOptions = field(default_factory=SimulationOptions)
    formation: FormationSpec | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The players' names."""
        if self.kind == "formation":
            assert self.formation is not None
            return self.formation.agents
        assert self.generators is not None
        return tuple(self.generators.index)

    @property
    def n_players(self) -> int:
        return len(self.names)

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

    def agents(self) -> AgentBatch:
        """Every unit's plant, wrapped as a multi-integrator agent (cached by content).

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
            self.generators, p.model, p.s_base_mva, p.w0_rad_s, int(p.load_reference_motor)
        )

    def channels(self, order: int | None = None, plant: str = "physical") -> Channels:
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
        return agent_channels(self.agents(), self.generators["d"].to_numpy(float), plant)

    def market_model(self) -> Market:
        """The quadratic-cost Cournot market of the generator table.

        Examples
        --------
        >>> load_scenario().market_model().price
        CournotPrice(p0=80.0, a=0.1)
        """
        if self.generators is None:
            raise ScenarioError("a formation scenario has no market", field="market")
        return market_from_table(self.generators, self.market.p0, self.market.a)

    def digraph(self) -> Any:
        """The communication digraph (:class:`dispatch.control.graph.Digraph`), checked.

        Examples
        --------
        >>> load_scenario().digraph()
        Digraph(n_nodes=6, n_edges=12)
        """
        return from_spec(self.graph, self.names)

    def game(self) -> Any:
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
        return dispatch_game(self.market_model(), t["p_min"], t["p_max"], t["d"])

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
            body["generators"] = [
                {k: (v if k == "name" else float(v)) for k, v in row.items()}
                for row in self.generators[list(COLUMN_NAMES)].to_dict(orient="records")
            ]
            body["market"] = {"p0": self.market.p0, "a": self.market.a}
            body["plant"] = {
                "model": self.plant.model,
                "s_base_mva": self.plant.s_base_mva,
                "w0_rad_s": self.plant.w0_rad_s,
                "load_reference_motor": self.plant.load_reference_motor,
            }
        if self.formation is not None:
            body["formation"] = self.formation.to_dict()
        body["graph"] = self.graph
        body["controller"] = self.controller
        body["simulation"] = {
            "horizon_s": self.simulation.horizon_s,
            "samples": self.simulation.samples,
        }
        return body


def _section(body: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = body.get(key)
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ScenarioError("must be an object", field=key)
    return dict(value)


def _from_body(body: Mapping[str, Any], base_dir: Path | None) -> Scenario:
    if not isinstance(body, Mapping):
        raise ScenarioError("a scenario must be a JSON object", field="scenario")
    known = {
        "name", "description", "kind", "generators", "market", "plant", "graph",
        "controller", "simulation", "formation", "demand_mw",
    }  # fmt: skip
    unknown = sorted(set(body) - known)
    if unknown:
        raise ScenarioError(
            f"unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}",
            field=unknown[0],
        )
    kind = body.get("kind", "dispatch")
    if kind not in KINDS:
        raise ScenarioError(f"unknown kind {kind!r}; use one of {KINDS}", field="kind")
    generators = None
    formation = None
    if kind == "dispatch":
        source = body.get("generators")
        if source is None:
            raise ScenarioError("a dispatch scenario needs a generator table", field="generators")
        if isinstance(source, str):
            if base_dir is None:
                raise ScenarioError("must be a list of generator records", field="generators")
            generators = read_table(base_dir / source)
        else:
            generators = read_table(source)
        overrides = _section(body, "demand_mw")
        for unit, value in overrides.items():
            if unit not in generators.index:
                raise ScenarioError("no such generator", field="demand_mw", generator=str(unit))
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ScenarioError(
                    f"{value!r} is not a number (MW)", field="demand_mw", generator=str(unit)
                )
            generators.loc[unit, "d"] = float(value)
        if overrides:
            generators = validate_table(generators)
    else:
        formation = FormationSpec.from_dict(_section(body, "formation"))
    market = _section(body, "market")
    plant = _section(body, "plant")
    sim = _section(body, "simulation")
    for section, values, allowed in (
        ("market", market, {"p0", "a"}),
        ("plant", plant, {"model", "s_base_mva", "w0_rad_s", "load_reference_motor"}),
        ("simulation", sim, {"horizon_s", "samples"}),
    ):
        extra = sorted(set(values) - allowed)
        if extra:
            raise ScenarioError(
                f"unknown key {extra[0]!r}; known: {', '.join(sorted(allowed))}",
                field=f"{section}.{extra[0]}",
            )
    coefficients = {}
    for key, default in (("p0", DEFAULT_P0), ("a", DEFAULT_A)):
        value = market.get(key, default)
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ScenarioError(f"{value!r} is not a number", field=f"market.{key}")
        coefficients[key] = float(value)
    try:
        price = CournotPrice(coefficients["p0"], coefficients["a"])
    except DispatchError as exc:  # a out of range, or a non-finite value: keep its field
        raise ScenarioError(exc.reason, field=exc.field) from exc
    graph = body.get("graph")
    if graph is not None and not isinstance(graph, Mapping):
        raise ScenarioError("must be an object or null", field="graph")
    controller = body.get("controller")
    if controller is not None and not isinstance(controller, Mapping):
        raise ScenarioError("must be an object or null", field="controller")
    scenario = Scenario(
        name=str(body.get("name", "custom")),
        description=str(body.get("description", "")),
        kind=kind,
        generators=generators,
        market=price,
        plant=PlantOptions(**plant),
        graph=None if graph is None else dict(graph),
        controller=None if controller is None else dict(controller),
        simulation=SimulationOptions(**sim),
        formation=formation,
    )
    _check_sections(scenario)
    return scenario


def _check_sections(scenario: Scenario) -> None:
    """Validate graph, plants and controller now, so that errors surface at load time.

    Wrapping the plants checks their zero dynamics (a non-minimum-phase unit is
    refused here) and gives the order r that a given controller must match. Tables
    beyond ``LOAD_CHECK_MAX_UNITS`` units, which only large studies build, are
    wrapped (and so checked) when simulated, keeping their equilibrium fast.
    """
    scenario.digraph()
    order = None
    if scenario.kind == "dispatch" and (
        scenario.n_players <= LOAD_CHECK_MAX_UNITS or scenario.controller is not None
    ):
        order = scenario.agents().order
    if scenario.controller is not None:
        gains = Gains.from_dict(scenario.controller, n_players=scenario.n_players)
        if order is not None and gains.order != order:
            motor = "with" if scenario.plant.load_reference_motor else "without"
            raise GainError(
                f"the units' models have order r = {order} ({scenario.plant.model} "
                f"{motor} the load-reference motor) but the controller asks for "
                f"order {gains.order}",
                field="controller.order",
            )


OVERRIDES = {
    "p0": ("market", "p0"),
    "a": ("market", "a"),
    "horizon_s": ("simulation", "horizon_s"),
    "horizon": ("simulation", "horizon_s"),
    "samples": ("simulation", "samples"),
    "s_base_mva": ("plant", "s_base_mva"),
    "w0_rad_s": ("plant", "w0_rad_s"),
    "model": ("plant", "model"),
    "load_reference_motor": ("plant", "load_reference_motor"),
    "graph": (None, "graph"),
    "controller": (None, "controller"),
    "name": (None, "name"),
    "demand_mw": (None, "demand_mw"),
}


def load_scenario(source: Any = None, **overrides: Any) -> Scenario:
    """Load a scenario: a shipped case, a file, a table, or a JSON body.

    Parameters
    ----------
    source : None, str, path, pandas.DataFrame, dict or Scenario
        None or ``"seed"``: Table 1 of the paper as printed (d_5 = 33 MW);
        ``"seed-text-demand"``: the demand of the paper's text (d_5 = 23 MW);
        ``"formation"``: Sec. V.A. A path to a scenario ``.json`` or a generator
        table (``.csv``, or ``.json`` records); a DataFrame with the table's
        columns; a dict in the scenario body format. A bare table gets the
        default market (p0 = 80 $/MWh, a = 0.1 $/MWh per MW: assumed values,
        the paper gives none), the default graph and automatic gains.
    **overrides
        ``p0``, ``a``, ``horizon_s`` (or ``horizon``), ``samples``, ``s_base_mva``,
        ``w0_rad_s``, ``model``, ``load_reference_motor``, ``graph``,
        ``controller``, ``name``, ``demand_mw``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError, TableError
        An unknown name or key, an unreadable file, a bad value.

    Examples
    --------
    >>> s = load_scenario()
    >>> s.name, s.n_players, s.market.p0
    ('seed', 6, 80.0)
    >>> load_scenario("seed", a=0.2).market.a
    0.2
    """
    unknown = sorted(set(overrides) - set(OVERRIDES))
    if unknown:
        raise ScenarioError(
            f"unknown override {unknown[0]!r}; known: {', '.join(sorted(OVERRIDES))}",
            field=unknown[0],
        )
    body, base_dir = _resolve(source)
    if overrides:
        body = json.loads(json.dumps(body, default=_jsonable))
        for key, value in overrides.items():
            if value is None and key not in {"graph", "controller"}:
                continue
            section, name = OVERRIDES[key]
            if section is None:
                body[name] = value
            else:
                body.setdefault(section, {})
                if body[section] is None:
                    body[section] = {}
                body[section][name] = value
    return _from_body(body, base_dir)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _resolve(source: Any) -> tuple[dict[str, Any], Path | None]:
    """Turn any accepted source into a scenario body and the folder its files are in."""
    if source is None:
        source = "seed"
    if isinstance(source, Scenario):
        return source.to_dict(), None
    if isinstance(source, pd.DataFrame):
        table = read_table(source)
        return Scenario(name="custom", generators=table).to_dict(), None
    if isinstance(source, Mapping):
        return dict(source), None
    if isinstance(source, (str, Path)):
        text = str(source)
        if isinstance(source, str) and text in shipped_scenarios():
            path = data_path(f"{text}.json")
        else:
            path = Path(source)
            if not path.is_file():
                raise ScenarioError(
                    f"no shipped scenario or file named {text!r}; shipped: "
                    f"{', '.join(shipped_scenarios())}",
                    field="scenario",
                )
        if path.suffix.lower() == ".json":
            try:
                body = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise ScenarioError(
                    f"cannot parse JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
                    field=str(path),
                ) from exc
            if isinstance(body, list):  # a table as JSON records
                table = read_table(body)
                return Scenario(name=path.stem, generators=table).to_dict(), None
            return body, path.parent
        table = read_table(path)
        return Scenario(name=path.stem, generators=table).to_dict(), None
    raise ScenarioError(f"cannot load a scenario from {type(source).__name__}", field="scenario")


