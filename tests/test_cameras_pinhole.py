"""Tests of cameras.pinhole: OpenCV pinhole and the paper's camera model (eqs 9-13)."""

import numpy as np
import pytest

from cameras.pinhole import (
    PaperCamera,
    bearings,
    check_K,
    opencv_from_paper,
    paper_camera_from_opencv,
    paper_image_to_pixels,
    paper_Kv,
    pixels_to_paper_image,
    project,
    project_paper,
    unproject,
    unproject_paper,
)
from cameras.transforms import apply_T, euler_zyx_to_R, make_T

PX_TOL = 1e-9  # px, pure floating point
MM_TOL = 1e-9  # mm
ANGLE_TOL = 1e-12  # rad
PHIS = (0.0, 0.3, -1.2, np.pi / 2, 2.5, np.pi)

K = np.array([[812.5, 0.0, 321.7], [0.0, 798.25, 243.1], [0.0, 0.0, 1.0]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


RX_PI = np.diag([1.0, -1.0, -1.0])


def rig(a, z_sign, p_bc):
    """T_base_camera with the camera rotated by a about base z; z_sign=-1: looking down base z."""
    R = Rz(a) if z_sign == 1 else Rz(a) @ RX_PI
    return make_T(R, p_bc)


def points_in_front(rng, T_base_camera, n=50):
    p_c = np.column_stack([rng.uniform(-300, 300, (n, 2)), rng.uniform(200, 1500, n)])
    return apply_T(T_base_camera, p_c), p_c


# --------------------------------------------------------------------------- OpenCV pinhole
def test_project_unproject_round_trip():
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-500, 500, (200, 2)), rng.uniform(1, 3000, 200)])
    uv = project(K, p)
    np.testing.assert_allclose(uv[:, 0], K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], rtol=0, atol=PX_TOL)
    np.testing.assert_allclose(unproject(K, uv, p[:, 2]), p, rtol=0, atol=MM_TOL * 1e3)


def test_single_point_shapes():
    p = np.array([10.0, -20.0, 500.0])
    uv = project(K, p)
    assert uv.shape == (2,)
    assert unproject(K, uv, 500.0).shape == (3,)
    assert bearings(K, uv).shape == (3,)


def test_bearings_are_unit_rays_through_the_points():
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-500, 500, (100, 2)), rng.uniform(1, 3000, 100)])
    b = bearings(K, project(K, p))
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=0, atol=1e-15 * 10)
    np.testing.assert_allclose(b, p / np.linalg.norm(p, axis=1, keepdims=True), rtol=0, atol=1e-12)


def test_skewed_K_round_trip():
    Ks = K.copy()
    Ks[0, 1] = 3.0
    p = np.array([[100.0, -50.0, 700.0], [-20.0, 80.0, 300.0]])
    np.testing.assert_allclose(unproject(Ks, project(Ks, p), p[:, 2]), p, rtol=0, atol=MM_TOL)


@pytest.mark.parametrize("z", [0.0, -1.0, np.nan])
def test_refuses_points_not_in_front(z):
    with pytest.raises(ValueError, match="not in front"):
        project(K, [[0.0, 0.0, 100.0], [1.0, 2.0, z]])
    with pytest.raises(ValueError, match="not in front"):
        unproject(K, [[1.0, 2.0]], z)


def test_check_K_refusals():
    with pytest.raises(ValueError, match="3x3"):
        check_K(np.eye(2))
    bad = K.copy()
    bad[2] = [0, 0, 2]
    with pytest.raises(ValueError, match="form"):
        check_K(bad)
    bad = K.copy()
    bad[1, 1] = -1
    with pytest.raises(ValueError, match="positive"):
        check_K(bad)
    bad = K.copy()
    bad[0, 1] = 1
    with pytest.raises(ValueError, match="skew"):
        check_K(bad, allow_skew=False)


