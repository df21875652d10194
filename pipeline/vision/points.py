"""Stage 3 (camera): 3-D target centres with covariances from the blobs.

Camera (paper section 3.2, and beyond it)
    The blob's centroid is undistorted with the manifest's ``dist``; its area
    is corrected by the local area scale of the undistortion. The depth then
    comes from one of two models:

    ``"area-law"``
        the paper's eq 17, ``z = z0 sqrt(A0 / A)``, with the centroid
        back-projected to that depth (eqs 9-15). Exact for a disc facing the
        camera; for a sphere it is biased off-axis, because the image of a
        sphere is an ellipse whose area grows with the field angle (and
        whose centre is not the projection of the sphere's centre).
    ``"silhouette"`` (the default)
        the exact model of :mod:`cameras.silhouette`: the sphere (or facing
        disc) whose silhouette has this centre and area. No off-axis bias.

    Behind a flat refractive port (``camera.port``; :class:`CameraModel`'s
    ``port``) neither model is a pinhole's: ``"silhouette"`` inverts the
    exact forward model of the target's silhouette through the port by Newton
    (:mod:`pipeline.vision.refractive`: the outline ray-traced, since it is no
    conic), ``"area-law"`` puts the centre at the law's depth on the
    centroid's exact refracted ray.

    Each point carries a 3x3 covariance propagated from the centroid's
    one-sigma (``pixel_std``, px, lateral) and the area's one-sigma (px², the
    depth): ``Sigma = J diag(s_u², s_v², s_A²) J^T`` with ``J = d p / d(u, v, A)``
    (central differences through the whole chain, undistortion included).
    Depth is far noisier than x, y, and the estimators see it.

:func:`measure_camera_points` is the stage: a :class:`pipeline.vision.targets.Blobs`
record in, a :class:`CameraPoints` record out (per frame: the point in the base
frame with its covariance, and the centroid, area and camera-frame point it
came from). The encoders' points are :mod:`pipeline.robot.encoders`.

Everything here is pure: arrays in, arrays out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cameras.distortion import is_ideal, undistort_pixels
from cameras.refraction import CameraPort
from cameras.silhouette import (
    area_law_constant,
    area_law_depth,
    disc_from_ellipse,
    sphere_from_ellipse,
)
from cameras.transforms import apply_T, invert_T
from pipeline.vision.refractive import centre_from_blob_port, centroid_ray_at_depth, on_axis_area

__all__ = [
    "DEPTH_MODELS",
    "CameraModel",
    "CameraPoints",
    "camera_points",
    "measure_camera_points",
    "calibrate_depth_scale",
    "self_calibrate_area_law",
    "self_calibrate_radius",
    "default_area_std",
    "FD_STEP_PX",
]

DEPTH_MODELS = ("silhouette", "area-law")

#: Relative floor of the area's one-sigma (0.5 %).
AREA_STD_REL_FLOOR = 0.005

#: Central-difference step for the covariance Jacobian: px for u, v, and the
#: same relative step (of sqrt(A)) for the area.
FD_STEP_PX = 1e-3


@dataclass(frozen=True)
class CameraModel:
    """What turns a blob into a 3-D point.

    Attributes
    ----------
    K : (3, 3) float, px
    dist : (k,) float or None
        OpenCV distortion coefficients.
    T_base_camera : (4, 4) float
    shape : {"sphere", "disc"}
    radius : float, mm
    A0, z0 : float
        Area-law constant: area ``A0`` (px²) at depth ``z0`` (mm).
    port : cameras.refraction.CameraPort or None
        A flat refractive port in front of the lens (``camera.port``); then
        ``K``, ``dist`` and ``T_base_camera`` are the air camera's behind it and
        every blob is back-projected through the port
        (:mod:`pipeline.vision.refractive`). None: air, the pinhole model.
    """

    K: np.ndarray
    dist: np.ndarray | None
    T_base_camera: np.ndarray
    shape: str
    radius: float
    A0: float
    z0: float
    port: CameraPort | None = None

    @classmethod
    def from_dataset(cls, ds, *, A0: float | None = None, z0: float | None = None) -> "CameraModel":
        """From a loaded :class:`pipeline.io.dataset.Dataset`; the area law from the
        manifest, or derived from the radius and K (at z0 = 1000 mm) when absent
        (behind a port: the on-axis silhouette through it)."""
        law = ds.target.area_law
        port = getattr(ds.camera, "port", None)
        if A0 is None:
            if law is not None:
                A0, z0 = float(law.A0), float(law.z0)
            else:
                z0 = 1000.0 if z0 is None else float(z0)
                if port is None:
                    A0 = float(area_law_constant(ds.camera.K, ds.target.shape, ds.target.radius, z0))
                else:
                    A0 = on_axis_area(ds.camera.K, port, ds.target.shape, float(ds.target.radius), z0)
        return cls(
            K=np.asarray(ds.camera.K, float),
            dist=None if is_ideal(ds.camera.dist) else np.asarray(ds.camera.dist, float),
            T_base_camera=np.asarray(ds.camera.T_base_camera, float),
            shape=ds.target.shape,
            radius=float(ds.target.radius),
            A0=float(A0),
            z0=float(z0),
            port=port,
        )


def _undistort(model: CameraModel, uv: np.ndarray, area: np.ndarray):
    """Ideal-pinhole centroid and area (the area scaled by the local Jacobian of the undistortion)."""
    if model.dist is None:
        return uv, area
    h = 0.5
    base = undistort_pixels(model.K, model.dist, uv)
    du = undistort_pixels(model.K, model.dist, uv + [h, 0.0]) - undistort_pixels(model.K, model.dist, uv - [h, 0.0])
    dv = undistort_pixels(model.K, model.dist, uv + [0.0, h]) - undistort_pixels(model.K, model.dist, uv - [0.0, h])
    det = np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]) / (2 * h) ** 2
    return base, area * det


def _p_camera(model: CameraModel, uv: np.ndarray, area: np.ndarray, depth: str) -> np.ndarray:
    uv_i, area_i = _undistort(model, uv, area)
    if model.port is not None:
        if depth == "silhouette":
            return centre_from_blob_port(model.K, model.port, model.shape, model.radius, uv_i, area_i)[0]
        return centroid_ray_at_depth(model.K, model.port, uv_i, area_law_depth(area_i, model.A0, model.z0))
    if depth == "silhouette":
        if model.shape == "sphere":
            return sphere_from_ellipse(model.K, uv_i, area_i, model.radius)
        return disc_from_ellipse(model.K, uv_i, area_i, model.radius)
    z = area_law_depth(area_i, model.A0, model.z0)
    m = np.linalg.solve(model.K, np.column_stack([uv_i, np.ones(len(uv_i))]).T).T
    return m * (z / m[:, 2])[:, None]


def _port_silhouette(model: CameraModel, uv: np.ndarray, area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres through the port and ``d p_camera / d(u, v, A)``: the inverse's Jacobian (the implicit-function
    theorem on the forward model), chained with the undistortion's (central differences, as the pinhole path)."""
    uv_i, area_i = _undistort(model, uv, area)
    p_cam, J = centre_from_blob_port(model.K, model.port, model.shape, model.radius, uv_i, area_i)
    if model.dist is None:
        return p_cam, J
    D = np.zeros((len(uv), 3, 3))  # d(u_i, v_i, A_i) / d(u, v, A)
    for k in range(2):
        d = np.zeros((len(uv), 2))
        d[:, k] = FD_STEP_PX
        (up, Ap), (um, Am) = _undistort(model, uv + d, area), _undistort(model, uv - d, area)
        D[:, :2, k] = (up - um) / (2 * FD_STEP_PX)
        D[:, 2, k] = (Ap - Am) / (2 * FD_STEP_PX)
    D[:, 2, 2] = area_i / area  # the undistorted area is the area times the local scale
    return p_cam, J @ D


