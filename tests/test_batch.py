"""Sweeps with dispatch.simulate_batch: results per variant, against single runs, on Dask."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest

import dispatch
from dispatch.batch import _random_variants, random_scenario, random_table

HORIZON, SAMPLES = 100.0, 201  # variants of the seed converge to 1e-4 within 30-80 s
TOL = 1e-4


@pytest.fixture(scope="module")
def seed():
    return dispatch.load_scenario("seed")


def _variant_scenario(base, var, k):
    table = base.generators.copy()
    table["d"], table["beta"], table["xi"] = var.d[k], var.beta[k], var.xi[k]
    return base.replace(generators=table)


def _units(df):
    return [c for c in df.columns if c.startswith("p_mw[")]


@pytest.fixture(scope="module")
def sweep(seed):
    return dispatch.simulate_batch(
        seed, variants=12, seed=7, horizon_s=HORIZON, samples=SAMPLES, chunk_size=5
    )


def test_result_table_has_one_row_per_variant(sweep, seed):
    assert list(sweep["variant"]) == list(range(12))
    assert _units(sweep) == [f"p_mw[{n}]" for n in seed.generators.index]
    for col in ("converged", "time_to_converge_s", "multiplier", "price", "error_mw",
                "reference_multiplier", "reference_price", "total_demand_mw"):  # fmt: skip
        assert col in sweep.columns
    assert sweep["converged"].all()
    assert (sweep["error_mw"] <= TOL).all() and (sweep["balance_error_mw"] <= TOL).all()
    # every variant lands on its own reference, which moves with its demand and costs
    assert sweep["reference_multiplier"].nunique() == 12
    np.testing.assert_allclose(sweep["multiplier"], sweep["reference_multiplier"], atol=TOL)
    np.testing.assert_allclose(sweep["price"], sweep["reference_price"], atol=TOL)
    long = sweep.attrs["dispatch"]
    assert list(long.columns) == ["variant", "unit", "p_mw", "reference_p_mw"]
    assert len(long) == 12 * 6
    np.testing.assert_allclose(long["p_mw"], long["reference_p_mw"], atol=TOL)
    # demand stays feasible and sums match the balance
    d = _random_variants(seed, 12, 0.1, 7).d
    np.testing.assert_allclose(sweep["total_demand_mw"], d.sum(axis=1))
    np.testing.assert_allclose(sweep[_units(sweep)].sum(axis=1), d.sum(axis=1), atol=TOL)


@pytest.mark.parametrize("k", [0, 6, 11])
def test_variants_agree_with_single_runs(sweep, seed, k):
    var = _random_variants(seed, 12, 0.1, 7)
    single = dispatch.simulate(_variant_scenario(seed, var, k), horizon_s=HORIZON, samples=SAMPLES)
    row = sweep.loc[k]
    np.testing.assert_allclose(row[_units(sweep)].to_numpy(float), single.final_dispatch.to_numpy(),
                               rtol=0, atol=1e-6)  # fmt: skip
    assert row["multiplier"] == pytest.approx(float(np.mean(single.mu[-1])), abs=1e-6)
    assert row["price"] == pytest.approx(float(single.price[-1]), abs=1e-6)
    assert bool(row["converged"]) == single.converged
    # both runs sample the same grid; the first sample within the tolerance agrees
    step = HORIZON / (SAMPLES - 1)
    assert row["time_to_converge_s"] == pytest.approx(single.time_to_converge_s, abs=step + 1e-9)
    assert row["reference_multiplier"] == pytest.approx(single.equilibrium.multiplier, abs=1e-9)


def test_listed_overrides_and_market(seed):
    names = list(seed.generators.index)
    variants = [
        {},
        {"demand_mw": {"G5": 23.0}},  # the text's demand
        {"beta": seed.generators["beta"].to_numpy() + 1.0, "p0": 90.0},
        {"xi": 0.8, "a": 0.2},
    ]
    df = dispatch.simulate_batch(seed, variants=variants, horizon_s=HORIZON, samples=SAMPLES)
    assert df["converged"].all()
    ref = dispatch.equilibrium(seed)
    np.testing.assert_allclose(
        df.loc[0, _units(df)].to_numpy(float), ref.dispatch.to_numpy(), atol=TOL
    )
    text = dispatch.equilibrium("seed-text-demand")
    np.testing.assert_allclose(
        df.loc[1, _units(df)].to_numpy(float), text.dispatch.to_numpy(), atol=TOL
    )
    assert df.loc[1, "reference_multiplier"] == pytest.approx(text.multiplier, abs=1e-9)
    # the price is p0 − a·Σd; the dispatch moves with the costs (β shifts only μ)
    shifted = dispatch.equilibrium(seed, p0=90.0)
    assert df.loc[2, "reference_price"] == pytest.approx(shifted.price, abs=1e-9)
    np.testing.assert_allclose(
        df.loc[2, _units(df)].to_numpy(float), ref.dispatch.to_numpy(), atol=TOL
    )
    assert df.loc[2, "reference_multiplier"] == pytest.approx(shifted.multiplier - 1.0, abs=1e-9)
    steep = dispatch.equilibrium(seed, a=0.2)
    assert df.loc[3, "reference_price"] == pytest.approx(steep.price, abs=1e-9)
    assert np.max(np.abs(df.loc[3, _units(df)].to_numpy(float) - steep.dispatch.to_numpy())) > 0.1
    assert names == [c[5:-1] for c in _units(df)]


def test_list_of_scenarios_groups_by_structure():
    seed = dispatch.load_scenario("seed")
    text = dispatch.load_scenario("seed-text-demand")
    formation = dispatch.load_scenario("formation")
    df = dispatch.simulate_batch([seed, formation, text], horizon_s=HORIZON, samples=SAMPLES)
    assert list(df["variant"]) == [0, 1, 2]
    assert list(df["method"]) == ["batch-explicit", "exact", "batch-explicit"]
    assert df.loc[[0, 2], "converged"].all()
    single = dispatch.simulate(text, horizon_s=HORIZON, samples=SAMPLES)
    np.testing.assert_allclose(df.loc[2, _units(df)].to_numpy(float), single.final_dispatch.to_numpy(),
                               atol=1e-6)  # fmt: skip


def test_progress_callback_and_text():
    seen = []
    dispatch.simulate_batch("seed", variants=7, chunk_size=3, horizon_s=10, samples=11,
                            progress=lambda done, total: seen.append((done, total)))  # fmt: skip
    assert seen == [(3, 7), (6, 7), (7, 7)]
    from dispatch.batch import _progress_printer

    buf = io.StringIO()
    _progress_printer(buf)(3, 7)
    assert buf.getvalue().startswith("simulate_batch: 3/7 variants (43%)")


def test_bad_input_is_reported():
    with pytest.raises(dispatch.DispatchError, match="unknown key"):
        dispatch.simulate_batch("seed", variants=[{"T_m": 0.3}], horizon_s=1, samples=2)
    with pytest.raises(dispatch.DispatchError, match="chunk_size"):
        dispatch.simulate_batch("seed", variants=2, chunk_size=0)
    with pytest.raises(dispatch.DispatchError, match="at least one"):
        dispatch.simulate_batch("seed", variants=0)
    with pytest.raises(dispatch.DispatchError):
        dispatch.simulate_batch("seed", variants=[{"d": [1.0, 2.0]}], horizon_s=1, samples=2)
    with pytest.raises(dispatch.InfeasibleError):
        dispatch.simulate_batch("seed", variants=[{"d": 100.0}], horizon_s=1, samples=2)


def test_synthetic_tables_follow_the_seed_ranges():
    t = random_table(500, seed=3)
    assert t.equals(random_table(500, seed=3))
    valid = dispatch.read_table(t)
    assert (valid["K_e"] == valid["K_m"]).all()
    assert ((valid["p_max"] - valid["p_min"]) >= 0).all() and (valid["p_max"] <= 50).all()
    total = valid["d"].sum()
    assert valid["p_min"].sum() < total < valid["p_max"].sum()
    s = random_scenario(60, seed=3)
    eq = dispatch.equilibrium(s)
    assert (eq.at_limit != "").any() and (eq.at_limit == "").any()  # some units on limits


# --------------------------------------------------------------------------- #
# Dask: the same chunks on a local cluster give the same table
# --------------------------------------------------------------------------- #


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as c:
        yield c


def test_dask_client_gives_the_local_results(cluster, seed):
    from dask.distributed import Client

    local = dispatch.simulate_batch(
        seed, variants=6, seed=11, chunk_size=2, horizon_s=30, samples=31
    )
    seen = []
    with Client(cluster) as client:
        remote = dispatch.simulate_batch(seed, variants=6, seed=11, chunk_size=2, horizon_s=30,
                                         samples=31, client=client,
                                         progress=lambda d, t: seen.append(d))  # fmt: skip
        # a second sweep of the same base on the same client (its scattered copy of the
        # base must not be released with the first one's)
        again = dispatch.simulate_batch(seed, variants=6, seed=11, chunk_size=2, horizon_s=30,
                                        samples=31, client=client)  # fmt: skip
    pd.testing.assert_frame_equal(local, remote)
    pd.testing.assert_frame_equal(local, again)
    pd.testing.assert_frame_equal(local.attrs["dispatch"], remote.attrs["dispatch"])
    assert sorted(seen) == [2, 4, 6]


def test_dask_scheduler_address(cluster):
    local = dispatch.simulate_batch("seed", variants=3, seed=5, horizon_s=20, samples=21)
    remote = dispatch.simulate_batch("seed", variants=3, seed=5, horizon_s=20, samples=21,
                                     scheduler=cluster.scheduler_address)  # fmt: skip
    pd.testing.assert_frame_equal(local, remote)


def test_compiled_and_numpy_kernels_give_the_same_sweep(seed, monkeypatch):
    pytest.importorskip("numba")
    from dispatch import options
    from dispatch.integrate.compiled import chain_evaluator
    from dispatch.integrate.explicit import ChainSystem
    from dispatch.simulate import build_closed_loop

    # The same equations: the compiled right-hand side equals the numpy one to
    # rounding on states it was not probed with.
    chain = ChainSystem(build_closed_loop(seed), demand=np.tile(seed.generators["d"].to_numpy(), (5, 1)))
    fun = chain_evaluator(chain)
    assert fun is not None
    rng = np.random.default_rng(7)
    for _ in range(5):
        X = rng.standard_normal(chain.nb * chain.B * chain.N) * 50.0
        want = chain.rhs(X)
        np.testing.assert_allclose(fun(X), want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))

    compiled = dispatch.simulate_batch(seed, variants=5, seed=2, horizon_s=30, samples=31)
    monkeypatch.setattr(options, "COMPILED_KERNELS", False)
    plain = dispatch.simulate_batch(seed, variants=5, seed=2, horizon_s=30, samples=31)
    units = _units(plain)
    # The step-size control sees the rounding differences (error norms are summed
    # in another order), so the two sweeps may take different steps: they agree
    # to the integrator's own accuracy, not to rounding.
    np.testing.assert_allclose(
        compiled[units].to_numpy(), plain[units].to_numpy(), rtol=options.EXPLICIT_RTOL, atol=0
    )
    assert (compiled["converged"] == plain["converged"]).all()


def test_threads_do_not_change_the_results(seed):
    """Chunks in threads give the very numbers of chunks run one after the other."""
    kw = dict(variants=9, seed=5, horizon_s=30, samples=31, chunk_size=4)
    one = dispatch.simulate_batch(seed, workers=1, **kw)
    three = dispatch.simulate_batch(seed, workers=3, **kw)
    pd.testing.assert_frame_equal(one, three)
    pd.testing.assert_frame_equal(one.attrs["dispatch"], three.attrs["dispatch"])
    with pytest.raises(dispatch.DispatchError, match="workers"):
        dispatch.simulate_batch(seed, variants=2, workers=0)
