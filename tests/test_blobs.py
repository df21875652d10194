"""Tests of pipeline.vision.blobs on images synthesised here (and on real camera images when present).

Every synthetic target has a known centre and area: discs and shaded spheres
are rendered by supersampling (8 x 8 samples a pixel, block-averaged), so a
pixel holds its exact partial coverage; blur, shading, backgrounds and noise
are added on top.  A sphere's silhouette is its outline whatever the shading,
so its area is pi R^2 for every look.
Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0),
so pixel (u, v) covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5].

Run with ``-s`` to see the measured figures.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.vision.blobs import (
    REJECT_REASONS,
    Blob,
    BlobParams,
    BlobRejected,
    detect_blobs,
    extract_blob,
    measure_blob,
    to_grey,
)

# ---------------------------------------------------------------- tolerances
CENTROID_TOL_PX = 0.05  # noiseless anti-aliased / blurred disc, any sub-pixel position
AREA_TOL_REL = 0.01  # ditto, relative area error
BIAS_TOL_PX = 0.005  # |mean centroid error| over many noisy draws
AREA_BIAS_TOL_REL = 0.002  # |mean relative area error| over many noisy draws
NOISY_SPREAD_MAX_PX = 0.03  # std of the centroid at contrast 50 sigma, R = 12 px
BACKGROUND_CENTROID_TOL_PX = 0.05  # gradient / vignetting / texture, noisy
BACKGROUND_AREA_TOL_REL = 0.01
# Texture under a *blurred* edge moves the edge itself (the image really changes):
# at 1.3 % texture and a 1 px blur that is ~0.035 px rms, up to ~0.08 px.
TEXTURE_BLURRED_CENTROID_TOL_PX = 0.1
EQUIV_CENTROID_TOL_PX = 0.01  # 8-bit grey vs 16-bit / colour / float versions
EQUIV_AREA_TOL_REL = 0.002
SHADED_CENTROID_TOL_PX = 0.05
SHADED_SCALE_TOL_REL = 0.02  # area ratio of two shaded spheres vs (R2 / R1)^2
# edge-based area of a shaded sphere vs its silhouette, contrast 100 sigma, 8-bit:
SHADED_AREA_BIAS_TOL_REL = 0.005  # |mean relative error| over a few draws
SHADED_AREA_TOL_REL = 0.012  # any draw
SHADED_OFF_AXIS_CENTROID_TOL_PX = 0.08  # light 25 deg off the axis (the contour centroid is ~1 px off)
SATURATED_AREA_TOL_REL = 0.01  # edge area of a clipped disc (clipped pixels left out)
RENDER_AREA_BIAS_TOL_REL = 0.006  # basecal's renders (pyrender, 4x MSAA): |mean| ...
RENDER_AREA_TOL_REL = 0.01  # ... and any frame
RENDER_CENTROID_RMS_PX = 0.035
ELLIPSE_AXIS_TOL_PX = 0.05
ELLIPSE_ANGLE_TOL_RAD = 0.005
REFLECTION_RATIO_TOL = 0.02  # second_best_ratio vs the true area ratio
SATURATED_CENTROID_TOL_PX = 0.05
# small dark dots (R = 3 to 5 px, blur up to 0.7 px; the blur test spreads the edge over 2 px):
# |mean relative area error|, the flat limb model
SMALL_DOT_AREA_TOL_REL = 0.01
REAL_CENTROID_TOL_PX = 0.3  # per dot, vs SimpleBlobDetector / moment centroid
REAL_CENTROID_RMS_PX = 0.1  # over all dots of an image

# the real photographs, committed with the repository (datasets/real/rct-circle-grid-10x10)
REAL_DIR = Path(__file__).resolve().parent.parent / "datasets" / "real" / "rct-circle-grid-10x10" / "images"

SUPERSAMPLE = 8
BG_LEVEL = 40.0  # 8-bit background grey level of the synthetic scenes
CONTRAST = 150.0  # 8-bit target plateau above the background


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


# ---------------------------------------------------------------- rendering


def _window(shape, cx, cy, ext):
    h, w = shape
    x0 = max(0, int(math.floor(cx - ext - 1)))
    x1 = min(w, int(math.ceil(cx + ext + 2)))
    y0 = max(0, int(math.floor(cy - ext - 1)))
    y1 = min(h, int(math.ceil(cy + ext + 2)))
    ss = SUPERSAMPLE
    xs = x0 - 0.5 + (np.arange((x1 - x0) * ss) + 0.5) / ss
    ys = y0 - 0.5 + (np.arange((y1 - y0) * ss) + 0.5) / ss
    return x0, x1, y0, y1, xs[None, :] - cx, ys[:, None] - cy


def _block_mean(samples, x0, x1, y0, y1):
    ss = SUPERSAMPLE
    return samples.reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3))


def render_ellipse(shape, cx, cy, a, b=None, angle=0.0):
    """Coverage (0..1) of a filled ellipse (a disc when b is None) with centre (cx, cy).

    ``angle`` is the direction of the ``a`` axis from +u towards +v.
    """
    b = a if b is None else b
    img = np.zeros(shape)
    x0, x1, y0, y1, X, Y = _window(shape, cx, cy, max(a, b))
    ca, sa = math.cos(angle), math.sin(angle)
    xr = X * ca + Y * sa
    yr = -X * sa + Y * ca
    inside = ((xr / a) ** 2 + (yr / b) ** 2 <= 1.0).astype(float)
    img[y0:y1, x0:x1] = _block_mean(inside, x0, x1, y0, y1)
    return img


def render_shaded_sphere(shape, cx, cy, radius, rim=0.3):
    """A sphere-like blob: 1 at the centre falling to ``rim`` at the limb (Lambert + ambient)."""
    img = np.zeros(shape)
    x0, x1, y0, y1, X, Y = _window(shape, cx, cy, radius)
    r2 = (X * X + Y * Y) / radius**2
    val = np.where(r2 <= 1.0, rim + (1.0 - rim) * np.sqrt(np.clip(1.0 - r2, 0.0, 1.0)), 0.0)
    img[y0:y1, x0:x1] = _block_mean(val, x0, x1, y0, y1)
    return img


def render_sphere(shape, cx, cy, radius, ambient=0.3, light_tilt=0.0, light_azimuth=0.0, gamma=1.0, psf=0.0):
    """An orthographic Lambertian sphere: ``ambient + (1 - ambient) max(0, n . l)``, the
    light ``light_tilt`` rad off the optical axis towards ``light_azimuth`` (from +u to
    +v), optionally gamma-encoded (``value ** (1 / gamma)``, as a renderer writes it),
    and a Gaussian PSF of ``psf`` px applied before the pixels integrate.  Its silhouette
    is the disc of ``radius``: area pi radius^2 whatever the look."""
    img = np.zeros(shape)
    x0, x1, y0, y1, X, Y = _window(shape, cx, cy, radius + 4.0 * psf)
    r2 = (X * X + Y * Y) / radius**2
    nz = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    lx = math.sin(light_tilt) * math.cos(light_azimuth)
    ly = math.sin(light_tilt) * math.sin(light_azimuth)
    ndl = np.maximum(0.0, X / radius * lx + Y / radius * ly + nz * math.cos(light_tilt))
    val = np.where(r2 <= 1.0, (ambient + (1.0 - ambient) * ndl) ** (1.0 / gamma), 0.0)
    if psf > 0:
        val = cv2.GaussianBlur(val, (0, 0), psf * SUPERSAMPLE, borderType=cv2.BORDER_CONSTANT)
    img[y0:y1, x0:x1] = _block_mean(val, x0, x1, y0, y1)
    return img


def background(shape, kind, rng, level=BG_LEVEL, texture_std=2.0):
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    if kind == "flat":
        return np.full(shape, level)
    if kind == "gradient":
        return level * (0.5 + uu / w + 0.5 * vv / h)
    if kind == "vignette":
        r2 = ((uu - w / 2) ** 2 + (vv - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        return 1.5 * level * (1.0 - 0.6 * r2)
    if kind == "texture":
        t = cv2.GaussianBlur(rng.standard_normal(shape), (0, 0), 3.0)
        return level + texture_std * t / t.std()
    raise ValueError(kind)


def to_dtype(img, dtype):
    if np.issubdtype(dtype, np.floating):
        return img.astype(dtype)
    top = np.iinfo(dtype).max
    return np.clip(np.round(img), 0, top).astype(dtype)


def scene(target, bg, rng=None, *, contrast=CONTRAST, noise=0.0, dtype=np.uint8):
    img = bg + contrast * target
    if noise:
        img = img + rng.normal(0.0, noise, img.shape)
    return to_dtype(img, dtype)


def random_centre(rng, shape, spread=2.0):
    h, w = shape
    return w / 2 + rng.uniform(-spread, spread), h / 2 + rng.uniform(-spread, spread)


def reject_reason(img, **kw) -> tuple[str, str]:
    with pytest.raises(BlobRejected) as info:
        extract_blob(img, **kw)
    assert info.value.reason in REJECT_REASONS
    return info.value.reason, str(info.value)


# ---------------------------------------------------------------- accuracy


@pytest.mark.parametrize("method", ["contour", "coverage", "intensity"])
def test_noiseless_antialiased_disc(rng, method):
    shape = (100, 120)
    errs, aerrs = [], []
    for radius in (10.0, 13.7, 25.0):
        for _ in range(8):
            cx, cy = random_centre(rng, shape)
            img = scene(render_ellipse(shape, cx, cy, radius), background(shape, "flat", rng), dtype=np.float64)
            blob = extract_blob(img, params=BlobParams(centroid_method=method))
            errs.append(np.hypot(*(blob.centroid_uv - (cx, cy))))
            aerrs.append(blob.area_px2 / (math.pi * radius**2) - 1.0)
    print(f"\n[{method}] noiseless AA disc: centroid max {max(errs):.4f} px, "
          f"area max |err| {100 * np.max(np.abs(aerrs)):.3f} %")
    assert max(errs) < CENTROID_TOL_PX
    assert np.max(np.abs(aerrs)) < AREA_TOL_REL


@pytest.mark.parametrize("sigma", [1.0, 2.0])
def test_noiseless_blurred_disc(rng, sigma):
    shape = (100, 120)
    radius = 16.0
    errs, aerrs = [], []
    for _ in range(8):
        cx, cy = random_centre(rng, shape)
        target = cv2.GaussianBlur(render_ellipse(shape, cx, cy, radius), (0, 0), sigma)
        blob = extract_blob(scene(target, background(shape, "flat", rng), dtype=np.float64))
        errs.append(np.hypot(*(blob.centroid_uv - (cx, cy))))
        aerrs.append(blob.area_px2 / (math.pi * radius**2) - 1.0)
        # the measured 25-75 % edge width is about 1.35 sigma (plus the pixel's own)
        assert 1.349 * sigma * 0.8 < blob.quality.edge_width_px < 1.349 * math.hypot(sigma, 0.5) * 1.2
    print(f"\nblurred disc sigma {sigma}: centroid max {max(errs):.4f} px, "
          f"area max |err| {100 * np.max(np.abs(aerrs)):.3f} %")
    assert max(errs) < CENTROID_TOL_PX
    assert np.max(np.abs(aerrs)) < AREA_TOL_REL


def test_centroid_and_area_unbiased_under_noise(rng):
    shape = (64, 64)
    radius = 12.0
    noise = 3.0  # 8-bit grey levels: contrast 150 / 3 = 50
    n = 200
    err = np.empty((n, 2))
    aerr = np.empty(n)
    for i in range(n):
        cx, cy = random_centre(rng, shape, spread=1.0)
        img = scene(render_ellipse(shape, cx, cy, radius), background(shape, "flat", rng), rng, noise=noise)
        blob = extract_blob(img)
        err[i] = blob.centroid_uv - (cx, cy)
        aerr[i] = blob.area_px2 / (math.pi * radius**2) - 1.0
        if i == 0:
            assert abs(blob.quality.noise_std - math.hypot(noise, 1 / math.sqrt(12))) < 0.3
            assert abs(blob.quality.contrast - CONTRAST / noise) < 0.15 * CONTRAST / noise
    bias = err.mean(axis=0)
    spread = err.std(axis=0)
    print(f"\nnoisy disc R={radius}, contrast {CONTRAST / noise:.0f} sigma, {n} draws: "
          f"centroid bias ({bias[0]:+.4f}, {bias[1]:+.4f}) px, spread ({spread[0]:.4f}, {spread[1]:.4f}) px; "
          f"area bias {100 * aerr.mean():+.3f} %, spread {100 * aerr.std():.3f} %")
    assert np.all(np.abs(bias) < BIAS_TOL_PX)
    assert np.all(spread < NOISY_SPREAD_MAX_PX)
    assert np.all(spread > 0)  # noise must move it: the test sees the noise
    assert abs(aerr.mean()) < AREA_BIAS_TOL_REL


@pytest.mark.parametrize("kind", ["gradient", "vignette", "texture"])
@pytest.mark.parametrize("blur", [0.0, 1.0])
def test_accuracy_on_uneven_backgrounds(rng, kind, blur):
    shape = (120, 160)
    radius = 12.0
    errs, aerrs = [], []
    for _ in range(12):
        cx, cy = random_centre(rng, shape, spread=20.0)
        target = render_ellipse(shape, cx, cy, radius)
        if blur:
            target = cv2.GaussianBlur(target, (0, 0), blur)
        img = scene(target, background(shape, kind, rng), rng, noise=1.0)
        blob = extract_blob(img)
        errs.append(np.hypot(*(blob.centroid_uv - (cx, cy))))
        aerrs.append(blob.area_px2 / (math.pi * radius**2) - 1.0)
    print(f"\n{kind}, blur {blur}: centroid max {max(errs):.4f} px rms {np.sqrt(np.mean(np.square(errs))):.4f}, "
          f"area max |err| {100 * np.max(np.abs(aerrs)):.3f} %")
    tol = TEXTURE_BLURRED_CENTROID_TOL_PX if (kind == "texture" and blur) else BACKGROUND_CENTROID_TOL_PX
    assert max(errs) < tol
    assert np.sqrt(np.mean(np.square(errs))) < BACKGROUND_CENTROID_TOL_PX
    assert np.max(np.abs(aerrs)) < BACKGROUND_AREA_TOL_REL


def test_bit_depths_and_colour_agree_with_8bit_grey(rng):
    shape = (96, 128)
    cx, cy = 60.37, 47.81
    radius = 14.0
    s = (background(shape, "gradient", rng) + CONTRAST * render_ellipse(shape, cx, cy, radius)) / 255.0
    s = s + rng.normal(0.0, 1.0 / 255.0, shape)  # one noise draw shared by every version
    tint = np.array([1.0, 0.95, 0.9])
    grey8 = to_dtype(255.0 * s, np.uint8)
    versions = {
        "grey16": (to_dtype(65535.0 * s, np.uint16), BlobParams()),
        "float": (s.astype(np.float32), BlobParams()),
        "grey8_hw1": (grey8[:, :, None], BlobParams()),
        "rgb8": (to_dtype(255.0 * s[:, :, None] * tint, np.uint8), BlobParams()),
        "bgr8": (to_dtype(255.0 * s[:, :, None] * tint[::-1], np.uint8), BlobParams(channel_order="bgr")),
        "rgba16": (
            np.dstack([to_dtype(65535.0 * s[:, :, None] * tint, np.uint16), np.full(shape, 65535, np.uint16)]),
            BlobParams(),
        ),
        "rgb8_max": (to_dtype(255.0 * s[:, :, None] * tint, np.uint8), BlobParams(colour_mode="max")),
    }
    ref = extract_blob(grey8)
    assert np.hypot(*(ref.centroid_uv - (cx, cy))) < CENTROID_TOL_PX
    for name, (img, params) in versions.items():
        blob = extract_blob(img, params=params)
        d = np.hypot(*(blob.centroid_uv - ref.centroid_uv))
        da = blob.area_px2 / ref.area_px2 - 1.0
        print(f"\n{name}: centroid differs by {d:.4f} px, area by {100 * da:+.3f} %")
        assert d < EQUIV_CENTROID_TOL_PX, name
        assert abs(da) < EQUIV_AREA_TOL_REL, name
        assert not blob.quality.saturated


def test_to_grey_weights_and_shapes():
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 0] = 100  # R
    assert np.allclose(to_grey(img), 29.9, atol=0.01)
    assert np.allclose(to_grey(img, BlobParams(channel_order="bgr")), 11.4, atol=0.01)
    assert np.allclose(to_grey(img, BlobParams(colour_mode="max")), 100.0)
    assert to_grey(np.zeros((4, 5), np.uint16)).dtype == np.float32
    with pytest.raises(ValueError):
        to_grey(np.zeros((4, 5, 2)))


def test_shaded_sphere_centroid_and_area_scaling(rng):
    areas = {}
    for radius in (12.0, 24.0):
        shape = (int(4 * radius + 40),) * 2
        vals = []
        for _ in range(6):
            cx, cy = random_centre(rng, shape, spread=1.0)
            img = scene(render_shaded_sphere(shape, cx, cy, radius), background(shape, "flat", rng), rng, noise=1.0)
            blob = extract_blob(img)
            assert np.hypot(*(blob.centroid_uv - (cx, cy))) < SHADED_CENTROID_TOL_PX
            assert blob.quality.circularity > 0.95
            vals.append(blob.area_px2)
        areas[radius] = float(np.mean(vals))
    ratio = areas[24.0] / areas[12.0]
    frac = areas[12.0] / (math.pi * 144.0)
    print(f"\nshaded sphere: area / silhouette {frac:.4f} at R=12; A(24)/A(12) = {ratio:.4f} (ideal 4)")
    assert abs(ratio / 4.0 - 1.0) < SHADED_SCALE_TOL_REL
    assert abs(frac - 1.0) < SHADED_AREA_BIAS_TOL_REL  # the silhouette (edge-based default)
    # the half-level area, still selectable, is a fixed-level area inside the silhouette
    level = BlobParams(area_method="level", centroid_method="contour")
    img = scene(render_shaded_sphere(shape, cx, cy, 24.0), background(shape, "flat", rng), rng, noise=1.0)
    blob = extract_blob(img, params=level)
    assert blob.quality.area_method == "level"
    assert 0.7 < blob.area_px2 / (math.pi * 24.0**2) < 0.95


SHADED_LOOKS = {
    "rim 0 %": {"ambient": 0.0},
    "rim 30 %": {"ambient": 0.3},
    "rim 70 %": {"ambient": 0.7},
    "rim 30 %, gamma 2.2": {"ambient": 0.3, "gamma": 2.2},
    "rim 30 %, light 25 deg off": {"ambient": 0.3, "light_tilt": math.radians(25.0), "light_azimuth": 0.7},
    "rim 70 %, psf 1 px": {"ambient": 0.7, "psf": 1.0},
}


@pytest.mark.parametrize("look", list(SHADED_LOOKS))
def test_shaded_sphere_area_is_the_silhouette(rng, look):
    errs, lev, cen = [], [], []
    level = BlobParams(area_method="level", centroid_method="contour")
    for radius in (12.0, 20.0):
        shape = (int(3 * radius + 40),) * 2
        for _ in range(4):
            cx, cy = random_centre(rng, shape, spread=1.0)
            target = render_sphere(shape, cx, cy, radius, **SHADED_LOOKS[look])
            img = scene(target, background(shape, "flat", rng), rng, noise=1.5)  # contrast 100 sigma
            blob = extract_blob(img)
            assert blob.quality.area_method == "edge"
            errs.append(blob.area_px2 / (math.pi * radius**2) - 1.0)
            cen.append(np.hypot(*(blob.centroid_uv - (cx, cy))))
            lev.append(extract_blob(img, params=level).area_px2 / (math.pi * radius**2) - 1.0)
    errs = np.array(errs)
    print(f"\nshaded sphere {look}: edge area bias {100 * errs.mean():+.3f} %, max |err| "
          f"{100 * np.abs(errs).max():.3f} %, centroid max {max(cen):.4f} px; level area {100 * np.mean(lev):+.2f} %")
    assert abs(errs.mean()) < SHADED_AREA_BIAS_TOL_REL
    assert np.abs(errs).max() < SHADED_AREA_TOL_REL
    assert max(cen) < SHADED_OFF_AXIS_CENTROID_TOL_PX
    assert np.mean(lev) < -0.01  # what the fixed level gives for a dark(er) rim


def test_centroid_of_a_sphere_lit_off_axis(rng):
    radius = 14.0
    shape = (100, 100)
    look = SHADED_LOOKS["rim 30 %, light 25 deg off"]
    d_edge, d_contour = [], []
    for _ in range(4):
        cx, cy = random_centre(rng, shape, spread=1.0)
        img = scene(render_sphere(shape, cx, cy, radius, **look), background(shape, "flat", rng), rng, noise=1.5)
        blob = extract_blob(img)
        assert np.allclose(blob.ellipse.centre_uv, blob.centroid_uv)
        d_edge.append(np.hypot(*(blob.centroid_uv - (cx, cy))))
        contour = extract_blob(img, params=BlobParams(centroid_method="contour"))
        d_contour.append(np.hypot(*(contour.centroid_uv - (cx, cy))))
    print(f"\nsphere lit 25 deg off axis: edge centroid max {max(d_edge):.4f} px, "
          f"half-level contour centroid min {min(d_contour):.3f} px")
    assert max(d_edge) < SHADED_OFF_AXIS_CENTROID_TOL_PX
    assert min(d_contour) > 0.5  # the half-level contour follows the light


def test_area_methods_are_selectable(rng):
    shape = (90, 90)
    cx, cy = 45.3, 44.6
    img = scene(render_sphere(shape, cx, cy, 14.0, ambient=0.3), background(shape, "flat", rng), rng, noise=1.5)
    true = math.pi * 14.0**2
    out = {m: extract_blob(img, params=BlobParams(area_method=m)) for m in ("edge", "gradient", "level")}
    for m, blob in out.items():
        assert blob.quality.area_method == m
    assert abs(out["edge"].area_px2 / true - 1.0) < SHADED_AREA_TOL_REL
    assert 0.0 < out["edge"].quality.limb_shading <= 1.0  # the shaded limb model was used
    assert math.isfinite(out["edge"].quality.edge_blur_px)
    # the rays' gradient maximum lies inside a shaded rim, the half level further inside
    assert out["level"].area_px2 < out["gradient"].area_px2 < out["edge"].area_px2
    # a flat disc: the flat limb model, and all three agree
    img = scene(render_ellipse(shape, cx, cy, 14.0), background(shape, "flat", rng), rng, noise=1.5)
    out = {m: extract_blob(img, params=BlobParams(area_method=m)) for m in ("edge", "gradient", "level")}
    assert out["edge"].quality.limb_shading < 0.5
    for blob in out.values():
        assert abs(blob.area_px2 / true - 1.0) < AREA_TOL_REL
    with pytest.raises(ValueError):
        BlobParams(area_method="median")


def test_edge_area_falls_back_to_the_level_area(rng):
    # too few pixels near the edge for the limb fit: the level area, and it says so
    shape = (64, 64)
    img = scene(render_ellipse(shape, 32.3, 31.8, 1.6), background(shape, "flat", rng), rng, noise=1.0)
    blob = extract_blob(img, min_area_px2=1.0)
    level = extract_blob(img, min_area_px2=1.0, params=BlobParams(area_method="level", centroid_method="contour"))
    assert blob.quality.area_method == "level"
    assert blob.area_px2 == level.area_px2 and np.allclose(blob.centroid_uv, level.centroid_uv)


def test_ellipse_fit_recovers_axes_and_angle(rng):
    shape = (120, 160)
    params = BlobParams(min_circularity=0.5)  # a 2:1 ellipse is "not round" by default
    for a, b in ((20.0, 10.0), (30.0, 12.0), (14.0, 11.0)):
        for _ in range(5):
            angle = rng.uniform(-math.pi / 2, math.pi / 2)
            cx, cy = random_centre(rng, shape)
            img = scene(render_ellipse(shape, cx, cy, a, b, angle), background(shape, "gradient", rng), rng, noise=1.0)
            blob = extract_blob(img, params=params)
            e = blob.ellipse
            assert np.allclose(e.centre_uv, blob.centroid_uv)
            assert np.hypot(*(e.centre_uv - (cx, cy))) < CENTROID_TOL_PX
            assert abs(e.semi_axes[0] - a) < ELLIPSE_AXIS_TOL_PX
            assert abs(e.semi_axes[1] - b) < ELLIPSE_AXIS_TOL_PX
            dang = (e.angle_rad - angle + math.pi / 2) % math.pi - math.pi / 2
            assert abs(dang) < ELLIPSE_ANGLE_TOL_RAD
            assert -math.pi / 2 < e.angle_rad <= math.pi / 2
            assert abs(blob.area_px2 / (math.pi * a * b) - 1.0) < AREA_TOL_REL
            assert abs(e.axis_ratio - b / a) < 0.01


# ---------------------------------------------------------------- rejections


def test_empty_images():
    for img in (np.zeros((48, 64), np.uint8), np.full((48, 64, 3), 77, np.uint8), np.zeros((0, 0), np.uint8),
                np.full((10, 10), np.nan)):
        reason, _ = reject_reason(img)
        assert reason == "empty_image"


def test_pure_noise_has_no_target(rng):
    shape = (240, 320)
    for kind in ("flat", "texture", "vignette"):
        img = scene(np.zeros(shape), background(shape, kind, rng), rng, noise=3.0)
        reason, msg = reject_reason(img)
        assert reason == "no_target", msg


def test_target_cut_by_border(rng):
    shape = (120, 160)
    img = scene(render_ellipse(shape, 4.3, 60.2, 12.0), background(shape, "flat", rng), rng, noise=1.0)
    with pytest.raises(BlobRejected) as info:
        extract_blob(img)
    assert info.value.reason == "touches_border"
    assert info.value.blob is not None and info.value.blob.quality.touches_border
    # accepted when asked, and flagged
    blob = extract_blob(img, params=BlobParams(reject_border=False, min_circularity=0.0))
    assert blob.quality.touches_border


def test_two_comparable_blobs_are_ambiguous(rng):
    shape = (240, 320)
    target = render_ellipse(shape, 100.3, 90.1, 12.0) + render_ellipse(shape, 230.7, 160.4, 11.0)
    reason, msg = reject_reason(scene(target, background(shape, "flat", rng), rng, noise=1.0))
    assert reason == "ambiguous"
    m = re.search(r"two bright blobs of (\d+) and (\d+) px\^2 at \(([\d.]+), ([\d.]+)\) and \(([\d.]+), ([\d.]+)\)", msg)
    assert m, msg
    a1, a2, u1, v1, u2, v2 = map(float, m.groups())
    assert abs(a1 - math.pi * 144) < 10 and 0.6 * math.pi * 121 < a2 < 1.1 * math.pi * 121
    assert np.hypot(u1 - 100.3, v1 - 90.1) < 0.1 and np.hypot(u2 - 230.7, v2 - 160.4) < 0.5


def test_small_reflection_is_ignored_and_noted(rng):
    shape = (240, 320)
    cx, cy = 100.3, 90.1
    target = render_ellipse(shape, cx, cy, 12.0) + 1.2 * render_ellipse(shape, 230.7, 160.4, 3.0)
    blob = extract_blob(scene(target, background(shape, "flat", rng), rng, noise=1.0))
    assert np.hypot(*(blob.centroid_uv - (cx, cy))) < CENTROID_TOL_PX
    assert blob.quality.n_candidates == 2
    assert abs(blob.quality.second_best_ratio - (3.0 / 12.0) ** 2) < REFLECTION_RATIO_TOL
    # a comparable but much dimmer blob (below the target's half level) is ignored too
    target = render_ellipse(shape, cx, cy, 12.0) + 0.35 * render_ellipse(shape, 230.7, 160.4, 12.0)
    blob = extract_blob(scene(target, background(shape, "flat", rng), rng, noise=1.0))
    assert np.hypot(*(blob.centroid_uv - (cx, cy))) < CENTROID_TOL_PX
    assert blob.quality.n_candidates == 2 and blob.quality.second_best_ratio < 0.05


def test_expected_area_picks_the_matching_blob(rng):
    shape = (240, 320)
    target = render_ellipse(shape, 100.3, 90.1, 6.0) + render_ellipse(shape, 230.7, 160.4, 20.0)
    img = scene(target, background(shape, "flat", rng), rng, noise=1.0)
    assert np.hypot(*(extract_blob(img).centroid_uv - (230.7, 160.4))) < CENTROID_TOL_PX
    small = extract_blob(img, expected_area=math.pi * 36.0)
    assert np.hypot(*(small.centroid_uv - (100.3, 90.1))) < CENTROID_TOL_PX
    assert small.quality.second_best_ratio > 5.0  # the big one is noted, not taken


def test_saturated_blob(rng):
    shape = (120, 160)
    cx, cy = 80.4, 60.6
    img = scene(render_ellipse(shape, cx, cy, 12.0), background(shape, "flat", rng), rng, contrast=400.0, noise=1.0)
    reason, msg = reject_reason(img)
    assert reason == "saturated" and "255" in msg
    blob = extract_blob(img, params=BlobParams(reject_saturated=False))
    assert blob.quality.saturated and blob.quality.saturated_fraction > 0.5
    assert np.hypot(*(blob.centroid_uv - (cx, cy))) < SATURATED_CENTROID_TOL_PX
    # the edge fit leaves the clipped pixels out: the area stays (the level area is biased high)
    assert abs(blob.area_px2 / (math.pi * 144.0) - 1.0) < SATURATED_AREA_TOL_REL
    level = extract_blob(img, params=BlobParams(reject_saturated=False, area_method="level"))
    assert level.area_px2 / (math.pi * 144.0) - 1.0 > 0.02
    # 16-bit: saturation is at 65535; the same scene scaled is fine below it
    img16 = scene(render_ellipse(shape, cx, cy, 12.0), background(shape, "flat", rng), rng,
                  contrast=400.0 * 100, noise=100.0, dtype=np.uint16)
    assert not extract_blob(img16).quality.saturated
    # a small specular highlight does not count as a saturated blob
    hl = render_ellipse(shape, cx, cy, 12.0) + 2.0 * render_ellipse(shape, cx - 3, cy - 3, 2.0)
    blob = extract_blob(scene(hl, background(shape, "flat", rng), rng, noise=1.0))
    assert 0 < blob.quality.saturated_fraction < 0.1 and not blob.quality.saturated


def test_not_round(rng):
    shape = (120, 160)
    square = np.zeros(shape)
    square[40:70, 60:90] = 1.0
    bar = render_ellipse(shape, 80.2, 60.3, 24.0, 8.0, 0.4)
    for target in (square, bar):
        reason, msg = reject_reason(scene(target, background(shape, "flat", rng), rng, noise=1.0))
        assert reason == "not_round" and "circularity" in msg
    # a disc well above the limit
    disc = extract_blob(scene(render_ellipse(shape, 80.2, 60.3, 8.0), background(shape, "flat", rng), rng, noise=1.0))
    assert disc.quality.circularity > 0.95


def test_low_contrast_and_too_small(rng):
    shape = (120, 160)
    bg = background(shape, "flat", rng)
    reason, msg = reject_reason(scene(render_ellipse(shape, 80.2, 60.3, 12.0), bg, rng, contrast=12.0, noise=2.0))
    assert reason == "low_contrast" and "contrast" in msg
    ok = extract_blob(scene(render_ellipse(shape, 80.2, 60.3, 12.0), bg, rng, contrast=30.0, noise=2.0))
    assert ok.quality.contrast > BlobParams().min_contrast
    reason, msg = reject_reason(scene(render_ellipse(shape, 80.2, 60.3, 2.0), bg, rng, noise=1.0))
    assert reason == "too_small" and "px^2" in msg
    assert extract_blob(scene(render_ellipse(shape, 80.2, 60.3, 2.0), bg, rng, noise=1.0), min_area_px2=5.0)


def test_blob_rejected_is_a_value_error():
    err = BlobRejected("no_target", "nothing seen")
    assert isinstance(err, ValueError) and err.reason == "no_target" and "nothing seen" in str(err)
    with pytest.raises(ValueError):
        BlobRejected("no_such_reason", "x")
    with pytest.raises(ValueError):
        BlobParams(centroid_method="median")
    with pytest.raises(ValueError):
        BlobParams(area_method="contour")


# ---------------------------------------------------------------- batch, speed


# ---------------------------------------------------------------- polarity, many targets, flat limb

DARK_EQUIV_TOL = 1e-9  # a dark target and its inverted bright image: the same numbers


def test_dark_polarity_measures_the_inverted_image(rng):
    shape = (96, 128)
    bright = scene(render_ellipse(shape, 60.3, 44.8, 9.0, 7.0, 0.4), background(shape, "gradient", rng), rng,
                   noise=1.5)
    dark = np.invert(bright)  # 255 - value: dark target on a light background
    b = extract_blob(bright)
    d = extract_blob(dark, params=BlobParams(polarity="dark"))
    assert np.allclose(b.centroid_uv, d.centroid_uv, atol=DARK_EQUIV_TOL, rtol=0)
    assert abs(b.area_px2 - d.area_px2) <= DARK_EQUIV_TOL * b.area_px2
    # a float image within [0, 1]: 1 - value
    f = extract_blob(1.0 - bright / 255.0, params=BlobParams(polarity="dark"))
    assert np.allclose(f.centroid_uv, b.centroid_uv, atol=EQUIV_CENTROID_TOL_PX)
    reject_reason(dark)  # taken for a bright target it is refused
    with pytest.raises(ValueError, match="polarity"):
        BlobParams(polarity="grey")


def test_detect_and_measure_many_targets(rng):
    shape = (120, 200)
    centres = [(30.2, 30.7, 6.0), (90.6, 31.1, 7.5), (150.3, 29.4, 5.0), (60.4, 85.9, 9.0), (140.8, 88.2, 4.0)]
    cov = sum(render_ellipse(shape, cx, cy, r) for cx, cy, r in centres)
    img = scene(cov, background(shape, "vignette", rng), rng, noise=1.0)
    det = detect_blobs(img)
    assert len(det) == len(centres)
    found = []
    for cx, cy, r in centres:
        i = int(np.argmin(np.hypot(det.centroid_uv[:, 0] - cx, det.centroid_uv[:, 1] - cy)))
        blob = measure_blob(det, i)
        found.append(i)
        assert np.hypot(*(blob.centroid_uv - (cx, cy))) < BACKGROUND_CENTROID_TOL_PX
        assert abs(blob.area_px2 / (math.pi * r * r) - 1.0) < BACKGROUND_AREA_TOL_REL
        assert blob.quality.second_best_ratio == 0.0 and blob.quality.n_candidates == len(centres)
    assert sorted(found) == list(range(len(centres)))
    # the same numbers as extract_blob on the image of one target
    one = scene(render_ellipse(shape, 60.4, 85.9, 9.0), background(shape, "flat", rng), rng, noise=1.0)
    d1 = detect_blobs(one)
    assert len(d1) == 1
    m, e = measure_blob(d1, 0), extract_blob(one)
    assert np.allclose(m.centroid_uv, e.centroid_uv, atol=1e-12) and m.area_px2 == e.area_px2
    assert det.params == BlobParams() and det.threshold > 0 and det.noise > 0
    with pytest.raises(BlobRejected) as info:
        detect_blobs(np.full(shape, 7, np.uint8))
    assert info.value.reason == "empty_image"


@pytest.mark.parametrize("blur", [0.0, 0.7])
def test_flat_limb_model_on_small_printed_dots(rng, blur):
    """Dark dots of radius 3 to 5 px on white: the flat limb fit alone is unbiased."""
    shape = (48, 48)
    params = BlobParams(polarity="dark", limb_model="flat")
    for r in (3.0, 4.0, 5.0):
        errs = []
        for _ in range(6):
            cx, cy = random_centre(rng, shape)
            cov = render_ellipse(shape, cx, cy, r)
            if blur:
                cov = cv2.GaussianBlur(cov, (0, 0), blur)
            img = to_dtype(230.0 - 180.0 * cov + rng.normal(0.0, 1.0, shape), np.uint8)
            blob = extract_blob(img, params=params, min_area_px2=5.0)
            assert np.hypot(blob.centroid_uv[0] - cx, blob.centroid_uv[1] - cy) < BACKGROUND_CENTROID_TOL_PX
            assert blob.quality.limb_shading == 0.0
            errs.append(blob.area_px2 / (math.pi * r * r) - 1.0)
        assert abs(np.mean(errs)) < SMALL_DOT_AREA_TOL_REL, (r, errs)
    with pytest.raises(ValueError, match="limb_model"):
        BlobParams(limb_model="shaded")


# ---------------------------------------------------------------- real images


def _real_inverted(name: str) -> np.ndarray:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real images not present at {REAL_DIR}")
    bgr = cv2.imread(str(REAL_DIR / name), cv2.IMREAD_COLOR)
    if bgr is None:
        pytest.skip(f"cannot read {REAL_DIR / name}")
    return 255 - cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # dark dots on white -> bright dots on black


def _real_dot_crops(inv: np.ndarray):
    """Crops around the grid's dots, each holding one dot: half the neighbour spacing."""
    grey = cv2.cvtColor(inv, cv2.COLOR_RGB2GRAY)
    n, _, stats, cents = cv2.connectedComponentsWithStats((grey > 100).astype(np.uint8))
    dots = [i for i in range(1, n)
            if 15 < stats[i, cv2.CC_STAT_AREA] < 400 and 0.5 < stats[i, 2] / stats[i, 3] < 2.0]
    c = cents[dots]
    dist = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    np.fill_diagonal(dist, np.inf)
    nn = dist.min(axis=1)
    h, w = grey.shape
    for (cx, cy), spacing in zip(c, nn):
        hs = int(0.5 * spacing) - 1
        x0, y0 = int(round(cx)) - hs, int(round(cy)) - hs
        if hs < 6 or x0 < 0 or y0 < 0 or x0 + 2 * hs + 1 > w or y0 + 2 * hs + 1 > h:
            continue
        yield (x0, y0), inv[y0 : y0 + 2 * hs + 1, x0 : x0 + 2 * hs + 1]


