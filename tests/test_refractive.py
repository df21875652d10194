"""Targets through a flat port: the tilted-port ray trace, the ray-traced silhouette, its inverse, camera.port."""

import json
import shutil

import numpy as np
import pytest

from cameras.pinhole import bearings
from cameras.refraction import (
    CameraPort,
    FlatPort,
    curve_region_moments,
    disc_silhouette_port,
    paraxial_pinhole,
    polar_region_moments,
    project_flat_port,
    project_port,
    ray_hits_sphere,
    snell_refract,
    sphere_coverage_flat_port,
    sphere_outline_port,
    sphere_silhouette_port,
    unproject_flat_port,
    unproject_port,
)
from cameras.silhouette import disc_ellipse, sphere_ellipse, sphere_from_ellipse
from pipeline.io.dataset import DatasetError, load_dataset
from pipeline.vision.refractive import blob_through_port, centre_from_blob_port, on_axis_area

#: Round trips and ray traces through the port, px (issue 15).
RAY_TOL_PX = 1e-9
#: Target centres recovered from their own exact blobs, mm.
CENTRE_TOL_MM = 1e-9
#: Ray-traced silhouette against a brute-force ray trace (16 x 16 rays a pixel): area (relative), centroid (px).
BRUTE_AREA_REL = 5e-3
BRUTE_CENTROID_PX = 0.01
#: A port of unit indices is no port: the exact pinhole ellipse, px and relative area.
PINHOLE_TOL_PX = 1e-9
PINHOLE_AREA_REL = 1e-10
#: The inverse's Jacobian against central differences of the inverse itself (relative to its largest entry).
JACOBIAN_RTOL = 1e-5
#: On the axis the sphere's limb is ~1 deg off it: its area is the paraxial pinhole's to O(theta^2).
PARAXIAL_LIMB_REL = 1e-3
#: Outline points: 32 already give the sphere's moments to 1e-9 px of 128's.
OUTLINE_CONVERGED_PX = 1e-9

K_AIR = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
PORTS = [
    CameraPort(FlatPort(d=20.0, t=10.0)),
    CameraPort(FlatPort(d=5.0, t=15.0, n_glass=1.53, n_water=1.345)),
    CameraPort(FlatPort(d=20.0, t=10.0), normal=(0.06, -0.04)),
]
IDS = ["20+10", "5+15", "tilted"]
R_TARGET = 12.0


def _centres(rng, n=40, z=(450.0, 800.0), half_field=0.4):
    """Centres over the field of view (up to ~23 deg off the axis in x)."""
    zz = rng.uniform(*z, n)
    return np.column_stack([zz * rng.uniform(-half_field, half_field, n), zz * rng.uniform(-0.3, 0.3, n), zz])


def _brute_rays(K, port: CameraPort, uv):
    """Snell's law at both faces of a port whose normal may be tilted, ray by ray (no port frame)."""
    f, nrm = port.flat, port.R_camera_port[:, 2]
    b = bearings(K, uv)
    a = b * (f.d / (b @ nrm))[:, None]
    g = snell_refract(b, nrm, f.n_air, f.n_glass)
    o = a + g * (f.t / (g @ nrm))[:, None]
    return o, snell_refract(g, nrm, f.n_glass, f.n_water)


def _brute_coverage(K, port: CameraPort, c, radius, box, ss=24):
    """Sub-pixel hits of the brute-force rays on a sphere in a pixel window ``box = (u0, u1, v0, v1)``."""
    u0, u1, v0, v1 = box
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    us = (np.arange(u0, u1 + 1)[:, None] + sub).ravel()
    vs = (np.arange(v0, v1 + 1)[:, None] + sub).ravel()
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    o, w = _brute_rays(K, port, uv)
    hit = ray_hits_sphere(o, w / np.linalg.norm(w, axis=1, keepdims=True), c, radius)
    area = hit.sum() / ss**2
    return uv[hit].mean(axis=0), area


