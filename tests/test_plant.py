"""Tests of dispatch.model.plant: the generator model of the paper's Sec. V.B and its variants."""

from __future__ import annotations

import control
import numpy as np
import pandas as pd
import pytest

from dispatch.errors import ModelError
from dispatch.model.plant import (
    BASE_PARAMETERS,
    FAMILY_SPECS,
    PLANT_FAMILIES,
    PLANT_PARAMETERS,
    TABLE_PARAMETERS,
    Plant,
    PlantBatch,
    build_plant,
    hydro_turbine,
    plant_matrices,
    reheat_turbine,
    tgov1,
    turbine_governor,
)

S_BASE = 100.0
W0 = 2 * np.pi * 50


def _rows(table: pd.DataFrame):
    return [row for _, row in table.iterrows()]


# --------------------------------------------------------------------------- #
# The seed family against the paper's Sec. V.B equations (with the power base)
# --------------------------------------------------------------------------- #


def test_g1_matrices_equal_the_model_equations_entry_by_entry(seed_table):
    p = turbine_governor(seed_table.iloc[0])
    # Hand-computed for G1 (T_m=0.35, T_e=0.1, K_m=K_e=1, D=5, H=4, R=0.05),
    # S_base = 100, w0 = 100π:  K_e S/(R w0 T_e) = 100/(0.05·100π·0.1) = 200/π,
    # w0/(2 H S) = 100π/800 = π/8, D/(2H) = 5/8.
    A_hand = np.array(
        [
            [-1 / 0.35, 1 / 0.35, 0.0],
            [0.0, -10.0, -200 / np.pi],
            [np.pi / 8, 0.0, -5 / 8],
        ]
    )
    # Entries are a handful of floating-point operations: agree to a few ulps.
    np.testing.assert_allclose(p.A, A_hand, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(p.B, [0.0, 10.0, 0.0])
    np.testing.assert_allclose(p.E, [0.0, 0.0, -np.pi / 8], rtol=1e-14, atol=0)
    np.testing.assert_array_equal(p.C, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(p.sys.D), np.zeros((1, 2)))


def test_seed_family_names_and_dimensions(seed_table):
    p = turbine_governor(seed_table.iloc[1])
    assert isinstance(p, Plant)
    assert p.sys.state_labels == ["P", "X_e", "omega"]
    assert p.sys.input_labels == ["u", "d"]
    assert p.sys.output_labels == ["P"]
    assert p.A.shape == (3, 3)
    assert p.B.shape == p.E.shape == p.C.shape == p.x0.shape == (3,)
    assert p.name == "G2"
    assert p.family == "turbine-governor"


def test_rest_state_values(seed_table):
    for row in _rows(seed_table):
        p = turbine_governor(row)
        np.testing.assert_array_equal(p.x0, [row.P0, row.P0 / row.K_m, 0.0])
        assert p.u0 == row.P0 / row.K_m


@pytest.mark.parametrize("family", sorted(PLANT_FAMILIES))
def test_rest_state_is_equilibrium_when_demand_equals_power(seed_table, family):
    for row in _rows(seed_table):
        p = build_plant(family, row)
        xdot = p.A @ p.x0 + p.B * p.u0 + p.E * row.P0
        # Cancellation of terms of size ‖A‖·P0 ≈ 64·50: a few ulps of 3e3.
        np.testing.assert_allclose(xdot, 0.0, atol=1e-11)


def test_rest_state_is_not_equilibrium_with_table_demand(seed_table):
    # G2 has d = 45 ≠ P0 = 35: the frequency must start to fall (dω/dt < 0).
    row = seed_table.iloc[1]
    p = turbine_governor(row)
    xdot = p.A @ p.x0 + p.B * p.u0 + p.E * row.d
    assert xdot[2] == pytest.approx(W0 / (2 * row.H) * (row.P0 - row.d) / S_BASE, rel=1e-14)
    assert xdot[2] < 0


def test_power_base_and_speed_are_parameters(seed_table):
    p = turbine_governor(seed_table.iloc[0], s_base_mva=50.0, w0_rad_s=2 * np.pi * 60)
    assert p.A[1, 2] == pytest.approx(-1.0 * 50 / (0.05 * 2 * np.pi * 60 * 0.1), rel=1e-14)
    assert p.A[2, 0] == pytest.approx(2 * np.pi * 60 / (8 * 50), rel=1e-14)


# --------------------------------------------------------------------------- #
# Transfer functions against the textbook forms (an independent route)
# --------------------------------------------------------------------------- #


def _closed_loop_tf(s, row, turbine):
    """P/u of governor → turbine → swing with droop feedback, from block diagrams."""
    governor = 1 / (1 + s * row.T_e)
    droop = row.K_e * S_BASE / (row.R * W0)
    swing = (W0 / (2 * row.H * S_BASE)) / (s + row.D / (2 * row.H))
    forward = governor * turbine
    return forward / (1 + forward * droop * swing)


def _state_space_tf(p: Plant, s):
    n = p.A.shape[0]
    return p.C @ np.linalg.solve(s * np.eye(n) - p.A, p.B)


S_POINTS = [0.3j, 1.0 + 2.0j, 5.0j, -0.2 + 0.7j, 20.0]


def test_seed_transfer_function(seed_table):
    for row in _rows(seed_table):
        p = turbine_governor(row)
        for s in S_POINTS:
            turbine = row.K_m / (1 + s * row.T_m)
            # Well-conditioned 3×3 solves: agreement to ~1e-13 relative.
            assert _state_space_tf(p, s) == pytest.approx(
                _closed_loop_tf(s, row, turbine), rel=1e-11
            )


def test_reheat_transfer_function_is_kundurs(seed_table):
    F_hp, T_rh = 0.3, 7.0
    for row in _rows(seed_table):
        p = reheat_turbine(row, F_hp=F_hp, T_rh=T_rh)
        for s in S_POINTS:
            turbine = row.K_m * (1 + s * F_hp * T_rh) / ((1 + s * row.T_m) * (1 + s * T_rh))
            assert _state_space_tf(p, s) == pytest.approx(
                _closed_loop_tf(s, row, turbine), rel=1e-11
            )


def test_hydro_transfer_function_is_the_penstock(seed_table):
    T_w = 2.0
    for row in _rows(seed_table):
        p = hydro_turbine(row, T_w=T_w)
        for s in S_POINTS:
            turbine = row.K_m * (1 - T_w * s) / (1 + 0.5 * T_w * s)
            assert _state_space_tf(p, s) == pytest.approx(
                _closed_loop_tf(s, row, turbine), rel=1e-11
            )


def test_reheat_structure(seed_table):
    p = reheat_turbine(seed_table.iloc[0])
    assert p.state_names == ("P_ch", "P_rh", "X_e", "omega")
    assert p.sys.output_labels == ["P"]
    np.testing.assert_array_equal(p.C, [0.3, 0.7, 0.0, 0.0])
    np.testing.assert_array_equal(p.x0, [30.0, 30.0, 30.0, 0.0])
    # Minimum phase for typical data: zeros −1/(F_hp T_rh) and −D/(2H).
    z = np.sort(control.zeros(p.sys[0, 0]).real)
    np.testing.assert_allclose(z, [-0.625, -1 / 2.1], rtol=1e-9)


def test_hydro_has_right_half_plane_zero(seed_table):
    p = hydro_turbine(seed_table.iloc[0], T_w=4.0)
    z = np.sort(control.zeros(p.sys[0, 0]).real)
    np.testing.assert_allclose(z, [-0.625, 0.25], rtol=1e-9)
    # Water hammer: the instantaneous response to u has the wrong sign.
    assert p.C @ p.B == pytest.approx(-2 * 1.0 / 0.1)


# --------------------------------------------------------------------------- #
# Registry and errors
# --------------------------------------------------------------------------- #


def test_registry():
    assert PLANT_FAMILIES == {
        "turbine-governor": turbine_governor,
        "reheat": reheat_turbine,
        "hydro": hydro_turbine,
        "tgov1": tgov1,
    }


def test_tgov1_is_a_valve_lag_then_a_turbine_lead_lag():
    """From u to P (speed held at 0): K_m (1 + s T2) / ((1 + s T_e)(1 + s T_m)), TGOV1's blocks."""
    row = dict(T_m=2.1, T_e=0.05, K_m=1.0, K_e=1.0, D=0.0, H=4.0, R=0.05, P0=40, d=40)
    p = tgov1(row, T2=1.0)
    A, B, C = p.A[:2, :2], p.B[:2], p.C[:2]  # the speed's row and column dropped
    for w in (0.01, 0.3, 1.0, 7.0, 40.0):
        s = 1j * w
        got = C @ np.linalg.solve(s * np.eye(2) - A, B)
        want = row["K_m"] * (1 + s * 1.0) / ((1 + s * row["T_e"]) * (1 + s * row["T_m"]))
        assert abs(got - want) < 1e-12 * abs(want)
    # the droop: a speed deviation moves the valve by −K_e S ω/(R w0) at rest
    assert p.A[1, 2] * row["T_e"] == pytest.approx(-100.0 / (0.05 * 2 * np.pi * 50))


def test_unknown_family_refused(seed_table):
    with pytest.raises(ModelError) as info:
        build_plant("gas-turbine", seed_table.iloc[0])
    err = info.value
    assert err.field == "plant.model"
    for known in PLANT_FAMILIES:
        assert known in str(err)
    with pytest.raises(ModelError, match="known families"):
        plant_matrices(seed_table, family="gas-turbine")


def test_build_plant_passes_options(seed_table):
    p = build_plant("reheat", seed_table.iloc[0], F_hp=0.25, T_rh=5.0, s_base_mva=200.0)
    np.testing.assert_array_equal(p.C, [0.25, 0.75, 0.0, 0.0])
    assert p.A[1, 1] == -1 / 5.0


def test_missing_parameter_refused():
    row = dict(name="G9", T_m=0.35, T_e=0.1, K_m=1, K_e=1, D=5, H=4, R=0.05, P0=30)
    with pytest.raises(ModelError) as info:
        turbine_governor(row)
    assert info.value.field == "d"
    assert info.value.generator == "G9"


@pytest.mark.parametrize("key", ["T_m", "T_e", "K_m", "H", "R"])
def test_non_positive_parameter_refused(seed_table, key):
    row = seed_table.iloc[2].copy()
    row[key] = 0.0
    with pytest.raises(ModelError, match="positive") as info:
        turbine_governor(row)
    assert info.value.field == key and info.value.generator == "G3"
    table = seed_table.copy()
    table.loc[2, key] = -1.0
    with pytest.raises(ModelError, match="positive") as info:
        plant_matrices(table)
    assert info.value.generator == "G3"


def test_non_finite_parameter_refused(seed_table):
    row = seed_table.iloc[0].copy()
    row["D"] = np.nan
    with pytest.raises(ModelError, match="finite"):
        turbine_governor(row)


def test_bad_family_options_refused(seed_table):
    with pytest.raises(ModelError, match="F_hp"):
        reheat_turbine(seed_table.iloc[0], F_hp=1.5)
    with pytest.raises(ModelError, match="T_w"):
        hydro_turbine(seed_table.iloc[0], T_w=0.0)
    with pytest.raises(ModelError, match="do not apply"):
        plant_matrices(seed_table, family="turbine-governor", T_w=1.0)


def test_plant_is_immutable(seed_table):
    p = turbine_governor(seed_table.iloc[0])
    with pytest.raises(ValueError):
        p.x0[0] = 1.0
    with pytest.raises(AttributeError):
        p.u0 = 3.0  # type: ignore[misc]


# --------------------------------------------------------------------------- #
# Batch builder against the per-row builders
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    ("family", "options"),
    [
        ("turbine-governor", {}),
        ("reheat", {}),
        ("reheat", {"F_hp": 0.2, "T_rh": 9.0}),
        ("hydro", {"T_w": 1.5}),
    ],
)
def test_batch_equals_per_row_builders(seed_table, family, options):
    batch = plant_matrices(
        seed_table, family=family, s_base_mva=120.0, w0_rad_s=2 * np.pi * 60, **options
    )
    assert isinstance(batch, PlantBatch)
    assert len(batch) == len(seed_table)
    assert batch.names == tuple(seed_table["name"])
    assert batch.family == family
    for i, row in enumerate(_rows(seed_table)):
        p = build_plant(family, row, s_base_mva=120.0, w0_rad_s=2 * np.pi * 60, **options)
        assert batch.state_names == p.state_names
        # Same formulas evaluated elementwise: equal to rounding (1e-12 relative).
        for mine, theirs in [
            (batch.A[i], p.A),
            (batch.B[i], p.B),
            (batch.E[i], p.E),
            (batch.C[i], p.C),
            (batch.x0[i], p.x0),
        ]:
            np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-12)
        assert batch.u0[i] == pytest.approx(p.u0, rel=1e-12)


