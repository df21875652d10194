"""The synthetic generator: determinism, the demo dataset, silhouettes (effects: tests/test_effects.py)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cameras.silhouette import disc_ellipse, sphere_ellipse
from cameras.transforms import make_T
from pipeline.io.dataset import load_dataset, load_truth
from pipeline import defaults
from synth.effects import RadialDistortion
from synth.generate import GeneratorConfig, generate, generate_to_folder

DEMO = Path(__file__).resolve().parent.parent / "datasets" / "demo"
#: Rendered silhouette area vs the exact ellipse, relative (radius >= 10 px).
AREA_REL_TOL = 0.01
#: Rendered silhouette centroid vs the exact ellipse centre, px.
CENTROID_TOL_PX = 0.05
#: Regenerated demo manifest/truth numbers vs the committed ones, relative and absolute: the IK's
#: iterations round in the last bits differently on another CPU or BLAS build (seen: 2 ulp on a joint,
#: 2e-13 mm on a point), while the images must be identical.
REGEN_REL_TOL = 1e-12
REGEN_ABS_TOL = 1e-12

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


def _assert_same_json(a, b, path):
    """``a == b`` with floats compared to REGEN_*_TOL (every other value, key and length exactly)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            _assert_same_json(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_json(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=REGEN_REL_TOL, abs_tol=REGEN_ABS_TOL), (path, a, b)
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def test_demo_json_comparison_catches_a_change():
    _assert_same_json({"a": [1.0, 2, "x"]}, {"a": [1.0 + 1e-15, 2, "x"]}, "t")
    for other in ({"a": [1.0 + 1e-9, 2, "x"]}, {"a": [1.0, 3, "x"]}, {"a": [1.0, 2]}, {"b": [1.0, 2, "x"]}):
        with pytest.raises(AssertionError):
            _assert_same_json({"a": [1.0, 2, "x"]}, other, "t")


def test_demo_dataset_matches_generator():
    """datasets/demo is what `basecal generate datasets/demo --name demo --seed 2026` makes."""
    ds = generate(GeneratorConfig(seed=2026, name="demo"))
    manifest = json.loads((DEMO / "dataset.json").read_text())
    truth = json.loads((DEMO / "truth.json").read_text())
    _assert_same_json(manifest, json.loads(json.dumps(ds.manifest)), "dataset.json")
    _assert_same_json(truth, json.loads(json.dumps(ds.truth)), "truth.json")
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


def test_config_refusals():
    for kwargs, msg in ((dict(n_points=2), "points"), (dict(pixel_std=-1), "pixel_std"), (dict(shape="cube"), "shape"),
                        (dict(radius=0), "radius"), (dict(bit_depth=12), "bit depth"),
                        (dict(effects=(RadialDistortion(), RadialDistortion(k1=0.1))), "given twice"),
                        (dict(effects=("radial_distortion",)), "Effect objects")):
        with pytest.raises(ValueError, match=msg):
            GeneratorConfig(**kwargs).validate()


def test_unreachable_grid_refused():
    with pytest.raises(ValueError, match="not reachable"):
        generate(GeneratorConfig(grid=np.array([[2000.0, 0, 0], [300, 0, 100], [300, 50, 100]]), n_points=3))


def test_sixteen_bit():
    ds = generate(GeneratorConfig(seed=6, bit_depth=16, **SMALL))
    assert ds.images["planned/000.png"].dtype == np.uint16
    assert ds.images["planned/000.png"].max() > 30000