@pytest.mark.parametrize("port", PORTS, ids=IDS)
def test_project_and_unproject_through_a_tilted_port_agree_with_snell(port):
    rng = np.random.default_rng(1)
    p = _centres(rng, 200)
    uv = project_port(K_AIR, port, p)
    o, w = unproject_port(K_AIR, port, uv)
    # the refracted ray of the pixel passes through the point: its distance from the ray is ~0
    miss = np.linalg.norm(np.cross(p - o, w), axis=1)
    assert miss.max() < 1e-9
    # and it is Snell's law at each face, traced ray by ray about the (tilted) normal
    ob, wb = _brute_rays(K_AIR, port, uv)
    np.testing.assert_allclose(o, ob, atol=1e-9)
    np.testing.assert_allclose(w, wb, atol=1e-12)
    # points on the ray project back to the pixel
    for s in (1.0, 300.0):
        np.testing.assert_allclose(project_port(K_AIR, port, o + s * w), uv, rtol=0, atol=RAY_TOL_PX)
    if not port.tilted:  # a perpendicular CameraPort is cameras.refraction's FlatPort
        np.testing.assert_array_equal(uv, project_flat_port(K_AIR, port.flat, p))
        np.testing.assert_array_equal(o, unproject_flat_port(K_AIR, port.flat, uv)[0])


@pytest.mark.parametrize("port", PORTS, ids=IDS)
def test_sphere_silhouette_against_a_brute_force_ray_trace(port):
    rng = np.random.default_rng(2)
    c = _centres(rng, 2, z=(500.0, 700.0), half_field=0.3)  # wholly inside the 640 x 480 image
    uv, area = sphere_silhouette_port(K_AIR, port, c, R_TARGET)
    for k in range(len(c)):
        if port.tilted:
            r = np.sqrt(area[k] / np.pi) + 3
            box = (int(uv[k, 0] - r), int(uv[k, 0] + r), int(uv[k, 1] - r), int(uv[k, 1] + r))
            ref_uv, ref_area = _brute_coverage(K_AIR, port, c[k], R_TARGET, box, ss=16)
        else:
            cov = sphere_coverage_flat_port(K_AIR, port.flat, c[k], R_TARGET, (640, 480), supersample=16)
            v, u = np.indices(cov.shape)
            ref_area, ref_uv = cov.sum(), np.array([(cov * u).sum(), (cov * v).sum()]) / cov.sum()
        assert abs(area[k] / ref_area - 1.0) < BRUTE_AREA_REL
        assert np.linalg.norm(uv[k] - ref_uv) < BRUTE_CENTROID_PX


def test_sphere_silhouette_is_not_a_conic_but_the_pinhole_ellipse_without_refraction():
    rng = np.random.default_rng(3)
    c = _centres(rng, 30)
    unit = FlatPort(d=20.0, t=10.0, n_glass=1.0, n_water=1.0)
    uv, area = sphere_silhouette_port(K_AIR, unit, c, R_TARGET)
    e = sphere_ellipse(K_AIR, c, R_TARGET)
    np.testing.assert_allclose(uv, e.centre_uv, rtol=0, atol=PINHOLE_TOL_PX)
    np.testing.assert_allclose(area, e.area, rtol=PINHOLE_AREA_REL)
    uv, area = disc_silhouette_port(K_AIR, unit, c, R_TARGET)
    e = disc_ellipse(K_AIR, c, R_TARGET)
    np.testing.assert_allclose(uv, e.centre_uv, rtol=0, atol=PINHOLE_TOL_PX)
    np.testing.assert_allclose(area, e.area, rtol=PINHOLE_AREA_REL)
    # through water the outline departs from every ellipse: its polar radius has harmonics beyond the 2nd
    pole, s = sphere_outline_port(K_AIR, PORTS[0], c[:1] * [1.0, 0.0, 1.0] + [250.0, 0.0, 0.0], R_TARGET, n=64)
    spectrum = np.abs(np.fft.rfft(s[0])) / s[0].mean()
    assert spectrum[3] > 1e-6


