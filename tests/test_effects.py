"""The unmodelled-effect vocabulary: declarations, draws, effects files, and what each effect changes.

Every rendered effect is compared with the same dataset without it (same
seed, no centroid noise): it must change what it models and nothing else, and
the manifest must not know about it.
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cameras.distortion import distort_pixels
from cameras.pinhole import project
from cameras.refraction import FlatPort, paraxial_pinhole, project_flat_port, sphere_coverage_flat_port
from cameras.silhouette import sphere_ellipse
from cameras.transforms import apply_T, exp_so3, invert_T, make_T, rotation_angle
from pipeline import defaults
from pipeline.robot.kinematics import DHRobot, fk
from synth import effects as fx
from synth.effects import (
    EFFECTS,
    OUT_OF_VOCABULARY,
    STAGES,
    VOCABULARY,
    CameraMisalignment,
    CameraTilt,
    DefocusBlur,
    EffectError,
    FlatPortRefraction,
    FocalError,
    FrameContext,
    TrueCamera,
    Turbidity,
    Vignetting,
    effect_from_json,
    effects_from_json,
    effects_to_json,
    load_effects_file,
    parse_effect,
)
from synth.generate import GeneratorConfig, generate
from synth.render import CameraWarp, TargetRenderer, coverage_centroid

DOCS = Path(__file__).resolve().parent.parent / "docs" / "effects.md"

#: Issue 13's vocabulary, verbatim.
ISSUE_13_NAMES = {
    "radial_distortion", "flat_port_refraction", "camera_tilt", "camera_misalignment", "focal_error",
    "target_radius_error", "vignetting", "turbidity", "defocus_blur", "encoder_offset", "link_length_error",
}
#: Draws per effect in the range checks.
N_DRAWS = 200
#: Image-centroid shift predicted by a distortion model applied to the undistorted centroid, px
#: (the centroid of a distorted silhouette is not the distorted centroid: a few 0.01 px at 13 px radius).
DISTORTION_TOL_PX = 0.05
#: A rigid rotation or scaling of the image about the principal point moves the silhouette exactly; what is
#: left is the render's sampling (px) and its area error (relative).
SIMILARITY_TOL_PX = 0.01
SIMILARITY_AREA_REL = 2e-3
#: Through the port: silhouette vs a brute-force ray trace of the sphere (the remap's accuracy).
PORT_CENTROID_TOL_PX = 0.01
PORT_AREA_REL_TOL = 2e-3
#: Sub-samples a pixel side of the brute-force ray trace.
RAY_TRACE_SUPERSAMPLE = 24
#: The silhouette centroid of an off-axis sphere is not its centre's image: bound, px.
CENTRE_VS_SILHOUETTE_PX = 0.3
#: Quantised images: one least significant bit, plus one for rounding on both sides.
LSB = 2
#: A target radius error of 1-8 % moves the silhouette's centroid by far less than this, px.
RADIUS_CENTROID_TOL_PX = 0.02
#: The image blur's sigma against the stated one, px (the discrete Gaussian is exact to rounding).
BLUR_SIGMA_TOL_PX = 1e-3

SMALL = dict(n_points=4, seed=4, pixel_std=0.0, image_noise_std=0.0)


# =========================================================================== declarations
def test_vocabulary_is_issue_13s_and_out_of_vocabulary_is_apart():
    assert set(VOCABULARY) == ISSUE_13_NAMES
    assert {"decentred_lens", "sensor_skew"} <= set(OUT_OF_VOCABULARY)
    assert not set(VOCABULARY) & set(OUT_OF_VOCABULARY)
    assert set(EFFECTS) == set(VOCABULARY) | set(OUT_OF_VOCABULARY)
    for name, cls in EFFECTS.items():
        assert cls.in_vocabulary == (name in VOCABULARY)


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_every_effect_declares_its_parameters(name):
    cls = EFFECTS[name]
    assert cls.stage in STAGES and cls.__doc__
    assert [f.name for f in dataclasses.fields(cls)] == [p.name for p in cls.params] and cls.params
    default = cls()
    for p in cls.params:
        assert p.unit and p.doc
        lo, hi = p.realistic
        assert p.hard[0] <= lo <= hi <= p.hard[1]
        assert p.hard[0] <= getattr(default, p.name) <= p.hard[1]


def test_register_refuses_a_bad_declaration():
    from dataclasses import dataclass
    from typing import ClassVar

    @dataclass(frozen=True)
    class Undeclared(fx.Effect):
        name: ClassVar[str] = "undeclared_test_effect"
        stage: ClassVar[str] = "camera"
        k: float = 0.0

    with pytest.raises(ValueError, match="declared params"):
        fx.register(Undeclared)
    with pytest.raises(ValueError, match="registered twice"):
        fx.register(fx.RadialDistortion)
    Undeclared.stage = "lens"
    with pytest.raises(ValueError, match="stage"):
        fx.register(Undeclared)
    assert "undeclared_test_effect" not in EFFECTS


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_draw_stays_in_range_and_is_deterministic(name):
    cls = EFFECTS[name]
    draws = [cls.draw(np.random.default_rng(seed)) for seed in range(N_DRAWS)]
    assert all(d.is_realistic() for d in draws)
    assert cls.draw(np.random.default_rng(7)) == cls.draw(np.random.default_rng(7))
    assert len({d for d in draws}) == N_DRAWS  # frozen dataclasses hash by value: all different
    for p in cls.params:
        values = np.array([getattr(d, p.name) for d in draws])
        assert np.all((values >= p.hard[0]) & (values <= p.hard[1]))
        if p.signed and p.realistic[1] > 0:
            assert (values > 0).any() and (values < 0).any(), p.name


def test_camera_tilt_draws_a_tilt_about_an_axis_perpendicular_to_the_optical_axis():
    lo, hi = CameraTilt.TILT_RANGE
    assert np.isclose(lo, np.radians(0.3)) and np.isclose(hi, np.radians(3.0))
    for seed in range(50):
        e = CameraTilt.draw(np.random.default_rng(seed))
        cam = e.camera(TrueCamera(defaults.DEFAULT_K, np.zeros(5), np.eye(4)))
        R = cam.T_base_camera[:3, :3]
        axis_tilt = np.arccos(np.clip(R[:, 2] @ [0, 0, 1], -1, 1))
        assert lo <= axis_tilt <= hi and np.isclose(axis_tilt, e.tilt, rtol=1e-12)
        assert np.isclose(rotation_angle(R), e.tilt, rtol=1e-9)  # a pure tilt: no roll mixed in


def test_camera_misalignment_rolls_about_the_optical_axis():
    e = CameraMisalignment(phi=np.radians(2.0))
    T = e.camera(TrueCamera(defaults.DEFAULT_K, np.zeros(5), defaults.DEFAULT_T_BASE_CAMERA)).T_base_camera
    R_camera_cameratrue = defaults.DEFAULT_T_BASE_CAMERA[:3, :3].T @ T[:3, :3]
    np.testing.assert_allclose(R_camera_cameratrue[:, 2], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], defaults.DEFAULT_T_BASE_CAMERA[:3, 3])
    assert np.isclose(rotation_angle(R_camera_cameratrue), np.radians(2.0))


def test_defocus_draws_focus_outside_the_working_volume():
    for seed in range(100):
        e = DefocusBlur.draw(np.random.default_rng(seed))
        assert DefocusBlur.NEAR[0] <= e.z_focus <= DefocusBlur.NEAR[1] or DefocusBlur.FAR[0] <= e.z_focus <= DefocusBlur.FAR[1]


@pytest.mark.parametrize("name, key, value", [("radial_distortion", "k1", 1.5), ("flat_port_refraction", "n_water", 2.5),
                                              ("focal_error", "scale", -0.9), ("vignetting", "strength", -0.1),
                                              ("camera_tilt", "rx", float("nan")), ("encoder_offset", "q3", 4.0)])
def test_a_value_out_of_its_physical_range_is_refused(name, key, value):
    with pytest.raises(EffectError, match=f"{name}.{key} .* physical range"):
        EFFECTS[name](**{key: value})


# =========================================================================== camera, image hooks (no rendering)
def test_flat_port_camera_is_the_air_camera_whose_paraxial_pinhole_is_the_manifest():
    e = FlatPortRefraction(distance_mm=25.0, glass_mm=8.0, n_glass=1.517, n_water=1.34)
    nominal = TrueCamera(defaults.DEFAULT_K, np.zeros(5), defaults.DEFAULT_T_BASE_CAMERA)
    true = e.camera(nominal)
    assert true.port == e.port
    K_w, z_virtual = paraxial_pinhole(true.K, true.port)
    np.testing.assert_allclose(K_w, defaults.DEFAULT_K, rtol=1e-15)
    np.testing.assert_allclose(true.K[0, 0], defaults.DEFAULT_K[0, 0] / 1.34, rtol=1e-15)
    # the paraxial centre is the nominal centre
    np.testing.assert_allclose(apply_T(true.T_base_camera, [0.0, 0.0, z_virtual]), defaults.DEFAULT_T_BASE_CAMERA[:3, 3],
                               atol=1e-12)
    # so near the axis the true camera sees what the nominal pinhole predicts (to O(theta^3) = 1e-12 px here)
    p_base = apply_T(defaults.DEFAULT_T_BASE_CAMERA, np.array([[1e-3, -2e-3, 700.0], [0.0, 5e-3, 800.0]]))
    uv_true = project_flat_port(true.K, true.port, apply_T(invert_T(true.T_base_camera), p_base))
    uv_nominal = project(defaults.DEFAULT_K, apply_T(invert_T(defaults.DEFAULT_T_BASE_CAMERA), p_base))
    np.testing.assert_allclose(uv_true, uv_nominal, rtol=0, atol=1e-9)
    with pytest.raises(EffectError, match="already has a port"):
        e.camera(true)


def test_vignetting_falls_off_to_one_minus_strength_at_the_corner():
    K = defaults.DEFAULT_K
    g = Vignetting(strength=0.4).gain((480, 640), K)
    assert g[240, 320] > 0.9999 and np.isclose(g.min(), 0.6) and np.isclose(g[0, 0], 0.6, atol=1e-3)
    out = Vignetting(strength=0.4).image(np.full((480, 640), 0.5), FrameContext(750.0, K))
    np.testing.assert_allclose(out, 0.5 * g)


def test_defocus_blur_grows_with_inverse_depth_from_focus():
    e = DefocusBlur(z_focus=600.0, gain=900.0)
    assert e.sigma_px(600.0) == 0.0
    assert np.isclose(e.sigma_px(750.0), 900.0 * (1 / 600 - 1 / 750))
    assert e.sigma_px(400.0) > e.sigma_px(500.0) > 0 and e.sigma_px(900.0) > e.sigma_px(750.0)
    step = np.zeros((64, 64))
    step[:, 32:] = 1.0
    K = defaults.DEFAULT_K
    np.testing.assert_array_equal(e.image(step, FrameContext(600.0, K)), step)  # in focus: untouched
    steepest = [np.abs(np.diff(e.image(step, FrameContext(z, K))[32])).max() for z in (700.0, 800.0, 1000.0)]
    assert 1.0 > steepest[0] > steepest[1] > steepest[2]  # the edge widens as z leaves the focus


def test_turbidity_attenuates_and_veils_with_depth():
    e = Turbidity(c_per_m=1.2, veiling=0.15, scatter_px_per_m=0.0)
    flat = np.full((32, 32), 0.6)
    t = np.exp(-1.2 * 0.8)
    np.testing.assert_allclose(e.image(flat, FrameContext(800.0, defaults.DEFAULT_K)), 0.6 * t + 0.15 * (1 - t))
    far = e.image(flat, FrameContext(1e6, defaults.DEFAULT_K))
    np.testing.assert_allclose(far, 0.15, atol=1e-12)  # nothing but veiling light far away


def test_camera_warp_samples_the_point_of_each_refracted_ray_on_the_target():
    from cameras.refraction import air_camera_from_paraxial, unproject_flat_port

    port = FlatPort(d=20.0, t=10.0)
    K_air, _ = air_camera_from_paraxial(defaults.DEFAULT_K, port)
    warp = CameraWarp(K_air, None, port, (64, 48))
    c = np.array([20.0, -10.0, 700.0])
    n = np.array([0.2, 0.1, -1.0]) / np.linalg.norm([0.2, 0.1, -1.0])
    uv = np.array([[3.0, 5.0], [40.0, 30.0], [63.0, 47.0]])
    o, w = unproject_flat_port(K_air, port, uv)
    for normal in (None, n):
        mu, mv = warp.maps(c, normal)
        if normal is None:  # the ray's point nearest the centre
            s = np.sum((c - o) * w, axis=1)
        else:  # the ray's crossing with the disc's plane
            s = ((c - o) @ n) / (w @ n)
        expected = project(warp.K_render, o + s[:, None] * w)
        got = np.column_stack([mu[uv[:, 1].astype(int), uv[:, 0].astype(int)], mv[uv[:, 1].astype(int), uv[:, 0].astype(int)]])
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="beyond the port"):
        warp.maps([0.0, 0.0, 25.0])
    assert CameraWarp(defaults.DEFAULT_K, np.zeros(5), None, (64, 48)).identity


# =========================================================================== text and files
def test_parse_effect():
    e = parse_effect("camera_tilt:rx_deg=0.5,ry=0.01")
    assert isinstance(e, CameraTilt) and np.isclose(e.rx, np.radians(0.5)) and e.ry == 0.01
    assert parse_effect("defocus_blur").gain == DefocusBlur().gain
    assert parse_effect("camera_misalignment:phi_deg=-1").phi == pytest.approx(-np.pi / 180)
    for bad, msg in (("nonsense", "unknown effect"), ("lens_distortion", "renamed radial_distortion"),
                     ("defocus_blur:radius=2", "no parameter 'radius'"), ("defocus_blur:gain=abc", "number"),
                     ("defocus_blur:gain", "key=value"), ("focal_error:scale_deg=1", "no parameter 'scale_deg'"),
                     ("focal_error:scale=0.8", "physical range")):
        with pytest.raises(EffectError, match=msg):
            parse_effect(bad)


def test_effects_file_round_trip(tmp_path):
    rng = np.random.default_rng(13)
    effects = tuple(cls.draw(rng) for cls in EFFECTS.values())
    path = tmp_path / "effects.json"
    path.write_text(json.dumps(effects_to_json(effects), indent=2))
    assert load_effects_file(path) == effects
    doc = json.loads(path.read_text())
    assert doc["effects"][0] == {"effect": effects[0].name, "params": effects[0].values()}
    # issue 13's candidate shape; missing parameters keep their defaults; extra top-level keys are ignored
    e = effect_from_json({"effect": "radial_distortion", "params": {"k1": -0.11, "k2": 0.02}})
    assert (e.k1, e.k2) == (-0.11, 0.02)
    assert effects_from_json({"effects": [{"effect": "focal_error"}], "verdict": []}) == (FocalError(),)
    # truth.json's entries (with stage and in_vocabulary) read back too
    entry = {**effects[0].to_json(), "stage": effects[0].stage, "in_vocabulary": True}
    assert effect_from_json(entry) == effects[0]


@pytest.mark.parametrize(
    "content, needles",
    [
        ('{"effects": [{"effect": "lens_flare"}]}', ["effects[0].effect", "unknown effect 'lens_flare'"]),
        ('{"effects": [{"effect": "focal_error"}, {"effect": "radial_distortion", "params": {"k9": 1}}]}',
         ["effects[1].params.k9", "no parameter 'k9'"]),
        ('{"effects": [{"effect": "flat_port_refraction", "params": {"n_water": 0.5}}]}',
         ["effects[0].params.n_water", "physical range [1, 2]"]),
        ('{"effects": [{"effect": "focal_error", "params": {"scale": "1%"}}]}', ["effects[0].params.scale", "number"]),
        ('{"effects": [{"effect": "focal_error", "params": {"scale": true}}]}', ["effects[0].params.scale", "number"]),
        ('{"effects": [{"effect": "focal_error", "params": [0.01]}]}', ["effects[0].params", "object"]),
        ('{"effects": [{"effect": "focal_error", "parameters": {}}]}', ["effects[0].parameters", "unknown key"]),
        ('{"effects": [{"effect": "focal_error", "stage": "robot"}]}', ["effects[0].stage", "camera"]),
        ('{"effects": [{"effect": "focal_error"}, {"effect": "focal_error"}]}', ["effects[1].effect", "twice"]),
        ('{"effects": ["focal_error"]}', ["effects[0]", "expected an object"]),
        ('{"effect": "focal_error"}', ['list "effects"']),
        ('{"effects": [', ["not valid JSON", "line 1"]),
    ],
)
def test_effects_file_refusals_name_the_file_and_the_key(tmp_path, content, needles):
    path = tmp_path / "fit.json"
    path.write_text(content)
    with pytest.raises(EffectError) as info:
        load_effects_file(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    for needle in needles:
        assert needle in msg


def test_missing_effects_file_is_one_line(tmp_path):
    with pytest.raises(EffectError, match="cannot read the effects file"):
        load_effects_file(tmp_path / "absent.json")


def test_docs_carry_the_table_of_effects():
    assert fx.effects_table_markdown() in DOCS.read_text()


# =========================================================================== rendered: each changes what it should
@pytest.fixture(scope="module")
def base():
    return generate(GeneratorConfig(**SMALL))


def _with(*effects, **kw):
    return generate(GeneratorConfig(**{**SMALL, **kw}, effects=effects))


def _centroids(ds):
    return np.array([f["mask_centroid_uv"] for f in ds.truth["frames"]])


def _areas(ds):
    return np.array([f["mask_area_px2"] for f in ds.truth["frames"]])


def _joints(ds):
    return np.array([f["joints"] for f in ds.manifest["frames"]])


def _manifest_without_joints(ds):
    m = json.loads(json.dumps(ds.manifest))
    for f in m["frames"]:
        del f["joints"]
    return m


def _assert_truth_records(ds, *effects):
    assert [(e["effect"], e["params"], e["stage"]) for e in ds.truth["effects"]] == [
        (e.name, e.values(), e.stage) for e in effects
    ]
    assert effects_from_json(ds.truth, "truth.json") == effects
    text = json.dumps(ds.manifest)
    assert not any(name in text for name in EFFECTS)


def _assert_images_unchanged(ds, base):
    for rel, img in base.images.items():
        assert np.array_equal(ds.images[rel], img), rel
        assert np.array_equal(ds.masks[rel], base.masks[rel]), rel


def _assert_geometry_unchanged(ds, base):
    """Only the images may differ: joints, manifest and the silhouettes are those without the effect."""
    assert _manifest_without_joints(ds) == _manifest_without_joints(base)
    np.testing.assert_array_equal(_joints(ds), _joints(base))
    for rel in base.masks:
        np.testing.assert_array_equal(ds.masks[rel], base.masks[rel])


def _camera_effect_common(ds, base, e):
    _assert_truth_records(ds, e)
    assert _manifest_without_joints(ds) == _manifest_without_joints(base)
    np.testing.assert_array_equal(_joints(ds), _joints(base))


@pytest.mark.render
@pytest.mark.parametrize("effect, dist", [(fx.RadialDistortion(k1=-0.2, k2=0.05), [-0.2, 0.05, 0, 0, 0]),
                                          (fx.DecentredLens(p1=1e-2, p2=-1e-2), [0, 0, 1e-2, -1e-2, 0])])
def test_lens_distortion_moves_the_image_as_modelled(base, effect, dist):
    ds = _with(effect)
    _camera_effect_common(ds, base, effect)
    assert ds.truth["camera_true"]["dist"] == dist and ds.manifest["camera"]["dist"] == [0.0] * 5
    uv0, uv1 = _centroids(base), _centroids(ds)
    predicted = distort_pixels(defaults.DEFAULT_K, np.array(dist), uv0)
    np.testing.assert_allclose(uv1, predicted, rtol=0, atol=DISTORTION_TOL_PX)
    assert np.abs(uv1 - uv0).max() > 3 * DISTORTION_TOL_PX  # it did move the off-axis points


@pytest.mark.render
def test_sensor_skew_shears_the_image_along_u(base):
    e = fx.SensorSkew(angle=np.radians(0.4))
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    K = defaults.DEFAULT_K
    assert np.isclose(ds.truth["camera_true"]["K"][0][1], K[0, 0] * np.tan(e.angle))
    uv0, uv1 = _centroids(base), _centroids(ds)
    shear = K[0, 0] * np.tan(e.angle) * (uv0[:, 1] - K[1, 2]) / K[1, 1]
    np.testing.assert_allclose(uv1[:, 0] - uv0[:, 0], shear, rtol=0, atol=SIMILARITY_TOL_PX)
    np.testing.assert_allclose(uv1[:, 1], uv0[:, 1], rtol=0, atol=SIMILARITY_TOL_PX)
    np.testing.assert_allclose(_areas(ds), _areas(base), rtol=SIMILARITY_AREA_REL)  # a shear keeps areas
    assert np.abs(shear).max() > 10 * SIMILARITY_TOL_PX


@pytest.mark.render
def test_camera_tilt_renders_from_the_tilted_camera(base):
    e = CameraTilt(rx=np.radians(0.6), ry=np.radians(-0.4))
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    T_true = np.array(ds.truth["camera_true"]["T_base_camera"])
    np.testing.assert_allclose(T_true, defaults.DEFAULT_T_BASE_CAMERA @ make_T(exp_so3([e.rx, e.ry, 0.0]), np.zeros(3)))
    p_camera = np.array([f["p_camera_true"] for f in ds.truth["frames"]])
    ell = sphere_ellipse(defaults.DEFAULT_K, p_camera, defaults.DEFAULT_TARGET_RADIUS)
    np.testing.assert_allclose(_centroids(ds), ell.centre_uv, rtol=0, atol=SIMILARITY_TOL_PX * 5)
    assert np.abs(_centroids(ds) - _centroids(base)).max() > 5.0  # 1 deg at 750 mm: ~13 px


@pytest.mark.render
def test_camera_misalignment_rotates_the_blobs_about_the_principal_point(base):
    e = CameraMisalignment(phi=np.radians(1.5))
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    c = defaults.DEFAULT_K[:2, 2]
    R = exp_so3([0.0, 0.0, -e.phi])[:2, :2]  # the camera turns by phi: the image by -phi
    np.testing.assert_allclose(_centroids(ds), (_centroids(base) - c) @ R.T + c, rtol=0, atol=SIMILARITY_TOL_PX)
    np.testing.assert_allclose(_areas(ds), _areas(base), rtol=SIMILARITY_AREA_REL)


@pytest.mark.render
def test_focal_error_scales_the_image_about_the_principal_point(base):
    e = FocalError(scale=-0.02)
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    c = defaults.DEFAULT_K[:2, 2]
    np.testing.assert_allclose(_centroids(ds) - c, (1 + e.scale) * (_centroids(base) - c), rtol=0,
                               atol=SIMILARITY_TOL_PX)
    np.testing.assert_allclose(_areas(ds), (1 + e.scale) ** 2 * _areas(base), rtol=SIMILARITY_AREA_REL)


@pytest.mark.render
def test_target_radius_error_changes_areas_not_centroids(base):
    e = fx.TargetRadiusError(rel=0.05)
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    assert ds.manifest["target"] == base.manifest["target"]  # nominal radius and its area law
    assert ds.truth["target_true"] == {"shape": "sphere", "radius": defaults.DEFAULT_TARGET_RADIUS * 1.05}
    np.testing.assert_allclose(_areas(ds), 1.05**2 * _areas(base), rtol=SIMILARITY_AREA_REL)
    np.testing.assert_allclose(_centroids(ds), _centroids(base), rtol=0, atol=RADIUS_CENTROID_TOL_PX)
    assert "target_true" not in base.truth


@pytest.mark.render
def test_encoder_offset_biases_the_readings_and_nothing_else(base):
    e = fx.EncoderOffset(q2=3e-3, q3=-2e-3, q6=1e-3)
    ds = _with(e)
    _assert_truth_records(ds, e)
    _assert_images_unchanged(ds, base)
    np.testing.assert_allclose(_joints(ds) - _joints(base), np.tile([0, 3e-3, -2e-3, 0, 0, 1e-3], (8, 1)), atol=1e-15)
    assert ds.truth["encoder_bias"] == [0.0, 3e-3, -2e-3, 0.0, 0.0, 1e-3]
    assert ds.truth["joints_true"] == base.truth["joints_true"]


@pytest.mark.render
def test_link_length_error_changes_the_true_robot_not_the_images(base):
    e = fx.LinkLengthError(a2=1.5, d4=-0.8)
    ds = _with(e)
    _assert_truth_records(ds, e)
    _assert_images_unchanged(ds, base)
    assert ds.manifest["robot"] == base.manifest["robot"]
    rows_true, rows_nominal = ds.truth["robot_true"]["dh"], base.manifest["robot"]["dh"]
    assert rows_true[1]["a"] == rows_nominal[1]["a"] + 1.5 and rows_true[3]["d"] == rows_nominal[3]["d"] - 0.8
    # the readings reach the target through the true robot, not through the nominal one
    nominal = DHRobot.from_manifest(ds.manifest["robot"])
    true = DHRobot.from_manifest(ds.truth["robot_true"])
    q = np.array(ds.truth["joints_true"]["planned"])
    p_true = np.array([fk(true, qi)[:3, 3] for qi in q])
    p_nominal = np.array([fk(nominal, qi)[:3, 3] for qi in q])
    np.testing.assert_allclose(p_true, ds.manifest["grid"], atol=1e-6)
    assert 0.3 < np.linalg.norm(p_nominal - p_true, axis=1).max() < 5.0


@pytest.mark.render
def test_vignetting_dims_the_field_and_keeps_the_silhouettes(base):
    e = Vignetting(strength=0.4)
    ds = _with(e)
    _assert_truth_records(ds, e)
    _assert_geometry_unchanged(ds, base)
    g = e.gain((480, 640), defaults.DEFAULT_K)
    for rel, img in base.images.items():
        assert np.abs(ds.images[rel].astype(float) - img * g).max() <= LSB, rel


@pytest.mark.render
def test_turbidity_lowers_contrast_with_depth_and_keeps_the_silhouettes(base):
    e = Turbidity(c_per_m=1.5, veiling=0.12, scatter_px_per_m=0.0)
    ds = _with(e)
    _assert_truth_records(ds, e)
    _assert_geometry_unchanged(ds, base)
    for rel, f in zip(base.images, ds.truth["frames"]):
        t = e.transmission(f["p_camera_true"][2])
        expected = base.images[rel] * t + 255 * e.veiling * (1 - t)
        assert np.abs(ds.images[rel] - expected).max() <= LSB, rel


@pytest.mark.render
def _discrete_gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """An independent blur of exact variance sigma**2: scipy's convolution with exp(-t) I_n(t), t = sigma**2."""
    from scipy.ndimage import convolve1d
    from scipy.special import ive

    r = int(np.ceil(6 * sigma)) + 2
    k = ive(np.arange(-r, r + 1), sigma**2)
    k /= k.sum()
    return convolve1d(convolve1d(img, k, axis=0, mode="nearest"), k, axis=1, mode="nearest")


