"""Tests of dispatch.plots: every applicable plot renders, labelled and with a legend."""

from __future__ import annotations

import io
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest

import dispatch
from dispatch import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
UNIT = re.compile(r"\((s|MW|rad/s|\$/MWh|MW/s|Hz|%)\)")


@pytest.fixture(scope="module")
def seed_result():
    return dispatch.simulate("seed", horizon_s=20, samples=81)


@pytest.fixture(scope="module")
def formation_result():
    return dispatch.simulate("formation", horizon_s=20, samples=81)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _decoded(png: bytes) -> np.ndarray:
    assert png.startswith(PNG_SIGNATURE)
    image = matplotlib.image.imread(io.BytesIO(png), format="png")
    assert image.shape[0] > 200 and image.shape[1] > 200
    return image


def test_available_plots(seed_result, formation_result):
    assert plots.available_plots(seed_result) == ["strategies", "multipliers", "frequency", "price"]
    assert plots.available_plots(formation_result) == ["strategies", "multipliers", "formation"]
    for kind in plots.available_plots(seed_result) + plots.available_plots(formation_result):
        assert kind in plots.PLOTS


@pytest.mark.parametrize("which", ["seed", "formation"])
def test_every_available_plot_renders_labelled_with_legend(which, seed_result, formation_result):
    result = seed_result if which == "seed" else formation_result
    for kind in plots.available_plots(result):
        png = plots.render_png(result, kind)
        image = _decoded(png)
        # Not a blank canvas: many distinct colours (lines, text, legend).
        rgb = np.round(image[..., :3].reshape(-1, 3) * 255).astype(np.int64)
        codes = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        assert np.unique(codes).size > 20, kind
        ax = plots.PLOTS[kind](result)
        assert ax.get_xlabel() and ax.get_ylabel(), kind
        assert ax.get_title(), kind
        legend = ax.get_legend()
        assert legend is not None and len(legend.get_texts()) >= 2, kind
        assert ax.lines, kind
        if which == "seed":
            # Physical quantities carry their units.
            assert UNIT.search(ax.get_xlabel()), (kind, ax.get_xlabel())
            assert UNIT.search(ax.get_ylabel()), (kind, ax.get_ylabel())
            labels = [t.get_text() for t in legend.get_texts()]
            if kind in {"strategies", "multipliers", "frequency"}:
                assert any(label.startswith("G1") for label in labels), (kind, labels)


def test_price_plot_has_a_labelled_twin_axis(seed_result):
    ax = plots.plot_price(seed_result)
    twins = [a for a in ax.figure.axes if a is not ax]
    assert len(twins) == 1
    assert UNIT.search(twins[0].get_ylabel())
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("imbalance" in label for label in labels)


def test_plots_draw_on_a_given_axes(seed_result):
    _, axes = plt.subplots(1, 2)
    assert plots.plot_strategies(seed_result, ax=axes[0]) is axes[0]
    assert plots.plot_multipliers(seed_result, ax=axes[1]) is axes[1]
    assert len(axes[0].lines) >= 6


def test_inapplicable_plots_are_refused(seed_result, formation_result):
    with pytest.raises(ValueError, match="does not apply"):
        plots.render_png(formation_result, "price")
    with pytest.raises(ValueError, match="does not apply"):
        plots.render_png(seed_result, "formation")
    with pytest.raises(ValueError, match="no speed state"):
        plots.plot_frequency(formation_result)


def test_save_all_writes_one_png_per_kind(seed_result, tmp_path):
    paths = plots.save_all(seed_result, tmp_path / "figs")
    assert [p.name for p in paths] == [f"{k}.png" for k in plots.available_plots(seed_result)]
    for p in paths:
        _decoded(p.read_bytes())
    # Figures are closed after saving, so a long batch does not pile them up.
    assert plt.get_fignums() == []
