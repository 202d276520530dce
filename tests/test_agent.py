"""Tests of dispatch.model.agent: exact wrapping as a multi-integrator agent (paper Sec. IV)."""

from __future__ import annotations

import control
import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp

from dispatch.errors import DispatchError, ModelError
from dispatch.model.agent import Agent, AgentBatch, wrap, wrap_batch
from dispatch.model.plant import (
    Plant,
    PlantBatch,
    build_plant,
    hydro_turbine,
    plant_matrices,
    reheat_turbine,
    turbine_governor,
)


def _rows(table: pd.DataFrame):
    return [row for _, row in table.iterrows()]


def _synthetic_plant(A, B, E, C, x0=None, name="X1") -> Plant:
    """A Plant built straight from matrices, for cases no family produces."""
    A = np.asarray(A, float)
    n = A.shape[0]
    sys = control.ss(
        A,
        np.column_stack([B, E]),
        np.atleast_2d(C),
        np.zeros((1, 2)),
        inputs=["u", "d"],
        outputs=["P"],
    )
    return Plant(sys=sys, x0=np.zeros(n) if x0 is None else np.asarray(x0), u0=0.0, name=name)


# --------------------------------------------------------------------------- #
# Relative degree and structure
# --------------------------------------------------------------------------- #


def test_relative_degree_two_from_u_for_every_seed_unit(seed_table):
    for row in _rows(seed_table):
        p = turbine_governor(row)
        assert p.C @ p.B == 0.0  # structurally zero: B only drives X_e
        # CAB = K_m/(T_m T_e): one product of exact entries, a few ulps.
        assert p.C @ p.A @ p.B == pytest.approx(row.K_m / (row.T_m * row.T_e), rel=1e-14)
        a0 = wrap(p, input_integrators=0)
        a1 = wrap(p)  # the load-reference motor is on by default
        assert a0.relative_degree == a1.relative_degree == 2
        assert (a0.order, a1.order) == (2, 3)
        assert a0.hf_gain == pytest.approx(row.K_m / (row.T_m * row.T_e), rel=1e-14)
        assert a1.hf_gain == pytest.approx(row.K_m / (row.T_m * row.T_e), rel=1e-14)


def test_tiny_markov_parameter_counts_as_zero(seed_table):
    # CB = 1e-17 against ‖C‖‖B‖ = 10: far below the relative tolerance, so the
    # relative degree is still 2 (rounding noise must not make it 1).
    p = turbine_governor(seed_table.iloc[0])
    q = _synthetic_plant(p.A, p.B + np.array([1e-17, 0, 0]), p.E, p.C, x0=p.x0)
    assert wrap(q).relative_degree == 2


def test_extended_system_with_motor(seed_table):
    p = turbine_governor(seed_table.iloc[3])
    a = wrap(p, name="G4")
    assert isinstance(a, Agent)
    assert a.name == "G4"
    assert a.input_integrators == 1
    assert a.state_names == ("P", "X_e", "omega", "u")
    np.testing.assert_array_equal(a.A[:3, :3], p.A)
    np.testing.assert_array_equal(a.A[:3, 3], p.B)
    np.testing.assert_array_equal(a.A[3], 0.0)
    np.testing.assert_array_equal(a.B, [0, 0, 0, 1])
    np.testing.assert_array_equal(a.E, np.append(p.E, 0.0))
    np.testing.assert_array_equal(a.C, [1, 0, 0, 0])
    np.testing.assert_array_equal(a.x0, np.append(p.x0, p.u0))
    assert a.T.shape == (3, 4) and a.t_d.shape == (3,) and a.feedback_state.shape == (4,)


def test_chain_of_two_integrators(seed_table):
    p = turbine_governor(seed_table.iloc[0])
    a = wrap(p, input_integrators=2)
    assert a.order == 4
    assert a.state_names == ("P", "X_e", "omega", "u", "u_dot")
    np.testing.assert_array_equal(a.x0, [*p.x0, p.u0, 0.0])
    assert wrap(p, input_integrators=3).state_names[-3:] == ("u", "u_dot", "u_dot2")