def test_batch_shapes_on_a_large_table(seed_table):
    big = pd.concat([seed_table] * 20_000, ignore_index=True)  # 120 000 units
    batch = plant_matrices(big, family="reheat")
    assert batch.A.shape == (120_000, 4, 4)
    assert batch.B.shape == batch.E.shape == batch.C.shape == batch.x0.shape == (120_000, 4)
    assert batch.u0.shape == (120_000,)
    np.testing.assert_array_equal(batch.A[6], batch.A[0])
    assert not batch.A.flags.writeable


def test_batch_without_name_column(seed_table):
    batch = plant_matrices(seed_table.drop(columns="name"))
    assert batch.names is None


# --------------------------------------------------------------------------- #
# One place for each family: the per-row plant is unit i of the batch
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize(
    ("family", "options"),
    [("turbine-governor", {}), ("reheat", {"F_hp": 0.2, "T_rh": 9.0}), ("hydro", {"T_w": 1.5})],
)
def test_per_row_plant_is_the_batch_unit_exactly(seed_table, family, options):
    batch = plant_matrices(seed_table, family=family, **options)
    for i, row in enumerate(_rows(seed_table)):
        p = build_plant(family, row, **options)
        for mine, theirs in [
            (p.A, batch.A[i]),
            (p.B, batch.B[i]),
            (p.E, batch.E[i]),
            (p.C, batch.C[i]),
            (p.x0, batch.x0[i]),
        ]:
            np.testing.assert_array_equal(mine, theirs)
        assert p.u0 == batch.u0[i]
        assert (p.name, p.family, p.state_names) == (row["name"], family, batch.state_names)
        q = batch.plant(i)
        np.testing.assert_array_equal(np.asarray(q.sys.A), np.asarray(p.sys.A))
        assert q.name == p.name and q.sys.state_labels == p.sys.state_labels


