"""The photometric diagnosis: the patch model, the image stage and the image-formation candidates.

Without rendering: the patch model on synthetic blurred targets, the
candidates' model against finite differences, and the candidates on
per-frame measurements drawn from known effects (and from looks that are no
effect: a lamp's fall-off with distance, a backdrop lit by it). With
rendering (``render``): folders from basecal's generator on the wide-field
rig, one image effect each at a mid-range value, none, and a geometric
effect only.
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest

from cameras.transforms import make_T
from synth.diagnosis import photometric as P
from synth.diagnosis.candidates import fold_of_points
from synth.diagnosis.patches import fit_patches, ring_profiles
from synth.effects import CameraTilt, DefocusBlur, Turbidity, Vignetting

#: Patch fit on synthetic targets: PSF sigma (px, and relative: the ring model leaves out the outline's
#: curvature, -3.5 % at sigma = R / 5), background and mean radiance (full scale, relative).
PATCH_SIGMA_TOL_PX = 0.05
PATCH_SIGMA_TOL_REL = 0.04
PATCH_BACKGROUND_TOL = 2e-3
PATCH_RADIANCE_TOL_REL = 0.01
#: Analytic Jacobian against central differences (relative to the largest entry).
JACOBIAN_TOL = 1e-6
#: Recovery on synthetic measurements.
VIGNETTING_TOL = 0.03
SCATTER_TOL_REL = 0.15
BLUR_TOL_REL = 0.1
#: Recovery on rendered folders.
RENDER_VIGNETTING_TOL = 0.05
RENDER_SCATTER_TOL_REL = 0.25
RENDER_VEILING_TOL_REL = 0.3
RENDER_BLUR_TOL_REL = 0.15
#: Blob areas against the rendered silhouettes under image effects (median, relative).
AREA_BIAS_TOL = 0.005
#: What diagnose's verdict asks of a candidate (synth.diagnosis.diagnose): score, shrink, size.
MIN_SCORE, MIN_SHRINK, PRACTICAL = 10.0, 0.3, 0.5


def _credible(fit) -> bool:
    before, after = P.heldout_gaps(fit)
    shrink = 1.0 - after / before if before > 0 else 0.0
    return (fit.score >= MIN_SCORE and shrink >= MIN_SHRINK and min(fit.magnitudes) >= PRACTICAL
            and fit.heldout["physics"] is None)


# ------------------------------------------------------------------ the patch model
def _target_image(R, sigma, centre, *, shading=0.4, level=0.5, bg=0.1, noise=0.004, rng=None, size=(96, 96)):
    """A shaded disc (rim ``level (1 - shading)``) blurred by a Gaussian PSF, integrated over pixels, with noise."""
    ss = 8
    h, w = size
    sub = (np.arange(w * ss) + 0.5) / ss - 0.5
    subv = (np.arange(h * ss) + 0.5) / ss - 0.5
    V, U = np.meshgrid(subv, sub, indexing="ij")
    rho2 = ((U - centre[0]) ** 2 + (V - centre[1]) ** 2) / R ** 2
    inside = rho2 < 1
    prof = level * ((1 - shading) + shading * np.sqrt(np.clip(1 - rho2, 0, 1)))
    img = np.where(inside, bg + prof, bg)
    if sigma > 0:  # the PSF on the supersampled image, then the pixel's box
        img = cv2.GaussianBlur(img, (0, 0), sigma * ss, borderType=cv2.BORDER_REPLICATE)
    img = img.reshape(h, ss, w, ss).mean(axis=(1, 3))
    mean_radiance = level * ((1 - shading) + shading * 2.0 / 3.0)
    return img + (rng.normal(0, noise, img.shape) if noise else 0.0), mean_radiance


@pytest.mark.parametrize("R", [12.0, 20.0])
def test_patch_fit_recovers_blur_background_and_mean_radiance(R):
    rng = np.random.default_rng(1)
    sigmas = [0.3, 0.8, 1.5, 2.5]
    rings, truth = [], []
    for s in sigmas:
        c = (47.3, 48.6)
        img, M = _target_image(R, s, c, rng=rng)
        rings.append(ring_profiles(img, c, (R, R), 0.0, 0.5, 1.0))
        truth.append(M)
    pf = fit_patches(rings, np.full(len(sigmas), R), np.full(len(sigmas), 0.5))
    np.testing.assert_allclose(np.sqrt(pf.variance), sigmas, atol=PATCH_SIGMA_TOL_PX, rtol=PATCH_SIGMA_TOL_REL)
    np.testing.assert_allclose(pf.background, 0.1, atol=PATCH_BACKGROUND_TOL)
    np.testing.assert_allclose(pf.mean_radiance, truth, rtol=PATCH_RADIANCE_TOL_REL)
    assert np.all(pf.variance_std > 0) and np.all(pf.mean_radiance_std > 0)


def test_patch_fit_ignores_a_speck_in_the_crop():
    rng = np.random.default_rng(2)
    c = (47.0, 47.5)
    img, M = _target_image(16.0, 1.0, c, rng=rng)
    clean = fit_patches([ring_profiles(img, c, (16.0, 16.0), 0.0, 1.0, 1.0)], [16.0], [1.0])
    img[20:23, 70:73] = 1.0  # a bright speck in the background ring
    dirty = fit_patches([ring_profiles(img, c, (16.0, 16.0), 0.0, 1.0, 1.0)], [16.0], [1.0])
    assert abs(dirty.background[0] - clean.background[0]) < 0.2 * PATCH_BACKGROUND_TOL
    assert abs(math.sqrt(dirty.variance[0]) - math.sqrt(clean.variance[0])) < 0.2 * PATCH_SIGMA_TOL_PX


# ------------------------------------------------------------------ synthetic measurements
K_PX = np.array([[800.0, 0.0, 319.5], [0.0, 800.0, 239.5], [0.0, 0.0, 1.0]])
R_CORNER = math.hypot(319.5, 239.5)


def _photometry(rng, n_points=32, err=(2e-3, 4e-4, 8e-3)):
    """Covariates of 2 sessions of a lattice seen at 400-540 mm over most of the image (no measurements yet)."""
    xs, ys, zs = np.linspace(-110, 110, 4), np.linspace(-80, 80, 4), [400.0, 540.0]
    p = np.array([[x, y, z] for z in zs for y in ys for x in xs])[:n_points]
    p = np.vstack([p, p + rng.normal(0, 15, p.shape) * [1, 1, 0.3]])
    uv = (K_PX @ (p / p[:, 2:]).T).T[:, :2]
    x, y = (uv[:, 0] - 319.5) / R_CORNER, (uv[:, 1] - 239.5) / R_CORNER
    n = len(p)
    e = np.tile(err, (n, 1))
    return P.Photometry(y=np.zeros((n, 3)), err=e, ok=np.ones(n, bool), z_mm=p[:, 2],
                        dist_mm=np.linalg.norm(p, axis=1), x=x, y_field=y, rho2=x * x + y * y,
                        r_corner_px=R_CORNER, focal_px=800.0, radius_px=800.0 * 12.0 / p[:, 2], patches=None,
                        points=np.tile(np.arange(len(p) // 2), 2), uv=uv)


def _with(ph, y):
    import dataclasses

    return dataclasses.replace(ph, y=y)


#: Nominal nuisances of the synthetic looks: ln M0, beta, phi, ax, ay, b0, bx, by, v0, vr.
NOMINAL = np.array([math.log(0.5), 0.0, -0.02, 0.0, 0.0, 0.1, 0.0, 0.0, 0.05, 0.02])
V0, B0 = P.NUISANCE.index("v0"), P.NUISANCE.index("b0")  # in a parameter vector


def _draw(ph, rng, classes=(), theta_effect=(), nominal=NOMINAL):
    model = P.PhotometricModel(ph, classes)
    y = model.predict(np.concatenate([nominal, theta_effect]))
    return _with(ph, y + rng.normal(size=y.shape) * ph.err)


def test_model_jacobian_matches_finite_differences():
    ph = _photometry(np.random.default_rng(3))
    model = P.PhotometricModel(ph, P.PHOTOMETRIC)
    effects = [0.2, 1.0, 0.12, 1.5, 1 / 600, 700]  # vignetting, turbidity, defocus (the focus as its inverse)
    theta = np.concatenate([NOMINAL + [0, 0.5, 0, 0.02, -0.03, 0, 0.01, -0.01, 0, 0.03], effects])
    _, J = model.predict(theta, jacobian=True)
    Jn = np.zeros_like(J)
    for j in range(len(theta)):
        h = 1e-9 if j == P.N_NUISANCE + 4 else 1e-6 * max(1.0, abs(theta[j]))
        a, b = theta.copy(), theta.copy()
        a[j] += h
        b[j] -= h
        Jn[:, :, j] = (model.predict(a) - model.predict(b)) / (2 * h)
    assert np.max(np.abs(J - Jn)) < JACOBIAN_TOL * np.max(np.abs(Jn))


@pytest.mark.parametrize("cls, theta", [
    (Vignetting, [0.25]),
    (Turbidity, [1.0, 0.04, 1.75]),
    (DefocusBlur, [1 / 2500.0, 800.0]),
    (DefocusBlur, [1 / 450.0, 800.0]),  # in focus inside the working volume
])
def test_synthetic_effect_ranks_first_and_is_recovered(cls, theta):
    rng = np.random.default_rng(4)
    ph = _draw(_photometry(rng), rng, [cls], theta)
    fits = P.photometric_candidates(ph)
    assert fits[0].name == cls.name and _credible(fits[0]), [(f.name, f.score, f.heldout["physics"]) for f in fits]
    e = fits[0].effects[0]
    if cls is Vignetting:
        assert abs(e.strength - theta[0]) < VIGNETTING_TOL
    elif cls is Turbidity:
        assert abs(e.scatter_px_per_m - theta[2]) < SCATTER_TOL_REL * theta[2]
    else:
        true = DefocusBlur(z_focus=1 / theta[0], gain=theta[1])
        _assert_blur_recovered(fits[0], true, NOMINAL, ph, BLUR_TOL_REL)


def _assert_blur_recovered(fit, true, nominal_true, ph, tol):
    """The PSF variance at the frames' depths, the lens's own and the defocus together.

    Over a working volume a few tenths of the distance deep, ``v0 + gain^2 (1/z - 1/z_focus)^2``
    is a quadratic in 1/z whose curvature is barely seen: focus, gain and the lens's own PSF trade
    off along it, while the blur at every depth is what the images show."""
    lens = lambda th: th[V0] + th[P.NUISANCE.index("vr")] * ph.rho2[ph.ok]  # noqa: E731
    z_mm = ph.z_mm[ph.ok]
    v_fit = lens(fit.heldout["theta"]) + np.array([fit.effects[0].sigma_px(z) for z in z_mm]) ** 2
    v_true = lens(nominal_true) + np.array([true.sigma_px(z) for z in z_mm]) ** 2
    assert np.sqrt(np.mean((np.sqrt(v_fit) - np.sqrt(v_true)) ** 2)) < tol * np.sqrt(np.mean(v_true))


def _stage(ph, rng):
    return P.image_stage(None, None, rng=rng, photometry=ph)


def test_no_effect_no_stage_gap_and_nothing_credible():
    rng = np.random.default_rng(5)
    hits, stage_hits = 0, 0
    for _ in range(10):
        ph = _draw(_photometry(rng), rng)
        stage_hits += _stage(ph, rng).significant
        hits += any(_credible(f) for f in P.photometric_candidates(ph))
    assert hits == 0 and stage_hits <= 1


def test_a_lamps_fall_off_is_no_turbidity_and_no_vignetting():
    # a point light at the camera: M ~ 1 / d^2 (cos^2 of the field angle over z^2), nothing else
    rng = np.random.default_rng(6)
    nominal = NOMINAL.copy()
    nominal[1] = 2.0
    ph = _draw(_photometry(rng), rng, nominal=nominal)
    assert not _stage(ph, rng).significant
    assert not any(_credible(f) for f in P.photometric_candidates(ph))


def test_a_lit_backdrop_is_no_vignetting():
    # the lamp at the camera also lights a backdrop, which darkens off the axis; the target does not
    rng = np.random.default_rng(7)
    nominal = NOMINAL.copy()
    nominal[1] = 2.0
    ph = _draw(_photometry(rng), rng, nominal=nominal)
    y = ph.y.copy()
    y[:, 1] = nominal[5] * (1.0 - 1.5 * (R_CORNER / ph.focal_px) ** 2 * ph.rho2)  # cos^3 of the field angle
    y[:, 1] += rng.normal(size=len(y)) * ph.err[:, 1]
    ph = _with(ph, y)
    assert _stage(ph, rng).significant  # a trend the nominal model has none of ...
    fits = {f.name: f for f in P.photometric_candidates(ph)}
    assert fits["vignetting"].score > MIN_SCORE  # ... that vignetting would take ...
    assert fits["vignetting"].heldout["physics"] is not None  # ... were the target not as bright off the axis
    assert not any(_credible(f) for f in fits.values())


def test_image_stage_after_the_fitted_effect_is_within_the_noise():
    rng = np.random.default_rng(8)
    ph = _draw(_photometry(rng), rng, [Vignetting], [0.25])
    before = _stage(ph, rng)
    fit = P.fit_photometric(ph, [Vignetting])
    after = P.image_stage(None, None, rng=np.random.default_rng(8), photometry=ph, effects=fit.effects)
    assert before.significant and not after.significant
    assert after.gap < before.gap / 10


def test_a_pair_of_image_effects_pays_for_its_parameters():
    rng = np.random.default_rng(9)
    ph = _draw(_photometry(rng), rng, [DefocusBlur], [1 / 2500.0, 800.0])
    single = P.fit_photometric(ph, [DefocusBlur])
    pair = P.fit_photometric(ph, [DefocusBlur, Vignetting])
    assert pair.k == single.k + 1 and pair.name == "vignetting+defocus_blur"
    assert pair.score < single.score  # the vignetting adds parameters and no fit


def test_not_a_photometric_candidate_is_refused():
    ph = _photometry(np.random.default_rng(10))
    with pytest.raises(ValueError, match="camera_tilt"):
        P.PhotometricModel(ph, [CameraTilt])


# ------------------------------------------------------------------ rendered folders
#: 2 x 16 frames of the wide-field rig (depths 400-540 mm), every target in the image.
WIDE_GRID = np.array([[x, y, z] for z in (60.0, 200.0) for y in (-100.0, 100.0) for x in (150.0, 230.0, 310.0, 390.0)])
WIDE_T_BASE_CAMERA = make_T(np.diag([1.0, -1, -1]), [270, 0, 600])
CASES = {
    "none": (),
    "vignetting": (Vignetting(strength=0.3),),
    "turbidity": (Turbidity(c_per_m=1.1, veiling=0.04, scatter_px_per_m=1.75),),
    "defocus_blur": (DefocusBlur(z_focus=2500.0, gain=800.0),),
    "camera_tilt": (CameraTilt(rx=0.02, ry=-0.012),),
}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Each case's photometry and its image stage (the folders rendered once)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from pipeline.run import run_pipeline
    from synth.diagnosis.forward import RigModel
    from synth.diagnosis.stages import observe
    from synth.generate import GeneratorConfig, generate_to_folder

    out = {}
    for name, effects in CASES.items():
        path = tmp_path_factory.mktemp(name)
        cfg = GeneratorConfig(n_points=len(WIDE_GRID), grid=WIDE_GRID, T_base_camera=WIDE_T_BASE_CAMERA,
                              effects=effects, seed=21)
        generate_to_folder(path / "ds", cfg)
        run = run_pipeline(path / "ds", reference=False)
        obs = observe(run)
        rig = RigModel.nominal(run.ds)
        ph = P.measure_photometry(obs, rig)
        out[name] = (obs, ph, P.image_stage(obs, rig, rng=np.random.default_rng(0), photometry=ph),
                     P.photometric_candidates(ph, fold_of_points(obs.points)), path / "ds")
    return out


@pytest.mark.render
@pytest.mark.parametrize("name", ["vignetting", "turbidity", "defocus_blur"])
def test_rendered_image_effect_is_found_and_recovered(rendered, name):
    obs, ph, stage, fits, _ = rendered[name]
    assert stage.significant and stage.stage == "image" and stage.unit == P.UNIT
    assert fits[0].name == name and _credible(fits[0]), [(f.name, f.score, f.heldout["physics"]) for f in fits]
    true, e = CASES[name][0], fits[0].effects[0]
    if name == "vignetting":
        assert abs(e.strength - true.strength) < RENDER_VIGNETTING_TOL
    elif name == "turbidity":
        assert abs(e.scatter_px_per_m - true.scatter_px_per_m) < RENDER_SCATTER_TOL_REL * true.scatter_px_per_m
        # the veiling light's change of the background with depth, (V - b0)(1 - t): c and V only as that product
        z = ph.z_mm[ph.ok]
        b0_true = float(rendered["none"][3][0].heldout["theta_nominal"][B0])
        shift = lambda t, b0: (t.veiling - b0) * (1.0 - np.exp(-t.c_per_m * z / 1000.0))  # noqa: E731
        fit_shift, true_shift = shift(e, fits[0].heldout["theta"][B0]), shift(true, b0_true)
        fit_shift, true_shift = fit_shift - fit_shift.mean(), true_shift - true_shift.mean()
        assert np.sqrt(np.mean((fit_shift - true_shift) ** 2)) < RENDER_VEILING_TOL_REL * np.std(true_shift)
    else:  # the renderer's own PSF: the nominal fit of the folder without effects
        _assert_blur_recovered(fits[0], true, rendered["none"][3][0].heldout["theta_nominal"], ph, RENDER_BLUR_TOL_REL)


@pytest.mark.render
@pytest.mark.parametrize("name", ["none", "camera_tilt"])
def test_rendered_folder_without_an_image_effect_has_no_photometric_verdict(rendered, name):
    _, _, stage, fits, _ = rendered[name]
    assert not stage.significant
    assert not any(_credible(f) for f in fits), [(f.name, f.score) for f in fits]


@pytest.mark.render
@pytest.mark.parametrize("name", ["turbidity", "defocus_blur", "vignetting"])
def test_rendered_image_effects_do_not_bias_blob_areas(rendered, name):
    from pipeline.io.dataset import load_truth

    obs, _, _, _, path = rendered[name]
    truth = load_truth(path)
    area_true = np.array([truth["frames"][int(f)]["mask_area_px2"] for f in obs.frames])
    assert abs(np.median(obs.area / area_true - 1.0)) < AREA_BIAS_TOL


# ------------------------------------------------------------------ another renderer's look
def _ray_cast_sphere(K, C, R, bg, lamp, ss=3):
    """The sphere of radius R at C (camera frame, mm) over a backdrop ``bg``, lit by a point light at ``lamp``
    (camera frame, mm; its light falls off as 1/d^2), Lambertian with a 20 % emission, ``ss``^2 rays a pixel."""
    img = bg.copy()
    h, w = bg.shape
    z = C[2]
    r_px = K[0, 0] * R / z * 1.2 + 3
    cu, cv = K[0, 0] * C[0] / z + K[0, 2], K[1, 1] * C[1] / z + K[1, 2]
    u0, u1 = int(max(cu - r_px, 0)), int(min(cu + r_px + 1, w))
    v0, v1 = int(max(cv - r_px, 0)), int(min(cv + r_px + 1, h))
    if u1 <= u0 or v1 <= v0:
        return img
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    V, U = np.meshgrid((np.arange(v0, v1)[:, None] + sub).ravel(), (np.arange(u0, u1)[:, None] + sub).ravel(),
                       indexing="ij")
    d = np.stack([(U - K[0, 2]) / K[0, 0], (V - K[1, 2]) / K[1, 1], np.ones_like(U)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ C
    disc = b * b - C @ C + R * R
    P_hit = (b - np.sqrt(np.maximum(disc, 0.0)))[..., None] * d
    n = (P_hit - C) / R
    to_lamp = lamp - P_hit
    dist = np.linalg.norm(to_lamp, axis=-1)
    rad = 0.2 + 0.45 * np.clip(np.sum(n * to_lamp, -1) / dist, 0.0, None) / (dist / 500.0) ** 2
    win = np.repeat(np.repeat(img[v0:v1, u0:u1], ss, 0), ss, 1)
    img[v0:v1, u0:u1] = np.where(disc > 0, rad, win).reshape(v1 - v0, ss, u1 - u0, ss).mean(axis=(1, 3))
    return img


def _disc_psf(img, radius_px):
    """A pillbox (defocus-like) PSF, 8x8 sub-pixel coverage."""
    r, ss = int(math.ceil(radius_px)) + 1, 8
    t = (np.arange((2 * r + 1) * ss) + 0.5) / ss - (r + 0.5)
    y, x = np.meshgrid(t, t, indexing="ij")
    k = (x * x + y * y <= radius_px ** 2).astype(float).reshape(2 * r + 1, ss, 2 * r + 1, ss).mean(axis=(1, 3))
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REPLICATE)


@pytest.fixture(scope="module")
def other_renderer(tmp_path_factory):
    """basecal's folders re-rendered another way: a lamp beside the camera whose light falls off with distance,
    a textured backdrop, a disc PSF, signal-dependent noise; image effects applied as docs/effects.md defines them."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from pipeline.io.writer import write_dataset
    from pipeline.run import run_pipeline
    from synth.diagnosis.forward import RigModel
    from synth.diagnosis.stages import observe
    from synth.generate import GeneratorConfig, generate

    out = {}
    g = generate(GeneratorConfig(n_points=len(WIDE_GRID), grid=WIDE_GRID, T_base_camera=WIDE_T_BASE_CAMERA, seed=31))
    for name, effects in (("none", ()), ("vignetting", (Vignetting(strength=0.3),))):
        rng = np.random.default_rng(32)
        K = np.array(g.truth["camera_true"]["K"])
        w, h = g.manifest["camera"]["image_size"]
        tex = cv2.resize(cv2.GaussianBlur(rng.normal(size=(h // 8, w // 8)), (0, 0), 5.0), (w, h))
        bg = 0.08 * (1.0 + 0.05 * tex / tex.std())
        images = {}
        for fr, ft in zip(g.manifest["frames"], g.truth["frames"]):
            C = np.array(ft["p_camera_true"])
            C[:2] += C[2] * np.array(ft["pixel_offset"]) / K[[0, 1], [0, 1]]
            img = _disc_psf(_ray_cast_sphere(K, C, g.manifest["target"]["radius"], bg, np.array([40.0, -30.0, 0.0])),
                            0.6)
            for e in effects:
                img = img * e.gain(img.shape, K)
            img = img + rng.normal(size=img.shape) * np.sqrt(4e-4 * np.clip(img, 0, None) + 2e-5)
            images[fr["image"]] = np.rint(np.clip(img, 0, 1) * 255).astype(np.uint8)
        path = tmp_path_factory.mktemp(f"other_{name}") / "ds"
        write_dataset(path, g.manifest, images)
        run = run_pipeline(path, reference=False)
        obs = observe(run)
        ph = P.measure_photometry(obs, RigModel.nominal(run.ds))
        out[name] = P.photometric_candidates(ph, fold_of_points(obs.points))
    return out


@pytest.mark.render
def test_another_renderers_look_is_no_image_effect(other_renderer):
    assert not any(_credible(f) for f in other_renderer["none"]), [(f.name, f.score) for f in other_renderer["none"]]


@pytest.mark.render
def test_vignetting_under_another_renderers_look_is_found(other_renderer):
    fits = other_renderer["vignetting"]
    assert fits[0].name == "vignetting" and _credible(fits[0]), [(f.name, f.score, f.heldout["physics"]) for f in fits]
    assert abs(fits[0].effects[0].strength - 0.3) < RENDER_VIGNETTING_TOL