def _simple_blob_detector():
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor, p.blobColor = True, 255
    p.minThreshold, p.maxThreshold, p.thresholdStep = 10, 250, 10
    p.filterByArea, p.minArea, p.maxArea = True, 10, 2000
    p.filterByCircularity = p.filterByConvexity = p.filterByInertia = False
    return cv2.SimpleBlobDetector_create(p)


def _moment_centroid(grey: np.ndarray) -> np.ndarray:
    border = np.r_[grey[0], grey[-1], grey[:, 0], grey[:, -1]]
    wgt = np.clip(grey - np.median(border), 0, None)
    vv, uu = np.mgrid[0 : grey.shape[0], 0 : grey.shape[1]]
    return np.array([(wgt * uu).sum(), (wgt * vv).sum()]) / wgt.sum()


# The inverted dots are clipped in some colour channels (the print is black
# there), so saturation is reported, not rejected, for these.
REAL_PARAMS = BlobParams(reject_saturated=False)


def test_real_single_dot():
    inv = _real_inverted("0.png")
    h, w = inv.shape[:2]
    crops = list(_real_dot_crops(inv))
    assert len(crops) > 50
    # the dot nearest the image centre
    (x0, y0), crop = min(crops, key=lambda oc: (oc[0][0] - w / 2) ** 2 + (oc[0][1] - h / 2) ** 2)
    blob = extract_blob(crop, params=REAL_PARAMS)
    grey = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY).astype(float)
    n_half = int((grey > 0.5 * grey.max()).sum())
    print(f"\nreal dot at ({x0 + blob.centroid_uv[0]:.2f}, {y0 + blob.centroid_uv[1]:.2f}): "
          f"area {blob.area_px2:.1f} px^2 (half-max pixel count {n_half}), circularity "
          f"{blob.quality.circularity:.3f}, contrast {blob.quality.contrast:.0f}")
    assert 0.7 * n_half < blob.area_px2 < 1.4 * n_half
    assert 30.0 < blob.area_px2 < 120.0  # dots are 8-10 px across in this image
    assert blob.quality.circularity > 0.9
    assert blob.quality.n_candidates == 1 and blob.quality.second_best_ratio == 0.0
    kps = _simple_blob_detector().detect(cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY))
    assert len(kps) == 1
    assert np.hypot(*(blob.centroid_uv - kps[0].pt)) < REAL_CENTROID_TOL_PX
    assert np.hypot(*(blob.centroid_uv - _moment_centroid(grey))) < REAL_CENTROID_TOL_PX