def test_seed_matrices_are_the_model_equations_bit_for_bit(seed_table):
    """Without S_n the matrices are the model's expressions (paper Sec. V.B with the power
    base, as :func:`turbine_governor` writes them), evaluated as written."""
    b = plant_matrices(seed_table)
    for i, row in enumerate(_rows(seed_table)):
        Tm, Te, Km, Ke, D, H, R = (
            float(row[k]) for k in ("T_m", "T_e", "K_m", "K_e", "D", "H", "R")
        )
        droop = Ke * S_BASE / (R * W0)
        swing = W0 / (2.0 * H * S_BASE)
        A = np.array(
            [[-1.0 / Tm, Km / Tm, 0.0], [0.0, -1.0 / Te, -droop / Te], [swing, 0.0, -D / (2.0 * H)]]
        )
        np.testing.assert_array_equal(b.A[i], A)
        np.testing.assert_array_equal(b.E[i], [0.0, 0.0, -swing])
        np.testing.assert_array_equal(b.x0[i], [row.P0, row.P0 / Km, 0.0])


@pytest.mark.parametrize("family", sorted(PLANT_FAMILIES))
def test_machine_base_equal_to_system_base_changes_nothing_bit_for_bit(seed_table, family):
    without = plant_matrices(seed_table, family=family, s_base_mva=120.0)
    with_sn = plant_matrices(seed_table.assign(S_n=120.0), family=family, s_base_mva=120.0)
    for k in ("A", "B", "E", "C", "x0", "u0"):
        np.testing.assert_array_equal(getattr(with_sn, k), getattr(without, k), err_msg=k)