@pytest.mark.parametrize("sigma", [0.2, 0.3, 0.5, 1.0, 2.5])
def test_image_blur_has_the_stated_variance_even_below_half_a_pixel(sigma):
    from synth.effects import _gaussian_blur

    img = np.zeros((61, 61))
    img[30, 30] = 1.0
    out = _gaussian_blur(img, sigma)
    x = np.arange(61) - 30
    assert abs(out.sum() - 1) < 1e-12
    assert abs(np.sqrt(out.sum(axis=0) @ x**2) - sigma) < BLUR_SIGMA_TOL_PX
    assert abs(np.sqrt(out.sum(axis=1) @ x**2) - sigma) < BLUR_SIGMA_TOL_PX


def test_defocus_blur_follows_each_frames_depth_and_keeps_the_silhouettes():
    grid = np.array([[200.0, -80.0, 100.0], [340.0, -80.0, 180.0], [200.0, 80.0, 180.0], [340.0, 80.0, 100.0]])
    base = _with(grid=grid)  # two depths
    e = DefocusBlur(z_focus=450.0, gain=1000.0)
    ds = _with(e, grid=grid)
    _assert_truth_records(ds, e)
    _assert_geometry_unchanged(ds, base)
    sigmas = []
    for rel, f in zip(base.images, ds.truth["frames"]):
        sigma = e.sigma_px(f["p_camera_true"][2])
        sigmas.append(sigma)
        expected = _discrete_gaussian(base.images[rel].astype(float), sigma)
        assert np.abs(ds.images[rel] - expected).max() <= LSB, rel
    assert min(sigmas) > 0.5 and np.ptp(sigmas) > 0.05  # the frames' depths differ, so do their blurs