def default_area_std(area_px2: np.ndarray, noise_std: float | np.ndarray | None = None,
                     plateau: float | np.ndarray | None = None, edge_width_px: float | np.ndarray = 1.0) -> np.ndarray:
    """One-sigma of a blob's area, px², when nothing better is known.

    The area of a blob measured by partial-pixel coverage sums the band of
    edge pixels (perimeter ``P = 2 sqrt(pi A)`` times the edge width ``w``);
    each carries the image noise over the plateau height, so
    ``s_A = sqrt(P w) * noise_std / plateau``. A floor of
    :data:`AREA_STD_REL_FLOOR` of the area covers threshold, shading and
    quantisation effects that the noise term does not see. Without the blob's
    noise and plateau, the floor alone is used. The centroid's ``pixel_std``
    is not used: the dataset format defines it as the centroid's one-sigma,
    which a rigid displacement of the target (no area change) also gives.
    """
    area = np.asarray(area_px2, dtype=float)
    floor = AREA_STD_REL_FLOOR * area
    if noise_std is None or plateau is None:
        return floor
    P = 2.0 * np.sqrt(np.pi * area)
    s = np.sqrt(P * np.maximum(np.asarray(edge_width_px, float), 1.0)) * np.asarray(noise_std, float) / np.maximum(
        np.asarray(plateau, float), 1e-12)
    return np.sqrt(s**2 + floor**2)


