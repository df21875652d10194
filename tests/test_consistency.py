"""When the sensors disagree: the consistency test, and a fused estimate never worse than both sensors.

Synthetic point pairs with known noise (the consistency test's false-alarm
rate, its verdict on a bias, the fallback), then the embedded demo dataset
with bad joints (the fused estimate uses the single-sensor robust fits'
outlier decisions, not an order-dependent gate) and with a wrong target
radius in the manifest (the camera's scale is off: ``basecal run`` says so
and exits 3).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cameras.transforms import apply_T, invert_T, log_se3, rotation_angle
from pipeline import defaults
from pipeline.estimation.consistency import CONSISTENCY_LEVEL, check_consistency
from pipeline.estimation.pairs import PointPairs
from pipeline.estimation.stages import estimate_sensor, fuse_sensors
from pipeline.io.dataset import load_truth
from pipeline.run import run_pipeline
from synth.app.cli import main
from synth.app.run_cmd import EXIT_INCONSISTENT

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

#: Camera-like point noise: lateral and depth one-sigma, mm (depth along base z).
CAM_STD_XY, CAM_STD_Z = 0.3, 1.2
#: Encoder-like point noise, mm.
ENC_STD = 0.05
#: The fused estimate (exact ML) against the filter's end point (frozen weights), sigmas.
FILTER_VS_EXACT_SIGMA = 0.05
#: Trials of the false-alarm test, and the most alarms allowed (1 %; 0.1 % expected).
FALSE_ALARM_TRIALS = 300
FALSE_ALARM_MAX = 3
#: A camera depth-scale bias (a wrong target radius): every camera point this much further from the
#: camera, relative. A scale about the camera's centre, the same at both bases, moves the camera-only
#: translation by ``s (t + (R - I) c)`` (about 2 mm here, in x and y): more than 10 sigma.
SCALE_BIAS = 0.05
#: Joint error of the outlier frames, rad (the issue's example).
OUTLIER_JOINT_RAD = 0.05
#: The fused estimate on outliers: at most this factor of the encoders' own error (the two use the same
#: outlier decisions; the camera adds little, and at 30 % outliers the encoders' Huber fit and the
#: fused least squares weigh the remaining points differently).
OUTLIER_FUSED_FACTOR = 1.25


def _pairs(rng, sensor, std, scale=0.0, n=18):
    T = defaults.DEFAULT_T_PLANNED_ACTUAL
    p_planned = defaults.default_grid(n)
    p_actual = apply_T(invert_T(T), p_planned)
    C = np.broadcast_to(np.diag(np.square(std)), (n, 3, 3)).copy()
    # the camera is fixed to each base: a scale error about its centre, the same in both base frames
    c = defaults.DEFAULT_T_BASE_CAMERA[:3, 3]
    pp = c + (1 + scale) * (p_planned - c) + rng.normal(size=(n, 3)) * std
    pa = c + (1 + scale) * (p_actual - c) + rng.normal(size=(n, 3)) * std
    return PointPairs(sensor, np.arange(n), np.arange(n), np.arange(n) + n, pp, pa, C, C.copy())


def _both(rng, scale=0.0):
    cam = _pairs(rng, "camera", np.array([CAM_STD_XY, CAM_STD_XY, CAM_STD_Z]), scale)
    enc = _pairs(rng, "encoders", np.full(3, ENC_STD))
    return cam, enc, {"camera": estimate_sensor(cam, reference=False), "encoders": estimate_sensor(enc, reference=False)}


def _t_err(T):
    return float(np.linalg.norm(T[:3, 3] - defaults.DEFAULT_T_PLANNED_ACTUAL[:3, 3]))


def test_false_alarms_at_the_stated_level():
    rng = np.random.default_rng(14)
    alarms, p = 0, []
    for _ in range(FALSE_ALARM_TRIALS):
        _, _, est = _both(rng)
        c = check_consistency(est["camera"], est["encoders"])
        alarms += not c.consistent
        p.append(c.p_value)
    assert alarms <= FALSE_ALARM_MAX, alarms
    # the p-values of an honest test are uniform: their median near 0.5
    assert 0.35 < np.median(p) < 0.65, np.median(p)
    assert CONSISTENCY_LEVEL == 0.999


def test_a_scale_bias_is_flagged_carried_by_its_axes_and_the_fusion_falls_back():
    rng = np.random.default_rng(3)
    cam, enc, est = _both(rng, scale=SCALE_BIAS)
    c = check_consistency(est["camera"], est["encoders"])
    assert not c.consistent and c.sigma > 10 and c.carried_by[0] in ("x", "y"), (c.sigma, c.carried_by)
    assert "disagree" in c.summary() and f"mostly {c.carried_by[0]}" in c.summary()
    fu = fuse_sensors({"camera": cam, "encoders": enc}, est, c)
    assert fu.decision == "fallback" and not fu.trusted and fu.fallback_sensor in ("camera", "encoders")
    worse = max(_t_err(e.result.T_planned_actual) for e in est.values())
    assert _t_err(fu.T_planned_actual) <= worse
    # the covariance covers the other sensor: the disagreement is within it
    other = est["camera" if fu.fallback_sensor == "encoders" else "encoders"].result.T_planned_actual
    d = log_se3(other @ invert_T(fu.T_planned_actual))
    assert d @ np.linalg.solve(fu.covariance, d) < 1.0
    assert any("disagree" in w for w in fu.warnings)


def test_consistent_sensors_fuse_with_the_filter():
    rng = np.random.default_rng(5)
    cam, enc, est = _both(rng)
    c = check_consistency(est["camera"], est["encoders"])
    fu = fuse_sensors({"camera": cam, "encoders": enc}, est, c)
    assert c.consistent and fu.decision == "kalman" and fu.trusted and not fu.excluded
    # the fused estimate is the exact ML of the filter's measurements (S(R) in the cost); the filter
    # ends at the frozen-weight fixed point: apart by the dS/dR term, a small fraction of a sigma
    d = log_se3(fu.T_planned_actual @ invert_T(fu.result.T_planned_actual))
    assert np.sqrt(d @ np.linalg.solve(fu.covariance, d)) < FILTER_VS_EXACT_SIGMA


# ------------------------------------------------------------------ on the demo dataset


def _truth():
    return np.asarray(load_truth(DEMO)["T_planned_actual"], float)


def _copy(tmp_path) -> tuple[Path, dict]:
    d = Path(shutil.copytree(DEMO, tmp_path / "ds"))
    return d, json.loads((d / "dataset.json").read_text())


def _err(T, truth):
    T = np.asarray(T, float)
    return np.linalg.norm(T[:3, 3] - truth[:3, 3]), np.degrees(rotation_angle(T[:3, :3] @ truth[:3, :3].T))


@pytest.mark.parametrize("n_bad", [4, 11])  # 11 of 36 frames: 30 %
def test_outlier_joints_are_left_out_by_the_encoders_own_fit(tmp_path, n_bad):
    d, m = _copy(tmp_path)
    rng = np.random.default_rng(n_bad)
    bad = rng.choice(len(m["frames"]), n_bad, replace=False)
    for i in bad:
        q = np.asarray(m["frames"][i]["joints"], float)
        q[rng.integers(3)] += OUTLIER_JOINT_RAD  # a shoulder or elbow joint: the tool point moves
        m["frames"][i]["joints"] = q.tolist()
    (d / "dataset.json").write_text(json.dumps(m))
    r = run_pipeline(d, reference=False)
    truth = _truth()
    e_enc = _err(r.sensors["encoders"]["T_planned_actual"], truth)[0]
    e_fused = _err(r.sensors["fused"]["T_planned_actual"], truth)[0]
    assert e_fused <= OUTLIER_FUSED_FACTOR * e_enc, (e_fused, e_enc)
    flagged = {p["point"] for p in r.sensors["encoders"]["residuals"] if not p["inlier"]}
    assert {g["point"] for g in r.sensors["fused"]["gated"] if g["sensor"] == "encoders"} == flagged
    assert all(g["sensor"] == "encoders" for g in r.sensors["fused"]["gated"])  # no good camera data is lost
    assert r.trusted


def test_wrong_target_radius_is_flagged_and_run_exits_3(tmp_path, capsys):
    d, m = _copy(tmp_path)
    m["target"]["radius"] *= 1.1  # the camera's depths are 10 % long
    m["target"].pop("area_law", None)
    (d / "dataset.json").write_text(json.dumps(m))
    rc = main(["run", str(d), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == EXIT_INCONSISTENT, out
    assert "camera and encoders disagree" in out and "basecal diagnose" in out
    doc = json.loads((tmp_path / "out" / "result.json").read_text())
    assert doc["trusted"] is False and doc["consistency"]["consistent"] is False
    assert doc["sensors"]["fused"]["method"] == "fallback"
    truth = _truth()
    errs = {s: _err(doc["sensors"][s]["T_planned_actual"], truth)[0] for s in ("camera", "encoders", "fused")}
    assert errs["fused"] <= max(errs["camera"], errs["encoders"]), errs
    assert doc["consistency"]["points"]["n_beyond"] > 0


@pytest.mark.parametrize("dof", [1, 3, 6, 30, 297])
def test_chi2_without_scipy_stats_equals_scipy_stats(dof):
    from scipy.stats import chi2

    from pipeline.estimation.chi2 import chi2_ppf, chi2_sf

    x = np.array([0.0, 0.5, dof, 3.0 * dof + 10.0])
    np.testing.assert_allclose(chi2_sf(x, dof), chi2.sf(x, dof), rtol=1e-12, atol=1e-300)
    p = np.array([1e-6, 0.5, 0.999, 1 - 1e-9])
    np.testing.assert_allclose(chi2_ppf(p, dof), chi2.ppf(p, dof), rtol=1e-11)