def test_outline_points_converge():
    rng = np.random.default_rng(4)
    c = _centres(rng, 20)
    ref_uv, ref_area = sphere_silhouette_port(K_AIR, PORTS[0], c, R_TARGET, n=128)
    uv, area = sphere_silhouette_port(K_AIR, PORTS[0], c, R_TARGET, n=32)
    assert np.abs(uv - ref_uv).max() < OUTLINE_CONVERGED_PX
    assert np.abs(area / ref_area - 1).max() < 1e-10


def test_region_moments_of_an_ellipse_are_exact():
    a, b, th, c0 = 14.0, 9.0, 0.4, np.array([100.0, 50.0])
    t = 2 * np.pi * np.arange(24) / 24
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    curve = c0 + (np.column_stack([a * np.cos(t), b * np.sin(t)]) @ rot.T)
    uv, area = curve_region_moments(curve[None][:, ::-1])  # either orientation
    np.testing.assert_allclose(uv[0], c0, atol=1e-12)
    np.testing.assert_allclose(area[0], np.pi * a * b, rtol=1e-13)
    # a circle in polar form about an off-centre pole
    pole = c0 + [3.0, -2.0]
    phi = 2 * np.pi * np.arange(64) / 64
    d = pole - c0
    proj = d[0] * np.cos(phi) + d[1] * np.sin(phi)
    s = -proj + np.sqrt(proj**2 - d @ d + a * a)
    uv, area = polar_region_moments(pole[None], s[None])
    np.testing.assert_allclose(uv[0], c0, atol=1e-10)
    np.testing.assert_allclose(area[0], np.pi * a * a, rtol=1e-12)


@pytest.mark.parametrize("shape", ["sphere", "disc"])
@pytest.mark.parametrize("port", PORTS, ids=IDS)
def test_inverse_round_trip(port, shape):
    rng = np.random.default_rng(5)
    c = _centres(rng, 50)
    uv, area = blob_through_port(K_AIR, port, shape, R_TARGET, c)
    c_back, J = centre_from_blob_port(K_AIR, port, shape, R_TARGET, uv, area)
    np.testing.assert_allclose(c_back, c, rtol=0, atol=CENTRE_TOL_MM)
    uv2, area2 = blob_through_port(K_AIR, port, shape, R_TARGET, c_back)
    np.testing.assert_allclose(uv2, uv, rtol=0, atol=RAY_TOL_PX)
    np.testing.assert_allclose(area2, area, rtol=1e-12)
    # the Jacobian is that of the inverse: central differences of the inverse itself
    h = np.array([1e-3, 1e-3, 1e-3 * np.sqrt(area.mean())])
    for k in range(3):
        d = np.zeros(3)
        d[k] = h[k]
        plus, _ = centre_from_blob_port(K_AIR, port, shape, R_TARGET, uv + d[:2], area + d[2])
        minus, _ = centre_from_blob_port(K_AIR, port, shape, R_TARGET, uv - d[:2], area - d[2])
        fd = (plus - minus) / (2 * h[k])
        assert np.abs(fd - J[:, :, k]).max() < JACOBIAN_RTOL * np.abs(J[:, :, k]).max()


def test_the_port_changes_what_a_pinhole_would_say():
    """Without the port model the same blob means a centre millimetres away (what issue 15 is about)."""
    rng = np.random.default_rng(6)
    c = _centres(rng, 20)
    port = PORTS[0]
    uv, area = blob_through_port(K_AIR, port, "sphere", R_TARGET, c)
    K_w, z_v = paraxial_pinhole(K_AIR, port.flat)
    paraxial = sphere_from_ellipse(K_w, uv, area, R_TARGET) + [0.0, 0.0, z_v]
    assert np.linalg.norm(paraxial - c, axis=1).max() > 1.0


