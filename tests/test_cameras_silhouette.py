"""Tests of cameras.silhouette: sphere / disc image ellipses, their inverses and the area law."""

import numpy as np
import pytest

from cameras.pinhole import bearings, project
from cameras.silhouette import (
    area_law_area,
    area_law_constant,
    area_law_depth,
    disc_conic,
    disc_ellipse,
    disc_from_ellipse,
    ellipse_from_conic,
    sphere_conic,
    sphere_ellipse,
    sphere_ellipse_jacobian,
    sphere_from_ellipse,
    sphere_from_ellipse_jacobian,
)

CENTRE_TOL_MM = 1e-6  # required accuracy of the inverses
PX_TOL = 1e-8  # px, closed forms vs conic route
REL_TOL = 1e-10  # relative, areas and semi-axes
TANGENT_TOL_MM = 1e-8  # distance of silhouette rays from the sphere surface
FD_REL_TOL = 1e-5  # analytic Jacobians vs central differences
BIAS_MIN_MM = 1.0  # the area law's off-axis depth bias is at least this in the test scene

K = np.array([[820.0, 0.0, 319.5], [0.0, 812.0, 239.5], [0.0, 0.0, 1.0]])
K_SQUARE = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
R = 25.0


def scene(rng, n=60):
    """Sphere centres over a wide field of view (up to ~40 deg off-axis)."""
    z = rng.uniform(300.0, 1500.0, n)
    xy = rng.uniform(-0.8, 0.8, (n, 2)) * z[:, None]
    return np.column_stack([xy, z])


def ray_distance(c, b):
    """Distance from points c (N, 3) to the rays through the origin along unit b (N, 3)."""
    return np.linalg.norm(np.cross(c, b), axis=-1)


# --------------------------------------------------------------------------- sphere
def test_sphere_round_trip():
    rng = np.random.default_rng(30)
    c = scene(rng)
    radius = rng.uniform(5.0, 60.0, len(c))
    e = sphere_ellipse(K, c, radius)
    c_hat = sphere_from_ellipse(K, e.centre_uv, e.area, radius)
    np.testing.assert_allclose(c_hat, c, rtol=0, atol=CENTRE_TOL_MM)


def test_on_axis_sphere_is_a_circle_with_the_area_law_constant():
    z = np.array([200.0, 600.0, 1800.0])
    c = np.column_stack([np.zeros(3), np.zeros(3), z])
    e = sphere_ellipse(K_SQUARE, c, R)
    radius_px = K_SQUARE[0, 0] * R / np.sqrt(z**2 - R**2)  # f tan(beta)
    np.testing.assert_allclose(e.semi_axes, np.column_stack([radius_px, radius_px]), rtol=REL_TOL)
    np.testing.assert_allclose(e.centre_uv, np.tile(K_SQUARE[:2, 2], (3, 1)), rtol=0, atol=PX_TOL)
    for zi, ai in zip(z, e.area):
        assert ai == pytest.approx(area_law_constant(K_SQUARE, "sphere", R, zi), rel=REL_TOL)


def test_silhouette_rays_are_tangent_to_the_sphere():
    rng = np.random.default_rng(31)
    c = scene(rng, 20)
    e = sphere_ellipse(K, c, R)
    pts = e.boundary_points(48)  # (N, 48, 2)
    for ci, pi in zip(c, pts):
        d = ray_distance(np.tile(ci, (len(pi), 1)), bearings(K, pi))
        np.testing.assert_allclose(d, R, rtol=0, atol=TANGENT_TOL_MM)
    # and they satisfy the conic
    Q = sphere_conic(K, c, R)
    h = np.concatenate([pts, np.ones(pts.shape[:2] + (1,))], axis=-1)
    val = np.einsum("npi,nij,npj->np", h, Q, h)
    scale = np.einsum("npi,nij,npj->np", np.abs(h), np.abs(Q), np.abs(h))
    assert np.all(np.abs(val) <= 1e-9 * scale)