@pytest.mark.render
def test_flat_port_bends_the_image_as_the_port_projects(base):
    e = FlatPortRefraction(distance_mm=20.0, glass_mm=10.0)
    ds = _with(e)
    _camera_effect_common(ds, base, e)
    cam = ds.truth["camera_true"]
    assert cam["port"] == {"distance_mm": 20.0, "glass_mm": 10.0, "n_air": 1.0, "n_glass": 1.49, "n_water": 1.333}
    assert ds.manifest["camera"]["K"] == base.manifest["camera"]["K"]
    K_air = np.array(cam["K"])
    port = FlatPort(d=20.0, t=10.0)
    p_camera = np.array([f["p_camera_true"] for f in ds.truth["frames"]])
    uv_centre = project_flat_port(K_air, port, p_camera)
    uv1, uv0 = _centroids(ds), _centroids(base)
    np.testing.assert_allclose(uv1, uv_centre, rtol=0, atol=CENTRE_VS_SILHOUETTE_PX)
    # the departure from the paraxial (nominal) image points outwards and grows with the field angle
    c = defaults.DEFAULT_K[:2, 2]
    r0 = np.linalg.norm(uv0 - c, axis=1)
    shift = np.sum((uv1 - uv0) * (uv0 - c), axis=1) / r0
    assert np.all(shift > 0)
    rel = (shift / r0)[np.argsort(r0)]
    assert np.all(np.diff(rel) > -1e-12) and rel[-1] > 2 * rel[0]  # grows with the field angle: not a scale