def test_on_axis_area_and_refusals():
    port = PORTS[0]
    a = on_axis_area(K_AIR, port, "sphere", R_TARGET, 700.0)
    K_w, z_v = paraxial_pinhole(K_AIR, port.flat)
    paraxial = np.pi * K_w[0, 0] * K_w[1, 1] * R_TARGET**2 / ((700.0 - z_v) ** 2 - R_TARGET**2)
    assert abs(a / paraxial - 1) < PARAXIAL_LIMB_REL  # on the axis the port is nearly its paraxial pinhole
    with pytest.raises(ValueError, match="beyond the port"):
        blob_through_port(K_AIR, port, "sphere", R_TARGET, [[0.0, 0.0, 35.0]])
    with pytest.raises(ValueError, match="shape"):
        blob_through_port(K_AIR, port, "cube", R_TARGET, [[0.0, 0.0, 700.0]])
    with pytest.raises(ValueError, match="areas > 0"):
        centre_from_blob_port(K_AIR, port, "sphere", R_TARGET, [[300.0, 200.0]], [0.0])
    with pytest.raises(ValueError, match="normal"):
        CameraPort(port.flat, normal=(0.1, 0.2, 0.3))


# --------------------------------------------------------------------------- camera.port in the dataset format

PORT_JSON = {"distance_mm": 20.0, "glass_mm": 10.0, "n_glass": 1.49, "n_water": 1.333}


def _demo_with_port(tmp_path, port):
    root = tmp_path / "ds"
    shutil.copytree("datasets/demo", root)
    m = json.loads((root / "dataset.json").read_text())
    m["camera"]["port"] = port
    (root / "dataset.json").write_text(json.dumps(m))
    return root


def test_camera_port_loads_and_round_trips(tmp_path):
    from pipeline.io.writer import manifest_from_dataset

    ds = load_dataset(_demo_with_port(tmp_path, {**PORT_JSON, "normal": [0.01, -0.02]}), check_images=False)
    assert ds.camera.port == CameraPort(FlatPort(20.0, 10.0, 1.0, 1.49, 1.333), (0.01, -0.02))
    assert manifest_from_dataset(ds)["camera"]["port"] == {**PORT_JSON, "normal": [0.01, -0.02]}
    assert load_dataset("datasets/demo", check_images=False).camera.port is None  # absent: air


@pytest.mark.parametrize("change, field, message", [
    ({"n_water": 2.5}, "camera.port.n_water", "outside"),
    ({"n_glass": 0.9}, "camera.port.n_glass", "outside"),
    ({"n_air": 2.1}, "camera.port.n_air", "outside"),
    ({"distance_mm": 0.0}, "camera.port.distance_mm", "> 0"),
    ({"glass_mm": -1.0}, "camera.port.glass_mm", "> 0"),
    ({"distance_mm": "20"}, "camera.port.distance_mm", "number"),
    ({"normal": [0.3, 0.3]}, "camera.port.normal", "small rotation"),
    ({"normal": [0.0, 0.0, 0.1]}, "camera.port.normal", "rx, ry"),
    ({"thickness": 3}, "camera.port.thickness", "unknown key"),
    ({"n_air": 2.0, "n_glass": 1.0, "n_water": 1.0, "normal": [0.3, 0.0]}, "camera.port", "do not pass the port"),
])
def test_camera_port_refusals_name_the_field(tmp_path, change, field, message):
    port = {**PORT_JSON, **change}
    with pytest.raises(DatasetError, match=message) as exc:
        load_dataset(_demo_with_port(tmp_path, port), check_images=False)
    assert exc.value.field == field
    assert "\n" not in str(exc.value)


def test_camera_port_requires_its_fields(tmp_path):
    port = dict(PORT_JSON)
    del port["n_water"]
    with pytest.raises(DatasetError, match="missing") as exc:
        load_dataset(_demo_with_port(tmp_path, port), check_images=False)
    assert exc.value.field == "camera.port.n_water"
