"""Projected silhouettes of spheres and discs, their inverses, and the paper's area law (eq 17).

Sphere
------
The rays tangent to a sphere of centre ``C`` (camera frame, mm) and radius
``R`` form the cone ``x^T (C C^T - (|C|^2 - R^2) I) x = 0``; through ``K^-1``
it is the image conic ``Q = K^-T (C C^T - (|C|^2 - R^2) I) K^-1`` (pixels
inside the silhouette have ``uv_h^T Q uv_h > 0``). For ``C_z > R`` it is an
ellipse. In normalised coordinates (``K = I``) it has the closed form::

    centre m = Z (X, Y) / (Z^2 - R^2)              (NOT the projection (X, Y) / Z)
    area   a = pi R^2 sqrt(|C|^2 - R^2) / (Z^2 - R^2)^(3/2)

and in pixels ``centre_uv = K @ [m, 1]``, ``area = fx fy a`` (an affine map sends
centres to centres and scales areas by its determinant). Off-axis the centre
moves outwards from the projected sphere centre and the area grows (for a fixed
depth ``Z`` it grows as ``sqrt(|C|^2 - R^2)``), so the area law (eq 17) is biased
off-axis. :func:`sphere_from_ellipse` inverts the closed form exactly: with
``Q = (Z^2 - R^2) / R^2`` and ``b = a / pi`` the unknown solves the cubic
``b^2 Q^2 (Q + 1) = (1 + |m|^2) Q + 1``, which has exactly one positive root.

Disc
----
A disc of centre ``C``, unit normal ``n`` and radius ``R`` images to the conic
``H^-T diag(1, 1, -R^2) H^-1`` with the plane-to-image homography
``H = K [e1, e2, C]``. A disc facing the camera (``n`` along the optical axis)
images exactly to an axis-aligned ellipse of semi-axes ``fx R / Z`` and
``fy R / Z`` (a circle when ``fx == fy``) centred on the projection of ``C``; its
area ``pi fx fy R^2 / Z^2`` follows the area law exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .pinhole import _points, check_K

__all__ = [
    "Ellipse",
    "sphere_conic",
    "disc_conic",
    "ellipse_from_conic",
    "sphere_ellipse",
    "disc_ellipse",
    "sphere_ellipse_jacobian",
    "sphere_from_ellipse",
    "sphere_from_ellipse_jacobian",
    "disc_from_ellipse",
    "area_law_depth",
    "area_law_area",
    "area_law_constant",
    "SHAPES",
]

SHAPES = ("sphere", "disc")
_MAX_NEWTON = 100


@dataclass(frozen=True)
class Ellipse:
    """A batch of image ellipses.

    Attributes
    ----------
    centre_uv : (N, 2) float, px
    semi_axes : (N, 2) float, px
        ``(major, minor)``, major >= minor > 0.
    angle : (N,) float, rad
        Direction of the major axis from the u axis towards the v axis, in (-pi/2, pi/2]
        (0 for a circle).
    area : (N,) float, px^2
        ``pi * major * minor``.
    """

    centre_uv: np.ndarray
    semi_axes: np.ndarray
    angle: np.ndarray
    area: np.ndarray

    def __len__(self) -> int:
        return len(self.area)

    def boundary_points(self, num: int = 64) -> np.ndarray:
        """Points on each ellipse.

        Parameters
        ----------
        num : int
            Points per ellipse, evenly spaced in the eccentric anomaly.

        Returns
        -------
        uv : (N, num, 2) float, px
        """
        s = np.linspace(0.0, 2.0 * np.pi, num, endpoint=False)
        a, b = self.semi_axes[:, 0:1], self.semi_axes[:, 1:2]
        c, sn = np.cos(self.angle)[:, None], np.sin(self.angle)[:, None]
        x, y = a * np.cos(s), b * np.sin(s)
        return np.stack([self.centre_uv[:, 0:1] + c * x - sn * y, self.centre_uv[:, 1:2] + sn * x + c * y], axis=-1)


# --------------------------------------------------------------------------- helpers
def _centres(c_camera: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray]:
    c, _ = _points(c_camera, 3, "c_camera")
    R = np.broadcast_to(np.asarray(radius, dtype=float), (len(c),)).copy()
    if not np.all(R > 0):
        raise ValueError(f"radius must be > 0 (mm), got {np.asarray(radius)!r}")
    return c, R


def _sphere_in_front(c: np.ndarray, R: np.ndarray) -> None:
    bad = ~(c[:, 2] > R)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{int(bad.sum())} sphere(s) are not entirely in front of the camera (need centre z > radius), "
            f"first at index {i}: z = {c[i, 2]!r} mm, R = {R[i]!r} mm; their silhouette is not an ellipse"
        )


def _per_point(x, n: int, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    out = np.broadcast_to(x.reshape(-1) if x.ndim else x, (n,)).copy()
    return out


# --------------------------------------------------------------------------- conics
def sphere_conic(K: np.ndarray, c_camera: np.ndarray, radius) -> np.ndarray:
    """Image conic of a sphere.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) or (3,) float, mm, camera frame
        Sphere centres, ``z > radius``.
    radius : float or (N,) float, mm

    Returns
    -------
    Q : (N, 3, 3) float, symmetric
        ``K^-T (C C^T - (|C|^2 - R^2) I) K^-1``; a pixel ``uv`` is inside the
        silhouette when ``[u, v, 1] Q [u, v, 1]^T > 0`` and on it when ``= 0``.
    """
    K = check_K(K)
    c, R = _centres(c_camera, radius)
    _sphere_in_front(c, R)
    M = c[:, :, None] * c[:, None, :] - (np.sum(c * c, axis=1) - R**2)[:, None, None] * np.eye(3)
    Ki = np.linalg.inv(K)
    return Ki.T @ M @ Ki


def _disc_frame(c: np.ndarray, normal_camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (N, 3) and in-plane axes e1, e2 (N, 3)."""
    n_pts = len(c)
    if normal_camera is None:
        nrm = np.tile([0.0, 0.0, 1.0], (n_pts, 1))
    else:
        nrm = np.broadcast_to(np.asarray(normal_camera, dtype=float).reshape(-1, 3), (n_pts, 3)).copy()
        length = np.linalg.norm(nrm, axis=1)
        if not np.all(length > 0):
            raise ValueError("normal_camera must be non-zero vectors")
        nrm = nrm / length[:, None]
    # e1: a unit vector perpendicular to n (cross with the least-aligned basis axis)
    helper = np.eye(3)[np.argmin(np.abs(nrm), axis=1)]
    e1 = np.cross(nrm, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(nrm, e1)
    return nrm, e1, e2


def disc_conic(K: np.ndarray, c_camera: np.ndarray, radius, normal_camera=None) -> np.ndarray:
    """Image conic of a disc's rim.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) or (3,) float, mm, camera frame
    radius : float or (N,) float, mm
    normal_camera : (3,) or (N, 3) float, camera frame, optional
        Disc normal; default ``(0, 0, 1)``: the disc faces the camera.

    Returns
    -------
    Q : (N, 3, 3) float, symmetric
        ``H^-T diag(1, 1, -R^2) H^-1``; pixels inside the image of the disc have
        ``[u, v, 1] Q [u, v, 1]^T < 0`` and its rim ``= 0``.

    Raises
    ------
    ValueError
        If part of the rim is at ``z <= 0`` or the camera lies in the disc's plane.
    """
    K = check_K(K)
    c, R = _centres(c_camera, radius)
    nrm, e1, e2 = _disc_frame(c, normal_camera)
    z_min = c[:, 2] - R * np.sqrt(np.clip(1.0 - nrm[:, 2] ** 2, 0.0, None))
    bad = ~(z_min > 0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{int(bad.sum())} disc(s) are not entirely in front of the camera, first at index {i} "
            f"(lowest rim point at z = {z_min[i]:.6g} mm); their image is not an ellipse"
        )
    edge_on = np.abs(np.sum(nrm * c, axis=1)) <= 1e-12 * np.linalg.norm(c, axis=1)
    if np.any(edge_on):
        raise ValueError(f"{int(edge_on.sum())} disc(s) are seen edge-on (the camera is in the disc's plane)")
    H = K @ np.stack([e1, e2, c], axis=-1)  # (N, 3, 3): plane (a, b, 1) -> image
    Hi = np.linalg.inv(H)
    D = np.zeros((len(c), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = -(R**2)
    return np.transpose(Hi, (0, 2, 1)) @ D @ Hi


def ellipse_from_conic(Q: np.ndarray) -> Ellipse:
    """Centre, semi-axes, orientation and area of conics that are real ellipses.

    Parameters
    ----------
    Q : (N, 3, 3) or (3, 3) float
        Symmetric conic matrices in pixels, any overall scale and sign:
        ``[u, v, 1] Q [u, v, 1]^T = 0`` on the ellipse.

    Returns
    -------
    Ellipse
        Arrays of length N.

    Raises
    ------
    ValueError
        If a conic is not a real, non-degenerate ellipse.
    """
    Q = np.asarray(Q, dtype=float)
    if Q.shape == (3, 3):
        Q = Q[None]
    if Q.ndim != 3 or Q.shape[1:] != (3, 3):
        raise ValueError(f"Q must have shape (N, 3, 3) or (3, 3), got {Q.shape}")
    Q = 0.5 * (Q + np.transpose(Q, (0, 2, 1)))
    A = Q[:, :2, :2]
    g = Q[:, :2, 2]
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2
    scale = np.abs(A).max(axis=(1, 2)) ** 2
    if np.any(~(det > 1e-14 * scale)):
        raise ValueError("a conic is not an ellipse (its quadratic part is not definite): check the input geometry")
    centre = -np.linalg.solve(A, g[..., None])[..., 0]
    f = Q[:, 2, 2] + np.sum(g * centre, axis=1)  # value of the conic at the centre
    lam, vec = np.linalg.eigh(A)  # ascending
    # real ellipse: f has the opposite sign of both eigenvalues
    ratio = -f[:, None] / lam
    if np.any(~(ratio > 0)):
        raise ValueError("a conic is an imaginary or degenerate ellipse (no real points): check the input geometry")
    ax = np.sqrt(ratio)  # semi-axis along each eigenvector
    major_idx = np.argmax(ax, axis=1)
    rows = np.arange(len(Q))
    a = ax[rows, major_idx]
    b = ax[rows, 1 - major_idx]
    v = vec[rows, :, major_idx]
    angle = np.arctan2(v[:, 1], v[:, 0])
    angle = np.where(angle <= -np.pi / 2, angle + np.pi, np.where(angle > np.pi / 2, angle - np.pi, angle))
    angle = np.where(a - b <= 1e-12 * a, 0.0, angle)
    return Ellipse(centre_uv=centre, semi_axes=np.column_stack([a, b]), angle=angle, area=np.pi * a * b)


def sphere_ellipse(K: np.ndarray, c_camera: np.ndarray, radius) -> Ellipse:
    """Exact image ellipse of spheres.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) or (3,) float, mm, camera frame (``z > radius``)
    radius : float or (N,) float, mm

    Returns
    -------
    Ellipse
        Off-axis, the centre is not the projection of the sphere centre and the
        area is larger than on-axis at the same depth.
    """
    return ellipse_from_conic(sphere_conic(K, c_camera, radius))


def disc_ellipse(K: np.ndarray, c_camera: np.ndarray, radius, normal_camera=None) -> Ellipse:
    """Exact image ellipse of discs.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) or (3,) float, mm, camera frame
    radius : float or (N,) float, mm
    normal_camera : (3,) or (N, 3) float, optional
        Default ``(0, 0, 1)``: a disc facing the camera, whose image is the
        axis-aligned ellipse of semi-axes ``fx R / z``, ``fy R / z`` centred on the
        projection of its centre.

    Returns
    -------
    Ellipse
    """
    return ellipse_from_conic(disc_conic(K, c_camera, radius, normal_camera))


# --------------------------------------------------------------------------- closed form and inverses
def sphere_ellipse_jacobian(K: np.ndarray, c_camera: np.ndarray, radius) -> np.ndarray:
    """Analytic Jacobian of the silhouette's (centre, area) with respect to the sphere centre.

    Parameters
    ----------
    K : (3, 3) float, px
    c_camera : (N, 3) or (3,) float, mm, camera frame
    radius : float or (N,) float, mm

    Returns
    -------
    J : (N, 3, 3) float
        Rows ``(u, v, area)`` (px, px, px^2), columns ``(X, Y, Z)`` (mm).
    """
    K = check_K(K)
    c, R = _centres(c_camera, radius)
    _sphere_in_front(c, R)
    X, Y, Z = c.T
    q = Z**2 - R**2
    s = np.sum(c * c, axis=1) - R**2
    a_n = np.pi * R**2 * np.sqrt(s) / q**1.5
    dm = np.zeros((len(c), 2, 3))
    dm[:, 0, 0] = Z / q
    dm[:, 1, 1] = Z / q
    dm[:, 0, 2] = -X * (Z**2 + R**2) / q**2
    dm[:, 1, 2] = -Y * (Z**2 + R**2) / q**2
    da = np.column_stack([a_n * X / s, a_n * Y / s, a_n * (Z / s - 3.0 * Z / q)]) * K[0, 0] * K[1, 1]
    return np.concatenate([K[:2, :2] @ dm, da[:, None, :]], axis=1)


def _ellipse_inputs(K, centre_uv, area, radius):
    K = check_K(K)
    uv, _ = _points(centre_uv, 2, "centre_uv")
    n = len(uv)
    A = _per_point(area, n, "area")
    R = _per_point(radius, n, "radius")
    if not np.all(A > 0):
        raise ValueError("area must be > 0 (px^2)")
    if not np.all(R > 0):
        raise ValueError("radius must be > 0 (mm)")
    m = np.linalg.solve(K, np.column_stack([uv, np.ones(n)]).T).T[:, :2]
    return K, m, A / (K[0, 0] * K[1, 1]), R


def sphere_from_ellipse(K: np.ndarray, centre_uv: np.ndarray, area, radius) -> np.ndarray:
    """Exact sphere centres from the centres and areas of their silhouettes.

    Inverts the closed form of the module docstring: the unique positive root
    ``Q`` of ``b^2 Q^2 (Q + 1) = (1 + |m|^2) Q + 1`` (``b = area_n / pi``, ``m`` the
    normalised ellipse centre) gives ``Z^2 = R^2 (Q + 1)`` and
    ``(X, Y) = m (Z^2 - R^2) / Z``. Newton's method from the upper bound
    ``(1 + |m|^2) / b`` converges monotonically (the cubic is convex for Q > 0);
    the on-axis area-law value ``1 / b`` is a lower bound.

    Parameters
    ----------
    K : (3, 3) float, px
    centre_uv : (N, 2) or (2,) float, px
        Ellipse centres (not the projected sphere centres).
    area : float or (N,) float, px^2
    radius : float or (N,) float, mm

    Returns
    -------
    c_camera : (N, 3) float, mm, camera frame
    """
    K, m, a_n, R = _ellipse_inputs(K, centre_uv, area, radius)
    b = a_n / np.pi
    rho2 = np.sum(m * m, axis=1)
    Qv = (1.0 + rho2) / b  # upper bound; the root is in [1 / b, (1 + rho2) / b]
    for _ in range(_MAX_NEWTON):
        f = b**2 * Qv**2 * (Qv + 1.0) - (1.0 + rho2) * Qv - 1.0
        fp = b**2 * (3.0 * Qv**2 + 2.0 * Qv) - (1.0 + rho2)
        step = f / fp
        Qn = np.maximum(Qv - step, 1.0 / b)
        if np.all(np.abs(Qn - Qv) <= 4e-16 * Qv):
            Qv = Qn
            break
        Qv = Qn
    Z = R * np.sqrt(Qv + 1.0)
    xy = m * (R**2 * Qv / Z)[:, None]
    return np.column_stack([xy, Z])


def sphere_from_ellipse_jacobian(K: np.ndarray, centre_uv: np.ndarray, area, radius) -> np.ndarray:
    """Jacobian ``d(c_camera) / d(u, v, area)`` of :func:`sphere_from_ellipse` (analytic).

    The inverse of :func:`sphere_ellipse_jacobian` at the recovered centre
    (implicit function theorem), for propagating a (3, 3) covariance of
    ``(u, v, area)`` (px^2, px^3, px^4) to the centre: ``J @ S @ J^T`` (mm^2).

    Parameters
    ----------
    K : (3, 3) float, px
    centre_uv : (N, 2) or (2,) float, px
    area : float or (N,) float, px^2
    radius : float or (N,) float, mm

    Returns
    -------
    J : (N, 3, 3) float
        Rows ``(X, Y, Z)`` (mm), columns ``(u, v, area)`` (px, px, px^2).
    """
    c = sphere_from_ellipse(K, centre_uv, area, radius)
    R = _per_point(radius, len(c), "radius")
    return np.linalg.inv(sphere_ellipse_jacobian(K, c, R))


def disc_from_ellipse(K: np.ndarray, centre_uv: np.ndarray, area, radius) -> np.ndarray:
    """Exact centres of discs facing the camera from their image centres and areas.

    ``Z = R sqrt(pi fx fy / area)``, ``(X, Y) = Z * m`` with ``m`` the normalised centre.

    Parameters
    ----------
    K : (3, 3) float, px
    centre_uv : (N, 2) or (2,) float, px
    area : float or (N,) float, px^2
    radius : float or (N,) float, mm

    Returns
    -------
    c_camera : (N, 3) float, mm, camera frame
    """
    K, m, a_n, R = _ellipse_inputs(K, centre_uv, area, radius)
    Z = R * np.sqrt(np.pi / a_n)
    return np.column_stack([m * Z[:, None], Z])


# --------------------------------------------------------------------------- area law (eq 17)
def area_law_depth(area, A0: float, z0: float):
    """Depth from the projected area, the paper's eq 17: ``z = z0 sqrt(A0 / area)``.

    Parameters
    ----------
    area : float or (N,) float, px^2
    A0 : float, px^2
        Area at the reference depth ``z0``.
    z0 : float, mm

    Returns
    -------
    z : float or (N,) float, mm
        Exact for a disc facing the camera; for a sphere exact only on-axis at
        ``z0`` (on-axis the bias is ``O(R^2 / z^2)``, off-axis the area grows and
        the depth is underestimated: use :func:`sphere_from_ellipse`).
    """
    area = np.asarray(area, dtype=float)
    if not np.all(area > 0) or not A0 > 0 or not z0 > 0:
        raise ValueError(f"area_law_depth needs area > 0, A0 > 0 (px^2) and z0 > 0 (mm), got A0={A0}, z0={z0}")
    return z0 * np.sqrt(A0 / area)


def area_law_area(z, A0: float, z0: float):
    """Projected area at depth ``z`` by the area law: ``A0 (z0 / z)^2`` (px^2)."""
    z = np.asarray(z, dtype=float)
    if not np.all(z > 0) or not A0 > 0 or not z0 > 0:
        raise ValueError(f"area_law_area needs z > 0, z0 > 0 (mm) and A0 > 0 (px^2), got A0={A0}, z0={z0}")
    return A0 * (z0 / z) ** 2


def area_law_constant(K: np.ndarray, shape: str, radius: float, z0: float) -> float:
    """The on-axis projected area ``A0`` (px^2) of a target at depth ``z0``.

    Parameters
    ----------
    K : (3, 3) float, px
    shape : {"sphere", "disc"}
        A disc faces the camera.
    radius : float, mm
    z0 : float, mm
        Depth of the target's centre.

    Returns
    -------
    A0 : float, px^2
        sphere: ``pi fx fy R^2 / (z0^2 - R^2)``; disc: ``pi fx fy R^2 / z0^2``.
    """
    K = check_K(K)
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0 (mm), got {radius}")
    ff = K[0, 0] * K[1, 1]
    if shape == "sphere":
        if not z0 > radius:
            raise ValueError(f"a sphere needs z0 > radius (the camera outside and in front), got z0={z0}, R={radius}")
        return float(np.pi * ff * radius**2 / (z0**2 - radius**2))
    if not z0 > 0:
        raise ValueError(f"z0 must be > 0 (mm), got {z0}")
    return float(np.pi * ff * radius**2 / z0**2)


# --------------------------------------------------------------------------- tilted discs (appended)
_TILTED_ITER = 30
_TILTED_TOL = (1e-7, 1e-9)  # px (centre), log area: the conic's own rounding is ~1e-11


def disc_from_ellipse_tilted(K: np.ndarray, centre_uv: np.ndarray, area, radius, normal_camera) -> np.ndarray:
    """Exact centres of tilted discs of known normal from their image ellipses' centres and areas.

    The inverse of :func:`disc_ellipse` for a known normal: the disc centre
    ``c = Z K^-1 [u_c, v_c, 1]`` is found (Newton's method on ``(u_c, v_c, log Z)``)
    whose ellipse has the given centre and area. A tilted disc's ellipse is smaller
    than a facing disc's at the same depth (to first order by ``cos`` of the angle
    between the normal and the line of sight, and larger by ``1 / cos`` of the
    line of sight's angle off the axis), and its centre is not the projection of
    the disc's centre.

    Parameters
    ----------
    K : (3, 3) float, px
    centre_uv : (N, 2) or (2,) float, px
        The ellipses' centres.
    area : float or (N,) float, px^2
    radius : float or (N,) float, mm
    normal_camera : (3,) or (N, 3) float, camera frame
        The discs' normals (either sign).

    Returns
    -------
    c_camera : (N, 3) float, mm, camera frame

    Raises
    ------
    ValueError
        If a disc would be seen edge-on, or Newton's method does not converge.
    """
    K, m, a_n, R = _ellipse_inputs(K, centre_uv, area, radius)
    n_pts = len(m)
    nrm = np.broadcast_to(np.asarray(normal_camera, dtype=float).reshape(-1, 3), (n_pts, 3))
    target = np.column_stack([np.asarray(centre_uv, dtype=float).reshape(-1, 2), np.log(a_n * K[0, 0] * K[1, 1])])
    # start: the facing disc; x = (u_c, v_c, log Z)
    x = np.column_stack([target[:, :2], np.log(R * np.sqrt(np.pi / a_n))])
    Ki = np.linalg.inv(K)

    def forward(x):
        ray = np.column_stack([x[:, :2], np.ones(len(x))]) @ Ki.T
        e = disc_ellipse(K, ray * np.exp(x[:, 2:3]), R, nrm)
        return np.column_stack([e.centre_uv, np.log(e.area)])

    step = np.array([1e-4, 1e-4, 1e-7])
    for _ in range(_TILTED_ITER):
        f = forward(x)
        r = f - target
        if np.all(np.abs(r[:, :2]) < _TILTED_TOL[0]) and np.all(np.abs(r[:, 2]) < _TILTED_TOL[1]):
            break
        J = np.empty((n_pts, 3, 3))
        for k in range(3):
            dx = np.zeros(3)
            dx[k] = step[k]
            J[:, :, k] = (forward(x + dx) - forward(x - dx)) / (2.0 * step[k])
        x = x - np.linalg.solve(J, r[..., None])[..., 0]
    else:
        raise ValueError("disc_from_ellipse_tilted did not converge: check the normals (a disc near edge-on?)")
    ray = np.column_stack([x[:, :2], np.ones(n_pts)]) @ Ki.T
    return ray * np.exp(x[:, 2:3])