def camera_points(
    model: CameraModel,
    centroid_uv: np.ndarray,
    area_px2: np.ndarray,
    *,
    pixel_std: float | np.ndarray = 0.5,
    area_std_px2: float | np.ndarray | None = None,
    depth: str = "silhouette",
    components: bool = False,
):
    """Target centres in the base frame from blob centroids and areas.

    Parameters
    ----------
    model : CameraModel
    centroid_uv : (N, 2) float, px (as measured, distorted)
    area_px2 : (N,) float, px²
    pixel_std : float or (N,) float, px
        One-sigma of each centroid coordinate.
    area_std_px2 : float or (N,) float, px², optional
        One-sigma of each area; default :func:`default_area_std`.
    depth : {"silhouette", "area-law"}

    components : bool
        Also return the lateral (centroid) and depth (area) parts of the covariance.

    Returns
    -------
    p_base : (N, 3) float, mm, base frame (the base the camera is fixed to)
    cov_base : (N, 3, 3) float, mm²
    cov_lateral, cov_area : (N, 3, 3) float, mm², only with ``components=True``
        ``cov_base == cov_lateral + cov_area``.
    """
    if depth not in DEPTH_MODELS:
        raise ValueError(f"depth model must be one of {DEPTH_MODELS}, got {depth!r}")
    uv = np.asarray(centroid_uv, dtype=float).reshape(-1, 2)
    area = np.asarray(area_px2, dtype=float).reshape(-1)
    n = len(uv)
    if len(area) != n:
        raise ValueError(f"{n} centroids but {len(area)} areas")
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(area)) and np.all(area > 0)):
        raise ValueError("centroids and areas must be finite, areas > 0 px²")
    s_uv = np.broadcast_to(np.asarray(pixel_std, float), (n,))
    s_A = default_area_std(area) if area_std_px2 is None else np.broadcast_to(np.asarray(area_std_px2, float), (n,))
    if model.port is not None and depth == "silhouette":
        p_cam, J = _port_silhouette(model, uv, area)
    else:
        p_cam = _p_camera(model, uv, area, depth)
        # Jacobian d p_camera / d(u, v, A) by central differences
        J = np.empty((n, 3, 3))
        steps = [FD_STEP_PX, FD_STEP_PX]
        for k in range(3):
            if k < 2:
                d = np.zeros((n, 2))
                d[:, k] = steps[k]
                plus = _p_camera(model, uv + d, area, depth)
                minus = _p_camera(model, uv - d, area, depth)
                J[:, :, k] = (plus - minus) / (2 * steps[k])
            else:
                hA = FD_STEP_PX * 2.0 * np.sqrt(np.pi * area)
                plus = _p_camera(model, uv, area + hA, depth)
                minus = _p_camera(model, uv, area - hA, depth)
                J[:, :, k] = (plus - minus) / (2 * hA)[:, None]
    Jl, Ja = J[:, :, :2], J[:, :, 2:]
    cov_lat = (Jl * (s_uv**2)[:, None, None]) @ np.transpose(Jl, (0, 2, 1))
    cov_area = (Ja * (s_A**2)[:, None, None]) @ np.transpose(Ja, (0, 2, 1))
    R = model.T_base_camera[:3, :3]
    p_base = apply_T(model.T_base_camera, p_cam)
    cov_lat = R @ cov_lat @ R.T
    cov_area = R @ cov_area @ R.T
    if components:
        return p_base, cov_lat + cov_area, cov_lat, cov_area
    return p_base, cov_lat + cov_area


