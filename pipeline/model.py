"""A model correction: what a run should believe about the rig instead of the manifest.

``basecal diagnose`` names the unmodelled effects of a rig and fits their
parameters; ``basecal run --model FILE`` then estimates with them. The
application layer turns an effects file into a :class:`ModelCorrection`
(``synth.model_from_effects``: through the effects' own stage hooks, the
same physics the generator renders and the diagnosis simulates); this module
holds the record and applies it to a loaded dataset (pure data, no synth).

Every field is the *corrected value*, or None to keep the manifest's:

=================  ==================================================================
``K``              the camera matrix (px); behind a port, the air camera's
``dist``           OpenCV distortion coefficients
``port``           a flat port in front of the lens (``camera.port``)
``T_base_camera``  the camera's pose in the base frame (tilt, misalignment, or the
                   air camera's centre behind a port)
``target_radius``  mm
``encoder_bias``   reading minus true joint angle, rad a joint: taken off every reading
``dh``             the DH rows ``{"a", "alpha", "d", "offset"}`` (mm, rad)
=================  ==================================================================

:func:`apply_model` returns the dataset as corrected; the stages then run on
it unchanged (``CameraModel.from_dataset``, ``robot_from_dataset``,
``measure_encoder_points``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cameras.refraction import CameraPort
from pipeline.io.dataset import Dataset, port_json

__all__ = ["ModelCorrection", "apply_model", "model_json"]


@dataclass(frozen=True, eq=False)
class ModelCorrection:
    """Corrected rig parameters (None: the manifest's) and where they came from.

    Attributes
    ----------
    K : (3, 3) float or None, px
    dist : (k,) float or None
    port : cameras.refraction.CameraPort or None
    T_base_camera : (4, 4) float or None
    target_radius : float or None, mm
    encoder_bias : (n,) float or None, rad
        Reading minus true joint angle.
    dh : tuple of dict or None
    source : str
        What the correction was made from (an effects file's path).
    effects : tuple of dict
        The effects applied, ``{"effect": NAME, "params": {...}, "stage": ...}``.
    not_applicable : tuple of (str, str)
        ``(effect, reason)`` of effects that do not change estimation.
    """

    K: np.ndarray | None = None
    dist: np.ndarray | None = None
    port: CameraPort | None = None
    T_base_camera: np.ndarray | None = None
    target_radius: float | None = None
    encoder_bias: np.ndarray | None = None
    dh: tuple | None = None
    source: str = ""
    effects: tuple = ()
    not_applicable: tuple = ()

    def __post_init__(self) -> None:
        for name, shape in (("K", (3, 3)), ("T_base_camera", (4, 4))):
            v = getattr(self, name)
            if v is not None:
                v = np.array(v, dtype=float)
                if v.shape != shape:
                    raise ValueError(f"ModelCorrection.{name} must have shape {shape}, got {v.shape}")
                object.__setattr__(self, name, v)
        for name in ("dist", "encoder_bias"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, np.array(v, dtype=float).reshape(-1))
        if self.target_radius is not None and not float(self.target_radius) > 0:
            raise ValueError(f"ModelCorrection.target_radius must be > 0 mm, got {self.target_radius}")
        if self.dh is not None:
            object.__setattr__(self, "dh", tuple(dict(r) for r in self.dh))

    @property
    def changes(self) -> tuple[str, ...]:
        """The fields that replace the manifest's."""
        return tuple(f for f in ("K", "dist", "port", "T_base_camera", "target_radius", "encoder_bias", "dh")
                     if getattr(self, f) is not None)


def apply_model(ds: Dataset, model: ModelCorrection | None) -> Dataset:
    """The dataset as the correction says the rig is (the folder is not touched).

    Parameters
    ----------
    ds : pipeline.io.dataset.Dataset
    model : ModelCorrection or None
        None: ``ds`` itself.

    Returns
    -------
    Dataset
        Camera, target and robot replaced where the correction gives them;
        every frame's joint readings less ``encoder_bias``. When the camera
        matrix, the port or the target radius changes, the manifest's
        ``target.area_law`` (a statement about the nominal model) is dropped,
        so that the law is derived from the corrected model.

    Raises
    ------
    ValueError
        An ``encoder_bias`` or ``dh`` whose length is not the robot's joint count,
        or ``dh`` for a robot described by a URDF.
    """
    if model is None:
        return ds
    cam = ds.camera
    camera = dataclasses.replace(
        cam,
        K=cam.K if model.K is None else model.K,
        dist=cam.dist if model.dist is None else model.dist,
        T_base_camera=cam.T_base_camera if model.T_base_camera is None else model.T_base_camera,
        port=cam.port if model.port is None else model.port,
    )
    target = ds.target
    if model.target_radius is not None:
        target = dataclasses.replace(target, radius=float(model.target_radius))
    if target.area_law is not None and (model.K is not None or model.port is not None or model.target_radius is not None):
        target = dataclasses.replace(target, area_law=None)
    robot = ds.robot
    if model.dh is not None:
        if robot.dh is None:
            raise ValueError("the model corrects DH rows but the dataset's robot is a URDF")
        if len(model.dh) != len(robot.dh):
            raise ValueError(f"the model has {len(model.dh)} DH rows, the robot {len(robot.dh)}")
        robot = dataclasses.replace(robot, dh=[{**old, **{k: float(v) for k, v in new.items()}}
                                               for old, new in zip(robot.dh, model.dh)])
    frames = ds.frames
    if model.encoder_bias is not None:
        bias = model.encoder_bias
        frames = []
        for f in ds.frames:
            if f.joints is not None and len(f.joints) != len(bias):
                raise ValueError(f"the model's encoder bias has {len(bias)} joints, frames[{f.index}] has {len(f.joints)}")
            frames.append(f if f.joints is None else dataclasses.replace(f, joints=np.asarray(f.joints) - bias))
    return dataclasses.replace(ds, camera=camera, target=target, robot=robot, frames=tuple(frames))


def model_json(model: ModelCorrection | None) -> dict | None:
    """``result.json``'s ``model``: where the correction came from and every value it replaced."""
    if model is None:
        return None
    values = {}
    for name in model.changes:
        v = getattr(model, name)
        if name == "port":
            values[name] = port_json(v)
        elif name == "dh":
            values[name] = [dict(r) for r in v]
        elif isinstance(v, np.ndarray):
            values[name] = v.tolist()
        else:
            values[name] = float(v)
    return {"source": model.source, "effects": [dict(e) for e in model.effects], "applied": values,
            "not_applicable": [{"effect": e, "reason": r} for e, r in model.not_applicable]}