def test_off_axis_centre_and_area():
    z = 800.0
    x = np.linspace(0.0, 600.0, 7)
    c = np.column_stack([x, np.zeros_like(x), np.full_like(x, z)])
    e = sphere_ellipse(K_SQUARE, c, R)
    # the ellipse centre is pushed outwards from the projected sphere centre: m = Z X / (Z^2 - R^2)
    u_expected = K_SQUARE[0, 0] * z * x / (z**2 - R**2) + K_SQUARE[0, 2]
    np.testing.assert_allclose(e.centre_uv[:, 0], u_expected, rtol=0, atol=PX_TOL)
    assert np.all(e.centre_uv[1:, 0] > project(K_SQUARE, c)[1:, 0] + 0.01)
    # the area grows with the field angle at constant depth, as sqrt(|C|^2 - R^2)
    assert np.all(np.diff(e.area) > 0)
    ratio = np.sqrt((x**2 + z**2 - R**2) / (z**2 - R**2))
    np.testing.assert_allclose(e.area / e.area[0], ratio, rtol=REL_TOL)
    # the major axis is radial (here along u)
    np.testing.assert_allclose(e.angle[1:], 0.0, rtol=0, atol=1e-9)
    assert np.all(e.semi_axes[1:, 0] > e.semi_axes[1:, 1])


def test_major_axis_is_radial():
    rng = np.random.default_rng(32)
    c = scene(rng, 30)
    e = sphere_ellipse(K_SQUARE, c, R)
    radial = np.arctan2(c[:, 1], c[:, 0])
    diff = (e.angle - radial + np.pi / 2) % np.pi - np.pi / 2  # angles mod pi
    np.testing.assert_allclose(diff, 0.0, rtol=0, atol=1e-6)
    assert np.all((e.angle > -np.pi / 2) & (e.angle <= np.pi / 2))


def test_area_law_is_biased_off_axis_and_sphere_from_ellipse_is_not():
    z0 = 800.0
    A0 = area_law_constant(K, "sphere", R, z0)
    x = np.array([0.0, 200.0, 400.0, 600.0])
    c = np.column_stack([x, 0.5 * x, np.full_like(x, z0)])
    e = sphere_ellipse(K, c, R)
    z_law = area_law_depth(e.area, A0, z0)
    assert abs(z_law[0] - z0) < CENTRE_TOL_MM  # exact on-axis at z0
    bias = z0 - z_law[1:]
    assert np.all(bias > BIAS_MIN_MM) and np.all(np.diff(bias) > 0)  # depth underestimated, worse off-axis
    np.testing.assert_allclose(sphere_from_ellipse(K, e.centre_uv, e.area, R), c, rtol=0, atol=CENTRE_TOL_MM)


def test_area_law_on_axis_sphere_has_small_known_bias():
    z0, z = 800.0, np.array([400.0, 1200.0])
    c = np.column_stack([np.zeros(2), np.zeros(2), z])
    e = sphere_ellipse(K, c, R)
    z_law = area_law_depth(e.area, area_law_constant(K, "sphere", R, z0), z0)
    np.testing.assert_allclose(z_law, z0 * np.sqrt((z**2 - R**2) / (z0**2 - R**2)), rtol=REL_TOL)
    assert np.all(np.abs(z_law - z) < 1.0) and np.all(np.abs(z_law - z) > 1e-3)


def test_forward_jacobian_matches_finite_differences_of_the_conic_route():
    rng = np.random.default_rng(33)
    c = scene(rng, 10)
    J = sphere_ellipse_jacobian(K, c, R)
    h = 1e-3  # mm
    for k in range(3):
        dc = np.zeros(3)
        dc[k] = h
        ep, em = sphere_ellipse(K, c + dc, R), sphere_ellipse(K, c - dc, R)
        col = np.column_stack([ep.centre_uv - em.centre_uv, ep.area - em.area]) / (2 * h)
        scale = np.abs(J).max(axis=(0, 2))  # per quantity (u, v, area)
        err = np.abs(J[:, :, k] - col).max(axis=0)
        assert np.all(err <= FD_REL_TOL * scale), (k, err, scale)


