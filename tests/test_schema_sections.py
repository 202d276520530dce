"""Each fact of a scenario declared once: the gains, and the sections built on them."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import dispatch
from dispatch.control.rule import Gains
from dispatch.control.section import GAIN_DEFAULTS, GAIN_NAMES, ControllerSection
from dispatch.errors import ModelError, ScenarioError
from dispatch.model.plant import FAMILY_SPECS
from dispatch.schema import ScenarioBody


def test_gains_are_the_controller_section() -> None:
    assert [f.name for f in dataclasses.fields(Gains)] == list(GAIN_NAMES)
    assert list(GAIN_DEFAULTS) == list(GAIN_NAMES) == list(ControllerSection.model_fields)
    # the dataclass's defaults are the section's, resolved
    assert dataclasses.asdict(Gains()) == ControllerSection().resolved()
    assert list(Gains().to_dict()) == list(GAIN_NAMES)
    assert Gains.from_dict(Gains(order=4, k=(2.0, 3.0, 4.0)).to_dict()).k == (2.0, 3.0, 4.0)


def test_every_gain_documents_its_default_in_the_json_schema() -> None:
    spec = ScenarioBody.model_json_schema()
    props = spec["$defs"]["ControllerSection"]["properties"]
    assert set(props) == set(GAIN_NAMES)
    for name in GAIN_NAMES:
        assert props[name]["x-default"] == GAIN_DEFAULTS[name]
        assert "Default:" in props[name]["description"]


def test_automatic_gains_leave_the_rest_at_the_section_defaults() -> None:
    scenario = dispatch.load_scenario("seed", controller=None)  # the seed's file sets gains
    report = dispatch.stability_report(scenario)
    g = report.gains
    for name in ("estimator", "output", "normalization"):
        assert getattr(g, name) == GAIN_DEFAULTS[name]


# ------------------------------------------------------------------ plant-family options
def test_reheat_options_are_set_from_a_body_and_reach_the_plants() -> None:
    import control  # python-control: the zeros of the per-row model, computed apart

    from dispatch.model.plant import reheat_turbine

    s = dispatch.load_scenario("seed", model="reheat", F_hp=0.4, T_rh=5.0)
    body = json.loads(json.dumps(s.to_dict()))
    assert body["plant"] == {**body["plant"], "model": "reheat", "F_hp": 0.4, "T_rh": 5.0}
    assert "T_w" not in body["plant"]
    again = dispatch.load_scenario(body)
    assert again.plant == s.plant
    # the zero of the reheater, -1/(F_hp T_rh), is a zero of every wrapped unit's dynamics
    zeros = np.asarray(again.agents().zero_dynamics_eigenvalues)
    np.testing.assert_allclose(zeros[:, 1].real, -1.0 / (0.4 * 5.0), rtol=1e-12)
    row = s.generators.iloc[0]
    plant = reheat_turbine(row, F_hp=0.4, T_rh=5.0)
    u_to_p = control.ss(plant.A, plant.B.reshape(-1, 1), plant.C.reshape(1, -1), 0.0)
    assert np.min(np.abs(control.zeros(u_to_p) + 1.0 / (0.4 * 5.0))) < 1e-9
    # the wrapped unit is that plant plus the load-reference motor (its last state)
    np.testing.assert_array_equal(again.agents().A[0][:4, :4], plant.A)
    # and the default reheater differs: the option is not ignored
    default = np.asarray(
        dispatch.load_scenario("seed", model="reheat").agents().zero_dynamics_eigenvalues
    )
    np.testing.assert_allclose(default[:, 1].real, -1.0 / (0.3 * 7.0), rtol=1e-12)


def test_a_reheat_scenario_simulates_to_its_equilibrium() -> None:
    s = dispatch.load_scenario("seed", model="reheat", F_hp=0.4, T_rh=5.0)
    r = dispatch.simulate(s, horizon_s=200.0, samples=201)
    assert r.converged
    gap = (r.final_dispatch - r.equilibrium.dispatch).abs().max()
    assert gap < 1e-6  # MW
    total = r.final_dispatch.sum()
    assert abs(total - s.generators["d"].sum()) < 1e-6  # MW: balance recomputed
    # each state's column carries the unit the family declares (P_ch had none)
    assert {"P_ch_mw", "P_rh_mw", "X_e_mw", "omega_rad_s", "u_mw"} <= set(r.trajectories.columns)


def test_every_family_declares_a_unit_for_each_state() -> None:
    for spec in FAMILY_SPECS.values():
        assert len(spec.state_units) == len(spec.states) > 0
        assert all(u in ("MW", "rad/s") for u in spec.state_units)


def test_hydro_option_is_set_and_the_unit_refused_as_documented() -> None:
    with pytest.raises(ModelError, match=r"non-minimum-phase: transmission zero at \+0.25 1/s"):
        dispatch.load_scenario("seed", model="hydro", T_w=4.0)  # the penstock zero at 1/T_w


@pytest.mark.parametrize(
    ("changes", "field", "reason"),
    [
        ({"model": "reheat", "T_w": 1.0}, "plant.T_w", "not an option of the 'reheat' family"),
        ({"model": "turbine-governor", "F_hp": 0.5}, "plant.F_hp", "its options: none"),
        ({"model": "reheat", "F_hp": 1.5}, "plant.F_hp", "F_hp = 1.5 must be <= 1"),
        ({"model": "reheat", "T_rh": 0.0}, "plant.T_rh", "T_rh = 0 must be > 0"),
        ({"model": "hydro", "T_w": "2"}, "plant.T_w", "is not a number"),
    ],
)
def test_bad_family_options_name_the_field(changes, field, reason) -> None:
    body = json.loads(json.dumps(dispatch.load_scenario("seed").to_dict()))
    body["plant"].update(changes)
    with pytest.raises(ScenarioError, match=reason) as info:
        dispatch.load_scenario(body)
    assert info.value.field == field


def test_family_options_are_documented_from_their_declaration() -> None:
    spec = ScenarioBody.model_json_schema()
    props = spec["$defs"]["PlantOptions"]["properties"]
    for family in FAMILY_SPECS.values():
        for opt in family.options:
            assert props[opt.name]["x-default"] == opt.default
            assert props[opt.name]["x-families"] == [family.name]
            assert opt.valid_range in props[opt.name]["description"]


# ------------------------------------------------------------------ the stored run record
def test_the_run_payload_fills_every_result_field_of_the_public_run() -> None:
    """The service stores simulation_payload and answers SimulationPublic: one set of keys."""
    from api.results import simulation_payload
    from api.schemas import SimulationBase, SimulationPublic

    payload = simulation_payload(dispatch.simulate(horizon_s=5.0, samples=6))
    record_side = set(SimulationBase.model_fields) | {
        "scenario", "error", "warnings", "links", "initial_run",
    }  # fmt: skip
    result_side = set(SimulationPublic.model_fields) - record_side
    # tracking is added by the worker for runs with events or a profile
    assert result_side - {"tracking"} <= set(payload)
    # what the payload has beyond the public run is internal: the plot list and the table's shape
    assert set(payload) - result_side == {"plots", "units", "variables"}
