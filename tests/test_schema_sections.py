"""Each fact of a scenario declared once: the gains, and the sections built on them."""

from __future__ import annotations

import dataclasses

import dispatch
from dispatch.control.rule import Gains
from dispatch.control.section import GAIN_DEFAULTS, GAIN_NAMES, ControllerSection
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