def self_calibrate_area_law(
    model: CameraModel, area_px2: np.ndarray, p_base_encoders: np.ndarray, *, z0: float | None = None
) -> tuple[float, float, float]:
    """Fit the area-law constant from frames seen by both sensors.

    With the depths ``z_i`` of the encoder points in the camera frame, the law
    ``A_i = A0 (z0 / z_i)^2`` is linear in ``A0``: least squares in the
    relative residual gives ``A0 = z0^-2 * mean(A_i z_i^2)``-like weighting
    (exactly: minimise sum((A_i z_i^2 / z0^2 - A0) / A0)^2).

    Parameters
    ----------
    model : CameraModel
    area_px2 : (N,) float, px²
    p_base_encoders : (N, 3) float, mm
    z0 : float, mm, optional
        Reference depth; default the median depth.

    Returns
    -------
    A0 : float, px²
    z0 : float, mm
    rel_rms : float
        RMS relative misfit of the law over the frames (how well it holds).
    """
    area = np.asarray(area_px2, float)
    if len(area) < 2:
        raise ValueError("self-calibrating the area law needs at least 2 frames seen by both sensors")
    p_cam = apply_T(invert_T(model.T_base_camera), np.asarray(p_base_encoders, float))
    z = p_cam[:, 2]
    if np.any(z <= 0):
        raise ValueError("an encoder point lies behind the camera: check T_base_camera")
    z0 = float(np.median(z)) if z0 is None else float(z0)
    k = area * z**2 / z0**2
    A0 = float(np.mean(k))
    return A0, z0, float(np.sqrt(np.mean((k / A0 - 1.0) ** 2)))


def self_calibrate_radius(
    model: CameraModel, centroid_uv: np.ndarray, area_px2: np.ndarray, p_base_encoders: np.ndarray
) -> tuple[float, float]:
    """Fit the target's effective radius for the silhouette depth model from encoder points.

    The exact sphere (and facing-disc) model puts the centre at a distance
    proportional to the radius for a given image (centre and area), so an
    area biased by the target's look (shading, blur, threshold) is a scale
    error of the depth. With the encoder depths ``z_enc`` of frames seen by
    both sensors, ``z_enc ~ s * z_cam`` in the least-squares sense, and the
    effective radius is ``s * radius``.

    Parameters
    ----------
    model : CameraModel
    centroid_uv : (N, 2) float, px
    area_px2 : (N,) float, px²
    p_base_encoders : (N, 3) float, mm

    Returns
    -------
    radius_mm : float
        The effective radius.
    rel_rms : float
        RMS relative misfit of the depths after the fit.
    """
    uv = np.asarray(centroid_uv, float).reshape(-1, 2)
    if len(uv) < 2:
        raise ValueError("self-calibrating the target radius needs at least 2 frames seen by both sensors")
    p_cam = _p_camera(model, uv, np.asarray(area_px2, float).reshape(-1), "silhouette")
    z_enc = apply_T(invert_T(model.T_base_camera), np.asarray(p_base_encoders, float))[:, 2]
    if np.any(z_enc <= 0):
        raise ValueError("an encoder point lies behind the camera: check T_base_camera")
    z_cam = p_cam[:, 2]
    s = float(z_enc @ z_cam / (z_cam @ z_cam))
    return s * model.radius, float(np.sqrt(np.mean((s * z_cam / z_enc - 1.0) ** 2)))


