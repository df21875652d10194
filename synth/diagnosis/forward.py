"""The measurement-level simulator of a rig: where the target's blob should be, frame by frame.

The encoder readings place the target (forward kinematics, at the base the
robot stands on), the camera fixed to that base images it: the sphere's (or
facing disc's) exact silhouette through the camera's pinhole, then through
its lens distortion and its flat port when it has them. Each frame's session
is self-contained (camera and robot share the base), so the prediction needs
no ``T_planned_actual``.

:class:`RigModel` is the rig as the simulator sees it: the manifest's nominal
model, or the nominal model with unmodelled effects applied through their
stage hooks (:mod:`synth.effects`: ``camera``, ``robot_rows``,
``encoder_bias``, ``target_radius``). :func:`predict_blobs` gives the blob
centroids and areas that an ideal extraction would measure.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cameras.distortion import distort_pixels, is_ideal
from cameras.pinhole import unproject
from cameras.refraction import project_port
from cameras.silhouette import disc_ellipse, sphere_ellipse
from cameras.transforms import apply_T, invert_T
from pipeline.robot import robot_from_dataset
from pipeline.robot.kinematics import DHRobot, DHRow
from synth.effects import TrueCamera

__all__ = ["RigModel", "Prediction", "predict_blobs", "project_targets", "BOUNDARY_POINTS"]

#: Points on the silhouette's boundary when it is mapped through distortion or a port.
BOUNDARY_POINTS = 96


@dataclass(frozen=True, eq=False)
class RigModel:
    """A rig as the measurement-level simulator sees it.

    Attributes
    ----------
    camera : TrueCamera
        ``K`` (px), ``dist`` (OpenCV), ``T_base_camera`` (mm), ``port`` (a
        ``FlatPort`` or ``CameraPort``, or None).
    robot : DHRobot or URDFRobot
    encoder_bias : (n,) float, rad
        Reading minus true joint angle.
    shape : {"sphere", "disc"}
    radius : float, mm
    effects : tuple of Effect
        What was applied to the nominal model to get this one.
    """

    camera: TrueCamera
    robot: object
    encoder_bias: np.ndarray
    shape: str
    radius: float
    effects: tuple = ()

    @classmethod
    def nominal(cls, ds) -> "RigModel":
        """The manifest's model of a loaded :class:`pipeline.io.dataset.Dataset`."""
        cam = ds.camera
        dist = np.zeros(5) if is_ideal(cam.dist) else np.asarray(cam.dist, float)
        robot = robot_from_dataset(ds)
        true = TrueCamera(K=np.asarray(cam.K, float), dist=dist, T_base_camera=np.asarray(cam.T_base_camera, float),
                          port=cam.port)
        return cls(true, robot, np.zeros(robot.n_joints), ds.target.shape, float(ds.target.radius))

    def with_effects(self, effects) -> "RigModel":
        """This model with effects applied in order (each through its stage hooks)."""
        cam, robot, bias, radius = self.camera, self.robot, self.encoder_bias.copy(), self.radius
        for e in effects:
            cam = e.camera(cam)
            radius = e.target_radius(radius)
            bias = bias + e.encoder_bias(len(bias))
            if isinstance(robot, DHRobot):
                rows = [{"a": r.a, "alpha": r.alpha, "d": r.d, "offset": r.offset} for r in robot.rows]
                new = e.robot_rows(rows)
                if new != rows:
                    robot = dataclasses.replace(robot, rows=tuple(DHRow(**r) for r in new))
        return RigModel(cam, robot, bias, self.shape, radius, tuple(self.effects) + tuple(effects))

    def supports(self, effect_cls) -> bool:
        """Whether an effect class can act on this rig (DH lengths need a DH robot)."""
        return not (effect_cls.stage == "robot" and "robot_rows" in effect_cls.__dict__
                    and not isinstance(self.robot, DHRobot))


@dataclass(frozen=True, eq=False)
class Prediction:
    """What the simulator says the extraction should measure.

    Attributes
    ----------
    centroid_uv : (N, 2) float, px
    area_px2 : (N,) float, px²
    p_camera : (N, 3) float, mm, the true camera frame
        The target centres.
    p_base : (N, 3) float, mm, base frame
    """

    centroid_uv: np.ndarray
    area_px2: np.ndarray
    p_camera: np.ndarray
    p_base: np.ndarray


def _polygon(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (N, 2) and areas (N,) of closed polygons (N, M, 2) (shoelace)."""
    x, y = uv[..., 0], uv[..., 1]
    x1, y1 = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    cross = x * y1 - x1 * y
    a = 0.5 * cross.sum(-1)
    cx = ((x + x1) * cross).sum(-1) / (6 * a)
    cy = ((y + y1) * cross).sum(-1) / (6 * a)
    return np.stack([cx, cy], -1), np.abs(a)


def predict_blobs(rig: RigModel, Q: np.ndarray) -> Prediction:
    """The blob each frame's joint readings predict.

    Parameters
    ----------
    rig : RigModel
    Q : (N, n) float, rad
        Encoder readings (the model's ``encoder_bias`` is taken off).

    Returns
    -------
    Prediction

    Notes
    -----
    Without distortion or port the silhouette is the exact conic
    (:mod:`cameras.silhouette`). With them its boundary
    (:data:`BOUNDARY_POINTS` points) is mapped: through a port, each boundary
    pixel's pinhole ray is taken to the target centre's depth plane and
    projected through the port (:func:`cameras.refraction.project_flat_port`),
    exact for a flat disc and to first order in the sphere's depth extent;
    then through the distortion (:func:`cameras.distortion.distort_pixels`).
    The polygon's area is corrected for the chord's shortfall (a regular
    ``M``-gon inscribed in an ellipse has ``M sin(2 pi / M) / (2 pi)`` of its area).
    """
    Q = np.atleast_2d(np.asarray(Q, float))
    return project_targets(rig, rig.robot.fk_points(Q - rig.encoder_bias))


def project_targets(rig: RigModel, p_base: np.ndarray) -> Prediction:
    """The blobs of targets at known centres (:func:`predict_blobs` without the robot).

    Parameters
    ----------
    rig : RigModel
    p_base : (N, 3) float, mm, base frame

    Returns
    -------
    Prediction
    """
    p_base = np.atleast_2d(np.asarray(p_base, float))
    cam = rig.camera
    p_camera = apply_T(invert_T(cam.T_base_camera), p_base)
    ell = (sphere_ellipse if rig.shape == "sphere" else disc_ellipse)(cam.K, p_camera, rig.radius)
    if cam.port is None and is_ideal(cam.dist):
        return Prediction(ell.centre_uv, ell.area, p_camera, p_base)
    M = BOUNDARY_POINTS
    b = ell.boundary_points(M)  # (N, M, 2)
    n = len(b)
    flat = b.reshape(-1, 2)
    if cam.port is not None:
        z = np.repeat(p_camera[:, 2], M)
        flat = project_port(cam.K, cam.port, unproject(cam.K, flat, z))
    if not is_ideal(cam.dist):
        flat = distort_pixels(cam.K, cam.dist, flat)
    uv, area = _polygon(flat.reshape(n, M, 2))
    area = area * (2 * np.pi) / (M * np.sin(2 * np.pi / M))
    return Prediction(uv, area, p_camera, p_base)
