"""Flat-port refractive camera: an ideal pinhole in air behind a flat glass port, water outside.

Geometry (camera frame, mm): the camera centre is the origin; the port's inner
face (air | glass) is the plane ``z = d`` and its outer face (glass | water) is
``z = d + t``, both perpendicular to the optical axis. A pixel's ray leaves the
centre in air along the pinhole bearing, refracts at both faces (Snell's law,
vector form) and continues straight in the water.

The system is axially symmetric about the optical axis. Along a ray the
invariant ``q = n_air sin(theta_air) = n_glass sin(theta_glass) = n_water sin(theta_water)``
holds, and the radial distance reached at depth ``z`` is::

    r(q) = sum_i L_i q / sqrt(n_i^2 - q^2),   L = (d, t, z - d - t)

which is increasing and convex in ``q``: projection is a 1-D root in ``q``
(safeguarded Newton, vectorised).

Near the axis (``q -> 0``) the port acts as a pinhole in the water whose focal
lengths are ``n_water / n_air`` times the air camera's and whose centre lies on
the optical axis at ``z_virtual = d + t - n_water (d / n_air + t / n_glass)``
(a few mm behind the air camera's centre for usual ports):
:func:`paraxial_pinhole` and its inverse :func:`air_camera_from_paraxial`.
That is the pinhole a user who calibrated in water near the axis would have.

For rendering and for ground truth: :func:`refracted_pixels_to_pinhole` maps
pixels of a flat-port camera to the pixels of an ideal pinhole at the same
centre that see the same point at a given depth (a remap table), and
:func:`sphere_coverage_flat_port` ray-traces a sphere's silhouette through the
port by brute force (supersampled coverage).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pinhole import _out, _points, bearings, check_K, project

__all__ = [
    "FlatPort",
    "N_AIR",
    "N_GLASS",
    "N_WATER",
    "snell_refract",
    "unproject_flat_port",
    "project_flat_port",
    "point_at_depth",
    "paraxial_pinhole",
    "air_camera_from_paraxial",
    "refracted_pixels_to_pinhole",
    "ray_hits_sphere",
    "sphere_coverage_flat_port",
]

N_AIR = 1.0
N_GLASS = 1.49
N_WATER = 1.333
#: Relative accuracy (of the point's largest coordinate, at least 1 mm) of the radial
#: distance solved by :func:`project_flat_port`: 1e-10 mm for a point 1 m away.
_REL_TOL = 1e-13
_MAX_ITER = 200


@dataclass(frozen=True)
class FlatPort:
    """A flat refractive port perpendicular to the optical axis.

    Attributes
    ----------
    d : float, mm
        Distance from the camera centre to the inner (air | glass) face, >= 0.
    t : float, mm
        Glass thickness, >= 0.
    n_air, n_glass, n_water : float
        Refractive indices (> 0) inside the housing, of the port and outside.
    """

    d: float
    t: float
    n_air: float = N_AIR
    n_glass: float = N_GLASS
    n_water: float = N_WATER

    def __post_init__(self) -> None:
        if not (np.isfinite(self.d) and np.isfinite(self.t) and self.d >= 0 and self.t >= 0):
            raise ValueError(f"FlatPort needs finite d >= 0 and t >= 0 (mm), got d={self.d}, t={self.t}")
        n = (self.n_air, self.n_glass, self.n_water)
        if not all(np.isfinite(x) and x > 0 for x in n):
            raise ValueError(f"FlatPort refractive indices must be finite and > 0, got {n}")

    @property
    def z_water(self) -> float:
        """Depth (mm) of the outer face: points must lie beyond it."""
        return self.d + self.t


def snell_refract(direction: np.ndarray, normal: np.ndarray, n1: float, n2: float) -> np.ndarray:
    """Refract unit directions at an interface (vector form of Snell's law).

    Parameters
    ----------
    direction : (N, 3) float, unit
        Incident directions.
    normal : (3,) or (N, 3) float, unit
        Interface normal pointing *along* the propagation (``direction . normal > 0``).
    n1, n2 : float
        Indices of the incident and transmitted media.

    Returns
    -------
    refracted : (N, 3) float, unit
        ``eta i + (cos_t - eta cos_i) n`` with ``eta = n1 / n2``.

    Raises
    ------
    ValueError
        On total internal reflection.
    """
    i = np.asarray(direction, dtype=float)
    n = np.broadcast_to(np.asarray(normal, dtype=float), i.shape)
    eta = n1 / n2
    cos_i = np.sum(i * n, axis=-1, keepdims=True)
    k = 1.0 - eta**2 * (1.0 - cos_i**2)
    if np.any(k < 0):
        raise ValueError(
            f"total internal reflection for {int((k < 0).sum())} ray(s) going from n={n1} to n={n2}: "
            f"those pixels see no point beyond the interface"
        )
    return eta * i + (np.sqrt(k) - eta * cos_i) * n


def unproject_flat_port(K: np.ndarray, port: FlatPort, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact rays in the water of pixels of a flat-port camera.

    Parameters
    ----------
    K : (3, 3) float, px
        Camera matrix of the pinhole camera in air.
    port : FlatPort
    uv : (N, 2) or (2,) float, px

    Returns
    -------
    origin_camera : (N, 3) or (3,) float, mm, camera frame
        Where the ray leaves the port's outer face (``z = d + t``).
    direction_camera : (N, 3) or (3,) float, unit, camera frame
        Ray direction in the water (``z > 0``).
    """
    uv2, single = _points(uv, 2, "uv")
    b = bearings(K, uv2)
    ez = np.array([0.0, 0.0, 1.0])
    a = b * (port.d / b[:, 2:3])  # hits the inner face
    g = snell_refract(b, ez, port.n_air, port.n_glass)
    o = a + g * (port.t / g[:, 2:3])  # hits the outer face
    w = snell_refract(g, ez, port.n_glass, port.n_water)
    w = w / np.linalg.norm(w, axis=1, keepdims=True)
    return _out(o, single), _out(w, single)


def point_at_depth(origin: np.ndarray, direction: np.ndarray, z: np.ndarray | float) -> np.ndarray:
    """Points of rays at a given camera-frame depth.

    Parameters
    ----------
    origin : (N, 3) or (3,) float, mm, camera frame
    direction : (N, 3) or (3,) float, camera frame (need not be unit; ``z`` component != 0)
    z : float or (N,) float, mm

    Returns
    -------
    p_camera : (N, 3) or (3,) float, mm, with ``p_camera[..., 2] == z``.
    """
    o = np.asarray(origin, dtype=float)
    w = np.asarray(direction, dtype=float)
    if np.any(w[..., 2] == 0):
        raise ValueError("point_at_depth: a ray is parallel to the image plane (direction z == 0)")
    z = np.asarray(z, dtype=float)
    s = (z - o[..., 2]) / w[..., 2]
    p = o + s[..., None] * w
    p[..., 2] = np.broadcast_to(z, p[..., 2].shape)
    return p


def _radial(q: np.ndarray, L: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """r(q) and dr/dq for q (N,), layer lengths L (N, 3), indices n (3,); empty layers add 0."""
    c = np.sqrt(np.maximum(n**2 - q[:, None] ** 2, 0.0))  # n_i cos(theta_i)
    live = L > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sum(np.where(live, L * q[:, None] / c, 0.0), axis=1)
        dr = np.sum(np.where(live, L * n**2 / c**3, 0.0), axis=1)
    return r, dr


def project_flat_port(K: np.ndarray, port: FlatPort, p_camera: np.ndarray) -> np.ndarray:
    """Pixels of points in the water seen through a flat port.

    Solves, per point, for the ray invariant ``q`` with ``r(q) = r_point``
    (see the module docstring) by safeguarded Newton; the radial error at the
    point's depth is below ``1e-13 * max(|p|_inf, 1 mm)`` (1e-10 mm at 1 m), or at
    floating-point resolution.

    Parameters
    ----------
    K : (3, 3) float, px
    port : FlatPort
    p_camera : (N, 3) or (3,) float, mm, camera frame
        Points in the water: ``z > d + t``.

    Returns
    -------
    uv : (N, 2) or (2,) float, px

    Raises
    ------
    ValueError
        For points not in the water, or (only when ``d = 0`` and the air is the
        densest medium) outside the cone of rays the port can pass.
    """
    K = check_K(K)
    p, single = _points(p_camera, 3, "p_camera")
    zw = port.z_water
    bad = ~(p[:, 2] > zw)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{int(bad.sum())} point(s) are not in the water (z <= d + t = {zw} mm), first at index {i} "
            f"with z = {p[i, 2]!r} mm; a flat-port camera only images points beyond its port"
        )
    n = np.array([port.n_air, port.n_glass, port.n_water])
    L = np.column_stack([np.full(len(p), port.d), np.full(len(p), port.t), p[:, 2] - zw])
    rho = np.hypot(p[:, 0], p[:, 1])

    # q ranges over [0, q_max): the ray starts in air (q < n_air) and a layer of
    # positive length needs q < its index. r(q) -> inf at q_max when the layer that
    # sets q_max has positive length; otherwise (d = 0 and air the densest medium)
    # r(q_max) is finite and points beyond that cone are unreachable.
    lengths = np.array([port.d, port.t, np.inf])
    q_max = float(min(n[0], *(n[i] for i in (1, 2) if lengths[i] > 0)))
    if not np.any((n == q_max) & (lengths > 0)):
        r_sup, _ = _radial(np.full(len(p), q_max), L, n)
        out = rho >= r_sup
        if np.any(out):
            i = int(np.flatnonzero(out)[0])
            raise ValueError(
                f"{int(out.sum())} point(s) lie outside the cone of rays this port passes (d = 0 and the air "
                f"is the densest medium); first at index {i}, radius {rho[i]:.6g} mm >= {r_sup[i]:.6g} mm"
            )

    # bracket: r(q) >= q * sum(L_i / n_i), so q_root <= rho / S; Newton from the right is
    # monotone for an increasing convex function.
    S = np.sum(L / n, axis=1)
    lo = np.zeros(len(p))
    hi = np.minimum(rho / S, q_max * (1.0 - 4e-16))
    q = hi.copy()
    tol = _REL_TOL * np.maximum(np.abs(p).max(axis=1), 1.0)
    for _ in range(_MAX_ITER):
        r, dr = _radial(q, L, n)
        f = r - rho
        todo = ~(np.abs(f) <= tol)
        if not np.any(todo):
            break
        hi = np.where(todo & (f > 0), q, hi)
        lo = np.where(todo & (f < 0), q, lo)
        with np.errstate(invalid="ignore", divide="ignore"):
            q_new = q - f / dr
        q_new = np.where((q_new > lo) & (q_new < hi), q_new, 0.5 * (lo + hi))
        q_new = np.where(todo, q_new, q)
        if np.array_equal(q_new, q):  # floating-point resolution reached
            break
        q = q_new
    # air-side ray and its pixel
    tan_air = q / np.sqrt(port.n_air**2 - q**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        radial_dir = np.where(rho[:, None] > 0, p[:, :2] / rho[:, None], 0.0)
    ray = np.column_stack([radial_dir * tan_air[:, None], np.ones(len(p))])
    return _out(project(K, ray), single)


# --------------------------------------------------------------------------- paraxial pinhole
def _paraxial_terms(port: FlatPort) -> tuple[float, float]:
    """Focal scale ``n_water / n_air`` and the virtual centre's depth ``z_virtual`` (mm)."""
    scale = port.n_water / port.n_air
    z_virtual = port.d + port.t - port.n_water * (port.d / port.n_air + port.t / port.n_glass)
    return scale, z_virtual


def _scale_focal(K: np.ndarray, s: float) -> np.ndarray:
    K = np.array(K, dtype=float)
    K[0, :2] *= s  # fx and the skew
    K[1, 1] *= s
    return K


def paraxial_pinhole(K_air: np.ndarray, port: FlatPort) -> tuple[np.ndarray, float]:
    """The in-water pinhole that agrees with a flat-port camera to first order near the axis.

    For a ray at air angle ``theta`` the port gives ``u - cx = fx tan(theta)``
    with ``tan(theta) ~ n_water x / (n_air (z - z_virtual))`` as ``theta -> 0``;
    so a pinhole with focal lengths (and skew) scaled by ``n_water / n_air``,
    the same principal point, and its centre at ``(0, 0, z_virtual)`` of the
    air camera's frame sees every point near the axis where the port camera
    does, up to ``O(theta^3)``.

    Parameters
    ----------
    K_air : (3, 3) float, px
        Camera matrix of the pinhole camera in air behind the port.
    port : FlatPort

    Returns
    -------
    K_water : (3, 3) float, px
        Camera matrix of the paraxial in-water pinhole.
    z_virtual : float, mm
        Depth of its centre in the air camera's frame,
        ``d + t - n_water (d / n_air + t / n_glass)`` (negative: behind the air
        camera's centre, when the water is denser than the air and the glass).
    """
    scale, z_virtual = _paraxial_terms(port)
    return _scale_focal(check_K(K_air), scale), float(z_virtual)


def air_camera_from_paraxial(K_water: np.ndarray, port: FlatPort) -> tuple[np.ndarray, float]:
    """Inverse of :func:`paraxial_pinhole`: the air camera behind ``port`` whose paraxial pinhole is ``K_water``.

    Parameters
    ----------
    K_water : (3, 3) float, px
        Camera matrix of the in-water pinhole (an in-water calibration near the axis).
    port : FlatPort

    Returns
    -------
    K_air : (3, 3) float, px
        Focal lengths and skew of ``K_water`` divided by ``n_water / n_air``.
    z_virtual : float, mm
        Depth of the in-water pinhole's centre in the air camera's frame: the
        air camera sits ``-z_virtual`` mm along the in-water pinhole's optical
        axis, ``T_base_camera_air = T_base_camera_water @ make_T(I, [0, 0, -z_virtual])``.
    """
    scale, z_virtual = _paraxial_terms(port)
    return _scale_focal(check_K(K_water), 1.0 / scale), float(z_virtual)


# --------------------------------------------------------------------------- rendering and ground truth
def refracted_pixels_to_pinhole(
    K_air: np.ndarray, port: FlatPort, uv: np.ndarray, z: np.ndarray | float, K_pinhole: np.ndarray
) -> np.ndarray:
    """Pixels of an ideal pinhole that see where flat-port pixels' refracted rays cross depth ``z``.

    The pinhole has the air camera's centre and axes and matrix ``K_pinhole``
    and no port. For a point ``p`` at depth ``z``,
    ``refracted_pixels_to_pinhole(K_air, port, project_flat_port(K_air, port, p), z, K_pinhole)``
    equals ``project(K_pinhole, p)``. As a remap table it turns a pinhole
    rendering of an object at depth ``z`` into the flat-port camera's image of
    it, exactly for points at that depth and to first order in the object's
    depth extent elsewhere.

    Parameters
    ----------
    K_air : (3, 3) float, px
        Air camera behind the port.
    port : FlatPort
    uv : (N, 2) or (2,) float, px
        Pixels of the flat-port camera.
    z : float or (N,) float, mm, camera frame
        Depth of the crossing, beyond the port (``z > d + t``).
    K_pinhole : (3, 3) float, px

    Returns
    -------
    uv_pinhole : (N, 2) or (2,) float, px
    """
    uv2, single = _points(uv, 2, "uv")
    z = np.asarray(z, dtype=float)
    if np.any(~(z > port.z_water)):
        raise ValueError(f"refracted_pixels_to_pinhole: depth z must lie beyond the port (z > d + t = {port.z_water} mm)")
    o, w = unproject_flat_port(K_air, port, uv2)
    return _out(project(K_pinhole, point_at_depth(o, w, z)), single)


def ray_hits_sphere(origin: np.ndarray, direction: np.ndarray, c: np.ndarray, radius: float) -> np.ndarray:
    """Whether rays meet a sphere in front of their origin.

    Parameters
    ----------
    origin : (N, 3) float, mm
    direction : (N, 3) float, unit
    c : (3,) float, mm
        Sphere centre, same frame.
    radius : float, mm

    Returns
    -------
    hit : (N,) bool
    """
    oc = np.asarray(origin, dtype=float) - np.asarray(c, dtype=float)
    w = np.asarray(direction, dtype=float)
    b = np.sum(w * oc, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - radius * radius)
    with np.errstate(invalid="ignore"):
        far = -b + np.sqrt(np.maximum(disc, 0.0))
    return (disc >= 0) & (far > 0)


def sphere_coverage_flat_port(
    K_air: np.ndarray,
    port: FlatPort,
    c_camera: np.ndarray,
    radius: float,
    image_size: tuple[int, int],
    supersample: int = 16,
) -> np.ndarray:
    """Silhouette coverage of a sphere seen through a flat port, by brute-force ray tracing.

    Every pixel of a window around the sphere is split into ``supersample``²
    sub-pixels (the sub-pixel ``j`` of pixel ``u`` at ``u - 0.5 + (j + 0.5) / supersample``);
    the exact refracted ray of each is traced (:func:`unproject_flat_port`)
    and tested against the sphere. The coverage's sum is the silhouette's
    area (px²) and its first moments the centroid; the discretisation error
    of the area falls as ``1 / supersample``² for a smooth outline.

    Parameters
    ----------
    K_air : (3, 3) float, px
    port : FlatPort
    c_camera : (3,) float, mm, camera frame
        Sphere centre; the whole sphere must lie in the water.
    radius : float, mm
    image_size : (int, int)
        ``(width, height)``, px.
    supersample : int

    Returns
    -------
    coverage : (H, W) float in [0, 1]
    """
    c = np.asarray(c_camera, dtype=float).reshape(3)
    if not radius > 0:
        raise ValueError(f"sphere radius must be > 0 mm, got {radius}")
    if not c[2] - radius > port.z_water:
        raise ValueError(f"the sphere (centre depth {c[2]} mm, radius {radius} mm) is not wholly beyond the port "
                         f"(z > d + t = {port.z_water} mm)")
    w_img, h_img = int(image_size[0]), int(image_size[1])
    corners = c + radius * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    uv = project_flat_port(K_air, port, corners)
    u0 = max(int(np.floor(uv[:, 0].min())) - 2, 0)
    v0 = max(int(np.floor(uv[:, 1].min())) - 2, 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 2, w_img - 1)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 2, h_img - 1)
    coverage = np.zeros((h_img, w_img))
    if u1 < u0 or v1 < v0:
        return coverage
    ss = int(supersample)
    sub = (np.arange(ss) + 0.5) / ss - 0.5
    us = (np.arange(u0, u1 + 1)[:, None] + sub[None, :]).ravel()
    vs = (np.arange(v0, v1 + 1)[:, None] + sub[None, :]).ravel()
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    o, d = unproject_flat_port(K_air, port, np.column_stack([uu.ravel(), vv.ravel()]))
    hit = ray_hits_sphere(o, d, c, radius).astype(float)
    h, w = v1 - v0 + 1, u1 - u0 + 1
    coverage[v0 : v1 + 1, u0 : u1 + 1] = hit.reshape(h, ss, w, ss).mean(axis=(1, 3))
    return coverage


# --------------------------------------------------------------------------- a mounted port, and blob outlines (issue 15)
#: Outline points of a blob through a port (polar samples of a sphere's, rim samples of a disc's);
#: the moments are integrated spectrally, so 48 points give the area to ~1e-12 relative.
OUTLINE_POINTS = 48
#: Absolute tolerance of an outline's radius, px.
_OUTLINE_TOL_PX = 1e-11
_OUTLINE_MAX_ITER = 60


@dataclass(frozen=True)
class CameraPort:
    """A flat port as mounted in front of a camera: its geometry and the direction of its normal.

    The port is axially symmetric about the line through the camera centre
    along its normal, so a port whose normal is off the optical axis is the
    perpendicular port of :class:`FlatPort` in the rotated *port frame*
    (``p_camera = R_camera_port @ p_port``); every function below works in that
    frame and rotates back.

    Attributes
    ----------
    flat : FlatPort
        ``d`` is measured along the normal, from the camera centre to the inner face.
    normal : (float, float), rad
        ``(rx, ry)``: the rotation vector ``(rx, ry, 0)`` of the camera frame
        that turns the optical axis onto the port's normal (towards the water);
        ``(0, 0)``: the port is perpendicular to the optical axis.
    """

    flat: FlatPort
    normal: tuple = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.flat, FlatPort):
            raise ValueError(f"CameraPort.flat must be a FlatPort, got {type(self.flat).__name__}")
        nrm = tuple(float(x) for x in np.asarray(self.normal, dtype=float).reshape(-1))
        if len(nrm) != 2 or not all(np.isfinite(nrm)):
            raise ValueError(f"CameraPort.normal must be two finite numbers (rx, ry) rad, got {self.normal!r}")
        object.__setattr__(self, "normal", nrm)

    @property
    def tilted(self) -> bool:
        return self.normal != (0.0, 0.0)

    @property
    def R_camera_port(self) -> np.ndarray:
        """(3, 3): the port frame's axes in the camera frame (its third column is the normal)."""
        from .transforms import exp_so3

        return exp_so3(np.array([self.normal[0], self.normal[1], 0.0]))


