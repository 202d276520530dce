"""Tests of dispatch.scenario and dispatch.schema: shipped cases, sources, overrides, errors,
round trips, and the schema against an independent JSON Schema validator."""

from __future__ import annotations

import json
import math
import shutil

import jsonschema
import numpy as np
import pandas as pd
import pytest

import dispatch
from dispatch.control import builders
from dispatch.control.rule import Gains
from dispatch.errors import DispatchError, GainError, GraphError, ScenarioError, TableError
from dispatch.model.table import COLUMN_NAMES, ExtraColumnsWarning, read_table
from dispatch.scenario import (
    OVERRIDES,
    PlantOptions,
    Scenario,
    SimulationOptions,
    data_path,
    load_scenario,
    shipped_scenarios,
)
from dispatch.schema import (
    BUILDER_OPTIONS,
    GraphSection,
    ScenarioBody,
    ScenarioFile,
    validated,
)


@pytest.fixture
def seed_records() -> list[dict]:
    return pd.read_csv(data_path("seed_table.csv"), comment="#").to_dict(orient="records")


@pytest.fixture
def scenario_dir(tmp_path):
    """A folder with a copy of the seed's table, for scenario files that name it."""
    shutil.copy(data_path("seed_table.csv"), tmp_path / "units.csv")
    return tmp_path


def write_json(path, body) -> str:
    path.write_text(json.dumps(body))
    return str(path)


def assert_same_case(left: Scenario, right: Scenario) -> None:
    pd.testing.assert_frame_equal(left.generators, right.generators)
    assert left.price == right.price


# --------------------------------------------------------------------------- #
# the data loader and the shipped cases


def test_data_path_finds_the_shipped_files() -> None:
    base = data_path()
    assert base.is_dir()
    for name in ("seed_table.csv", "seed.json", "seed-text-demand.json", "formation.json"):
        assert data_path(name).is_file()
        assert data_path(name).parent == base
    assert shipped_scenarios() == ["formation", "seed", "seed-text-demand"]


@pytest.mark.parametrize("source", [None, "seed"])
def test_seed_is_table_1_as_printed(source) -> None:
    s = load_scenario(source)
    assert isinstance(s, Scenario)
    assert (s.name, s.kind, s.n_players) == ("seed", "dispatch", 6)
    assert s.names == ("G1", "G2", "G3", "G4", "G5", "G6")
    pd.testing.assert_frame_equal(s.generators, read_table(data_path("seed_table.csv")))
    assert s.generators.loc["G5", "d"] == 33.0
    assert s.price.p0 == 80.0 and s.price.a == 0.1
    assert s.plant == PlantOptions()
    assert s.plant.w0_rad_s == pytest.approx(2 * math.pi * 50)
    assert s.graph == {"builder": "ring-plus-skip"}
    assert s.controller["order"] == 3 and s.controller["k"] == [3.0, 3.0]
    assert s.controller["consensus_gain"] == 1.0 and s.controller["epsilon"] == 0.1
    assert s.controller["estimator"] == "transpose"
    assert "assumed" in s.description


def test_seed_text_demand_differs_only_in_d5() -> None:
    seed = load_scenario("seed").generators
    text = load_scenario("seed-text-demand").generators
    assert text["d"].tolist() == [30.0, 45.0, 28.0, 40.0, 23.0, 25.0]
    pd.testing.assert_frame_equal(text.drop(columns="d"), seed.drop(columns="d"))


def test_formation_scenario() -> None:
    s = load_scenario("formation")
    assert s.kind == "formation" and s.generators is None
    f = s.formation
    assert f.agents == ("A1", "A2", "A3", "A4", "A5")
    np.testing.assert_array_equal(f.landmarks, np.tile([1.0, 2.0], (5, 1)))
    angles = 2 * np.pi * np.arange(5) / 5
    np.testing.assert_allclose(
        f.offsets, 5 * np.column_stack([np.cos(angles), np.sin(angles)]), atol=1e-11
    )
    assert f.beta == 5.0 and f.box == (-10.0, 10.0)
    assert s.controller["order"] == 2
    with pytest.raises(ScenarioError):
        s.market_model()


# --------------------------------------------------------------------------- #
# other sources


def test_path_to_a_csv_table(tmp_path) -> None:
    path = tmp_path / "mine.csv"
    shutil.copy(data_path("seed_table.csv"), path)
    for source in (path, str(path)):
        s = load_scenario(source)
        assert s.name == "mine"
        assert_same_case(s, load_scenario())
        assert s.graph is None and s.controller is None  # defaults for what a table leaves out


