"""Tests of cameras.distortion against OpenCV and an independent implementation of the model."""

import cv2
import numpy as np
import pytest

from cameras.distortion import (
    check_dist,
    distort_pixels,
    is_ideal,
    project_distorted,
    undistort_pixels,
    undistort_to_normalized,
)
from cameras.pinhole import project

ROUND_TRIP_TOL_PX = 1e-6  # required accuracy of distort(undistort(uv)) and back
MODEL_TOL_PX = 1e-9  # independent formula vs OpenCV: floating point only
W, H = 640, 480
K = np.array([[810.0, 0.0, 318.4], [0.0, 805.0, 242.7], [0.0, 0.0, 1.0]])

COEFFS = {
    "barrel": [-0.28, 0.09, 0.0, 0.0, -0.01],
    "pincushion": [0.18, 0.03, 0.0, 0.0],
    "tangential": [0.0, 0.0, 1.5e-3, -2.0e-3],
    "rational8": [0.6, -0.2, 1e-3, 5e-4, 0.05, 0.75, -0.1, 0.12],
    "prism12": [-0.25, 0.08, 2e-4, -3e-4, 0.0, 0.0, 0.0, 0.0, 2e-3, -1e-4, 1e-3, 2e-4],
    "tilt14": [-0.25, 0.08, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, -0.02],
}


def pixel_grid(step=16):
    u, v = np.meshgrid(np.arange(0, W, step, dtype=float), np.arange(0, H, step, dtype=float))
    return np.column_stack([u.ravel(), v.ravel()])


def brown_conrady(K, dist, xy):
    """Independent implementation of OpenCV's model (up to 12 coefficients, no tilt)."""
    d = np.zeros(12)
    d[: len(dist)] = dist
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    x, y = xy.T
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2**2
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2**2
    return np.column_stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])


@pytest.mark.parametrize("name", [n for n in COEFFS if n != "tilt14"])
def test_matches_independent_formula(name):
    rng = np.random.default_rng(10)
    p = np.column_stack([rng.uniform(-250, 250, (200, 2)), rng.uniform(400, 1200, 200)])
    uv = project_distorted(K, COEFFS[name], p)
    np.testing.assert_allclose(uv, brown_conrady(K, COEFFS[name], p[:, :2] / p[:, 2:]), rtol=0, atol=MODEL_TOL_PX)


@pytest.mark.parametrize("name", list(COEFFS))
def test_agrees_with_cv2_projectPoints_with_a_pose(name):
    rng = np.random.default_rng(11)
    obj = rng.uniform(-200, 200, (100, 3))
    rvec, tvec = np.array([0.1, -0.2, 0.3]), np.array([5.0, -10.0, 900.0])
    uv_cv, _ = cv2.projectPoints(obj, rvec, tvec, K, np.array(COEFFS[name]))
    p_camera = obj @ cv2.Rodrigues(rvec)[0].T + tvec
    uv_cv = uv_cv.reshape(-1, 2)
    np.testing.assert_allclose(project_distorted(K, COEFFS[name], p_camera), uv_cv, rtol=0, atol=MODEL_TOL_PX)
    # project_distorted == distort_pixels o ideal projection
    uv_2step = distort_pixels(K, COEFFS[name], project(K, p_camera))
    np.testing.assert_allclose(uv_2step, uv_cv, rtol=0, atol=MODEL_TOL_PX)


@pytest.mark.parametrize("name", list(COEFFS))
def test_round_trips_over_the_image(name):
    d = COEFFS[name]
    uv = pixel_grid()
    # observed (distorted) pixels -> ideal -> distorted
    ideal = undistort_pixels(K, d, uv)
    np.testing.assert_allclose(distort_pixels(K, d, ideal), uv, rtol=0, atol=ROUND_TRIP_TOL_PX)
    # ideal -> distorted -> ideal
    dist_uv = distort_pixels(K, d, uv)
    np.testing.assert_allclose(undistort_pixels(K, d, dist_uv), uv, rtol=0, atol=ROUND_TRIP_TOL_PX)
    # the distortion is not negligible, so the round trip is a real check
    assert np.abs(dist_uv - uv).max() > 1.0


def test_undistort_to_normalized_is_the_ray():
    d = COEFFS["barrel"]
    rng = np.random.default_rng(12)
    p = np.column_stack([rng.uniform(-200, 200, (100, 2)), rng.uniform(500, 1000, 100)])
    xy = undistort_to_normalized(K, d, project_distorted(K, d, p))
    np.testing.assert_allclose(xy, p[:, :2] / p[:, 2:], rtol=0, atol=ROUND_TRIP_TOL_PX / K[0, 0])


@pytest.mark.parametrize("ideal", [None, [], [0.0] * 5, np.zeros(8)])
def test_ideal_pinhole(ideal):
    assert is_ideal(ideal)
    uv = pixel_grid(64)
    np.testing.assert_array_equal(distort_pixels(K, ideal, uv), uv)
    np.testing.assert_allclose(undistort_pixels(K, ideal, uv), uv, rtol=0, atol=1e-12)
    p = np.array([[10.0, 20.0, 300.0]])
    np.testing.assert_allclose(project_distorted(K, ideal, p), project(K, p), rtol=0, atol=1e-12)


def test_single_point_shape():
    d = COEFFS["barrel"]
    assert undistort_pixels(K, d, [100.0, 50.0]).shape == (2,)
    assert project_distorted(K, d, [1.0, 2.0, 300.0]).shape == (2,)


def test_refusals():
    with pytest.raises(ValueError, match="4, 5, 8, 12 or 14"):
        check_dist([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        check_dist([np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="skew"):
        Ks = K.copy()
        Ks[0, 1] = 1.0
        distort_pixels(Ks, COEFFS["barrel"], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="not in front"):
        project_distorted(K, COEFFS["barrel"], [[0.0, 0.0, -1.0]])


def test_non_invertible_pixels_are_refused_or_nan():
    # r_d = r (1 + k1 r^2) with k1 = -0.5 peaks at r_d = 0.544: pixels farther out have no preimage
    d = [-0.5, 0.0, 0.0, 0.0]
    uv = np.array([[K[0, 2] + 50.0, K[1, 2]], [K[0, 2] + 0.7 * K[0, 0], K[1, 2]]])
    with pytest.raises(ValueError, match="not invertible"):
        undistort_pixels(K, d, uv)
    out = undistort_pixels(K, d, uv, strict=False)
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1]))