def _mounted(port) -> tuple[FlatPort, np.ndarray | None]:
    """(FlatPort, R_camera_port or None) of a FlatPort or CameraPort."""
    if isinstance(port, CameraPort):
        return port.flat, (port.R_camera_port if port.tilted else None)
    if isinstance(port, FlatPort):
        return port, None
    raise ValueError(f"expected a FlatPort or CameraPort, got {type(port).__name__}")


_I3 = np.eye(3)


def project_port(K: np.ndarray, port, p_camera: np.ndarray) -> np.ndarray:
    """Pixels of points in the water seen through a port that may be tilted.

    Parameters
    ----------
    K : (3, 3) float, px
        The air camera behind the port.
    port : FlatPort or CameraPort
    p_camera : (N, 3) or (3,) float, mm, camera frame
        Beyond the port's outer face (along its normal).

    Returns
    -------
    uv : (N, 2) or (2,) float, px
        :func:`project_flat_port` for a perpendicular port; otherwise the same
        root in the port frame (with ``K = I``) and its air ray projected by ``K``.
    """
    flat, R = _mounted(port)
    if R is None:
        return project_flat_port(K, flat, p_camera)
    K = check_K(K)
    p, single = _points(p_camera, 3, "p_camera")
    m = project_flat_port(_I3, flat, p @ R)  # air ray in the port frame, normalised
    ray = np.column_stack([m, np.ones(len(m))]) @ R.T
    return _out(project(K, ray), single)


