"""Monte-Carlo sweeps: vectorised estimators vs the library, efficiency vs the CRLB, seeding, Dask."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cameras.transforms import apply_T, invert_T, log_se3
from pipeline.estimation.estimators import estimate_closed_form, get_estimator
from pipeline.robot.kinematics import fk_points
from pipeline.vision.points import camera_points
from synth.accuracy import montecarlo as mc

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"
from pipeline.defaults import DEFAULT_T_PLANNED_ACTUAL

#: Trials a level in the efficiency test (the benchmark runs 10,000).
TRIALS = 2500
#: Batched and library estimates of the same draw agree to this many sigma: one implementation
#: (the single estimate is the batch of one), so rounding only, and the per-point fusion of the
#: 'weighted' row's data done point by point or at once.
AGREE_SIGMA = 1e-6
#: ... and their covariances (relative).
AGREE_COV_RTOL = 1e-6
#: basecal run's fused estimate on consistent data: efficiency at every level (issue 14).
FUSED_EFFICIENCY = 0.95
#: Monte-Carlo standard errors allowed below the efficiency target.
MC_SIGMAS = 3.0


@pytest.fixture(scope="module")
def rig():
    return mc.preset_rig("default")


@pytest.fixture(scope="module")
def pixel_sweep(rig):
    """The 'Done when' sweep, 0.1 to 3 px, measurement level, in-process."""
    return mc.run_sweeps(rig, [mc.parse_sweep("pixel_std=0.1:3:8")], trials=TRIALS, seed=2026)


# --------------------------------------------------------------------------- specs and rigs
def test_parse_sweep_forms():
    s = mc.parse_sweep("pixel_std=0.1:3:8")
    assert s.param == "pixel_std" and len(s.values) == 8
    np.testing.assert_allclose(s.values, np.geomspace(0.1, 3, 8))
    assert mc.parse_sweep("joint_std=1e-4,1e-3").values == (1e-4, 1e-3)
    np.testing.assert_allclose(mc.parse_sweep("displacement=0.5:2:4:lin").values, [0.5, 1.0, 1.5, 2.0])
    assert mc.parse_points("6,12,18,50").values == (6, 12, 18, 50)
    assert mc.parse_sweep("area_noise=0.01").param == "area_std_rel"
    for bad in ("pixel_std", "pixel_std=0:3:8", "nope=1,2", "pixel_std=1:2", "pixel_std=a,b", "joint_std=-1,2"):
        with pytest.raises(ValueError):
            mc.parse_sweep(bad)


def test_rig_levels_keep_the_geometry_consistent(rig):
    for r in (rig, mc.rig_at(rig, "n_points", 8), mc.rig_at(rig, "displacement", 1.5)):
        np.testing.assert_allclose(fk_points(r.robot, r.q_planned), r.grid, atol=1e-5)
        np.testing.assert_allclose(fk_points(r.robot, r.q_actual), apply_T(invert_T(r.T_planned_actual), r.grid),
                                   atol=1e-5)
    big = mc.rig_at(rig, "displacement", 1.5)
    np.testing.assert_allclose(log_se3(big.T_planned_actual), 1.5 * log_se3(DEFAULT_T_PLANNED_ACTUAL))
    assert mc.rig_at(rig, "pixel_std", 2.0).pixel_std == 2.0
    with pytest.raises(ValueError):
        mc.preset_rig("nope")


def test_rig_from_the_demo_dataset():
    from pipeline.io.dataset import load_truth

    r = mc.rig_from_dataset(str(DEMO))
    assert r.n_points == 18 and r.pixel_std == pytest.approx(0.3) and r.joint_std == pytest.approx(2e-4)
    d = log_se3(r.T_planned_actual @ invert_T(load_truth(str(DEMO))["T_planned_actual"]))
    assert np.all(np.abs(d[:3]) < 1.0) and np.all(np.abs(d[3:]) < 2e-3)  # the encoders' estimate
    res = mc.run_sweeps(r, [mc.parse_sweep("pixel_std=0.3")], trials=200, seed=1)
    assert res.data["sweeps"][0]["levels"][0]["estimators"]["fused"]["n_ok"] == 200


# --------------------------------------------------------------------------- vectorised == library
@pytest.mark.parametrize("shape", ["sphere", "disc"])
def test_batched_points_equal_the_pipeline(shape, rig):
    import dataclasses

    r = dataclasses.replace(rig, shape=shape)
    tb = mc.true_blobs(r)
    rng = np.random.default_rng(4)
    uv = tb["uv"].reshape(-1, 2) + rng.normal(0, 0.5, (36, 2))
    A = tb["area"].reshape(-1) * (1 + 0.01 * rng.normal(size=36))
    p1, C1 = mc.camera_points_batch(r, uv, A, 0.5, 0.005 * A)
    p2, C2 = camera_points(r.camera_model(), uv, A, pixel_std=0.5, area_std_px2=0.005 * A)
    np.testing.assert_allclose(p1, p2, atol=1e-9)
    np.testing.assert_allclose(C1, C2, rtol=1e-5, atol=1e-10)


@pytest.mark.parametrize("pixel_std", [0.1, 3.0])
def test_batched_estimators_equal_the_library(rig, pixel_std):
    r = mc.rig_at(rig, "pixel_std", pixel_std)
    draws = mc.draw_measurements(r, 6, np.random.default_rng(11))
    batch = mc.estimate_all_batch(draws)
    for m in range(len(draws)):
        lib = mc.estimate_all_library(mc._draw_pairs(draws, m))
        for name in mc.ESTIMATORS:
            T, cov, _ = lib[name]
            dev = np.abs(log_se3(batch[name][0][m] @ invert_T(T))) / np.sqrt(np.diag(cov))
            assert np.all(dev < AGREE_SIGMA), (name, m, dev)
            np.testing.assert_allclose(batch[name][1][m], cov, rtol=AGREE_COV_RTOL, atol=1e-9 * np.abs(cov).max())


def test_closed_form_equals_scipy_align_vectors_and_the_library(rig):
    draws = mc.draw_measurements(rig, 5, np.random.default_rng(2))
    pp, pa = draws.cam_pp, draws.cam_pa
    res = get_estimator("closed-form").estimate_batch(pp, pa)
    T, ok = res.T_planned_actual, res.ok
    assert ok.all() and res.converged.all()
    for m in range(5):
        a, b = pp[m] - pp[m].mean(0), pa[m] - pa[m].mean(0)
        R_scipy = Rotation.align_vectors(a, b)[0].as_matrix()  # the peer implementation
        np.testing.assert_allclose(T[m, :3, :3], R_scipy, atol=1e-10)
        np.testing.assert_allclose(T[m], estimate_closed_form(pp[m], pa[m]).T_planned_actual, atol=1e-10)


#: The sweeps' fused row against basecal run's stages on the same pairs (sigmas): the same
#: estimator from two starts (the run starts from the Kalman filter's end point), each within
#: ML_TOL_SIGMA of the stationary point.
RUN_AGREE_SIGMA = 1e-4


def _point_pairs(sensor, pp, pa, cp, ca):
    from pipeline.estimation.pairs import PointPairs

    n = len(pp)
    return PointPairs(sensor, np.arange(n), np.arange(n), np.arange(n, 2 * n), pp, pa, cp, ca)


def test_fused_row_is_what_basecal_run_does(rig):
    """The fused row (consistency test, then the fused ML or the fallback) is basecal run's stages 5-6:
    on consistent draws the fused estimate, on a draw with the encoders biased the fallback."""
    from pipeline.estimation.consistency import check_consistency
    from pipeline.estimation.stages import estimate_sensor, fuse_sensors

    r = mc.rig_at(rig, "pixel_std", 0.3)
    draws = mc.draw_measurements(r, 6, np.random.default_rng(5))
    draws.enc_pa[5] += [0.6, -0.4, 0.3]  # an encoder bias far beyond the encoders' noise
    batch = get_estimator("fused").estimate_batch(*draws.sensor("both"), sensors=draws.labels("both"))
    assert batch.info["consistent"].tolist() == [True] * 5 + [False]
    for m in range(6):
        pairs = {s: _point_pairs(s, *(a[m] for a in draws.sensor(s))) for s in ("camera", "encoders")}
        est = {s: estimate_sensor(p, reference=False) for s, p in pairs.items()}
        cons = check_consistency(est["camera"], est["encoders"])
        fusion = fuse_sensors(pairs, est, cons)
        assert fusion.trusted == bool(batch.info["consistent"][m])
        dev = log_se3(batch.T_planned_actual[m] @ invert_T(fusion.T_planned_actual))
        assert np.sqrt(dev @ np.linalg.solve(fusion.covariance, dev)) < RUN_AGREE_SIGMA, m
        np.testing.assert_allclose(batch.covariance[m], fusion.covariance, rtol=1e-4)
    assert fusion.fallback_sensor == batch.info["fallback_sensor"][5]  # a rigid shift: both fit their noise


#: Consistent sensors (issue 14, done-when (b)): measurement-level trials, and the most that
#: basecal run's consistency test may flag at its 99.9 % level (1 %; 0.1 % expected). The
#: benchmark (benchmarks/bench_estimators.py) runs 1,000.
CONSISTENCY_TRIALS = 200
CONSISTENCY_MAX_FLAGS = 2


def test_consistent_sensors_are_not_flagged(rig):
    """Camera-only and encoder-only estimates of the same draws, through basecal run's own stages
    (estimate_sensor, check_consistency): flagged no more than the test's level allows, and the
    fused row decides the same on every draw."""
    from pipeline.estimation.consistency import check_consistency
    from pipeline.estimation.stages import estimate_sensor

    draws = mc.draw_measurements(rig, CONSISTENCY_TRIALS, np.random.default_rng(14))
    flags = []
    for m in range(CONSISTENCY_TRIALS):
        est = {s: estimate_sensor(_point_pairs(s, *(a[m] for a in draws.sensor(s))), reference=False)
               for s in ("camera", "encoders")}
        flags.append(not check_consistency(est["camera"], est["encoders"]).consistent)
    assert sum(flags) <= CONSISTENCY_MAX_FLAGS, sum(flags)
    batch = get_estimator("fused").estimate_batch(*draws.sensor("both"), sensors=draws.labels("both"))
    assert (~batch.info["consistent"]).tolist() == flags


def test_library_backend_gives_the_batch_numbers(rig):
    sw = [mc.Sweep("pixel_std", (0.5,))]
    a = mc.run_sweeps(rig, sw, trials=12, seed=3, backend="library").raw[(0, 0)]
    b = mc.run_sweeps(rig, sw, trials=12, seed=3).raw[(0, 0)]
    assert a["ok"].all() and b["ok"].all()
    sd = np.sqrt(np.mean(b["e"] ** 2, axis=0))
    assert np.all(np.abs(a["e"] - b["e"]) < AGREE_SIGMA * sd)


# --------------------------------------------------------------------------- accuracy vs the bound
def test_efficient_estimators_reach_the_bound(pixel_sweep):
    levels = pixel_sweep.data["sweeps"][0]["levels"]
    assert [lv["value"] for lv in levels][0] == pytest.approx(0.1) and levels[-1]["value"] == pytest.approx(3.0)
    for lv in levels:
        for name, target in (("weighted", 0.9), ("fused", FUSED_EFFICIENCY)):
            e = lv["estimators"][name]
            assert e["n_ok"] == TRIALS
            for w in ("t", "r"):
                assert e[f"efficiency_{w}"] >= target - MC_SIGMAS * e[f"efficiency_{w}_se"], (lv["value"], name, w, e)
                assert e[f"efficiency_{w}"] <= 1.0 + MC_SIGMAS * e[f"efficiency_{w}_se"], (lv["value"], name, w, e)


def test_unweighted_closed_form_falls_short_under_anisotropic_noise(pixel_sweep):
    levels = pixel_sweep.data["sweeps"][0]["levels"]
    for lv in levels[:4]:  # up to ~0.4 px the camera's depth noise dwarfs its lateral noise
        cf, w = lv["estimators"]["closed_form"], lv["estimators"]["camera"]
        assert cf["efficiency_t"] < 0.5 and cf["efficiency_r"] < 0.5
        assert cf["efficiency_t"] < w["efficiency_t"] - 10 * w["efficiency_t_se"]
        # the paper's Gauss-Newton converges to the same unweighted least squares
        assert lv["estimators"]["paper"]["rmse_t_mm"] == pytest.approx(cf["rmse_t_mm"], rel=1e-6)
    assert levels[0]["estimators"]["closed_form"]["efficiency_t"] < 0.1


def test_fusion_beats_both_sensors(pixel_sweep):
    for l, lv in enumerate(pixel_sweep.data["sweeps"][0]["levels"]):
        b = lv["crlb"]
        assert b["fused"]["rmse_t_mm"] < min(b["camera"]["rmse_t_mm"], b["encoders"]["rmse_t_mm"])
        raw = pixel_sweep.raw[(0, l)]
        j = {n: mc.ESTIMATORS.index(n) for n in ("fused", "camera", "encoders")}
        for sl in (slice(0, 3), slice(3, 6)):
            sq = {n: np.sum(raw["e"][:, k, sl] ** 2, axis=1) for n, k in j.items()}
            for other in ("camera", "encoders"):
                d = sq["fused"] - sq[other]  # paired: the same draws
                assert d.mean() < MC_SIGMAS * d.std(ddof=1) / np.sqrt(len(d)), (lv["value"], other)
        if lv["value"] < 0.5:  # where the camera adds a lot, strictly better on these draws
            assert lv["checks"]["fused_below_single_t"] and lv["checks"]["fused_below_single_r"]


def test_reported_covariances_are_honest(pixel_sweep):
    from synth.accuracy.crlb import nees_band

    levels = pixel_sweep.data["sweeps"][0]["levels"]
    for name in mc.ESTIMATORS:  # the unweighted baselines too: they report a sandwich covariance
        means = []
        for lv in levels:
            n = lv["estimators"][name]["nees"]
            lo, hi = nees_band(n["n"], probability=0.9999)  # 48 checks: a Bonferroni-wide band each
            assert lo <= n["mean"] <= hi, (name, lv["value"], n)
            means.append(n["mean"])
        lo, hi = nees_band(TRIALS * len(levels), probability=0.999)  # and the pooled band
        assert lo <= np.mean(means) <= hi, (name, means)


# --------------------------------------------------------------------------- seeding and scale-out
def _same(a, b):
    assert a.raw.keys() == b.raw.keys()
    for k in a.raw:
        for f in ("e", "nees", "ok"):
            assert np.array_equal(a.raw[k][f], b.raw[k][f], equal_nan=True), (k, f)
    strip = lambda d: {k: v for k, v in d.items() if k not in ("timing",)}  # noqa: E731
    sa, sb = strip(a.data), strip(b.data)
    sa["setup"] = {**sa["setup"], "scheduler": None}
    sb["setup"] = {**sb["setup"], "scheduler": None}
    for s in sa["sweeps"] + sb["sweeps"]:
        for lv in s["levels"]:
            lv.pop("simulate_s", None)
            for e in lv["estimators"].values():
                e.pop("seconds", None)
    assert sa == sb


SMALL = [mc.parse_sweep("pixel_std=0.2,2"), mc.parse_points("6,18")]


def test_same_seed_same_numbers_different_seed_different(rig):
    a = mc.run_sweeps(rig, SMALL, trials=300, seed=9, chunk_size=100)
    b = mc.run_sweeps(rig, SMALL, trials=300, seed=9, chunk_size=100)
    _same(a, b)
    c = mc.run_sweeps(rig, SMALL, trials=300, seed=10, chunk_size=100)
    assert not np.array_equal(a.raw[(0, 0)]["e"], c.raw[(0, 0)]["e"])


def test_local_scheduler_gives_the_in_process_numbers(rig):
    """``scheduler='local'``: a dask.distributed LocalCluster on all cores."""
    pytest.importorskip("distributed")
    a = mc.run_sweeps(rig, SMALL, trials=300, seed=4, chunk_size=100)
    b = mc.run_sweeps(rig, SMALL, trials=300, seed=4, chunk_size=100, scheduler="local")
    _same(a, b)
    assert b.data["setup"]["scheduler"] == "local"


def test_tcp_scheduler_on_a_local_cluster(rig):
    """A running dask.distributed LocalCluster reached by its tcp:// address."""
    distributed = pytest.importorskip("distributed")
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://")
        b = mc.run_sweeps(rig, SMALL[:1], trials=200, seed=6, chunk_size=50, scheduler=addr)
        with distributed.Client(addr) as client:
            c = mc.run_sweeps(rig, SMALL[:1], trials=200, seed=6, chunk_size=50, scheduler=client)
    a = mc.run_sweeps(rig, SMALL[:1], trials=200, seed=6, chunk_size=50)
    _same(a, b)
    _same(a, c)