@pytest.mark.parametrize("name", ["0.png", "14.png"])
def test_real_all_dots_agree_with_opencv(name):
    inv = _real_inverted(name)
    det = _simple_blob_detector()
    d_sbd, d_mom, n_rejected = [], [], 0
    for _, crop in _real_dot_crops(inv):
        try:
            blob = extract_blob(crop, params=REAL_PARAMS)
        except BlobRejected:
            n_rejected += 1
            continue
        grey = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
        kps = det.detect(grey)
        if len(kps) == 1:
            d_sbd.append(np.hypot(*(blob.centroid_uv - kps[0].pt)))
        d_mom.append(np.hypot(*(blob.centroid_uv - _moment_centroid(grey.astype(float)))))
        assert blob.quality.circularity > 0.9
    d_sbd, d_mom = np.array(d_sbd), np.array(d_mom)
    print(f"\n{name}: {len(d_mom)} dots measured, {n_rejected} rejected; vs SimpleBlobDetector rms "
          f"{np.sqrt(np.mean(d_sbd**2)):.3f} max {d_sbd.max():.3f} px; vs moments rms "
          f"{np.sqrt(np.mean(d_mom**2)):.3f} max {d_mom.max():.3f} px")
    assert len(d_mom) >= 0.9 * (len(d_mom) + n_rejected) and len(d_sbd) >= 0.9 * len(d_mom)
    assert np.sqrt(np.mean(d_sbd**2)) < REAL_CENTROID_RMS_PX and d_sbd.max() < REAL_CENTROID_TOL_PX
    assert np.sqrt(np.mean(d_mom**2)) < REAL_CENTROID_RMS_PX and d_mom.max() < REAL_CENTROID_TOL_PX