def test_path_to_json_records(tmp_path, seed_records) -> None:
    s = load_scenario(write_json(tmp_path / "records.json", seed_records))
    assert s.name == "records"
    assert_same_case(s, load_scenario())


def test_path_to_a_scenario_file_naming_a_csv_beside_it(scenario_dir) -> None:
    body = {
        "name": "mine",
        "generators": "units.csv",
        "market": {"p0": 90.0},
        "demand_mw": {"G5": 23.0},
        "simulation": {"horizon_s": 50.0},
    }
    s = load_scenario(write_json(scenario_dir / "case.json", body))
    assert s.name == "mine"
    assert s.price.p0 == 90.0 and s.price.a == 0.1  # a keeps its default
    assert s.generators.loc["G5", "d"] == 23.0
    assert s.simulation == SimulationOptions(horizon_s=50.0, samples=None)
    pd.testing.assert_frame_equal(s.generators, load_scenario("seed-text-demand").generators)


def test_dataframe_source() -> None:
    frame = pd.read_csv(data_path("seed_table.csv"), comment="#")
    s = load_scenario(frame)
    assert s.name == "custom"
    assert_same_case(s, load_scenario())


def test_dict_source(seed_records) -> None:
    s = load_scenario({"name": "body", "generators": seed_records, "market": {"p0": 70, "a": 0.2}})
    assert s.name == "body"
    assert (s.price.p0, s.price.a) == (70.0, 0.2)
    pd.testing.assert_frame_equal(s.generators, load_scenario().generators)


def test_scenario_source_passes_through() -> None:
    s = load_scenario("seed-text-demand")
    assert_same_case(load_scenario(s), s)


# --------------------------------------------------------------------------- #
# keyword overrides


def test_market_overrides() -> None:
    s = load_scenario("seed", p0=95.0, a=0.25)
    assert (s.price.p0, s.price.a) == (95.0, 0.25)
    pd.testing.assert_frame_equal(s.generators, load_scenario().generators)
    assert load_scenario(a=0.0).price.a == 0.0


@pytest.mark.parametrize("key", ["horizon", "horizon_s"])
def test_horizon_override(key: str) -> None:
    assert load_scenario(**{key: 12.5}).simulation.horizon_s == 12.5


def test_overrides_apply_to_every_source(tmp_path) -> None:
    path = tmp_path / "t.csv"
    shutil.copy(data_path("seed_table.csv"), path)
    frame = load_scenario().generators
    for source in (None, "seed-text-demand", path, frame, load_scenario()):
        assert load_scenario(source, p0=60.0).price.p0 == 60.0


def test_demand_override() -> None:
    s = load_scenario(demand_mw={"G5": 23.0})
    pd.testing.assert_frame_equal(s.generators, load_scenario("seed-text-demand").generators)


def test_other_overrides() -> None:
    s = load_scenario(
        samples=11, s_base_mva=200.0, name="x", graph={"builder": "complete"}, controller=None
    )
    assert s.simulation.samples == 11
    assert s.plant.s_base_mva == 200.0
    assert s.name == "x"
    assert s.graph == {"builder": "complete"}
    assert s.controller is None


def test_none_overrides_are_ignored() -> None:
    assert load_scenario(p0=None, a=None).price == load_scenario().price


# --------------------------------------------------------------------------- #
# errors name the field


def test_unknown_name() -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario("seeds")
    assert exc.value.field == "scenario"
    assert "seeds" in str(exc.value) and "seed-text-demand" in str(exc.value)


def test_unknown_override() -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario(price=3.0)
    assert exc.value.field == "price"
    assert all(k in str(exc.value) for k in OVERRIDES)


def test_unknown_top_level_key(seed_records) -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario({"generators": seed_records, "gains": {}})
    assert exc.value.field == "gains"