@pytest.mark.render
@pytest.mark.parametrize("port", [FlatPort(d=20.0, t=10.0), FlatPort(d=40.0, t=15.0),
                                  FlatPort(d=5.0, t=5.0, n_glass=1.53, n_water=1.345)])
def test_port_remap_matches_a_brute_force_ray_trace(port):
    """The remapped pinhole render against the exact silhouette of the sphere traced through the port."""
    from cameras.refraction import air_camera_from_paraxial

    K_air, _ = air_camera_from_paraxial(defaults.DEFAULT_K, port)
    size = defaults.DEFAULT_IMAGE_SIZE
    warp = CameraWarp(K_air, None, port, size)
    radius = 12.0
    with TargetRenderer(size, "sphere", radius) as r:
        for c in ([0.0, 0.0, 750.0], [100.0, -60.0, 720.0], [200.0, 150.0, 760.0], [230.0, -20.0, 710.0],
                  [-150.0, 160.0, 780.0]):
            c = np.array(c)
            out = warp.apply(r.render(warp.K_render, make_T(np.eye(3), c)), c, 0.1)
            exact = sphere_coverage_flat_port(K_air, port, c, radius, size, supersample=RAY_TRACE_SUPERSAMPLE)
            assert exact[:, 0].sum() == exact[:, -1].sum() == exact[0].sum() == exact[-1].sum() == 0  # not clipped
            err = np.linalg.norm(coverage_centroid(out.coverage) - coverage_centroid(exact))
            assert err < PORT_CENTROID_TOL_PX, (c, err)
            assert abs(out.coverage.sum() / exact.sum() - 1) < PORT_AREA_REL_TOL, c