# ---------------------------------------------------------------- basecal's own renders


@pytest.mark.render
def test_basecal_renders_area_and_centroid():
    """pyrender images (4x MSAA, light at the camera, rim ~70 %) against the exact silhouette."""
    from synth.generate import GeneratorConfig, generate

    ds = generate(GeneratorConfig(n_points=6, seed=1))
    frames = ds.truth["frames"]
    res = {}
    for name, params in (("edge", BlobParams()), ("level", BlobParams(area_method="level", centroid_method="contour"))):
        e, c = [], []
        for img, fr in zip(ds.images.values(), frames):
            blob = extract_blob(img, params=params)
            e.append(blob.area_px2 / fr["mask_area_px2"] - 1.0)
            c.append(blob.centroid_uv - np.array(fr["mask_centroid_uv"]))
        res[name] = (np.array(e), np.sqrt(np.mean(np.sum(np.square(c), axis=1))))
    e, crms = res["edge"]
    el, crms_l = res["level"]
    print(f"\nrenders ({len(e)}): edge area bias {100 * e.mean():+.3f} % (max |err| {100 * np.abs(e).max():.3f} %), "
          f"centroid rms {crms:.4f} px; level area bias {100 * el.mean():+.3f} %, contour centroid rms {crms_l:.4f} px")
    assert len(e) == 12
    assert abs(e.mean()) < RENDER_AREA_BIAS_TOL_REL
    assert np.abs(e).max() < RENDER_AREA_TOL_REL
    assert crms < RENDER_CENTROID_RMS_PX and crms < crms_l
    assert el.mean() < -0.02  # the half-level area these renders had