@pytest.mark.parametrize(
    ("section", "key"), [("market", "slope"), ("plant", "inertia"), ("simulation", "dt")]
)
def test_unknown_section_key(seed_records, section: str, key: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario({"generators": seed_records, section: {key: 1.0}})
    assert exc.value.field == f"{section}.{key}"


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"a": -0.1}, "market.a"),
        ({"a": math.inf}, "market.a"),
        ({"a": "steep"}, "market.a"),
        ({"a": True}, "market.a"),
        ({"p0": math.nan}, "market.p0"),
        ({"p0": "80"}, "market.p0"),
        ({"horizon": -1.0}, "simulation.horizon_s"),
        ({"samples": 1}, "simulation.samples"),
        ({"s_base_mva": 0.0}, "plant.s_base_mva"),
        ({"w0_rad_s": math.inf}, "plant.w0_rad_s"),
    ],
)
def test_bad_values_name_their_field(overrides: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario(**overrides)
    assert exc.value.field == field
    assert repr(field) in str(exc.value)


def test_bad_demand_override_names_generator_and_field() -> None:
    with pytest.raises(ScenarioError) as exc:
        load_scenario(demand_mw={"G9": 3.0})
    assert (exc.value.generator, exc.value.field) == ("G9", "demand_mw")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(demand_mw={"G2": "lots"})
    assert (exc.value.generator, exc.value.field) == ("G2", "demand_mw")
    with pytest.raises(TableError) as exc:
        load_scenario(demand_mw={"G2": math.inf})
    assert (exc.value.generator, exc.value.field) == ("G2", "d")


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({}, "generators"),
        ({"kind": "market"}, "kind"),
        ({"generators": "units.csv"}, "generators"),  # a file name needs a file
        ({"generators": [], "market": 80}, "generators"),
        ({"kind": "formation", "formation": {"agents": ["a"]}}, "formation"),
    ],
)
def test_malformed_bodies(body: dict, field: str) -> None:
    with pytest.raises((ScenarioError, TableError)) as exc:
        load_scenario(body)
    assert exc.value.field == field


def test_non_object_sections(seed_records) -> None:
    for key in ("market", "graph", "controller"):
        with pytest.raises(ScenarioError) as exc:
            load_scenario({"generators": seed_records, key: [1, 2]})
        assert exc.value.field == key


