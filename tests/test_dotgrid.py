"""pipeline.vision.dotgrid: dot grids found in order, the PnP reference, depth from area; the tilted disc.

Synthetic grids are rendered here through a known pose (every dot the exact
ellipse of its tilted disc, 4 x 4 supersampled) among clutter; the real
photographs are the committed ``datasets/real/rct-circle-grid-10x10``.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cameras.silhouette import disc_ellipse, disc_from_ellipse, disc_from_ellipse_tilted
from cameras.transforms import make_T
from pipeline.vision.dotgrid import (
    DotGrid,
    GridNotFound,
    GridSpec,
    area_law_depth_mm,
    calibrate_intrinsics,
    calibrate_radius,
    disc_model_area_px2,
    disc_model_depth_mm,
    find_dot_grid,
    grid_pose,
)

REAL = Path(__file__).resolve().parent.parent / "datasets" / "real" / "rct-circle-grid-10x10"
REAL_GRID = GridSpec(10, 10, 25.4)
K_REAL = np.array([[550.0, 0.0, 320.0], [0.0, 550.0, 240.0], [0.0, 0.0, 1.0]])

# ---------------------------------------------------------------- tolerances
SYNTH_CENTROID_TOL_PX = 0.08  # a rendered dot's centre vs its exact ellipse's (noise 1 grey level)
SYNTH_AREA_TOL_REL = 0.03  # ... its area (dots of radius 2.5 to 6 px, blur 0.5 px)
SYNTH_POSE_T_TOL_MM = 2.0  # the grid's pose from the found dots vs the rendered one
SYNTH_POSE_R_TOL_DEG = 0.3
EXACT_POSE_TOL = 1e-6  # noiseless projections: mm and rad
DIST_TOL = 1e-4  # distortion recovered from noiseless projections
TILTED_TOL_MM = 1e-6  # disc_from_ellipse_tilted round trip
SMALL_DISC_REL = 2e-3  # the small-disc (solid angle) area against the exact ellipse's, r / z <= 0.02
REAL_PNP_RMS_MAX_PX = 1.0  # nominal camera, any image (measured 0.20 to 0.84)
REAL_PNP_RMS_TOTAL_MAX_PX = 0.5  # all images (measured 0.40)
SS = 4


def _K(f=400.0, w=320, h=240):
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def _centred(grid: GridSpec, rx_deg, ry_deg, rz_deg, z_mm, flip=False):
    """T_camera_target of a grid whose centre lies on the optical axis at depth z_mm, z towards the
    camera (or, with ``flip``, away from it)."""
    R = Rotation.from_euler("xyz", [rx_deg, ry_deg, rz_deg], degrees=True).as_matrix()
    if not flip:
        R = R @ Rotation.from_euler("x", 180, degrees=True).as_matrix()
    centre = grid.points_target().mean(axis=0)
    return make_T(R, np.array([0.0, 0.0, z_mm]) - R @ centre)


def render_grid(grid: GridSpec, K, T_camera_target, radius_mm, *, size=(320, 240), paper=235.0, ink=40.0,
                noise=1.0, rng=None, clutter=0, big=2.0, blur_px=0.5):
    """A dot grid seen through K at T_camera_target, dark dots on light paper (the large dot at index 0),
    with ``clutter`` dark rectangles and specks beside it. Returns the image and the exact ellipses."""
    rng = rng or np.random.default_rng(0)
    w, h = size
    p_camera = grid.points_target() @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
    radii = np.full(grid.n, radius_mm)
    radii[0] *= big
    ell = disc_ellipse(K, p_camera, radii, T_camera_target[:3, 2])
    cov = np.zeros((h * SS, w * SS), np.float32)
    ys, xs = (np.mgrid[0 : h * SS, 0 : w * SS] + 0.5) / SS - 0.5
    for (cx, cy), (a, b), ang in zip(ell.centre_uv, ell.semi_axes, ell.angle):
        x0, x1 = max(0, int((cx - a - 2) * SS)), min(w * SS, int((cx + a + 3) * SS))
        y0, y1 = max(0, int((cy - a - 2) * SS)), min(h * SS, int((cy + a + 3) * SS))
        X, Y = xs[y0:y1, x0:x1] - cx, ys[y0:y1, x0:x1] - cy
        c, s = math.cos(ang), math.sin(ang)
        inside = ((X * c + Y * s) / a) ** 2 + ((-X * s + Y * c) / b) ** 2 <= 1.0
        cov[y0:y1, x0:x1] = np.maximum(cov[y0:y1, x0:x1], inside)
    if blur_px > 0:  # the lens's blur, before the pixels integrate
        cov = cv2.GaussianBlur(cov, (0, 0), blur_px * SS)
    img = paper - (paper - ink) * cov.reshape(h, SS, w, SS).mean(axis=(1, 3))
    for _ in range(clutter):  # dark clutter: bars and specks of any size, away from the grid
        u, v = rng.uniform(0, w), rng.uniform(0, h)
        if np.min(np.hypot(ell.centre_uv[:, 0] - u, ell.centre_uv[:, 1] - v)) < 25:
            continue
        cv2.rectangle(img, (int(u), int(v)), (int(u + rng.uniform(2, 30)), int(v + rng.uniform(2, 8))), float(ink), -1)
    img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), ell


# ---------------------------------------------------------------- the tilted disc (cameras.silhouette)


def test_tilted_disc_round_trip_and_facing_case():
    rng = np.random.default_rng(3)
    K = _K(550.0, 640, 480)
    c = np.column_stack([rng.uniform(-250, 250, 60), rng.uniform(-200, 200, 60), rng.uniform(300, 1500, 60)])
    for tilt in (0.0, 1e-6, 20.0, 60.0, 80.0):
        n = Rotation.from_euler("xy", [tilt, 0.3 * tilt], degrees=True).apply([0.0, 0.0, -1.0])
        ok = np.abs(c @ n) > 0.05 * np.linalg.norm(c, axis=1)  # not nearly edge-on
        e = disc_ellipse(K, c[ok], 6.0, n)
        back = disc_from_ellipse_tilted(K, e.centre_uv, e.area, 6.0, n)
        assert np.abs(back - c[ok]).max() < TILTED_TOL_MM * np.abs(c[ok]).max(), tilt
    # facing: the same as the facing-disc inverse
    e = disc_ellipse(K, c, 6.0)
    assert np.allclose(disc_from_ellipse_tilted(K, e.centre_uv, e.area, 6.0, [0, 0, 1]),
                       disc_from_ellipse(K, e.centre_uv, e.area, 6.0), atol=1e-6)
    # a small tilted disc's area is the facing one's times |n . c| / z (its solid angle over the
    # facing disc's), which eq 17 ignores: its depth from the facing model is z sqrt(z / |n . c|)
    n = Rotation.from_euler("x", 40, degrees=True).apply([0.0, 0.0, -1.0])
    e_t = disc_ellipse(K, c, 6.0, n)
    cos_view = np.abs(c @ n) / c[:, 2]
    assert np.allclose(e_t.area / disc_ellipse(K, c, 6.0).area, cos_view, rtol=SMALL_DISC_REL)
    assert np.allclose(area_law_depth_mm(e_t.area, 6.0, K), c[:, 2] / np.sqrt(cos_view), rtol=SMALL_DISC_REL)
    assert np.allclose(disc_model_depth_mm(e_t.centre_uv, e_t.area, 6.0, K, n), c[:, 2], atol=1e-5)


def test_area_law_depth_and_radius_calibration():
    K = _K(550.0, 640, 480)
    z = np.array([400.0, 800.0, 1200.0])
    area = math.pi * K[0, 0] * K[1, 1] * 6.0**2 / z**2
    assert np.allclose(area_law_depth_mm(area, 6.0, K), z)
    unit = math.pi * K[0, 0] * K[1, 1] / z**2
    assert calibrate_radius(area, unit) == pytest.approx(6.0)
    noisy = area * np.array([1.0, 1.0, 30.0])  # one bad dot does not move the median
    assert calibrate_radius(noisy, unit) == pytest.approx(6.0)
    p = np.column_stack([np.zeros(3), np.zeros(3), z])
    assert np.allclose(disc_model_area_px2(K, p, [0, 0, 1], 6.0), area)
    with pytest.raises(ValueError, match="radius"):
        calibrate_radius([np.nan], [1.0])


# ---------------------------------------------------------------- synthetic grids


@pytest.mark.parametrize("grid, angles, z, flip", [
    (GridSpec(6, 8, 20.0), (10, -15, 30), 450.0, False),
    (GridSpec(7, 7, 20.0), (-25, 5, 170), 520.0, False),
    (GridSpec(5, 9, 15.0), (35, 20, -100), 420.0, False),
    (GridSpec(7, 7, 20.0), (0, 0, 90), 450.0, True),  # seen from the mirrored side
])
def test_synthetic_grid_found_in_order_among_clutter(grid, angles, z, flip):
    rng = np.random.default_rng(7)
    K = _K()
    T_ct = _centred(grid, *angles, z, flip=flip)
    img, ell = render_grid(grid, K, T_ct, 4.0, rng=rng, clutter=60)
    dots = find_dot_grid(np.dstack([img] * 3), grid, name="synthetic.png")
    assert isinstance(dots, DotGrid) and dots.ok.sum() >= grid.n - 2
    # seen from behind, a square grid keeps z towards the camera: its frame is the rendered one
    # mirrored, x and y swapped (dot (r, c) is the rendered (c, r))
    r, c = np.divmod(np.arange(grid.n), grid.cols)
    order = c * grid.cols + r if flip else np.arange(grid.n)
    ell = type(ell)(ell.centre_uv[order], ell.semi_axes[order], ell.angle[order], ell.area[order])
    err = np.hypot(*(dots.centroid_uv - ell.centre_uv).T)
    assert np.max(err[dots.ok]) < SYNTH_CENTROID_TOL_PX, err.max()
    rel = dots.area_px2[dots.ok] / ell.area[dots.ok] - 1.0
    assert np.max(np.abs(rel)) < SYNTH_AREA_TOL_REL, rel
    assert dots.area_px2[0] > 3.0 * np.median(dots.area_px2)  # the origin dot first
    pose = grid_pose(dots.points_target(), dots.centroid_uv, K, used=dots.ok)
    assert pose.normal_camera[2] < 0  # z towards the camera
    if flip:
        return
    assert np.linalg.norm(pose.T_camera_target[:3, 3] - T_ct[:3, 3]) < SYNTH_POSE_T_TOL_MM
    dR = Rotation.from_matrix(pose.T_camera_target[:3, :3].T @ T_ct[:3, :3]).magnitude()
    assert math.degrees(dR) < SYNTH_POSE_R_TOL_DEG


def test_no_grid_is_an_error_naming_the_image():
    grid = GridSpec(6, 8, 20.0)
    K = _K()
    rng = np.random.default_rng(11)
    blank = np.full((240, 320), 230, np.uint8)
    with pytest.raises(GridNotFound, match=r"blank\.png: no 6 x 8 dot grid found"):
        find_dot_grid(blank, grid, name="blank.png")
    speckle = np.clip(230 + np.random.default_rng(1).normal(0, 3, (240, 320)), 0, 255).astype(np.uint8)
    with pytest.raises(GridNotFound, match=r"speckle\.png: no 6 x 8 dot grid found"):
        find_dot_grid(speckle, grid, name="speckle.png")
    img, ell = render_grid(grid, K, _centred(grid, 0, 0, 0, 450.0), 3.0, rng=rng)
    cut = int(np.sort(ell.centre_uv[:, 0])[-grid.rows] - 6)  # the last column of dots cut away
    with pytest.raises(GridNotFound, match=r"cut\.png: no 6 x 8 dot grid found: only 4[0-7] "):
        find_dot_grid(img[:, :cut], grid, name="cut.png")
    no_big, _ = render_grid(grid, K, _centred(grid, 0, 0, 0, 450.0), 3.0, rng=rng, big=1.0)
    with pytest.raises(GridNotFound, match="no large origin dot"):
        find_dot_grid(no_big, grid, name="plain.png")
    with pytest.raises(ValueError, match="2 x 2"):
        GridSpec(1, 5, 10.0)
    with pytest.raises(ValueError, match="spacing"):
        GridSpec(4, 5, -1.0)


# ---------------------------------------------------------------- PnP and calibration


def test_grid_pose_exact_on_noiseless_projections():
    grid = GridSpec(6, 7, 20.0)
    K = _K(550.0, 640, 480)
    T = _centred(grid, 20, -10, 35, 700.0)
    p_c = grid.points_target() @ T[:3, :3].T + T[:3, 3]
    uv = p_c[:, :2] / p_c[:, 2:] * 550.0 + K[:2, 2]
    pose = grid_pose(grid.points_target(), uv, K)
    assert np.abs(pose.T_camera_target - T).max() < EXACT_POSE_TOL
    assert pose.rms_px < 1e-6 and np.allclose(pose.p_camera, p_c, atol=1e-6)
    uv_bad = uv.copy()
    uv_bad[3:] = np.nan
    with pytest.raises(ValueError, match="at least 4"):
        grid_pose(grid.points_target(), uv_bad, K)


def test_calibrate_intrinsics_recovers_distortion_and_K():
    grid = GridSpec(8, 10, 25.0)
    K = _K(550.0, 640, 480)
    dist = np.array([0.08, -0.15, 0.002, -0.001, 0.0])
    rng = np.random.default_rng(5)
    P, U = [], []
    for _ in range(10):
        T = _centred(grid, rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-180, 180), rng.uniform(500, 800))
        T[:2, 3] += rng.uniform(-60, 60, 2)
        uv, _ = cv2.projectPoints(grid.points_target(), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, dist)
        P.append(grid.points_target())
        U.append(uv[:, 0, :])
    K_guess = K.copy()
    K_guess[0, 0] *= 1.02
    K_guess[1, 2] += 8.0
    cal = calibrate_intrinsics(P, U, (640, 480), K_guess, model="k1k2p1p2")
    assert np.abs(cal.dist[:4] - dist[:4]).max() < DIST_TOL and np.abs(cal.K - K).max() < 1e-3
    assert cal.rms_px < 1e-4 and len(cal.poses) == 10
    held = calibrate_intrinsics(P, U, (640, 480), K, model="k1k2", fit_focal=False, fit_centre=False)
    assert np.array_equal(held.K, K) and held.dist[2] == held.dist[3] == 0.0
    with pytest.raises(ValueError, match="model"):
        calibrate_intrinsics(P, U, (640, 480), K, model="fisheye")


# ---------------------------------------------------------------- the real photographs


@pytest.fixture(scope="module")
def real_grids():
    if not REAL.is_dir():
        pytest.fail(f"the committed real images are missing: {REAL}")
    out = []
    for i in range(15):
        bgr = cv2.imread(str(REAL / "images" / f"{i}.png"))
        out.append(find_dot_grid(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), REAL_GRID, name=f"{i}.png"))
    return out


def test_real_every_dot_found_and_ordered(real_grids):
    sq = []
    for g in real_grids:
        assert g.centroid_uv.shape == (100, 2) and np.isfinite(g.centroid_uv).all()
        assert g.ok.sum() >= 99, (g.name, g.rejected)
        assert g.area_px2[0] > 3.0 * np.nanmedian(g.area_px2[1:]), g.name  # the large dot first
        pose = grid_pose(g.points_target(), g.centroid_uv, K_REAL, used=g.ok)
        assert pose.normal_camera[2] < 0, g.name  # z towards the camera in every image
        assert pose.rms_px < REAL_PNP_RMS_MAX_PX, (g.name, pose.rms_px)
        # the grid order: neighbours along x are one spacing apart, in every row
        d = np.linalg.norm(np.diff(pose.p_camera.reshape(10, 10, 3), axis=1), axis=2)
        assert np.allclose(d, 25.4, atol=0.5)
        sq.append(np.nansum(pose.residual_uv**2))
    total = math.sqrt(sum(sq) / sum(int(g.ok.sum()) for g in real_grids))
    print(f"\nreal: PnP RMS over all images {total:.3f} px (nominal camera)")
    assert total < REAL_PNP_RMS_TOTAL_MAX_PX