# --------------------------------------------------------------------------- #
# Machine bases: H, D, R per unit on S_n (docs/model.md, "The generator table")
# --------------------------------------------------------------------------- #


def test_machine_base_scales_swing_and_droop_by_hand(seed_table):
    # G1 (T_e=0.1, K_e=1, D=5, H=4, R=0.05) on a 250 MVA machine base, S_base = 100:
    # H_sys = 4·2.5 = 10 s, D_sys = 12.5, 1/R_sys = 2.5/0.05 = 50, so
    # w0/(2 H_sys S_base) = 100π/2000 = π/20, D_sys/(2 H_sys) = 5/8 (unchanged),
    # K_e S_base/(R_sys w0 T_e) = 100·50/(100π·0.1) = 500/π.
    row = seed_table.iloc[0].copy()
    row["S_n"] = 250.0
    p = turbine_governor(row)
    assert p.A[2, 0] == pytest.approx(np.pi / 20, rel=1e-14)
    assert p.E[2] == pytest.approx(-np.pi / 20, rel=1e-14)
    assert p.A[2, 2] == pytest.approx(-5 / 8, rel=1e-14)
    assert p.A[1, 2] == pytest.approx(-500 / np.pi, rel=1e-14)
    # The rest of the model does not depend on the base.
    base = turbine_governor(seed_table.iloc[0])
    np.testing.assert_array_equal(p.A[:2, :2], base.A[:2, :2])
    np.testing.assert_array_equal(p.B, base.B)
    np.testing.assert_array_equal(p.x0, base.x0)