def test_one_partition_median_is_numpys_to_the_bit():
    """The extraction's medians (``limb._median``) are np.median's: odd and even sizes, ties, both
    float widths, infinities, NaN; other arrays are np.median's own."""
    from pipeline.vision.limb import _median

    gen = np.random.default_rng(12)
    for dtype in (np.float32, np.float64):
        for n in list(range(2, 40)) + [255, 256, 10_000, 10_001, 19_200]:
            for x in (gen.normal(size=n), gen.integers(0, 4, n).astype(float), gen.normal(size=n) * 1e30):
                x = x.astype(dtype)
                got, want = _median(x), np.median(x)
                assert got.dtype == want.dtype and (got == want or (np.isnan(got) and np.isnan(want))), (n, dtype)
        x = gen.normal(size=101).astype(dtype)
        x[[3, 50]] = [np.inf, -np.inf]
        assert _median(x) == np.median(x)
        for where in (0, 50, 100):
            y = x.copy()
            y[where] = np.nan
            assert np.isnan(_median(y))
        y = x.copy()
        y[:80] = np.nan  # NaN beyond the middle too
        assert np.isnan(_median(y))
    assert _median(np.array([7.5])) == 7.5
    assert _median(np.arange(7)) == np.median(np.arange(7))  # integers: numpy's
    m = np.arange(12.0).reshape(3, 4)
    assert _median(m) == np.median(m)