def test_bad_options(rig):
    with pytest.raises(ValueError):
        mc.run_sweeps(rig, SMALL, trials=10, scheduler="bogus")
    with pytest.raises(ValueError):
        mc.run_sweeps(rig, SMALL, trials=10, level="nope")
    with pytest.raises(ValueError):
        mc.run_sweeps(rig, [mc.parse_sweep("image_noise_std=0.01")], trials=10)


@pytest.mark.render
@pytest.mark.slow
def test_image_level_renders_and_extracts(rig):
    res = mc.run_sweeps(rig, [mc.Sweep("pixel_std", (0.3,))], trials=1, level="image", seed=0, reference_trials=0)
    lv = res.data["sweeps"][0]["levels"][0]
    for name in mc.ESTIMATORS:
        assert lv["estimators"][name]["n_ok"] == 1, name
    fused = lv["estimators"]["fused"]["rmse_t_mm"]
    assert fused < 5 * lv["crlb"]["fused"]["rmse_t_mm"]  # one trial: loosely at the bound
    assert res.data["timing"]["per_trial_s"] > 0
    print(f"image level: {res.data['timing']['per_trial_s']:.2f} s a trial")


# --------------------------------------------------------------------------- the registry
def test_a_registered_estimator_appears_in_the_sweeps(rig):
    """Adding an estimator is one class: the sweep runs it (its default row, on the baseline data)."""
    from pipeline.estimation.estimators import ESTIMATORS, Estimator, estimate_closed_form, register

    @register
    class Toy(Estimator):
        name = "toy"
        description = "the closed form, one trial at a time"

        def estimate(self, p_planned, p_actual, cov_planned=None, cov_actual=None, **options):
            return estimate_closed_form(p_planned, p_actual)

    try:
        assert mc.ESTIMATORS[-1] == "toy" and mc.ESTIMATOR_INFO["toy"]["data"] == "baseline"
        res = mc.run_sweeps(rig, [mc.Sweep("pixel_std", (0.5,))], trials=40, seed=4)
        lv = res.data["sweeps"][0]["levels"][0]["estimators"]
        assert lv["toy"]["n_ok"] == 40 and lv["toy"]["label"] == "the closed form, one trial at a time"
        assert lv["toy"]["rmse_t_mm"] == pytest.approx(lv["closed_form"]["rmse_t_mm"], rel=1e-9)
        assert res.data["setup"]["estimators"]["toy"]["bound"] == "camera"
    finally:
        ESTIMATORS.pop("toy")
    assert "toy" not in mc.ESTIMATORS