def unproject_port(K: np.ndarray, port, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact rays in the water of pixels seen through a port that may be tilted.

    Parameters
    ----------
    K : (3, 3) float, px
    port : FlatPort or CameraPort
    uv : (N, 2) or (2,) float, px

    Returns
    -------
    origin_camera : (N, 3) or (3,) float, mm, camera frame
        Where the ray leaves the port's outer face.
    direction_camera : (N, 3) or (3,) float, unit, camera frame
    """
    flat, R = _mounted(port)
    if R is None:
        return unproject_flat_port(K, flat, uv)
    uv2, single = _points(uv, 2, "uv")
    b = bearings(K, uv2) @ R  # the air rays in the port frame
    if np.any(~(b[:, 2] > 0)):
        raise ValueError("unproject_port: a pixel's ray does not reach the port (it points away from the port's normal)")
    o, w = unproject_flat_port(_I3, flat, b[:, :2] / b[:, 2:3])
    return _out(o @ R.T, single), _out(w @ R.T, single)


def _water_rays(xyz: np.ndarray, flat: FlatPort) -> tuple[np.ndarray, np.ndarray]:
    """Water rays (origin on the outer face, unit direction) of air rays ``xyz`` (N, 3), ``z > 0``, port frame.

    The closed form of :func:`unproject_flat_port` along each ray's meridional
    plane: ``tan(theta_air) = rho``, ``q = n_air sin(theta_air)``, the radial
    offset at the outer face ``d rho + t q / sqrt(n_glass^2 - q^2)`` and the
    water slope ``q / sqrt(n_water^2 - q^2)``.
    """
    mx, my = xyz[:, 0] / xyz[:, 2], xyz[:, 1] / xyz[:, 2]
    rho = np.hypot(mx, my)
    q = flat.n_air * rho / np.sqrt(1.0 + rho * rho)
    r_out = flat.d * rho + flat.t * q / np.sqrt(flat.n_glass**2 - q * q)
    slope = q / np.sqrt(flat.n_water**2 - q * q)
    with np.errstate(invalid="ignore", divide="ignore"):
        ex, ey = np.where(rho > 0, mx / rho, 1.0), np.where(rho > 0, my / rho, 0.0)
    o = np.column_stack([r_out * ex, r_out * ey, np.full(len(rho), flat.z_water)])
    w = np.column_stack([slope * ex, slope * ey, np.ones(len(rho))]) / np.sqrt(1.0 + slope * slope)[:, None]
    return o, w


def _targets_beyond(port, c_camera, radius, what: str):
    """(FlatPort, R_camera_port or None, centres (N, 3), radii (N,)), each target wholly beyond the port."""
    flat, R = _mounted(port)
    c, _ = _points(c_camera, 3, "c_camera")
    rad = np.broadcast_to(np.asarray(radius, dtype=float), (len(c),))
    if not np.all(rad > 0):
        raise ValueError(f"{what} radius must be > 0 mm")
    depth = c[:, 2] if R is None else c @ R[:, 2]
    bad = ~(depth - rad > flat.z_water)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{int(bad.sum())} target(s) not wholly beyond the port (depth - radius <= d + t = "
                         f"{flat.z_water} mm along its normal), first at index {i}")
    return flat, R, c, rad


def _outline_angles(n: int) -> tuple[np.ndarray, np.ndarray]:
    phi = 2.0 * np.pi * np.arange(n) / n
    return np.cos(phi), np.sin(phi)


def sphere_outline_port(
    K: np.ndarray,
    port,
    c_camera: np.ndarray,
    radius,
    n: int = OUTLINE_POINTS,
    pole_uv: np.ndarray | None = None,
    s_init: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The exact outline of spheres seen through a port, in polar form about a pole.

    The outline is where the pixels' refracted rays (:func:`unproject_port`)
    touch the sphere. Through a port it is not a conic: it is ray-traced. For
    each direction ``phi_j = 2 pi j / n`` from the pole (a pixel inside the
    silhouette: by default the projection of the centre, whose ray passes
    through it), the radius ``s_j`` at which the ray's distance from the centre
    equals the radius is found by a safeguarded secant (to 1e-11 px).

    Parameters
    ----------
    K : (3, 3) float, px
        The air camera (ideal pinhole) behind the port.
    port : FlatPort or CameraPort
    c_camera : (N, 3) float, mm, camera frame
        Sphere centres, each sphere wholly beyond the port.
    radius : float or (N,) float, mm
    n : int
        Outline points a sphere.
    pole_uv : (N, 2) float, px, optional
        Default ``project_port(K, port, c_camera)``.
    s_init : (N, n) float, px, optional
        Starting radii (a nearby solution); default from the image of a point
        one radius off the centre.

    Returns
    -------
    pole_uv : (N, 2) float, px
    s : (N, n) float, px
        The outline's points are ``pole_uv + s_j (cos phi_j, sin phi_j)``.
    """
    flat, R, c, rad = _targets_beyond(port, c_camera, radius, "sphere")
    N = len(c)
    pole = project_port(K, port, c) if pole_uv is None else np.asarray(pole_uv, dtype=float).reshape(N, 2)
    cs, sn = _outline_angles(n)
    if s_init is None:
        side = np.cross(c, [0.0, 0.0, 1.0] if R is None else R[:, 2])
        side_norm = np.linalg.norm(side, axis=1, keepdims=True)
        side = np.where(side_norm > 1e-9 * np.linalg.norm(c, axis=1, keepdims=True), side / np.maximum(side_norm, 1e-300),
                        [1.0, 0.0, 0.0])
        r0 = np.linalg.norm(project_port(K, port, c + rad[:, None] * side) - pole, axis=1)
        s_init = np.repeat(r0[:, None], n, axis=1)
    s_init = np.asarray(s_init, dtype=float).reshape(N, n)
    # everything in the port frame, where each pixel's water ray has a closed form
    Kinv = np.linalg.inv(check_K(K))
    if R is not None:
        Kinv = R.T @ Kinv
        c = c @ R
    cc = np.repeat(c, n, axis=0)
    rr = np.repeat(rad, n)
    pole_f = np.repeat(pole, n, axis=0)
    dirs = np.tile(np.column_stack([cs, sn]), (N, 1))

    def g(idx: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Distance of the pixel's water ray from the centre, minus the radius (mm)."""
        uv = pole_f[idx] + s[:, None] * dirs[idx]
        o, w = _water_rays(uv @ Kinv[:, :2].T + Kinv[:, 2], flat)
        oc = cc[idx] - o
        return np.linalg.norm(np.cross(oc, w), axis=1) - rr[idx]

    # secant from (0, -R) (the pole's ray passes through the centre) and the start; safeguarded by the bracket
    x0, f0 = np.zeros(N * n), -rr.copy()
    x1 = s_init.reshape(-1).copy()
    every = np.arange(N * n)
    f1 = g(every, x1)
    lo, hi = np.where(f1 < 0, x1, 0.0), np.where(f1 > 0, x1, np.inf)
    todo = every
    for _ in range(_OUTLINE_MAX_ITER):
        a0, b0, a1, b1 = x0[todo], f0[todo], x1[todo], f1[todo]
        with np.errstate(divide="ignore", invalid="ignore"):
            x2 = a1 - b1 * (a1 - a0) / (b1 - b0)
        l, h = lo[todo], hi[todo]
        fallback = np.where(np.isfinite(h), 0.5 * (l + h), 2.0 * np.maximum(a1, l))
        x2 = np.where(np.isfinite(x2) & (x2 > l) & (x2 < h), x2, fallback)
        f2 = g(todo, x2)
        lo[todo] = np.where(f2 < 0, np.maximum(l, x2), l)
        hi[todo] = np.where(f2 > 0, np.minimum(h, x2), h)
        done = (np.abs(x2 - a1) <= _OUTLINE_TOL_PX) | (f2 == 0)
        x0[todo], f0[todo], x1[todo], f1[todo] = a1, b1, x2, f2
        todo = todo[~done]
        if len(todo) == 0:
            break
    else:
        raise ValueError(f"sphere_outline_port: {len(todo)} outline point(s) did not converge")
    return pole, x1.reshape(N, n)


def polar_region_moments(pole_uv: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids and areas of star-shaped regions given in polar form about their poles.

    ``A = 1/2 integral s^2 dphi`` and ``centroid = pole + 1/(3 A) integral s^3 (cos, sin) dphi``,
    by the trapezoidal rule over ``n`` equally spaced directions (spectrally
    accurate for a smooth outline).

    Parameters
    ----------
    pole_uv : (N, 2) float, px
    s : (N, n) float, px
        Radii in the directions ``2 pi j / n``.

    Returns
    -------
    centroid_uv : (N, 2) float, px
    area : (N,) float, px²
    """
    s = np.asarray(s, dtype=float)
    n = s.shape[1]
    cs, sn = _outline_angles(n)
    area = np.pi / n * np.sum(s**2, axis=1)
    s3 = s**3
    m = 2.0 * np.pi / (3.0 * n) * np.column_stack([s3 @ cs, s3 @ sn])
    return np.asarray(pole_uv, dtype=float) + m / area[:, None], area


def curve_region_moments(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids and areas of regions bounded by smooth closed curves sampled uniformly in a parameter.

    Green's theorem with spectral derivatives (FFT) of the samples: exact to
    rounding for a curve whose coordinates are trigonometric polynomials of
    degree below ``n / 2``, and exponentially accurate for smooth ones.

    Parameters
    ----------
    uv : (N, n, 2) float, px
        ``n`` points of each curve at equally spaced parameter values (either orientation).

    Returns
    -------
    centroid_uv : (N, 2) float, px
    area : (N,) float, px²
    """
    uv = np.asarray(uv, dtype=float)
    n = uv.shape[1]
    ref = uv.mean(axis=1, keepdims=True)
    x, y = (uv - ref)[..., 0], (uv - ref)[..., 1]
    k = np.fft.fftfreq(n, 1.0 / n)
    if n % 2 == 0:
        k[n // 2] = 0.0
    dx = np.fft.ifft(1j * k * np.fft.fft(x, axis=1), axis=1).real
    dy = np.fft.ifft(1j * k * np.fft.fft(y, axis=1), axis=1).real
    a = np.pi * np.mean(x * dy - y * dx, axis=1)  # signed by the orientation
    mx = np.pi * np.mean(x * x * dy, axis=1)
    my = -np.pi * np.mean(y * y * dx, axis=1)
    return ref[:, 0] + np.column_stack([mx, my]) / a[:, None], np.abs(a)


def sphere_silhouette_port(
    K: np.ndarray, port, c_camera: np.ndarray, radius, n: int = OUTLINE_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and area of the exact silhouette of spheres seen through a port (ray-traced outline).

    Parameters
    ----------
    K : (3, 3) float, px
        The air camera behind the port.
    port : FlatPort or CameraPort
    c_camera : (N, 3) or (3,) float, mm, camera frame
    radius : float or (N,) float, mm
    n : int
        Outline points (:func:`sphere_outline_port`).

    Returns
    -------
    centroid_uv : (N, 2) or (2,) float, px
    area : (N,) or () float, px²
    """
    c, single = _points(c_camera, 3, "c_camera")
    uv, area = polar_region_moments(*sphere_outline_port(K, port, c, radius, n))
    return _out(uv, single), _out(area, single)


def disc_outline_port(K: np.ndarray, port, c_camera: np.ndarray, radius, n: int = OUTLINE_POINTS) -> np.ndarray:
    """Images of the rims of discs facing the camera (normal along the optical axis) through a port.

    Parameters
    ----------
    K : (3, 3) float, px
    port : FlatPort or CameraPort
    c_camera : (N, 3) float, mm, camera frame
    radius : float or (N,) float, mm
    n : int

    Returns
    -------
    uv : (N, n, 2) float, px
        The rim points ``c + R (cos t_j, sin t_j, 0)``, ``t_j = 2 pi j / n``, each
        projected exactly (:func:`project_port`).
    """
    _, _, c, rad = _targets_beyond(port, c_camera, radius, "disc")
    N = len(c)
    cs, sn = _outline_angles(n)
    rim = c[:, None, :] + rad[:, None, None] * np.stack([cs, sn, np.zeros(n)], axis=1)[None]
    return project_port(K, port, rim.reshape(-1, 3)).reshape(N, n, 2)


def disc_silhouette_port(
    K: np.ndarray, port, c_camera: np.ndarray, radius, n: int = OUTLINE_POINTS
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and area of the images of discs facing the camera, through a port.

    A flat disc's image is bounded by the image of its rim
    (:func:`disc_outline_port`); its moments are integrated by
    :func:`curve_region_moments`.

    Returns
    -------
    centroid_uv : (N, 2) or (2,) float, px
    area : (N,) or () float, px²
    """
    c, single = _points(c_camera, 3, "c_camera")
    uv, area = curve_region_moments(disc_outline_port(K, port, c, radius, n))
    return _out(uv, single), _out(area, single)


__all__ += [
    "OUTLINE_POINTS",
    "CameraPort",
    "project_port",
    "unproject_port",
    "sphere_outline_port",
    "polar_region_moments",
    "curve_region_moments",
    "sphere_silhouette_port",
    "disc_outline_port",
    "disc_silhouette_port",
]