# --------------------------------------------------------------------------- the paper's model
def test_paper_image_frame_correspondence():
    # principal point is the origin of E_v; x_v points up the image, y_v right
    pp = K[:2, 2]
    np.testing.assert_allclose(pixels_to_paper_image(pp, K), [0.0, 0.0], rtol=0, atol=PX_TOL)
    np.testing.assert_allclose(pixels_to_paper_image(pp + [0.0, -10.0], K), [10.0, 0.0], rtol=0, atol=PX_TOL)
    np.testing.assert_allclose(pixels_to_paper_image(pp + [7.0, 0.0], K), [0.0, 7.0], rtol=0, atol=PX_TOL)
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 640, (30, 2))
    np.testing.assert_allclose(paper_image_to_pixels(pixels_to_paper_image(uv, K), K), uv, rtol=0, atol=PX_TOL)


def test_eq9_literal_matches_opencv():
    """Eq 9 applied to camera-frame points equals the OpenCV pixels mapped to E_v."""
    rng = np.random.default_rng(4)
    f_c = 8.0
    a1, a2 = K[1, 1] / f_c, K[0, 0] / f_c  # alpha1 scales x_v = -y_c: the swap
    p_c = np.column_stack([rng.uniform(-300, 300, (50, 2)), rng.uniform(200, 1500, 50)])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    p_v_eq9 = (f_c / p_c[:, 2])[:, None] * (p_c[:, :2] @ (np.diag([a1, a2]) @ J).T)
    np.testing.assert_allclose(p_v_eq9, pixels_to_paper_image(project(K, p_c), K), rtol=0, atol=PX_TOL)


@pytest.mark.parametrize("phi_c", PHIS)
def test_paper_Kv_is_eq11_for_parallel_and_reflected_for_antiparallel(phi_c):
    cam = PaperCamera(f_c=8.0, alpha1=99.0, alpha2=101.0, phi_c=phi_c, z_sign=1)
    z = 640.0
    c, s = np.cos(phi_c), np.sin(phi_c)
    eq11 = cam.f_c / z * np.array([[0, -cam.alpha1], [cam.alpha2, 0]]) @ np.array([[c, -s], [s, c]])
    np.testing.assert_allclose(paper_Kv(cam, z), eq11, rtol=0, atol=1e-14)
    # anti-parallel: eq 11 with alpha1 -> -alpha1 and phi_c -> -phi_c
    down = PaperCamera(f_c=8.0, alpha1=99.0, alpha2=101.0, phi_c=phi_c, z_sign=-1)
    eq11_flip = cam.f_c / z * np.array([[0, cam.alpha1], [cam.alpha2, 0]]) @ np.array([[c, s], [-s, c]])
    np.testing.assert_allclose(paper_Kv(down, z), eq11_flip, rtol=0, atol=1e-14)
    assert paper_Kv(cam, np.array([z, 2 * z])).shape == (2, 2, 2)


@pytest.mark.parametrize("z_sign", [1, -1])
@pytest.mark.parametrize("a", PHIS)
def test_paper_projection_equals_opencv(a, z_sign):
    """Eq 10 with K_v of eq 11 gives the same image points as OpenCV, with p_bc != 0."""
    rng = np.random.default_rng(5)
    T = rig(a, z_sign, p_bc=[35.0, -60.0, 900.0 if z_sign == -1 else -900.0])
    cam = paper_camera_from_opencv(K, T)
    assert cam.z_sign == z_sign
    p_b, p_c = points_in_front(rng, T)
    p_v = project_paper(cam, p_b, T)
    np.testing.assert_allclose(paper_image_to_pixels(p_v, K), project(K, p_c), rtol=0, atol=PX_TOL)
    # explicit K_v form of eq 10 (depth z_c = z_sign * (z_b - z_bc))
    d = p_b - T[:3, 3]
    Kv = paper_Kv(cam, z_sign * d[:, 2])
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Kv, d[:, :2]), p_v, rtol=0, atol=PX_TOL)
    # inverse: eq 10 solved for pbar_b, augmented with z_b (eq 15)
    np.testing.assert_allclose(unproject_paper(cam, p_v, p_c[:, 2], T), p_b, rtol=0, atol=MM_TOL * 1e3)