@pytest.mark.parametrize("family", sorted(PLANT_FAMILIES))
def test_steady_speed_deviation_on_a_machine_base(seed_table, family):
    # Hand derivation: at rest with u fixed, P = K_m (u − K_e S_n ω/(R w0)) and
    # D S_n ω/w0 = P − d (H, D, R on S_n), hence
    #     ω = w0 (K_m u − d) / (S_n (D + K_m K_e / R)),
    # the textbook Δω/w0 = −ΔP/(S_n (D + 1/R)) for K_m = K_e = 1.
    s_n = np.array([250.0, 40.0, 100.0, 600.0, 75.0, 1000.0])
    table = seed_table.assign(S_n=s_n)
    b = plant_matrices(table, family=family)
    for i, row in enumerate(_rows(table)):
        u = row.P0 / row.K_m
        x = np.linalg.solve(b.A[i], -(b.B[i] * u + b.E[i] * row.d))
        omega = W0 * (row.K_m * u - row.d) / (row.S_n * (row.D + row.K_m * row.K_e / row.R))
        # A 3×3 or 4×4 solve with entries up to ~1e2: a few ulps of the terms that
        # cancel in ω (K_m u against d), not of ω, which is 0 where they balance.
        terms = max(row.K_m * u, abs(row.d))
        scale = W0 * terms / (row.S_n * (row.D + row.K_m * row.K_e / row.R))
        assert x[-1] == pytest.approx(omega, rel=1e-12, abs=1e-13 * scale)
        assert b.C[i] @ x == pytest.approx(row.d + row.D * row.S_n * x[-1] / W0, rel=1e-12)


def test_machine_base_equals_hand_converted_data(seed_table):
    # Data on S_n, or the same data converted to S_base by hand (H·S_n/S_base,
    # D·S_n/S_base, R·S_base/S_n): the same plant.
    s_n = np.array([250.0, 40.0, 100.0, 600.0, 75.0, 1000.0])
    ratio = s_n / S_BASE
    on_machine = plant_matrices(seed_table.assign(S_n=s_n), family="reheat")
    converted = seed_table.assign(
        H=seed_table.H * ratio, D=seed_table.D * ratio, R=seed_table.R / ratio
    )
    on_system = plant_matrices(converted, family="reheat")
    np.testing.assert_allclose(on_machine.A, on_system.A, rtol=1e-14, atol=0)
    np.testing.assert_allclose(on_machine.E, on_system.E, rtol=1e-14, atol=0)


def test_machine_base_in_a_row_and_in_a_table_agree(seed_table):
    table = seed_table.assign(S_n=[250.0, 40.0, 100.0, 600.0, 75.0, 1000.0])
    b = plant_matrices(table, family="hydro")
    for i, row in enumerate(_rows(table)):
        np.testing.assert_array_equal(hydro_turbine(row).A, b.A[i])


@pytest.mark.parametrize("value", [0.0, -100.0, np.inf, np.nan])
def test_bad_machine_base_refused(seed_table, value):
    table = seed_table.assign(S_n=100.0)
    table.loc[3, "S_n"] = value
    with pytest.raises(ModelError) as info:
        plant_matrices(table)
    assert info.value.field == "S_n" and info.value.generator == "G4"
    assert "S_n" in str(info.value)
    row = table.iloc[3]
    with pytest.raises(ModelError) as info:
        turbine_governor(row)
    assert info.value.field == "S_n" and info.value.generator == "G4"


# --------------------------------------------------------------------------- #
# Declarations
# --------------------------------------------------------------------------- #


def test_table_parameters_are_the_table_declaration():
    from dispatch.model.table import COLUMNS

    declared = {c.name: c for c in COLUMNS}
    assert set(TABLE_PARAMETERS) == {*PLANT_PARAMETERS, "S_n"}
    for name, param in TABLE_PARAMETERS.items():
        col = declared[name]
        assert (param.unit, param.description, param.lower, param.lower_strict) == (
            col.unit,
            col.description,
            col.lower,
            col.lower_strict,
        )


