"""Targets seen through a flat refractive port: blob <-> target centre, exactly.

Behind a flat port (``camera.port`` of the dataset format) the camera's
``K`` and ``T_base_camera`` are those of the **air camera** (the lens and its
centre of projection, inside the housing); :class:`cameras.refraction.CameraPort`
holds the port's geometry in that camera's frame.

Forward model (:func:`blob_through_port`)
    The target's silhouette through the port, in ideal (undistorted) pixels
    of the air camera. A sphere's outline is not a conic behind a port: it is
    **ray-traced** (:func:`cameras.refraction.sphere_outline_port`: the pixels
    whose exact refracted rays touch the sphere, in polar form about the
    projection of the centre) and its area and centroid integrated from the
    outline (spectrally accurate; with :data:`cameras.refraction.OUTLINE_POINTS`
    points the moments are exact to ~1e-12 px). A disc facing the camera is
    bounded by the exact image of its rim.

Inverse (:func:`centre_from_blob_port`)
    Per blob, the centre whose silhouette has the measured centroid and area:
    3 unknowns, 3 measurements (``u``, ``v``, ``sqrt(A)``), Newton with the
    forward model's Jacobian by forward differences, vectorised over blobs,
    started from the paraxial in-water pinhole along the centroid's exact
    refracted ray. Its Jacobian ``d centre / d(u, v, A)`` is the inverse of
    the forward Jacobian at the solution (the implicit-function theorem:
    the covariance propagates through the same model).

Everything here is pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

from cameras.refraction import (
    OUTLINE_POINTS,
    CameraPort,
    curve_region_moments,
    disc_outline_port,
    paraxial_pinhole,
    point_at_depth,
    project_port,
    polar_region_moments,
    sphere_outline_port,
    unproject_port,
)

__all__ = [
    "blob_through_port",
    "centre_from_blob_port",
    "centroid_ray_at_depth",
    "on_axis_area",
    "NEWTON_STEP_TOL_MM",
    "NEWTON_MAX_ITER",
    "FD_STEP_MM",
]

#: Newton stops when every coordinate's step is below this, mm (the error after it is far smaller).
NEWTON_STEP_TOL_MM = 1e-8
NEWTON_MAX_ITER = 30
#: Forward-difference step of the forward model's Jacobian, mm (relative error ~1e-7).
FD_STEP_MM = 1e-4


def _moments(K, port, shape, radius, c, n, hint=None):
    """(uv (N, 2), area (N,), hint) of targets at ``c``; ``hint`` (pole, radii) warm-starts a sphere's outline."""
    if shape == "sphere":
        pole, s = sphere_outline_port(K, port, c, radius, n, *(hint or (None, None)))
        uv, area = polar_region_moments(pole, s)
        return uv, area, (pole, s)
    uv, area = curve_region_moments(disc_outline_port(K, port, c, radius, n))
    return uv, area, None


def _check_shape(shape: str) -> None:
    if shape not in ("sphere", "disc"):
        raise ValueError(f"target shape must be 'sphere' or 'disc', got {shape!r}")


