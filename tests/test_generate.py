"""The synthetic generator: determinism, the demo dataset, silhouettes, effects."""

import json
from pathlib import Path

import numpy as np
import pytest

from cameras.distortion import distort_pixels
from cameras.silhouette import disc_ellipse, sphere_ellipse
from cameras.transforms import apply_T, invert_T, make_T
from pipeline.io.dataset import load_dataset, load_truth
from pipeline import defaults
from synth.effects import EFFECTS, CameraTilt, JointOffsets, LensDistortion, effect_from_json, parse_effect
from synth.generate import GeneratorConfig, generate, generate_to_folder

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"
#: Rendered silhouette area vs the exact ellipse, relative (radius >= 10 px).
AREA_REL_TOL = 0.01
#: Rendered silhouette centroid vs the exact ellipse centre, px.
CENTROID_TOL_PX = 0.05
#: Image-centroid shift predicted by the distortion model, px.
DISTORTION_TOL_PX = 0.1

pytestmark = pytest.mark.render

SMALL = dict(n_points=4, image_noise_std=0.01)


def test_same_seed_same_bytes(tmp_path):
    cfg = GeneratorConfig(seed=7, **SMALL)
    generate_to_folder(tmp_path / "a", cfg)
    generate_to_folder(tmp_path / "b", cfg)
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == 2 + 2 * 4
    for rel in files_a:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_other_seed_other_noise():
    a = generate(GeneratorConfig(seed=1, **SMALL))
    b = generate(GeneratorConfig(seed=2, **SMALL))
    assert a.manifest["frames"][0]["joints"] != b.manifest["frames"][0]["joints"]
    assert not np.array_equal(a.images["planned/000.png"], b.images["planned/000.png"])


