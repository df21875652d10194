"""``basecal run --model FILE``: an effects file as a model correction, and its effect on the estimates.

The unit tests apply each effect of the vocabulary to the demo's nominal model
(no rendering); the rendered tests generate small folders with the diagnosis
suite's wide-field camera (2 x 16 frames on a grid that stays inside the image
in both sessions, so that every folder keeps every frame and the errors
compare on the same frames) and check issue 15's figure: with the true effects
modelled, the affected sensor's error is back within 1.5x the no-effect error
of the same rig and seed. ``benchmarks/bench_model.py`` makes the full table
(every geometric effect, 2 x 32 frames).
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cameras.refraction import CameraPort, FlatPort, air_camera_from_paraxial
from cameras.transforms import exp_so3, invert_T, log_so3, make_T
from pipeline.io.dataset import load_dataset
from pipeline.model import ModelCorrection, apply_model, model_json
from pipeline.run import RunError, run_pipeline
from synth.effects import EFFECTS, EffectError, effects_to_json, parse_effect
from synth.model_from_effects import NOT_APPLICABLE, load_model, model_from_effects
from tests.cli_helpers import DEMO, assert_refused, basecal

#: Issue 15: with the true parameters modelled, the error is within this factor of the no-effect error.
MODELLED_RATIO = 1.5
SEED = 7
#: 4 x 2 x 2 grid points (planned frame, mm) and a displacement that keep every target inside the image.
GRID = np.array([[x, y, z] for z in (60.0, 200.0) for y in (-60.0, 60.0) for x in np.linspace(180.0, 360.0, 4)])
T_PLANNED_ACTUAL = make_T(exp_so3([0.0, 0.0, 0.08]), [-10.0, 8.0, 2.0])


def _demo():
    return load_dataset(DEMO, check_images=False)


def _changes(spec: str) -> ModelCorrection:
    return model_from_effects(_demo(), [parse_effect(spec)], source="fit.json")


# --------------------------------------------------------------------------- the correction, effect by effect


def test_each_geometric_effect_corrects_what_its_hook_changes():
    ds = _demo()
    assert _changes("radial_distortion:k1=-0.1,k2=0.02").changes == ("dist",)
    np.testing.assert_array_equal(_changes("radial_distortion:k1=-0.1,k2=0.02").dist, [-0.1, 0.02, 0, 0, 0])
    m = _changes("focal_error:scale=0.02")
    assert m.changes == ("K",) and np.isclose(m.K[0, 0], 1.02 * ds.camera.K[0, 0])
    for spec in ("camera_tilt:rx_deg=1,ry_deg=-0.5", "camera_misalignment:phi_deg=2"):
        m = _changes(spec)
        assert m.changes == ("T_base_camera",)
        np.testing.assert_allclose(m.T_base_camera[:3, 3], ds.camera.T_base_camera[:3, 3])  # turned about its centre
    m = _changes("target_radius_error:rel=0.05")
    assert m.changes == ("target_radius",) and np.isclose(m.target_radius, 1.05 * ds.target.radius)
    m = _changes("encoder_offset:q2=0.002,q5=-0.001")
    assert m.changes == ("encoder_bias",)
    np.testing.assert_array_equal(m.encoder_bias, [0, 0.002, 0, 0, -0.001, 0])
    m = _changes("link_length_error:a2=1.5,d4=-0.7")
    assert m.changes == ("dh",)
    assert np.isclose(m.dh[1]["a"], ds.robot.dh[1]["a"] + 1.5) and np.isclose(m.dh[3]["d"], ds.robot.dh[3]["d"] - 0.7)
    assert m.effects == ({"effect": "link_length_error", "params": parse_effect("link_length_error:a2=1.5,d4=-0.7")
                          .values(), "stage": "robot"},)


def test_a_port_makes_the_manifest_camera_the_air_camera_behind_it():
    """The dataset format's convention: with camera.port, K and T_base_camera are the air camera's."""
    ds = _demo()
    m = _changes("flat_port_refraction:distance_mm=25,glass_mm=8")
    port = FlatPort(d=25.0, t=8.0)
    K_air, z_virtual = air_camera_from_paraxial(ds.camera.K, port)
    assert set(m.changes) == {"K", "port", "T_base_camera"}
    assert m.port == CameraPort(port)
    np.testing.assert_allclose(m.K, K_air)
    np.testing.assert_allclose(m.T_base_camera, ds.camera.T_base_camera @ make_T(np.eye(3), [0, 0, -z_virtual]))
    fixed = apply_model(ds, m)
    assert fixed.camera.port == CameraPort(port) and fixed.target.area_law is None  # the law is the nominal model's
    assert ds.camera.port is None and ds.target.area_law is not None  # the loaded dataset is untouched
    with pytest.raises(EffectError, match="fit.json: flat_port_refraction: the camera already has a port"):
        model_from_effects(fixed, [parse_effect("flat_port_refraction")], source="fit.json")


def test_image_effects_are_not_applicable_with_their_reason():
    m = model_from_effects(_demo(), [parse_effect(n) for n in ("vignetting", "turbidity", "defocus_blur")])
    assert m.changes == () and m.effects == ()
    assert [e for e, _ in m.not_applicable] == ["vignetting", "turbidity", "defocus_blur"]
    assert all(why == NOT_APPLICABLE[e] for e, why in m.not_applicable)
    assert {n for n, cls in EFFECTS.items() if cls.stage == "image"} == set(NOT_APPLICABLE)


def test_apply_model_corrects_joints_and_dh_and_refuses_mismatches():
    ds = _demo()
    m = model_from_effects(ds, [parse_effect("encoder_offset:q1=0.003"), parse_effect("link_length_error:a2=1.0")])
    fixed = apply_model(ds, m)
    for f, g in zip(ds.frames, fixed.frames):
        np.testing.assert_allclose(g.joints, f.joints - [0.003, 0, 0, 0, 0, 0])
    assert fixed.robot.dh[1]["a"] == ds.robot.dh[1]["a"] + 1.0
    assert apply_model(ds, None) is ds
    with pytest.raises(ValueError, match="encoder bias has 2 joints"):
        apply_model(ds, ModelCorrection(encoder_bias=[0.0, 0.1]))
    with pytest.raises(ValueError, match="shape"):
        ModelCorrection(K=np.eye(4))
    doc = model_json(m)
    assert doc["applied"]["encoder_bias"] == [0.003, 0, 0, 0, 0, 0] and len(doc["applied"]["dh"]) == 6
    assert [e["effect"] for e in doc["effects"]] == ["encoder_offset", "link_length_error"]


def test_run_model_on_the_demo_and_its_refusals(tmp_path):
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(effects_to_json([parse_effect("encoder_offset:q2=0.001"), parse_effect("vignetting")])))
    rc, out, err = basecal("run", DEMO, "--out", tmp_path / "out", "--model", fit, "--no-timing")
    assert rc in (0, 3), err
    assert "model " in out and "encoder_offset applied (encoder_bias)" in out
    assert "vignetting not applicable to estimation" in out
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert res["model"]["source"] == str(fit) and res["model"]["applied"] == {"encoder_bias": [0, 0.001, 0, 0, 0, 0]}
    assert res["model"]["not_applicable"][0]["effect"] == "vignetting"
    plain = run_pipeline(DEMO, reference=False)
    assert plain.model is None and plain.to_json()["model"] is None
    # the encoders move, the camera does not
    fixed = run_pipeline(DEMO, reference=False, model=load_model(fit, _demo()))
    assert np.array_equal(fixed.estimates["camera"].result.T_planned_actual,
                          plain.estimates["camera"].result.T_planned_actual)
    assert not np.allclose(fixed.estimates["encoders"].result.T_planned_actual,
                           plain.estimates["encoders"].result.T_planned_actual, atol=1e-6)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"effects": [{"effect": "lens_flare"}]}))
    assert_refused(basecal("run", DEMO, "--out", tmp_path / "o2", "--model", bad), str(bad), "effects[0].effect")
    assert_refused(basecal("run", DEMO, "--out", tmp_path / "o3", "--model", tmp_path / "missing.json"),
                   "cannot read the effects file")
    with pytest.raises(RunError, match="--model: the model's encoder bias"):
        run_pipeline(DEMO, model=ModelCorrection(encoder_bias=[0.0]))


# --------------------------------------------------------------------------- on rendered folders


def _error(run, truth: dict, sensor: str) -> tuple[float, float]:
    T = run.estimates[sensor].result.T_planned_actual
    T_true = np.asarray(truth["T_planned_actual"], float)
    return (float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
            float(np.linalg.norm(log_so3((invert_T(T_true) @ T)[:3, :3]))))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    import dataclasses

    from synth.diagnosis.suite import suite_config
    from synth.generate import generate_to_folder

    root = tmp_path_factory.mktemp("model")
    offsets = ",".join(f"q{j}=0.00275" for j in range(1, 7))
    cases = {"none": (), "port": (parse_effect("flat_port_refraction:distance_mm=25,glass_mm=12"),),
             "mixed": (parse_effect("camera_tilt:rx_deg=1.2,ry_deg=0.8"), parse_effect("target_radius_error:rel=0.04"),
                       parse_effect(f"encoder_offset:{offsets}"))}
    for name, effects in cases.items():
        cfg = dataclasses.replace(suite_config(effects, SEED, len(GRID), name), grid=GRID,
                                  T_planned_actual=T_PLANNED_ACTUAL)
        generate_to_folder(root / name, cfg)
    return root


def _within(err, ref) -> bool:
    return err[0] <= MODELLED_RATIO * ref[0] and err[1] <= MODELLED_RATIO * ref[1]


@pytest.mark.render
def test_port_in_the_manifest_brings_the_camera_back(folders, tmp_path):
    truth = json.loads((folders / "port" / "truth.json").read_text())
    air = _error(run_pipeline(folders / "none", reference=False), json.loads((folders / "none" / "truth.json")
                                                                             .read_text()), "camera")
    # the user who knows the housing: the true air camera and port in dataset.json
    known = tmp_path / "port"
    shutil.copytree(folders / "port", known)
    m = json.loads((known / "dataset.json").read_text())
    true_cam = truth["camera_true"]
    m["camera"].update(K=true_cam["K"], T_base_camera=true_cam["T_base_camera"], port=true_cam["port"])
    (known / "dataset.json").write_text(json.dumps(m))
    with_port = run_pipeline(known, reference=False)
    assert with_port.camera.model.port is not None and len(with_port.camera) == 2 * len(GRID)
    assert _within(_error(with_port, truth, "camera"), air)
    # --model with the true effects file is the same model: the same estimate
    via_model = run_pipeline(folders / "port", reference=False,
                             model=lambda ds: load_model(folders / "port" / "truth.json", ds))
    np.testing.assert_allclose(via_model.estimates["camera"].result.T_planned_actual,
                               with_port.estimates["camera"].result.T_planned_actual, atol=1e-9)
    # and the nominal pinhole is not (the effect is visible)
    assert not _within(_error(run_pipeline(folders / "port", reference=False), truth, "camera"), air)


@pytest.mark.render
def test_true_effects_bring_both_sensors_back(folders, tmp_path):
    none_truth = json.loads((folders / "none" / "truth.json").read_text())
    base = run_pipeline(folders / "none", reference=False)
    truth = json.loads((folders / "mixed" / "truth.json").read_text())
    rc, out, err = basecal("run", folders / "mixed", "--out", tmp_path / "out", "--model",
                           folders / "mixed" / "truth.json", "--json")
    assert rc in (0, 3), err
    doc = json.loads(out)
    assert doc["model"]["applied"] == ["camera_tilt", "target_radius_error", "encoder_offset"]
    fixed = run_pipeline(folders / "mixed", reference=False,
                         model=lambda ds: load_model(folders / "mixed" / "truth.json", ds))
    nominal = run_pipeline(folders / "mixed", reference=False)
    for sensor in ("camera", "encoders"):
        ref = _error(base, none_truth, sensor)
        assert _within(_error(fixed, truth, sensor), ref), sensor
        assert not _within(_error(nominal, truth, sensor), ref), sensor  # the effects are visible
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert set(res["model"]["applied"]) == {"T_base_camera", "target_radius", "encoder_bias"}
