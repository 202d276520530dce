"""Tests of dispatch.scenario: shipped cases, sources, overrides, errors, round trips."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pandas as pd
import pytest

import dispatch
from dispatch.errors import GainError, GraphError, ScenarioError, TableError
from dispatch.model.table import read_table
from dispatch.scenario import (
    OVERRIDES,
    PlantOptions,
    Scenario,
    SimulationOptions,
    data_path,
    load_scenario,
    shipped_scenarios,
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
    assert left.market == right.market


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
    assert s.market.p0 == 80.0 and s.market.a == 0.1
    assert s.plant == PlantOptions()
    assert s.plant.w0_rad_s == pytest.approx(2 * math.pi * 50)
    assert s.graph == {"builder": "ring-plus-skip"}
    assert s.controller["order"] == 3 and s.controller["k"] == [3.0, 3.0]
    assert s.controller["alpha"] == 1.0 and s.controller["epsilon"] == 0.1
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
    assert s.market.p0 == 90.0 and s.market.a == 0.1  # a keeps its default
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
    assert (s.market.p0, s.market.a) == (70.0, 0.2)
    pd.testing.assert_frame_equal(s.generators, load_scenario().generators)


def test_scenario_source_passes_through() -> None:
    s = load_scenario("seed-text-demand")
    assert_same_case(load_scenario(s), s)


# --------------------------------------------------------------------------- #
# keyword overrides


def test_market_overrides() -> None:
    s = load_scenario("seed", p0=95.0, a=0.25)
    assert (s.market.p0, s.market.a) == (95.0, 0.25)
    pd.testing.assert_frame_equal(s.generators, load_scenario().generators)
    assert load_scenario(a=0.0).market.a == 0.0


@pytest.mark.parametrize("key", ["horizon", "horizon_s"])
def test_horizon_override(key: str) -> None:
    assert load_scenario(**{key: 12.5}).simulation.horizon_s == 12.5


def test_overrides_apply_to_every_source(tmp_path) -> None:
    path = tmp_path / "t.csv"
    shutil.copy(data_path("seed_table.csv"), path)
    frame = load_scenario().generators
    for source in (None, "seed-text-demand", path, frame, load_scenario()):
        assert load_scenario(source, p0=60.0).market.p0 == 60.0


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
    assert load_scenario(p0=None, a=None).market == load_scenario().market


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