def blob_through_port(K: np.ndarray, port: CameraPort, shape: str, radius: float, c_camera: np.ndarray,
                      n: int = OUTLINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and area of targets' silhouettes seen through a port (the forward model).

    Parameters
    ----------
    K : (3, 3) float, px
        The air camera behind the port (ideal pinhole: distortion is handled by the caller).
    port : CameraPort
    shape : {"sphere", "disc"}
        A disc faces the camera (normal along the optical axis).
    radius : float, mm
    c_camera : (N, 3) float, mm, camera frame
        Target centres, wholly beyond the port.
    n : int
        Outline points.

    Returns
    -------
    centroid_uv : (N, 2) float, px
    area_px2 : (N,) float, px²
    """
    _check_shape(shape)
    uv, area, _ = _moments(K, port, shape, float(radius), np.atleast_2d(np.asarray(c_camera, float)), n)
    return uv, area


def _forward_jacobian(K, port, shape, radius, c, n):
    """F = (u, v, sqrt(A)) at ``c`` (N, 3) and dF/dc (N, 3, 3) by forward differences (outline warm-started)."""
    uv, area, hint = _moments(K, port, shape, radius, c, n)
    F = np.column_stack([uv, np.sqrt(area)])
    J = np.empty((len(c), 3, 3))
    for k in range(3):
        ck = c.copy()
        ck[:, k] += FD_STEP_MM
        uv_k, area_k, _ = _moments(K, port, shape, radius, ck, n, hint)
        J[:, :, k] = (np.column_stack([uv_k, np.sqrt(area_k)]) - F) / FD_STEP_MM
    return F, J


def _initial(K, port: CameraPort, shape, radius, uv, area, rounds: int = 3):
    """A start for Newton on the centroid's exact refracted ray: the range from the paraxial in-water
    pinhole, then corrected by the local magnification (the image of two radii across the ray)."""
    K_w, z_virtual = paraxial_pinhole(K, port.flat)
    o, w = unproject_port(K, port, uv)
    lam = radius * np.sqrt(np.pi * K_w[0, 0] * K_w[1, 1] / area + (1.0 if shape == "sphere" else 0.0))
    lam = lam - np.linalg.norm(o - port.R_camera_port[:, 2] * z_virtual, axis=1)  # along the water ray from o
    e1 = np.cross(w, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(w, e1)
    floor = 2.0 * radius
    for _ in range(rounds):
        c = o + w * np.maximum(lam, floor)[:, None]
        d = project_port(K, port, np.concatenate([c + radius * e1, c - radius * e1, c + radius * e2, c - radius * e2]))
        a, b, p, q = np.split(d, 4)
        u, v = 0.5 * (a - b), 0.5 * (p - q)
        est = np.pi * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        # area ~ 1 / range^2 about the ray's start
        lam = np.maximum(lam, floor) * np.sqrt(est / area)
    return o + w * np.maximum(lam, floor)[:, None]


def _depth_floor(port: CameraPort, radius: float) -> float:
    return port.flat.z_water + radius * (1.0 + 1e-6) + 1e-6


def centre_from_blob_port(K: np.ndarray, port: CameraPort, shape: str, radius: float, centroid_uv: np.ndarray,
                          area_px2: np.ndarray, *, n: int = OUTLINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Target centres whose silhouettes through the port have the given centroids and areas (Newton).

    Parameters
    ----------
    K : (3, 3) float, px
        The air camera behind the port (ideal pixels: undistort first).
    port : CameraPort
    shape : {"sphere", "disc"}
    radius : float, mm
    centroid_uv : (N, 2) float, px
    area_px2 : (N,) float, px²
    n : int
        Outline points of the forward model.

    Returns
    -------
    c_camera : (N, 3) float, mm, camera frame
    J : (N, 3, 3) float, mm/px and mm/px²
        ``d c_camera / d(u, v, A)``: the inverse of the forward model's Jacobian at the solution.

    Raises
    ------
    ValueError
        A blob for which Newton does not converge (no target beyond the port gives it).
    """
    _check_shape(shape)
    uv = np.asarray(centroid_uv, dtype=float).reshape(-1, 2)
    area = np.asarray(area_px2, dtype=float).reshape(-1)
    if not (np.all(np.isfinite(uv)) and np.all(area > 0)):
        raise ValueError("centroids and areas must be finite, areas > 0 px²")
    radius = float(radius)
    target = np.column_stack([uv, np.sqrt(area)])
    c = _initial(K, port, shape, radius, uv, area)
    R = port.R_camera_port
    floor = _depth_floor(port, radius)
    dF = np.zeros((len(uv), 3, 3))
    todo = np.arange(len(uv))
    for _ in range(NEWTON_MAX_ITER):
        F, Jc = _forward_jacobian(K, port, shape, radius, c[todo], n)
        dF[todo] = Jc
        step = np.linalg.solve(Jc, (F - target[todo])[:, :, None])[:, :, 0]
        new = c[todo] - step
        for _halve in range(30):  # keep every target beyond the port
            short = new @ R[:, 2] < floor
            if not np.any(short):
                break
            step[short] *= 0.5
            new[short] = c[todo][short] - step[short]
        c[todo] = new
        todo = todo[~(np.abs(step).max(axis=1) <= NEWTON_STEP_TOL_MM)]
        if len(todo) == 0:
            break
    else:
        raise ValueError(f"{len(todo)} blob(s) match no target beyond the port (Newton did not converge), "
                         f"first at index {int(todo[0])}")
    J = np.linalg.inv(dF)
    J[:, :, 2] /= 2.0 * np.sqrt(area)[:, None]  # d sqrt(A) / dA
    return c, J


def centroid_ray_at_depth(K: np.ndarray, port: CameraPort, centroid_uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Points at camera-frame depth ``z`` on the centroids' exact refracted rays (the area law behind a port).

    Parameters
    ----------
    K : (3, 3) float, px
    port : CameraPort
    centroid_uv : (N, 2) float, px
    z : (N,) float, mm

    Returns
    -------
    p_camera : (N, 3) float, mm
    """
    o, w = unproject_port(K, port, np.asarray(centroid_uv, float).reshape(-1, 2))
    return point_at_depth(o, w, z)


def on_axis_area(K: np.ndarray, port: CameraPort, shape: str, radius: float, z0: float) -> float:
    """Area (px²) of the target's silhouette through the port on the optical axis at depth ``z0`` mm."""
    return float(blob_through_port(K, port, shape, radius, np.array([[0.0, 0.0, float(z0)]]))[1][0])