@pytest.mark.render
def test_camera_effects_compose_and_disc_renders_through_a_port():
    effects = (fx.RadialDistortion(k1=-0.1), FlatPortRefraction(), fx.SensorSkew(), CameraTilt(rx=0.01))
    ds = _with(*effects, shape="disc")
    _assert_truth_records(ds, *effects)
    z = np.array([f["p_camera_true"][2] for f in ds.truth["frames"]])
    nominal_area = np.pi * (defaults.DEFAULT_K[0, 0] * defaults.DEFAULT_TARGET_RADIUS / z) ** 2
    np.testing.assert_allclose(_areas(ds), nominal_area, rtol=0.1)  # the whole disc, about as big as nominal


# =========================================================================== the command line
@pytest.mark.render
def test_generate_cli_reads_an_effects_file(tmp_path, capsys):
    from synth.app.cli import main

    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(effects_to_json([fx.RadialDistortion(k1=-0.11, k2=0.02)])))
    out = tmp_path / "ds"
    assert main(["generate", str(out), "--points", "3", "--effects", str(fit), "--effect", "encoder_offset:q2=0.002"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert [e["effect"] for e in truth["effects"]] == ["radial_distortion", "encoder_offset"]
    assert load_effects_file(out / "truth.json") == (fx.RadialDistortion(k1=-0.11, k2=0.02), fx.EncoderOffset(q2=0.002))
    assert "effect" not in (out / "dataset.json").read_text()
    capsys.readouterr()
    fit.write_text('{"effects": [{"effect": "radial_distortion", "params": {"k1": 3}}]}')
    assert main(["generate", str(tmp_path / "no"), "--effects", str(fit)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--effects" in err and str(fit) in err and "effects[0].params.k1" in err
    assert not (tmp_path / "no").exists()
