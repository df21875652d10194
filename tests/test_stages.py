"""Each stage of ``basecal run`` on its own, through its record, on the embedded demo dataset.

The demo is synthetic, so ``truth.json`` (read here by the tests only) says
where every point and the transform really are.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cameras.transforms import apply_T, invert_T, rotation_angle
from pipeline.estimation.estimators import DegenerateGeometryError
from pipeline.estimation.pairs import check_observable, combine_pairs, pair_points
from pipeline.estimation.stages import estimate_sensor, fuse_sensors
from pipeline.io.dataset import load_dataset, load_truth, read_image
from pipeline.io.result import result_to_json, write_result
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import encoder_points, measure_encoder_points
from pipeline.run import noise_from_dataset, run_pipeline
from pipeline.vision.points import CameraModel, measure_camera_points
from pipeline.vision.targets import Blobs, extract_targets

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"

#: Camera points against the true target centres, mm (the depth dominates).
CAMERA_POINT_TOL_MM = 3.0
#: Squared Mahalanobis distance of a camera point from the truth (chi-square, 3 dof: median 2.37,
#: 99.99 % below 21.1): the median of 36 and their maximum.
CHI2_3_MEDIAN_MAX, CHI2_3_MAX = 6.0, 21.1
#: Encoder points against the true tool points (2e-4 rad joint noise), mm.
ENCODER_POINT_TOL_MM = 0.5
#: Single-sensor and fused estimates against the truth.
CAMERA_TOL_MM, CAMERA_TOL_DEG = 3.0, 0.5
ENCODER_TOL_MM, ENCODER_TOL_DEG = 0.3, 0.05
#: Exactness of identities between records.
EXACT = 1e-9


@pytest.fixture(scope="module")
def ds():
    return load_dataset(DEMO, check_images=False)


@pytest.fixture(scope="module")
def truth():
    return load_truth(DEMO)


@pytest.fixture(scope="module")
def blobs(ds):
    return extract_targets(ds, workers=1)


@pytest.fixture(scope="module")
def cam(ds, blobs):
    return measure_camera_points(CameraModel.from_dataset(ds), blobs, pixel_std=noise_from_dataset(ds).pixel_std)


@pytest.fixture(scope="module")
def enc(ds):
    return measure_encoder_points(robot_from_dataset(ds), ds, joint_std=noise_from_dataset(ds).joint_std)


def _true_points(ds, truth, frames):
    """True target centres in the base frame, from truth.json's per-frame camera-frame centres."""
    T_base_camera = np.asarray(ds.camera.T_base_camera, float)
    p_camera = np.array([truth["frames"][int(i)]["p_camera_true"] for i in frames], float)
    return apply_T(T_base_camera, p_camera)


# ------------------------------------------------------------------ Blobs


def test_blobs_one_entry_a_frame_in_order(ds, blobs):
    assert [t.frame for t in blobs.targets] == [f.index for f in ds.frames if f.image is not None]
    assert len(blobs.accepted) == len(blobs.targets) == 36 and not blobs.rejected
    assert blobs.centroid_uv.shape == (36, 2) and blobs.area_px2.shape == (36,)
    assert set(blobs.by_frame()) == set(blobs.frames.tolist())


def test_blobs_parallel_and_in_memory_agree(ds, blobs):
    par = extract_targets(ds, workers=2)
    mem = extract_targets(ds, images={f.image: read_image(ds, f) for f in ds.frames})
    for other in (par, mem):
        np.testing.assert_array_equal(other.centroid_uv, blobs.centroid_uv)
        np.testing.assert_array_equal(other.area_px2, blobs.area_px2)


@pytest.mark.parametrize("workers", [1, 2])
def test_blobs_progress_counts_every_frame_as_it_arrives(ds, blobs, workers):
    """``progress(done, total)`` in the calling process, once a frame, 1..N in order, serial or forked."""
    calls = []
    out = extract_targets(ds, workers=workers, progress=lambda done, total: calls.append((done, total)))
    n = len(blobs.targets)
    assert calls == [(k, n) for k in range(1, n + 1)]
    np.testing.assert_array_equal(out.centroid_uv, blobs.centroid_uv)