def test_coordinates_are_derivatives_of_power(seed_table):
    # ξ_(k+1) = dξ_k/dt along any trajectory: check T A_e = shifted T and the
    # disturbance column, i.e. the defining identities of the coordinates.
    for q in (0, 1, 2):
        for row in _rows(seed_table):
            a = wrap(reheat_turbine(row), input_integrators=q)
            r = a.order
            np.testing.assert_allclose(a.T[1:], a.T[:-1] @ a.A, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(a.t_d[1:], a.T[:-1] @ a.E, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(a.T[:-1] @ a.B, 0.0, atol=1e-12)
            assert a.T[r - 1] @ a.B == pytest.approx(a.hf_gain)
            np.testing.assert_allclose(a.feedback_state, a.T[r - 1] @ a.A, rtol=1e-12)
            assert a.feedback_d == pytest.approx(a.T[r - 1] @ a.E, rel=1e-12, abs=1e-15)


def test_disturbance_enters_the_coordinates_for_long_chains(seed_table):
    # The seed family has CE = CAE = 0 but CA²E ≠ 0, so the d-term shows up in
    # ξ_4 (r = 4) and in the feedback for r = 3: the wrapping must carry it.
    row = seed_table.iloc[0]
    a3 = wrap(turbine_governor(row), input_integrators=1)
    a4 = wrap(turbine_governor(row), input_integrators=2)
    np.testing.assert_array_equal(a3.t_d, 0.0)
    ca2e = row.K_m * row.K_e / (2 * row.H * row.R * row.T_m * row.T_e)
    assert a3.feedback_d == pytest.approx(ca2e, rel=1e-12)
    assert a4.t_d[3] == pytest.approx(ca2e, rel=1e-12)


def test_xi_and_linearizing_input_broadcast(seed_table):
    a = wrap(turbine_governor(seed_table.iloc[1]))
    xs = np.vstack([a.x0, 2 * a.x0, 0 * a.x0])
    xi = a.chain_coordinates(xs, 45.0)
    assert xi.shape == (3, 3)
    np.testing.assert_allclose(xi[1], a.T @ (2 * a.x0) + a.t_d * 45.0, rtol=1e-12, atol=1e-9)
    v = a.linearizing_input(xs, 45.0, np.array([0.0, 1.0, 2.0]))
    assert v.shape == (3,)
    assert isinstance(a.linearizing_input(a.x0, 45.0, 0.0), float)


# --------------------------------------------------------------------------- #
# Exactness of the wrapping: simulate the plant and the integrator chain
# --------------------------------------------------------------------------- #


def _nu(t):
    return np.sin(t) + 0.5 * np.cos(0.7 * t)


@pytest.mark.parametrize("family", ["turbine-governor", "reheat"])
@pytest.mark.parametrize("q", [0, 1, 2])
def test_linearizing_feedback_is_exact(seed_table, family, q):
    for row in _rows(seed_table)[:3] + _rows(seed_table)[4:5]:  # G5 has the odd T_e = 0.90
        a = wrap(build_plant(family, row), input_integrators=q)
        r, ne, d = a.order, a.A.shape[0], float(row.d)  # d ≠ P0 for most units

        def rhs(t, z, a=a, ne=ne, d=d):
            x, xi = z[:ne], z[ne:]
            nu = _nu(t)
            v = a.linearizing_input(x, d, nu)
            dx = a.A @ x + a.B * v + a.E * d
            dxi = np.append(xi[1:], nu)  # the chain ξ^(r) = ν
            return np.concatenate([dx, dxi])

        z0 = np.concatenate([a.x0, a.chain_coordinates(a.x0, d)])
        sol = solve_ivp(rhs, (0.0, 10.0), z0, method="DOP853", rtol=1e-10, atol=1e-12)
        assert sol.success
        x, xi_chain = sol.y[:ne].T, sol.y[ne:].T
        P = x @ a.C
        # Both are integrated to rtol 1e-10 over ~10 s with stable zero
        # dynamics; 1e-7 relative to the power's size leaves ample margin.
        scale = np.max(np.abs(P))
        np.testing.assert_allclose(P, xi_chain[:, 0], rtol=0, atol=1e-7 * scale)
        # All the coordinates, not only P, follow the chain.
        xi_plant = a.chain_coordinates(x, d)
        for k in range(r):
            s = max(1.0, np.max(np.abs(xi_chain[:, k])))
            np.testing.assert_allclose(xi_plant[:, k], xi_chain[:, k], rtol=0, atol=1e-7 * s)


# --------------------------------------------------------------------------- #
# Zero dynamics
# --------------------------------------------------------------------------- #


def test_seed_zeros_are_real_negative_and_equal_minus_d_over_2h(seed_table):
    for row in _rows(seed_table):
        a = wrap(turbine_governor(row))
        # 3 states, ρ = 2: exactly one zero; it is the swing pole −D/(2H)
        # (with P ≡ 0 the swing equation is the only motion left).
        assert a.zeros.shape == (1,)
        z = a.zeros[0]
        assert abs(z.imag) < 1e-12 and z.real < 0
        assert z.real == pytest.approx(-row.D / (2 * row.H), rel=1e-9)
        np.testing.assert_allclose(a.zero_dynamics_eigenvalues, a.zeros, rtol=1e-9)


def test_reheat_zeros(seed_table):
    for row in _rows(seed_table):
        a = wrap(reheat_turbine(row, F_hp=0.3, T_rh=7.0))
        expected = np.sort(np.array([-row.D / (2 * row.H), -1 / (0.3 * 7.0)], dtype=complex))
        # QZ on a well-scaled 5×5 pencil: accurate to ~1e-12; 1e-9 is safe.
        np.testing.assert_allclose(a.zeros, expected, rtol=1e-9)
        np.testing.assert_allclose(a.zero_dynamics_eigenvalues, expected, rtol=1e-9)


@pytest.mark.parametrize(
    ("family", "options"), [("turbine-governor", {}), ("reheat", {}), ("reheat", {"F_hp": 0.5})]
)
def test_batch_zero_dynamics_equal_python_control_zeros(seed_table, family, options):
    ab = wrap_batch(plant_matrices(seed_table, family=family, **options))
    for i, row in enumerate(_rows(seed_table)):
        zeros = np.sort(np.asarray(control.zeros(build_plant(family, row, **options).sys[0, 0])))
        np.testing.assert_allclose(ab.zero_dynamics_eigenvalues[i], zeros, rtol=1e-9)


# --------------------------------------------------------------------------- #
# Refusals
# --------------------------------------------------------------------------- #


def test_hydro_refused_with_location_of_the_zero(seed_table):
    with pytest.raises(ModelError) as info:
        wrap(hydro_turbine(seed_table.iloc[0]), input_integrators=1, name="G1")
    err = info.value
    assert isinstance(err, DispatchError)
    assert err.generator == "G1" and err.field == "plant.model"
    msg = str(err)
    assert "G1" in msg and "non-minimum-phase" in msg
    assert "+0.5 1/s" in msg  # T_w = 2 s: the penstock zero at +1/T_w
    assert "-0.625" not in msg  # the stable zero is not blamed


def test_hydro_refused_in_batch(seed_table):
    with pytest.raises(ModelError) as info:
        wrap_batch(plant_matrices(seed_table, family="hydro", T_w=4.0))
    assert info.value.generator == "G1"
    assert "+0.25 1/s" in str(info.value)
    assert "6 units affected" in str(info.value)


def test_name_defaults_to_the_plant_name(seed_table):
    with pytest.raises(ModelError) as info:
        wrap(hydro_turbine(seed_table.iloc[2]))
    assert info.value.generator == "G3"


def test_undamped_unit_refused_as_marginal(seed_table):
    # D = 0 puts the zero −D/(2H) on the imaginary axis.
    row = seed_table.iloc[0].copy()
    row["D"] = 0.0
    with pytest.raises(ModelError, match="marginal") as info:
        wrap(turbine_governor(row))
    assert info.value.generator == "G1"
    table = seed_table.copy()
    table.loc[4, "D"] = 0.0
    with pytest.raises(ModelError, match="marginal") as info:
        wrap_batch(plant_matrices(table))
    assert info.value.generator == "G5"


def test_zero_high_frequency_gain_refused(seed_table):
    p = turbine_governor(seed_table.iloc[0])
    for B, C in [(np.zeros(3), p.C), (p.B, np.zeros(3))]:
        with pytest.raises(ModelError, match="high-frequency gain") as info:
            wrap(_synthetic_plant(p.A, B, p.E, C, name="X1"))
        assert info.value.generator == "X1" and info.value.field == "plant.model"
    # An output the input cannot reach: P decoupled from the governor.
    A = p.A.copy()
    A[0, 1] = 0.0
    A[0, 2] = 0.0
    with pytest.raises(ModelError, match="does not reach"):
        wrap(_synthetic_plant(A, p.B, p.E, p.C), name="X2")


def test_zero_high_frequency_gain_refused_in_batch(seed_table):
    b = plant_matrices(seed_table)
    B = b.B.copy()
    B[2] = 0.0
    broken = PlantBatch(
        A=b.A, B=B, E=b.E, C=b.C, x0=b.x0, u0=b.u0, state_names=b.state_names, names=b.names
    )
    with pytest.raises(ModelError, match="high-frequency gain") as info:
        wrap_batch(broken)
    assert info.value.generator == "G3"


def test_mixed_relative_degree_refused_in_batch(seed_table):
    tg, hy = plant_matrices(seed_table.iloc[:2]), plant_matrices(seed_table.iloc[2:3], family="hydro")
    mixed = PlantBatch(
        *(np.concatenate([getattr(tg, k), getattr(hy, k)]) for k in "A B E C x0 u0".split()),
        state_names=tg.state_names,
        names=("G1", "G2", "G3"),
    )
    with pytest.raises(ModelError, match="relative degree 1 differs") as info:
        wrap_batch(mixed)
    assert info.value.generator == "G3"


def test_negative_integrators_refused(seed_table):
    p = turbine_governor(seed_table.iloc[0])
    with pytest.raises(ModelError):
        wrap(p, input_integrators=-1)
    with pytest.raises(ModelError):
        wrap(p, input_integrators=1.5)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- #
# Batch wrapping against the per-unit wrapping
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("family", ["turbine-governor", "reheat"])
@pytest.mark.parametrize("q", [0, 1, 2])
def test_batch_equals_per_unit_wrap(seed_table, family, q):
    ab = wrap_batch(plant_matrices(seed_table, family=family), input_integrators=q)
    assert isinstance(ab, AgentBatch)
    assert len(ab) == len(seed_table) and ab.names == tuple(seed_table["name"])
    for i, row in enumerate(_rows(seed_table)):
        a = wrap(build_plant(family, row), input_integrators=q)
        assert (ab.order, ab.relative_degree, ab.input_integrators) == (
            a.order,
            a.relative_degree,
            a.input_integrators,
        )
        assert ab.state_names == a.state_names
        # Matrix powers vs repeated products: equal up to rounding (entries up
        # to ~1e5 for r = 4, hence the scale-aware absolute floor).
        for k in ["A", "B", "E", "C", "x0", "T", "t_d", "feedback_state"]:
            mine, theirs = getattr(ab, k)[i], getattr(a, k)
            atol = 1e-12 * max(1.0, np.max(np.abs(theirs)))
            np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=atol, err_msg=k)
        assert ab.feedback_d[i] == pytest.approx(a.feedback_d, rel=1e-12, abs=1e-12)
        assert ab.hf_gain[i] == pytest.approx(a.hf_gain, rel=1e-12)
        np.testing.assert_allclose(ab.zero_dynamics_eigenvalues[i], a.zeros, rtol=1e-9)


def test_batch_xi_and_input_match_per_unit(seed_table):
    ab = wrap_batch(plant_matrices(seed_table))
    rng = np.random.default_rng(0)
    x = ab.x0 + rng.normal(size=ab.x0.shape)
    d = seed_table["d"].to_numpy(float)
    nu = rng.normal(size=len(seed_table))
    xi, v = ab.chain_coordinates(x, d), ab.linearizing_input(x, d, nu)
    assert xi.shape == (6, 3) and v.shape == (6,)
    for i, row in enumerate(_rows(seed_table)):
        a = wrap(turbine_governor(row))
        np.testing.assert_allclose(xi[i], a.chain_coordinates(x[i], d[i]), rtol=1e-12, atol=1e-12)
        assert v[i] == pytest.approx(a.linearizing_input(x[i], d[i], nu[i]), rel=1e-12)


def test_batch_on_a_large_table(seed_table):
    big = pd.concat([seed_table] * 5_000, ignore_index=True)  # 30 000 units
    ab = wrap_batch(plant_matrices(big))
    assert ab.T.shape == (30_000, 3, 4)
    # Copies of G1 every sixth row: the same zero, to rounding.
    z = ab.zero_dynamics_eigenvalues[::6, 0]
    np.testing.assert_allclose(z, np.full(z.shape, -0.625 + 0j), rtol=1e-12)


# --------------------------------------------------------------------------- #
# One wrapping: the per-unit agent is the batch of one, checked by other routes
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("family", ["turbine-governor", "reheat"])
@pytest.mark.parametrize("q", [0, 1, 2])
def test_per_unit_agent_is_the_batch_unit_exactly(seed_table, family, q):
    ab = wrap_batch(plant_matrices(seed_table, family=family), input_integrators=q)
    for i, row in enumerate(_rows(seed_table)):
        a = wrap(build_plant(family, row), input_integrators=q)
        for k in ["A", "B", "E", "C", "x0", "T", "t_d", "feedback_state",
                  "zero_dynamics_eigenvalues"]:  # fmt: skip
            np.testing.assert_array_equal(getattr(a, k), getattr(ab, k)[i], err_msg=k)
        assert (a.feedback_d, a.hf_gain) == (ab.feedback_d[i], ab.hf_gain[i])
        assert a.name == row["name"]
        assert not a.T.flags.writeable and not a.zeros.flags.writeable


def _zero_dynamics_by_scipy(A, B, C, rho):
    """Zero dynamics of one plant: kernel of [C; …; CA^(ρ−1)] by SVD (scipy), explicit powers."""
    from scipy.linalg import null_space

    powers = [C @ np.linalg.matrix_power(A, k) for k in range(rho + 1)]
    A_cl = A - np.outer(B, powers[rho]) / (powers[rho - 1] @ B)
    basis = null_space(np.vstack(powers[:rho]))
    return np.sort(np.linalg.eigvals(basis.T @ A_cl @ basis).astype(complex))


@pytest.mark.parametrize(
    ("family", "options"),
    [("turbine-governor", {}), ("reheat", {}), ("reheat", {"F_hp": 0.0}), ("hydro", {})],
)
def test_batch_zero_dynamics_equal_an_independent_single_unit_route(seed_table, family, options):
    table = seed_table.assign(S_n=[250.0, 40.0, 100.0, 600.0, 75.0, 1000.0])
    batch = plant_matrices(table, family=family, **options)
    from dispatch.model.agent import _relative_degree, _zero_dynamics_batch

    rho = int(_relative_degree(batch.A, batch.B, batch.C)[0])
    assert rho == {"hydro": 1, "reheat": 3 if options else 2}.get(family, 2)
    zd = _zero_dynamics_batch(batch.A, batch.B, batch.C, rho)
    for i in range(len(batch)):
        theirs = _zero_dynamics_by_scipy(batch.A[i], batch.B[i], batch.C[i], rho)
        # Two orthonormal kernel bases (QR, SVD) of a well-conditioned 3×3/4×4 system.
        np.testing.assert_allclose(zd[i], theirs, rtol=1e-9, atol=1e-12)
        zeros = np.asarray(control.zeros(batch.plant(i).sys[0, 0]))
        zeros = np.sort(zeros[np.argsort(np.abs(zeros))][: batch.A.shape[-1] - rho])
        np.testing.assert_allclose(zd[i], zeros, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("q", [0, 1, 2])
def test_coordinates_equal_explicit_matrix_powers(seed_table, q):
    # The wrapping builds C_e A_e^k by repeated products; compare with matrix_power.
    for row in _rows(seed_table):
        a = wrap(turbine_governor(row), input_integrators=q)
        rows = [a.C @ np.linalg.matrix_power(a.A, k) for k in range(a.order + 1)]
        scale = max(1.0, np.max(np.abs(rows[-1])))
        np.testing.assert_allclose(a.T, np.vstack(rows[:-1]), rtol=1e-12, atol=1e-12 * scale)
        np.testing.assert_allclose(a.feedback_state, rows[-1], rtol=1e-12, atol=1e-12 * scale)
        t_d = [0.0] + [rows[k - 2] @ a.E for k in range(2, a.order + 1)]
        np.testing.assert_allclose(a.t_d, t_d, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- #
# Machine bases through the wrapping
# --------------------------------------------------------------------------- #


def test_machine_base_leaves_zeros_and_gains_invariant(seed_table):
    # D/(2H), K_m/(T_m T_e) and droop·swing = K_e/(2 H R) do not depend on the base
    # (see dispatch.model.plant.to_system_base), so neither do the zeros, the
    # high-frequency gain or C A² E; only the speed's coupling to P changes.
    table = seed_table.assign(S_n=[250.0, 40.0, 100.0, 600.0, 75.0, 1000.0])
    on_sn = wrap_batch(plant_matrices(table))
    on_base = wrap_batch(plant_matrices(seed_table))
    np.testing.assert_allclose(on_sn.zero_dynamics_eigenvalues, on_base.zero_dynamics_eigenvalues,
                               rtol=1e-12)  # fmt: skip
    np.testing.assert_allclose(on_sn.hf_gain, on_base.hf_gain, rtol=1e-14)
    np.testing.assert_allclose(on_sn.feedback_d, on_base.feedback_d, rtol=1e-12)
    ratio = table["S_n"].to_numpy() / 100.0
    np.testing.assert_allclose(on_sn.A[:, 2, 0], on_base.A[:, 2, 0] / ratio, rtol=1e-14)


def test_wrap_table_machine_base_bit_for_bit_and_cached_apart():
    import dispatch
    from dispatch.model.agent import wrap_table

    table = dispatch.load_scenario().generators
    plain = wrap_table(table)
    same = wrap_table(table.assign(S_n=100.0))  # S_n = S_base: the same numbers
    for k in ["A", "B", "E", "C", "x0", "T", "t_d", "feedback_state", "feedback_d",
              "hf_gain", "zero_dynamics_eigenvalues"]:  # fmt: skip
        np.testing.assert_array_equal(getattr(same, k), getattr(plain, k), err_msg=k)
    other = wrap_table(table.assign(S_n=250.0))
    assert other is not plain and other is wrap_table(table.assign(S_n=250.0))
    assert not np.array_equal(other.A, plain.A)


def test_machine_base_through_a_simulation():
    import dispatch

    s = dispatch.load_scenario("seed")
    plain = dispatch.simulate(s, horizon_s=5, samples=21)
    # S_n = S_base in a column: the same run, bit for bit.
    same = dispatch.simulate(s.replace(generators=s.generators.assign(S_n=100.0)),
                             horizon_s=5, samples=21)  # fmt: skip
    pd.testing.assert_frame_equal(same.trajectories, plain.trajectories, check_exact=True)
    # S_n = 2.5 S_base: exact linearization makes P(t) independent of the plant, and
    # with P(t) given, dω/dt = −D/(2H) ω + w0 (P − d)/(2 H S_n) from ω(0) = 0 gives
    # ω(t) scaled by S_base/S_n = 0.4 at every instant (H, D per unit on S_n).
    big = dispatch.simulate(s.replace(generators=s.generators.assign(S_n=250.0)),
                            horizon_s=5, samples=21)  # fmt: skip
    a, b = plain.trajectories, big.trajectories
    # Two exact (matrix-exponential) runs of different closed loops: P agrees to ~1e-11 MW.
    np.testing.assert_allclose(b["P_mw"], a["P_mw"], rtol=0, atol=1e-8)
    scale = np.max(np.abs(a["omega_rad_s"]))
    np.testing.assert_allclose(b["omega_rad_s"], 0.4 * a["omega_rad_s"], rtol=0, atol=1e-8 * scale)
    assert scale > 1.0  # the speeds do move: the check is not vacuous