def test_inverse_jacobian_matches_finite_differences():
    rng = np.random.default_rng(34)
    c = scene(rng, 10)
    e = sphere_ellipse(K, c, R)
    J = sphere_from_ellipse_jacobian(K, e.centre_uv, e.area, R)
    steps = np.array([1e-3, 1e-3, 1e-3 * e.area.min()])
    for k in range(3):
        d = np.zeros(3)
        d[k] = steps[k]
        cp = sphere_from_ellipse(K, e.centre_uv + d[:2], e.area + d[2], R)
        cm = sphere_from_ellipse(K, e.centre_uv - d[:2], e.area - d[2], R)
        fd = (cp - cm) / (2 * steps[k])
        scale = np.abs(fd).max()
        np.testing.assert_allclose(J[:, :, k], fd, rtol=0, atol=FD_REL_TOL * scale)


# --------------------------------------------------------------------------- disc
def test_facing_disc_is_an_exact_circle_centred_on_the_projection():
    rng = np.random.default_rng(35)
    c = scene(rng, 30)
    e = disc_ellipse(K_SQUARE, c, R)
    r_px = K_SQUARE[0, 0] * R / c[:, 2]
    np.testing.assert_allclose(e.semi_axes, np.column_stack([r_px, r_px]), rtol=REL_TOL)
    np.testing.assert_allclose(e.centre_uv, project(K_SQUARE, c), rtol=0, atol=PX_TOL)
    # anisotropic K: axis-aligned ellipse fx R / z by fy R / z
    e2 = disc_ellipse(K, c, R)
    np.testing.assert_allclose(e2.semi_axes, np.column_stack([K[0, 0], K[1, 1]]) * (R / c[:, 2])[:, None], rtol=REL_TOL)
    np.testing.assert_allclose(e2.angle, 0.0, rtol=0, atol=1e-12)


def test_area_law_is_exact_for_a_facing_disc_everywhere():
    rng = np.random.default_rng(36)
    c = scene(rng, 30)
    z0 = 700.0
    A0 = area_law_constant(K, "disc", R, z0)
    e = disc_ellipse(K, c, R)
    np.testing.assert_allclose(area_law_depth(e.area, A0, z0), c[:, 2], rtol=REL_TOL)
    np.testing.assert_allclose(area_law_area(c[:, 2], A0, z0), e.area, rtol=REL_TOL)
    np.testing.assert_allclose(disc_from_ellipse(K, e.centre_uv, e.area, R), c, rtol=0, atol=CENTRE_TOL_MM)


def test_tilted_disc_rim_lies_on_its_ellipse():
    rng = np.random.default_rng(37)
    c = scene(rng, 10)
    normal = np.array([0.4, -0.3, 1.0])
    e = disc_ellipse(K, c, R, normal)
    assert np.all(e.semi_axes[:, 0] > e.semi_axes[:, 1] * 1.01)
    n = normal / np.linalg.norm(normal)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    for ci, ai, bi, ang, cen in zip(c, *e.semi_axes.T, e.angle, e.centre_uv):
        rim = ci + R * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
        d = project(K, rim) - cen
        cs, sn = np.cos(ang), np.sin(ang)
        x, y = d @ [cs, sn], d @ [-sn, cs]
        np.testing.assert_allclose((x / ai) ** 2 + (y / bi) ** 2, 1.0, rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- refusals
def test_refusals():
    with pytest.raises(ValueError, match="in front"):
        sphere_ellipse(K, [0.0, 0.0, 20.0], 25.0)
    with pytest.raises(ValueError, match="in front"):
        disc_ellipse(K, [0.0, 0.0, 10.0], 25.0, [1.0, 0.0, 0.2])
    with pytest.raises(ValueError, match="edge-on"):
        disc_ellipse(K, [100.0, 0.0, 500.0], 25.0, [0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="radius"):
        sphere_ellipse(K, [0.0, 0.0, 500.0], -1.0)
    with pytest.raises(ValueError, match="not an ellipse"):
        ellipse_from_conic(np.diag([1.0, -1.0, 1.0]))  # a hyperbola
    with pytest.raises(ValueError, match="no real points"):
        ellipse_from_conic(np.diag([1.0, 1.0, 1.0]))  # imaginary
    with pytest.raises(ValueError, match="shape"):
        area_law_constant(K, "cube", R, 500.0)
    with pytest.raises(ValueError, match="z0 > radius"):
        area_law_constant(K, "sphere", R, R)
    with pytest.raises(ValueError, match="area > 0"):
        area_law_depth(0.0, 100.0, 500.0)
    assert disc_conic(K, [0.0, 0.0, 500.0], R).shape == (1, 3, 3)