def test_blobs_refusals_name_file_and_frame(tmp_path):
    d = Path(shutil.copytree(DEMO, tmp_path / "ds"))
    m = json.loads((d / "dataset.json").read_text())
    corrupt, blank = m["frames"][3], m["frames"][7]
    (d / corrupt["image"]).write_bytes(b"not a png")
    img = cv2.imread(str(d / blank["image"]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(d / blank["image"]), np.zeros_like(img))
    out = extract_targets(load_dataset(d, check_images=False))
    rej = {t.frame: t for t in out.rejected}
    assert set(rej) == {3, 7}
    assert rej[3].reason == "image" and corrupt["image"] in rej[3].message and "frames[3]" in rej[3].message
    assert rej[7].reason in ("empty_image", "no_target", "low_contrast") and "frames[7]" in rej[7].message
    assert len(out.accepted) == 34


# ------------------------------------------------------------------ points


def test_camera_points_record(ds, truth, blobs, cam):
    assert cam.sensor == "camera" and len(cam) == 36 and not cam.rejected
    np.testing.assert_array_equal(cam.frames, blobs.frames)
    np.testing.assert_allclose(apply_T(cam.model.T_base_camera, cam.p_camera), cam.p_base, atol=EXACT)
    np.testing.assert_allclose(cam.cov_lateral + cam.cov_area, cam.cov_base, atol=EXACT)
    assert np.all(cam.p_camera[:, 2] > 0) and np.all(cam.area_std_px2 > 0)
    r = cam.p_base - _true_points(ds, truth, cam.frames)
    d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(cam.cov_base), r)  # chi-square, 3 dof, if honest
    assert np.median(d2) < CHI2_3_MEDIAN_MAX and d2.max() < CHI2_3_MAX, (np.median(d2), d2.max())


def test_camera_points_refuse_a_bad_blob_alone(ds, blobs):
    t0 = blobs.accepted[0]
    broken = dataclasses.replace(t0, blob=dataclasses.replace(t0.blob, area_px2=-1.0))  # an impossible area
    bad = Blobs((broken,) + blobs.targets[1:], blobs.params)
    out = measure_camera_points(CameraModel.from_dataset(ds), bad, pixel_std=0.3)
    assert len(out) == 35 and [i for i, _ in out.rejected] == [t0.frame]
    assert "no 3-D point" in out.rejected[0][1] and f"frames[{t0.frame}]" in out.rejected[0][1]


def test_encoder_points_record(ds, truth, enc):
    assert enc.sensor == "encoders" and len(enc) == 36
    np.testing.assert_allclose(enc.p_base, encoder_points(enc.robot, enc.joints, enc.joint_std)[0], atol=EXACT)
    err = np.linalg.norm(enc.p_base - _true_points(ds, truth, enc.frames), axis=1)
    assert err.max() < ENCODER_POINT_TOL_MM, err.max()
    assert enc.cov_base.shape == (36, 3, 3) and np.all(np.linalg.eigvalsh(enc.cov_base) > 0)


# ------------------------------------------------------------------ pairs


def test_pairs_from_dataset_pairs(ds, cam, truth):
    pr = pair_points(ds, cam)
    assert pr.sensor == "camera" and len(pr) == 18
    by_index = {f.index: f for f in ds.frames}
    for k in range(len(pr)):
        a, b = by_index[pr.frame_planned[k]], by_index[pr.frame_actual[k]]
        assert (a.session, b.session) == ("planned", "actual") and a.point == b.point == pr.points[k]
    assert list(pr.points) == sorted(pr.points)
    # the true transform maps actual to planned points within the camera's noise
    T = np.asarray(truth["T_planned_actual"], float)
    assert np.median(np.linalg.norm(pr.p_planned - apply_T(T, pr.p_actual), axis=1)) < CAMERA_POINT_TOL_MM