# --------------------------------------------------------------------------- the stage


@dataclass(frozen=True, eq=False)
class CameraPoints:
    """The record of the camera-points stage: one entry a frame whose target was measured.

    Attributes
    ----------
    frames : (N,) int
        Frame indices (manifest ``frames[]``), in manifest order.
    centroid_uv : (N, 2) float, px
        The blob centroids the points came from, as measured (distorted).
    area_px2 : (N,) float, px²
        The blob areas.
    area_std_px2 : (N,) float, px²
        One-sigma of each area (:func:`default_area_std` from the blob's quality).
    pixel_std : float, px
        One-sigma of each centroid coordinate.
    p_camera : (N, 3) float, mm, camera frame
        Target centres; ``p_camera[:, 2]`` is the depth along the optical axis.
    p_base : (N, 3) float, mm, base frame (the base the camera is fixed to)
    cov_base : (N, 3, 3) float, mm²
        ``cov_lateral + cov_area``.
    cov_lateral, cov_area : (N, 3, 3) float, mm²
        The centroid's and the area's parts of the covariance.
    depth_model : str
        ``"silhouette"`` or ``"area-law"``.
    model : CameraModel
        The camera model used (after any self-calibration).
    rejected : tuple of (int, str)
        ``(frame, reason)`` of the blobs that gave no 3-D point.
    """

    frames: np.ndarray
    centroid_uv: np.ndarray
    area_px2: np.ndarray
    area_std_px2: np.ndarray
    pixel_std: float
    p_camera: np.ndarray
    p_base: np.ndarray
    cov_base: np.ndarray
    cov_lateral: np.ndarray
    cov_area: np.ndarray
    depth_model: str
    model: CameraModel
    rejected: tuple = ()

    sensor = "camera"

    def __len__(self) -> int:
        return len(self.frames)

    def by_frame(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """``{frame: (p_base (3,), cov_base (3, 3))}``."""
        return {int(i): (self.p_base[k], self.cov_base[k]) for k, i in enumerate(self.frames)}


def _area_std(targets) -> np.ndarray:
    """:func:`default_area_std` of the accepted blobs of a :class:`pipeline.vision.targets.FrameTargets`
    (from its columns), (N,) px²."""
    with np.errstate(invalid="ignore"):  # a broken (negative) area is refused by camera_points itself
        return default_area_std(targets.area_px2, targets.column("quality.noise_std"),
                                targets.column("quality.plateau"), targets.column("quality.edge_width_px"))


def measure_camera_points(model: CameraModel, blobs, *, pixel_std: float, depth: str = "silhouette") -> CameraPoints:
    """3-D target centres with covariances from every accepted blob.

    Parameters
    ----------
    model : CameraModel
    blobs : pipeline.vision.targets.Blobs
    pixel_std : float, px
        One-sigma of each centroid coordinate (floored at 1e-3 px).
    depth : {"silhouette", "area-law"}

    Returns
    -------
    CameraPoints
        A blob that yields no point (for example a depth behind the camera)
        is refused alone, with its reason in ``rejected``.
    """
    if depth not in DEPTH_MODELS:
        raise ValueError(f"depth model must be one of {DEPTH_MODELS}, got {depth!r}")
    s_px = max(float(pixel_std), 1e-3)
    # the accepted blobs' numbers by column (no per-frame objects: a long folder's records stay small)
    cols = blobs.targets
    frames_ok, uv_all, A_all = cols.frames_ok, cols.centroid_uv, cols.area_px2
    sA_all = _area_std(cols)
    keep, rejected, whole = [], [], None
    if len(frames_ok):
        try:
            whole = camera_points(model, uv_all, A_all, pixel_std=s_px, area_std_px2=sA_all, depth=depth,
                                  components=True)
            keep = list(range(len(frames_ok)))
        except ValueError:  # find the blobs that fail and refuse those alone
            for k, t in enumerate(blobs.accepted):
                try:
                    camera_points(model, uv_all[k:k + 1], A_all[k:k + 1], pixel_std=s_px,
                                  area_std_px2=sA_all[k:k + 1], depth=depth)
                    keep.append(k)
                except ValueError as exc:
                    rejected.append((t.frame, f"{t.image}: frames[{t.frame}]: no 3-D point from the blob: {exc}"))
    n = len(keep)
    uv = uv_all[keep] if n else np.zeros((0, 2))
    A = A_all[keep] if n else np.zeros(0)
    s_A = sA_all[keep] if n else np.zeros(0)
    if whole is not None:  # every blob gave a point: the first computation stands
        p, C, C_lat, C_area = whole
    elif n:
        p, C, C_lat, C_area = camera_points(model, uv, A, pixel_std=s_px, area_std_px2=s_A, depth=depth, components=True)
    else:
        p, C_lat, C_area = np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3, 3))
        C = C_lat
    return CameraPoints(
        frames=np.asarray(frames_ok[keep], dtype=int) if n else np.zeros(0, dtype=int), centroid_uv=uv,
        area_px2=A, area_std_px2=s_A,
        pixel_std=s_px, p_camera=apply_T(invert_T(model.T_base_camera), p), p_base=p, cov_base=C,
        cov_lateral=C_lat, cov_area=C_area, depth_model=depth, model=model, rejected=tuple(rejected),
    )