def test_demo_dataset_matches_generator():
    """datasets/demo is what `basecal generate datasets/demo --name demo --seed 2026` makes."""
    ds = generate(GeneratorConfig(seed=2026, name="demo"))
    manifest = json.loads((DEMO / "dataset.json").read_text())
    truth = json.loads((DEMO / "truth.json").read_text())
    assert manifest == json.loads(json.dumps(ds.manifest))
    assert truth == json.loads(json.dumps(ds.truth))
    import cv2

    for rel, img in ds.images.items():
        on_disk = cv2.imread(str(DEMO / rel), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(on_disk, img), rel


def test_dataset_loads_and_truth_is_complete(tmp_path):
    cfg = GeneratorConfig(seed=3, **SMALL)
    generate_to_folder(tmp_path / "d", cfg)
    ds = load_dataset(tmp_path / "d")
    assert len(ds.pairs()) == 4
    truth = load_truth(tmp_path / "d")
    assert np.allclose(truth["T_planned_actual"], defaults.DEFAULT_T_PLANNED_ACTUAL)
    for key in ("joints_true", "seed", "noise", "effects", "frames", "camera_true", "robot_true"):
        assert key in truth
    assert truth["noise"]["pixel_std"] == cfg.pixel_std and truth["seed"] == 3
    # encoder readings are the true joints plus noise of the stated size
    q_read = np.array([f["joints"] for f in ds.manifest["frames"]])
    q_true = np.vstack([truth["joints_true"]["planned"], truth["joints_true"]["actual"]])
    assert np.std(q_read - q_true) < 5 * cfg.joint_std


@pytest.mark.parametrize("x, y, z, radius", [(0, 0, 750, 12), (150, -90, 700, 12), (-200, 120, 800, 15), (60, 40, 500, 8)])
def test_sphere_mask_area_matches_exact_ellipse(x, y, z, radius):
    from synth.render import TargetRenderer

    K = defaults.DEFAULT_K
    with TargetRenderer(defaults.DEFAULT_IMAGE_SIZE, "sphere", radius) as r:
        out = r.render(K, make_T(np.eye(3), [x, y, z]))
    e = sphere_ellipse(K, np.array([[x, y, z]], float), radius)
    r_px = np.sqrt(e.area[0] / np.pi)
    assert r_px >= 10
    assert abs(out.mask_area_px2 - e.area[0]) / e.area[0] < AREA_REL_TOL
    assert np.all(np.abs(out.mask_centroid_uv - e.centre_uv[0]) < CENTROID_TOL_PX)


def test_disc_mask_matches_exact_ellipse():
    from synth.render import TargetRenderer

    K = defaults.DEFAULT_K
    c = np.array([120.0, -60.0, 650.0])
    with TargetRenderer(defaults.DEFAULT_IMAGE_SIZE, "disc", 14.0) as r:
        # tool z along -camera z: the disc faces the camera
        out = r.render(K, make_T(np.diag([1.0, -1.0, -1.0]), c))
    e = disc_ellipse(K, c[None], 14.0)
    assert abs(out.mask_area_px2 - e.area[0]) / e.area[0] < AREA_REL_TOL
    assert np.all(np.abs(out.mask_centroid_uv - e.centre_uv[0]) < CENTROID_TOL_PX)


def test_lens_distortion_effect_moves_the_image_as_modelled():
    k1 = -0.5
    plain = generate(GeneratorConfig(seed=4, pixel_std=0.0, **SMALL))
    dist = generate(GeneratorConfig(seed=4, pixel_std=0.0, effects=(LensDistortion(k1=k1),), **SMALL))
    assert dist.truth["effects"][0]["name"] == "lens_distortion"
    assert dist.truth["camera_true"]["dist"][0] == k1
    assert dist.manifest["camera"]["dist"] == [0.0] * 5  # unmodelled: the manifest does not know
    moves = []
    for rel in plain.masks:
        uv0 = np.array(plain.truth["frames"][list(plain.masks).index(rel)]["mask_centroid_uv"])
        uv1 = np.array(dist.truth["frames"][list(dist.masks).index(rel)]["mask_centroid_uv"])
        predicted = distort_pixels(defaults.DEFAULT_K, np.array([k1, 0, 0, 0, 0]), uv0[None])[0]
        assert np.linalg.norm(uv1 - predicted) < DISTORTION_TOL_PX, rel
        moves.append(np.linalg.norm(uv1 - uv0))
    assert max(moves) > 10 * DISTORTION_TOL_PX  # it did move the off-axis points


def test_camera_tilt_effect():
    tilt = CameraTilt(rx=0.01)
    ds = generate(GeneratorConfig(seed=4, pixel_std=0.0, effects=(tilt,), **SMALL))
    T_true = np.array(ds.truth["camera_true"]["T_base_camera"])
    assert not np.allclose(T_true, defaults.DEFAULT_T_BASE_CAMERA)
    assert np.allclose(np.array(ds.manifest["camera"]["T_base_camera"]), defaults.DEFAULT_T_BASE_CAMERA)
    # the true camera sees the target where the tilted projection puts it
    f0 = ds.truth["frames"][0]
    p_base = np.array(ds.manifest["grid"][0])
    p_cam = apply_T(invert_T(T_true), p_base)
    uv = defaults.DEFAULT_K @ (p_cam / p_cam[2])
    e = sphere_ellipse(defaults.DEFAULT_K, p_cam[None], defaults.DEFAULT_TARGET_RADIUS)
    assert np.linalg.norm(np.array(f0["mask_centroid_uv"]) - e.centre_uv[0]) < 0.1
    assert np.linalg.norm(uv[:2] - np.array(ds.truth["frames"][0]["mask_centroid_uv"])) < 2.0


def test_joint_offsets_effect_biases_readings():
    off = JointOffsets(q2=0.01, q3=-0.005)
    ds = generate(GeneratorConfig(seed=4, joint_std=0.0, effects=(off,), **SMALL))
    q_read = np.array([f["joints"] for f in ds.manifest["frames"] if f["session"] == "planned"])
    q_true = np.array(ds.truth["joints_true"]["planned"])
    assert np.allclose(q_read - q_true, [0, 0.01, -0.005, 0, 0, 0], atol=1e-12)


def test_parse_effect():
    e = parse_effect("camera_tilt:rx_deg=0.5,rz=0.01")
    assert isinstance(e, CameraTilt) and np.isclose(e.rx, np.radians(0.5)) and e.rz == 0.01
    assert effect_from_json(e.to_json()) == e
    assert parse_effect("blur").sigma == 1.0
    for bad, msg in (("nonsense", "unknown effect"), ("blur:radius=2", "no parameter"), ("blur:sigma=abc", "number"),
                     ("blur:sigma", "key=value")):
        with pytest.raises(ValueError, match=msg):
            parse_effect(bad)
    for name in ("lens_distortion", "camera_tilt", "joint_offsets", "focal_error", "link_length_error", "blur",
                 "vignetting", "turbidity"):
        assert name in EFFECTS


def test_image_effects_run():
    ds = generate(GeneratorConfig(seed=5, effects=(parse_effect("blur:sigma=1.5"), parse_effect("vignetting"),
                                                   parse_effect("turbidity:c_per_m=0.3")), **SMALL))
    assert [e["name"] for e in ds.truth["effects"]] == ["blur", "vignetting", "turbidity"]
    assert ds.images["planned/000.png"].max() > 100


def test_config_refusals():
    for kwargs, msg in ((dict(n_points=2), "points"), (dict(pixel_std=-1), "pixel_std"), (dict(shape="cube"), "shape"),
                        (dict(radius=0), "radius"), (dict(bit_depth=12), "bit depth")):
        with pytest.raises(ValueError, match=msg):
            GeneratorConfig(**kwargs).validate()


def test_unreachable_grid_refused():
    with pytest.raises(ValueError, match="not reachable"):
        generate(GeneratorConfig(grid=np.array([[2000.0, 0, 0], [300, 0, 100], [300, 50, 100]]), n_points=3))


def test_sixteen_bit():
    ds = generate(GeneratorConfig(seed=6, bit_depth=16, **SMALL))
    assert ds.images["planned/000.png"].dtype == np.uint16
    assert ds.images["planned/000.png"].max() > 30000