@pytest.mark.parametrize("a", PHIS)
def test_phi_c_is_angle_of_base_x_axis_in_camera(a):
    cam_up = paper_camera_from_opencv(K, rig(a, 1, [0, 0, 0]))
    cam_down = paper_camera_from_opencv(K, rig(a, -1, [0, 0, 0]))
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    assert abs(wrap(cam_up.phi_c + a)) < ANGLE_TOL  # parallel: R_bc = Rz(-phi_c)
    assert abs(wrap(cam_down.phi_c - a)) < ANGLE_TOL  # anti-parallel: R_bc = Rz(phi_c) Rx(pi)
    for cam, s in ((cam_up, 1), (cam_down, -1)):
        x_b_in_camera = rig(a, s, [0, 0, 0])[:3, :3].T @ [1.0, 0.0, 0.0]
        assert abs(wrap(np.arctan2(x_b_in_camera[1], x_b_in_camera[0]) - cam.phi_c)) < ANGLE_TOL


@pytest.mark.parametrize("z_sign", [1, -1])
@pytest.mark.parametrize("a", PHIS)
def test_opencv_paper_opencv_round_trip(a, z_sign):
    T = rig(a, z_sign, [12.0, -7.0, 850.0])
    for f_c in (4.0, 8.0, 25.0):
        cam = paper_camera_from_opencv(K, T, f_c=f_c)
        assert cam.alpha1 * cam.f_c == pytest.approx(K[1, 1], rel=1e-15)
        assert cam.alpha2 * cam.f_c == pytest.approx(K[0, 0], rel=1e-15)
        K2, T2 = opencv_from_paper(cam, K[:2, 2], T[:3, 3])
        np.testing.assert_allclose(K2, K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(T2, T, rtol=0, atol=1e-12)
        cam2 = paper_camera_from_opencv(K2, T2, f_c=f_c)
        assert cam2.z_sign == cam.z_sign
        assert cam2.phi_c == pytest.approx(cam.phi_c, abs=ANGLE_TOL)


def test_dataset_default_rig_looks_down():
    T = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 900], [0, 0, 0, 1]], dtype=float)
    cam = paper_camera_from_opencv(K, T)
    assert cam.z_sign == -1 and abs(cam.phi_c) < ANGLE_TOL
    p_v = project_paper(cam, [[0.0, 0.0, 100.0], [10.0, 0.0, 100.0]], T)
    np.testing.assert_allclose(p_v[0], [0.0, 0.0], rtol=0, atol=PX_TOL)
    # base +x is camera +x (image right) -> paper +y_v
    assert p_v[1, 1] > 0 and abs(p_v[1, 0]) < PX_TOL


def test_a1_violation_is_refused():
    T = make_T(euler_zyx_to_R([0.3, 0.01, 0.0]), [0, 0, 0])
    with pytest.raises(ValueError, match=r"\(A1\)"):
        paper_camera_from_opencv(K, T)
    cam = paper_camera_from_opencv(K, T, a1_tol=0.02)  # accepted when asked
    with pytest.raises(ValueError, match="does not match"):
        project_paper(cam, [0.0, 0.0, 500.0], T)


def test_paper_refusals():
    with pytest.raises(ValueError, match="skew"):
        Ks = K.copy()
        Ks[0, 1] = 2.0
        paper_camera_from_opencv(Ks, np.eye(4))
    with pytest.raises(ValueError, match="z_sign"):
        PaperCamera(8.0, 100.0, 100.0, 0.0, z_sign=0)
    with pytest.raises(ValueError, match="f_c"):
        PaperCamera(-8.0, 100.0, 100.0, 0.0)
    cam = paper_camera_from_opencv(K, np.eye(4))
    with pytest.raises(ValueError, match="not in front"):
        project_paper(cam, [0.0, 0.0, -5.0], np.eye(4))