def calibrate_depth_scale(model: CameraModel, blobs, encoder_points, planned_frames, depth: str) -> tuple[CameraModel, dict]:
    """Calibrate the camera's depth scale on frames seen by both sensors.

    The area-law constant ``A0`` for ``depth="area-law"`` (:func:`self_calibrate_area_law`),
    the target's effective radius for ``depth="silhouette"`` (:func:`self_calibrate_radius`).

    Parameters
    ----------
    model : CameraModel
    blobs : pipeline.vision.targets.Blobs
    encoder_points : pipeline.robot.encoders.EncoderPoints
    planned_frames : iterable of int
        The frames that may be used (the planned session's).
    depth : {"silhouette", "area-law"}

    Returns
    -------
    model : CameraModel
        With the calibrated constant.
    area_law : dict
        What was calibrated and from how many frames: the entries that update
        ``result.json``'s ``area_law``.

    Raises
    ------
    ValueError
        Fewer than 2 usable frames.
    """
    bl, enc = blobs.by_frame(), encoder_points.by_frame()
    both = [i for i in planned_frames if i in bl and i in enc]
    if len(both) < 2:
        raise ValueError("--self-calibrate needs at least 2 planned frames with both a usable image and joints")
    uv = np.array([bl[i].centroid_uv for i in both])
    A = np.array([bl[i].area_px2 for i in both])
    p = np.array([enc[i][0] for i in both])
    src = f"self-calibrated from {len(both)} planned frames"
    if depth == "area-law":
        A0, z0, rel = self_calibrate_area_law(model, A, p)
        return dataclasses.replace(model, A0=A0, z0=z0), {"A0": A0, "z0": z0, "source": src, "rel_rms": rel}
    radius, rel = self_calibrate_radius(model, uv, A, p)
    info = {"target_radius_mm": radius, "nominal_radius_mm": model.radius,
            "radius_source": f"{src} (rel. rms {rel:.2g})"}
    return dataclasses.replace(model, radius=radius), info