def test_unparseable_scenario_file(tmp_path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{"name": "x",\n "generators": [}')
    with pytest.raises(ScenarioError, match="line 2") as exc:
        load_scenario(path)
    assert exc.value.field == str(path)


def test_bad_table_in_a_scenario_file(scenario_dir) -> None:
    text = (scenario_dir / "units.csv").read_text().replace("G4,0.40,", "G4,-0.40,")
    (scenario_dir / "units.csv").write_text(text)
    with pytest.raises(TableError) as exc:
        load_scenario(write_json(scenario_dir / "case.json", {"generators": "units.csv"}))
    assert (exc.value.generator, exc.value.field) == ("G4", "T_m")


@pytest.mark.parametrize(
    ("graph", "field"),
    [({"builder": "star"}, "graph.builder"), ({"edges": [["G1", "G2", 1.0]]}, "graph")],
)
def test_bad_graph_section_fails_at_load(scenario_dir, graph: dict, field: str) -> None:
    path = write_json(scenario_dir / "case.json", {"generators": "units.csv", "graph": graph})
    with pytest.raises(GraphError) as exc:
        load_scenario(path)
    assert exc.value.field == field


@pytest.mark.parametrize(
    ("controller", "field"),
    [
        ({"order": 3, "k": [3.0], "alpha": 1.0, "epsilon": 0.1}, "controller.k"),
        ({"alpha": -1.0}, "controller.alpha"),
        ({"gain": 2.0}, "controller.gain"),
    ],
)
def test_bad_controller_section_fails_at_load(scenario_dir, controller: dict, field: str) -> None:
    path = write_json(
        scenario_dir / "case.json", {"generators": "units.csv", "controller": controller}
    )
    with pytest.raises(GainError) as exc:
        load_scenario(path)
    assert exc.value.field == field


# --------------------------------------------------------------------------- #
# round trips


@pytest.mark.parametrize("name", ["seed", "seed-text-demand"])
def test_to_dict_round_trip(name: str) -> None:
    s = load_scenario(name)
    body = s.to_dict()
    again = load_scenario(json.loads(json.dumps(body)))  # through JSON text
    assert_same_case(again, s)
    assert (again.name, again.plant, again.graph, again.controller, again.simulation) == (
        s.name,
        s.plant,
        s.graph,
        s.controller,
        s.simulation,
    )
    assert again.to_dict() == body


def test_formation_round_trip() -> None:
    s = load_scenario("formation")
    again = load_scenario(s.to_dict())
    assert again.kind == "formation"
    assert again.formation.to_dict() == s.formation.to_dict()
    assert again.controller == s.controller


def test_round_trip_keeps_overrides() -> None:
    s = load_scenario(p0=65.0, a=0.3, demand_mw={"G1": 25.0})
    again = load_scenario(s.to_dict())
    assert_same_case(again, s)
    assert again.generators.loc["G1", "d"] == 25.0


def test_equilibrium_accepts_every_source(tmp_path) -> None:
    path = tmp_path / "t.csv"
    shutil.copy(data_path("seed_table.csv"), path)
    reference = dispatch.equilibrium().dispatch
    for source in ("seed", path, load_scenario().generators, load_scenario().to_dict()):
        np.testing.assert_array_equal(dispatch.equilibrium(source).dispatch, reference)


# --------------------------------------------------------------------------- #
# the schema: one declaration for the library, the files and HTTP


def test_overrides_never_serialise_the_table(monkeypatch) -> None:
    frame = load_scenario().generators
    monkeypatch.setattr(Scenario, "to_dict", lambda self: pytest.fail("to_dict was called"))
    monkeypatch.setattr(json, "dumps", lambda *a, **k: pytest.fail("json.dumps was called"))
    s = load_scenario(frame, p0=85.0, a=0.2, horizon_s=30.0, name="x")
    assert (s.price.p0, s.price.a, s.simulation.horizon_s, s.name) == (85.0, 0.2, 30.0, "x")
    # Overrides of a scenario keep its table as it is: the same object, not a copy.
    base = load_scenario()
    assert load_scenario(base, p0=70.0, samples=11).generators is base.generators


def test_consensus_gain_and_its_alias() -> None:
    for key in ("consensus_gain", "alpha"):
        s = load_scenario(controller={"order": 3, key: 2.5})
        assert s.controller == {"order": 3, "consensus_gain": 2.5}
        assert Gains.from_dict(s.controller).consensus_gain == 2.5
    with pytest.raises(GainError, match="not both") as exc:
        load_scenario(controller={"alpha": 1.0, "consensus_gain": 2.0})
    assert exc.value.field == "controller.alpha"
    # The shipped files use the new name; a file with the old one still loads.
    assert "consensus_gain" in json.loads(data_path("seed.json").read_text())["controller"]


def test_generator_rows_name_their_path_and_unit(seed_records) -> None:
    rows = [dict(r) for r in seed_records]
    rows[3]["H"] = "heavy"
    with pytest.raises(TableError) as exc:
        load_scenario({"generators": rows})
    assert (exc.value.field, exc.value.generator) == ("generators[3].H", "G4")
    assert "'heavy' is not a number" in exc.value.reason
    rows = [dict(r) for r in seed_records]
    del rows[1]["xi"]
    with pytest.raises(TableError) as exc:
        load_scenario({"generators": rows})
    assert (exc.value.field, exc.value.generator) == ("generators[1]", "G2")
    assert "missing key 'xi'" in exc.value.reason
    # Ranges are the table's check, the same for rows, CSV and DataFrames.
    rows = [dict(r) for r in seed_records]
    rows[3]["T_m"] = -0.4
    with pytest.raises(TableError) as exc:
        load_scenario({"generators": rows})
    assert (exc.value.field, exc.value.generator) == ("T_m", "G4")


def test_extra_row_keys_are_ignored_with_a_warning(seed_records) -> None:
    rows = [{**r, "owner": "utility"} for r in seed_records]
    with pytest.warns(ExtraColumnsWarning, match="owner"):
        s = load_scenario({"generators": rows})
    assert list(s.generators.columns) == list(COLUMN_NAMES)


def test_only_a_file_may_name_a_table(scenario_dir) -> None:
    body = {"generators": "units.csv"}
    assert validated(ScenarioFile, body).generators == "units.csv"
    with pytest.raises(ScenarioError) as exc:
        validated(ScenarioBody, body)
    assert exc.value.field == "generators" and "must be a list" in exc.value.reason
    assert load_scenario(write_json(scenario_dir / "case.json", body)).n_players == 6


def test_sections_built_by_hand_raise_named_errors() -> None:
    assert PlantOptions(s_base_mva=200.0) == PlantOptions(s_base_mva=200)
    assert hash(SimulationOptions(samples=5)) == hash(SimulationOptions(samples=5))
    for build, field in (
        (lambda: PlantOptions(s_base_mva=-1.0), "plant.s_base_mva"),
        (lambda: PlantOptions(model="diesel"), "plant.model"),
        (lambda: SimulationOptions(samples=True), "simulation.samples"),
        (lambda: SimulationOptions(horizon_s=1.0, dt=0.1), "simulation.dt"),
    ):
        with pytest.raises(ScenarioError) as exc:
            build()
        assert exc.value.field == field


@pytest.mark.parametrize(
    ("graph", "field"),
    [
        ({"builder": "ring-plus-skip", "cycles": 3}, "graph.cycles"),
        ({"builder": "directed-ring", "weight": 0.0}, "graph.weight"),
        ({"builder": "random-hamiltonian-cycles", "cycles": 0}, "graph.cycles"),
        ({"edges": [["G1", "G2", 1.0]], "weights": [[0.0]]}, "graph.weights"),
        ({"edges": [["G1", 2.5, 1.0]]}, "graph.edges[0][1]"),
        ({"weights": [[0, 1], [1, 0]], "nodes": ["G1", "G2"]}, "graph.nodes"),
        ({}, "graph"),
    ],
)
def test_graph_sections_are_checked_by_the_schema(graph: dict, field: str) -> None:
    with pytest.raises(GraphError) as exc:
        load_scenario(graph=graph)
    assert exc.value.field == field


def test_every_builder_option_is_declared() -> None:
    assert set(BUILDER_OPTIONS) == set(builders.BUILDERS)
    for options in BUILDER_OPTIONS.values():
        assert set(options) <= set(GraphSection.model_fields)
    s = load_scenario(graph={"builder": "random-hamiltonian-cycles", "cycles": 2, "seed": 4})
    assert s.digraph() == builders.random_hamiltonian_cycles(6, 2, 4, nodes=s.names)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"landmarks": [[1.0, 2.0]] * 4}, "formation.landmarks"),
        ({"y0": [[0.0]] * 5}, "formation"),
        ({"box": [3.0, 3.0]}, "formation.box"),
        ({"offsets": [[0.0, "x"]] * 5}, "formation.offsets[0][1]"),
    ],
)
def test_formation_shapes(change: dict, field: str) -> None:
    body = load_scenario("formation").to_dict()
    body["formation"].update(change)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(body)
    assert exc.value.field == field