def test_per_row_defaults_are_the_declared_ones():
    import inspect

    for family, builder in PLANT_FAMILIES.items():
        spec = FAMILY_SPECS[family]
        sig = inspect.signature(builder).parameters
        assert [o.name for o in spec.options] == list(sig)[3:]
        for opt in spec.options:
            assert sig[opt.name].default == opt.default
        assert sig["s_base_mva"].default == BASE_PARAMETERS["s_base_mva"].default
        assert sig["w0_rad_s"].default == BASE_PARAMETERS["w0_rad_s"].default


@pytest.mark.parametrize(
    ("family", "option", "good", "bad"),
    [
        ("reheat", "F_hp", [0.0, 1.0], [-1e-12, 1.0 + 1e-12, np.nan]),
        ("reheat", "T_rh", [1e-3], [0.0, -1.0, np.inf]),
        ("hydro", "T_w", [1e-3], [0.0, -2.0]),
    ],
)
def test_declared_option_ranges_are_enforced_at_the_bounds(seed_table, family, option, good, bad):
    for value in good:
        plant_matrices(seed_table, family=family, **{option: value})
        build_plant(family, seed_table.iloc[0], **{option: value})
    for value in bad:
        for build in (
            lambda v: plant_matrices(seed_table, family=family, **{option: v}),
            lambda v: build_plant(family, seed_table.iloc[0], **{option: v}),
        ):
            with pytest.raises(ModelError, match=option) as info:
                build(value)
            assert info.value.field == f"plant.{option}"


def test_option_of_another_family_refused_per_row(seed_table):
    with pytest.raises(ModelError, match="do not apply") as info:
        build_plant("hydro", seed_table.iloc[0], F_hp=0.3)
    assert info.value.field == "plant.options"
    assert "T_w" in str(info.value)  # says what the family does take


def test_bases_refused_with_their_field(seed_table):
    for field, value in (("s_base_mva", 0.0), ("w0_rad_s", -1.0), ("s_base_mva", np.nan)):
        with pytest.raises(ModelError) as info:
            plant_matrices(seed_table, **{field: value})
        assert info.value.field == field
        with pytest.raises(ModelError) as info:
            build_plant("turbine-governor", seed_table.iloc[0], **{field: value})
        assert info.value.field == field


def test_non_numeric_value_named_with_its_unit(seed_table):
    table = seed_table.astype(object)
    table.loc[4, "H"] = "four"
    with pytest.raises(ModelError, match="must be a number, got 'four'") as info:
        plant_matrices(table)
    assert (info.value.field, info.value.generator) == ("H", "G5")
    row = dict(seed_table.iloc[1])
    row["T_e"] = None
    with pytest.raises(ModelError, match="must be a number, got None") as info:
        turbine_governor(row)
    assert (info.value.field, info.value.generator) == ("T_e", "G2")


def test_batch_error_counts_the_affected_units(seed_table):
    table = seed_table.copy()
    table.loc[[1, 3], "R"] = 0.0
    with pytest.raises(ModelError, match=r"2 units affected") as info:
        plant_matrices(table)
    assert (info.value.field, info.value.generator) == ("R", "G2")


def test_missing_column_refused_in_batch(seed_table):
    with pytest.raises(ModelError, match="missing plant parameter") as info:
        plant_matrices(seed_table.drop(columns=["H", "d"]))
    assert info.value.field == "H"
    assert "'d'" in str(info.value)


# --------------------------------------------------------------------------- #
# python-control is loaded only by the per-row objects
# --------------------------------------------------------------------------- #


def test_batched_path_does_not_load_python_control(seed_table, tmp_path):
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import pandas as pd\n"
        "import api.main\n"
        "import dispatch\n"
        "from dispatch.model.agent import wrap_batch, wrap_table\n"
        "from dispatch.model.plant import plant_matrices\n"
        f"t = pd.read_csv({str(tmp_path / 't.csv')!r})\n"
        "wrap_batch(plant_matrices(t))\n"
        "wrap_table(dispatch.load_scenario().generators)\n"
        "assert 'control' not in sys.modules, 'python-control was loaded'\n"
        "from dispatch.model.plant import turbine_governor\n"
        "turbine_governor(t.iloc[0])\n"
        "assert 'control' in sys.modules\n"
    )
    seed_table.to_csv(tmp_path / "t.csv", index=False)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