def test_combine_pairs_information_weighting(ds, cam, enc):
    one = combine_pairs(pair_points(ds, enc))
    np.testing.assert_allclose(one.p_planned, pair_points(ds, enc).p_planned, atol=EXACT)
    pc, pe = pair_points(ds, cam), pair_points(ds, enc)
    both = combine_pairs(pc, pe)
    k = 0
    W = np.linalg.inv(pc.cov_planned[k]) + np.linalg.inv(pe.cov_planned[k])
    want = np.linalg.solve(W, np.linalg.solve(pc.cov_planned[k], pc.p_planned[k])
                           + np.linalg.solve(pe.cov_planned[k], pe.p_planned[k]))
    np.testing.assert_allclose(both.p_planned[k], want, atol=1e-6)
    assert np.all(np.linalg.eigvalsh(pe.cov_planned - both.cov_planned) > -1e-12)  # never less certain


def test_check_observable_refuses_collinear_and_few(ds, enc):
    pr = pair_points(ds, enc)
    line = [k for k, p in enumerate(pr.p_planned) if abs(p[1] - pr.p_planned[0][1]) < 1 and abs(p[2] - pr.p_planned[0][2]) < 1]
    sub = type(pr)(pr.sensor, *(a[line] for a in (pr.points, pr.frame_planned, pr.frame_actual, pr.p_planned,
                                                   pr.p_actual, pr.cov_planned, pr.cov_actual)))
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        check_observable(sub)
    two = type(pr)(pr.sensor, *(a[:2] for a in (pr.points, pr.frame_planned, pr.frame_actual, pr.p_planned,
                                                 pr.p_actual, pr.cov_planned, pr.cov_actual)))
    with pytest.raises(DegenerateGeometryError, match="only 2 usable pair"):
        check_observable(two)


# ------------------------------------------------------------------ estimates


def _err(T, truth):
    Tt = np.asarray(truth["T_planned_actual"], float)
    return np.linalg.norm(T[:3, 3] - Tt[:3, 3]), np.degrees(rotation_angle(T[:3, :3] @ Tt[:3, :3].T))


@pytest.mark.parametrize("sensor, tol_mm, tol_deg", [("camera", CAMERA_TOL_MM, CAMERA_TOL_DEG),
                                                     ("encoders", ENCODER_TOL_MM, ENCODER_TOL_DEG)])
def test_sensor_estimate_record(ds, cam, enc, truth, sensor, tol_mm, tol_deg):
    pts = cam if sensor == "camera" else enc
    est = estimate_sensor(pair_points(ds, pts))
    assert est.sensor == sensor and est.reference is not None and len(est.pairs) == 18
    dt, dr = _err(est.result.T_planned_actual, truth)
    assert dt < tol_mm and dr < tol_deg
    assert est.result.covariance.shape == (6, 6) and est.result.converged


def test_fusion_record(ds, cam, enc, truth):
    fu = fuse_sensors({"camera": pair_points(ds, cam), "encoders": pair_points(ds, enc)})
    frames = [m.frame for m in fu.measurements]
    assert frames == sorted(frames) and len(fu.measurements) == 36
    # within one frame the camera's measurement comes first
    for a, b in zip(fu.measurements, fu.measurements[1:]):
        if a.frame == b.frame:
            assert (a.sensor, b.sensor) == ("camera", "encoders")
    dt, dr = _err(fu.T_planned_actual, truth)
    assert dt < ENCODER_TOL_MM and dr < ENCODER_TOL_DEG
    assert max(fu.batch_difference_sigma) < 1.0 and not fu.gated and not fu.warnings
    assert len(fu.combined) == 18


# ------------------------------------------------------------------ composition and result.json


def test_run_records_and_result_json(tmp_path):
    run = run_pipeline(DEMO)
    assert run.blobs is not None and run.camera is not None and run.encoders is not None
    assert set(run.estimates) == {"camera", "encoders"} and run.fusion is not None
    doc = result_to_json(run)
    path = write_result(run, tmp_path / "out")
    back = json.loads(path.read_text())
    assert back == json.loads(json.dumps(doc))
    assert back["dataset"] == str(DEMO.resolve())
    np.testing.assert_allclose(back["T_planned_actual"], run.fusion.T_planned_actual, atol=0)
    assert [r["point"] for r in back["sensors"]["camera"]["residuals"]] == run.pairs["camera"].points.tolist()
    assert invert_T(np.asarray(back["T_planned_actual"])).shape == (4, 4)