@pytest.mark.parametrize(("agent", "field"), [("A1", "graph.nodes"), ("", "graph.nodes[1]")])
def test_formation_agents_checked_at_load_with_the_default_graph(agent: str, field: str) -> None:
    # No graph section: the default graph, built at load, still refuses the names.
    body = load_scenario("formation").to_dict()
    body.pop("graph", None)
    body["formation"]["agents"][1] = agent
    with pytest.raises(GraphError) as exc:
        load_scenario(body)
    assert exc.value.field == field


def test_bare_table_loads_without_building_its_default_graph(monkeypatch) -> None:
    # Its names are checked unique by the table: the graph waits for a simulation.
    table = load_scenario().generators
    monkeypatch.setattr(Scenario, "digraph", lambda self: pytest.fail("graph built at load"))
    assert load_scenario(table).graph is None


GOOD_CHANGES = [
    {"market": {"a": 0.0}},
    {"controller": {"k": 5}},
    {"controller": None, "graph": {"builder": "complete"}},
    {"simulation": {"horizon_s": 12.5, "samples": 3}},
]
BAD_CHANGES = [
    {"market": {"a": -1}},
    {"market": {"p0": "80"}},
    {"controller": {"k": [3, -1]}},
    {"controller": {"order": 1}},
    {"kind": "market"},
    {"plant": {"model": "diesel"}},
    {"colour": "red"},
    {"simulation": {"samples": 1}},
    {"graph": {"builder": "star"}},
    {"description": 5},
]


@pytest.mark.parametrize("name", ["seed", "formation"])
def test_the_json_schema_agrees_with_the_loader(name: str) -> None:
    # An independent validator (jsonschema) reads the published JSON Schema; a body
    # passes it exactly when load_scenario takes it.
    validator = jsonschema.Draft202012Validator(ScenarioBody.model_json_schema())
    base = json.loads(json.dumps(load_scenario(name).to_dict()))
    validator.validate(base)
    for change in GOOD_CHANGES:
        body = {**base, **change}
        validator.validate(body)
        load_scenario(body)
    for change in BAD_CHANGES:
        body = {**base, **change}
        assert not validator.is_valid(body), change
        with pytest.raises(DispatchError):
            load_scenario(body)
    if name == "seed":
        body = json.loads(json.dumps(base))
        body["generators"][3]["T_m"] = -0.4  # the table's ranges are in the schema too
        assert not validator.is_valid(body)
        with pytest.raises(TableError):
            load_scenario(body)
