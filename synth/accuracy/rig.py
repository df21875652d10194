"""The simulated rig of the accuracy sweeps, and the figures a sweep varies on it.

A :class:`Rig` is everything a Monte-Carlo trial needs: camera, target, robot,
grid, the true displacement, the joints that reach the grid from both bases and
the noise figures. :func:`preset_rig` builds one from a preset
(:data:`PRESETS`), :func:`rig_from_dataset` from a recorded dataset (its
geometry, its noise as ``basecal run`` estimates it), :func:`rig_at` changes one
sweepable figure (:data:`SWEEP_PARAMS`: noise, grid size, displacement) and
re-solves the joints where the geometry changed. :mod:`synth.accuracy.montecarlo`
draws and scores trials on rigs (and re-exports these names).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cameras.silhouette import area_law_constant
from cameras.transforms import exp_se3, invert_T, log_se3, make_T, vec6_from_T
from pipeline import defaults
from pipeline.estimation.estimators import estimate_weighted
from pipeline.io.dataset import DatasetWarning, load_dataset
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import encoder_points
from pipeline.robot.kinematics import IKError, ik, zebra_zero_like
from pipeline.run import run_pipeline
from pipeline.vision.points import AREA_STD_REL_FLOOR, CameraModel

__all__ = ["SWEEP_PARAMS", "PRESETS", "Rig", "preset_rig", "rig_from_dataset", "rig_at"]

#: Sweepable figures: unit, value type, what it is.
SWEEP_PARAMS = {
    "pixel_std": ("px", float, "centroid noise (one-sigma of u and v)"),
    "joint_std": ("rad", float, "encoder noise (one-sigma of every joint)"),
    "area_std_rel": ("", float, "area noise (one-sigma as a fraction of the area)"),
    "n_points": ("", int, "number of grid points"),
    "displacement": ("x", float, "displacement size (scale of the preset's translation and rotation)"),
    "image_noise_std": ("", float, "sensor noise (fraction of full scale; image level only)"),
}
_ALIASES = {
    "pixel": "pixel_std", "pixel_noise": "pixel_std", "joint": "joint_std", "joint_noise": "joint_std",
    "area_std": "area_std_rel", "area_noise": "area_std_rel", "area": "area_std_rel",
    "points": "n_points", "grid_points": "n_points", "displacement_scale": "displacement",
    "image_noise": "image_noise_std",
}


def _canonical(name: str) -> str:
    key = name.strip().lower().replace("-", "_")
    key = _ALIASES.get(key, key)
    if key not in SWEEP_PARAMS:
        raise ValueError(f"unknown sweep figure {name!r}; choose from {', '.join(SWEEP_PARAMS)}")
    return key


@dataclass(frozen=True, eq=False)
class Rig:
    """Everything a trial needs: geometry and noise figures.

    Attributes
    ----------
    name : str
    K : (3, 3) float, px
        Ideal pinhole (a recorded camera's distortion is not simulated).
    T_base_camera : (4, 4) float
    image_size : (int, int)
        ``(width, height)``, px.
    shape : {"sphere", "disc"}
    radius : float, mm
    A0, z0 : float
        Area-law constant (px² at mm) for :class:`pipeline.vision.points.CameraModel`.
    robot : pipeline.robot.kinematics.SerialRobot
        A DH or URDF robot.
    grid : (N, 3) float, mm, planned frame
        True target positions.
    R_planned_tool : (N, 3, 3) float
        Tool orientation at every grid point, planned frame.
    T_planned_actual : (4, 4) float
        True displacement.
    T_nominal : (4, 4) float
        The displacement that ``displacement`` scales.
    q_planned, q_actual : (N, n) float, rad
        True joints reaching the grid from each base.
    pixel_std : float, px
    joint_std : float, rad
    area_std_rel : float
        One-sigma of the area over the area.
    image_noise_std : float
        Image level only: sensor noise, fraction of full scale.
    source : str
        ``"preset:NAME"`` or ``"dataset:PATH"``.
    full_grid, full_R_planned_tool, full_q_planned : arrays or None
        A recorded rig's points, of which ``n_points`` keeps the first ones.
    """

    name: str
    K: np.ndarray
    T_base_camera: np.ndarray
    image_size: tuple
    shape: str
    radius: float
    A0: float
    z0: float
    robot: Any
    grid: np.ndarray
    R_planned_tool: np.ndarray
    T_planned_actual: np.ndarray
    T_nominal: np.ndarray
    q_planned: np.ndarray
    q_actual: np.ndarray
    pixel_std: float = defaults.PIXEL_STD
    joint_std: float = defaults.JOINT_STD
    area_std_rel: float = defaults.AREA_STD_REL
    image_noise_std: float = defaults.IMAGE_NOISE_STD
    source: str = "preset:default"
    full_grid: np.ndarray | None = None
    full_R_planned_tool: np.ndarray | None = None
    full_q_planned: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        return len(self.grid)

    def camera_model(self):
        """The :class:`pipeline.vision.points.CameraModel` of this rig (no distortion)."""
        return CameraModel(K=self.K, dist=None, T_base_camera=self.T_base_camera, shape=self.shape,
                           radius=float(self.radius), A0=float(self.A0), z0=float(self.z0))

    def to_json(self) -> dict:
        """A description for the report (plain lists and numbers)."""
        x = vec6_from_T(self.T_planned_actual)
        return {
            "name": self.name,
            "source": self.source,
            "camera": {"K": self.K.tolist(), "T_base_camera": self.T_base_camera.tolist(),
                       "image_size": list(self.image_size)},
            "target": {"shape": self.shape, "radius_mm": float(self.radius)},
            "robot": self.robot.name,
            "n_points": self.n_points,
            "grid_mm": self.grid.tolist(),
            "T_planned_actual": self.T_planned_actual.tolist(),
            "displacement": {"translation_mm": x[:3].tolist(), "euler_zyx_rad": x[3:].tolist(),
                             "angle_rad": float(np.linalg.norm(log_se3(self.T_planned_actual)[3:]))},
            "noise": {"pixel_std_px": float(self.pixel_std), "joint_std_rad": float(self.joint_std),
                      "area_std_rel": float(self.area_std_rel), "image_noise_std": float(self.image_noise_std)},
        }


def _solve_joints(robot, grid, R_tool, T_base_planned, seeds=None) -> np.ndarray:
    """Joints reaching ``T_base_planned @ (R_tool_i, grid_i)`` for every point, path-seeded."""
    qs = []
    q_prev = None
    for i, p in enumerate(grid):
        q0 = seeds[i] if seeds is not None else q_prev
        T_target = T_base_planned @ make_T(R_tool[i], p)
        try:
            res = ik(robot, T_target, q0=q0)
        except IKError as exc:
            raise ValueError(f"grid point {i} {np.round(p, 3).tolist()} is not reachable: {exc}") from None
        qs.append(res.q)
        q_prev = res.q
    return np.array(qs)


def _preset_base(name: str) -> dict:
    base = dict(
        K=defaults.DEFAULT_K.copy(), T_base_camera=defaults.DEFAULT_T_BASE_CAMERA.copy(),
        image_size=tuple(defaults.DEFAULT_IMAGE_SIZE), shape="sphere", radius=defaults.DEFAULT_TARGET_RADIUS,
        n_points=18, pixel_std=defaults.PIXEL_STD, joint_std=defaults.JOINT_STD, area_std_rel=defaults.AREA_STD_REL,
        image_noise_std=defaults.IMAGE_NOISE_STD,
    )
    base.update(PRESETS[name])
    base["A0"] = area_law_constant(base["K"], base["shape"], base["radius"], 750.0)
    base["z0"] = 750.0
    return base


#: Named rigs: overrides of the demo rig (``pipeline.defaults`` defaults, the
#: generator's noise figures; the area's one-sigma is
#: :data:`pipeline.vision.points.AREA_STD_REL_FLOOR` of the area).
PRESETS: dict[str, dict] = {
    "default": {},
    "disc": {"shape": "disc"},
    "noisy-encoders": {"joint_std": 1.0e-3},
}


def preset_rig(name: str = "default") -> Rig:
    """A named rig (:data:`PRESETS`) with its true joints solved by inverse kinematics.

    Raises
    ------
    ValueError
        Unknown name.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    b = _preset_base(name)
    robot = zebra_zero_like()
    grid = defaults.default_grid(b["n_points"])
    R_tool = np.broadcast_to(defaults.DEFAULT_R_PLANNED_TOOL, (len(grid), 3, 3)).copy()
    T = defaults.DEFAULT_T_PLANNED_ACTUAL.copy()
    qp = _solve_joints(robot, grid, R_tool, np.eye(4))
    qa = _solve_joints(robot, grid, R_tool, invert_T(T))
    return Rig(
        name=name, K=b["K"], T_base_camera=b["T_base_camera"], image_size=b["image_size"], shape=b["shape"],
        radius=float(b["radius"]), A0=float(b["A0"]), z0=float(b["z0"]), robot=robot, grid=grid,
        R_planned_tool=R_tool, T_planned_actual=T, T_nominal=T.copy(), q_planned=qp, q_actual=qa,
        pixel_std=float(b["pixel_std"]), joint_std=float(b["joint_std"]), area_std_rel=float(b["area_std_rel"]),
        image_noise_std=float(b["image_noise_std"]), source=f"preset:{name}",
    )


def rig_from_dataset(path: str | os.PathLike, *, area_std_rel: float | None = None) -> Rig:
    """The rig of a recorded dataset folder, for studying one's own set-up.

    Camera (``K``, ``T_base_camera``, image size; distortion is not
    simulated), target, robot (DH rows or a URDF, :func:`pipeline.robot.robot_from_dataset`)
    and noise figures come from the manifest (``noise.pixel_std`` / ``noise.joint_std``,
    or :mod:`pipeline.defaults`). The grid is the manifest's ``grid``, else the
    forward kinematics of the planned session's joints; the tool orientation
    at every point is that of the planned joints. The displacement is
    *estimated* from the recording: the weighted estimate from the encoder
    pairs, or, without joints, ``basecal run``'s best estimate.

    Parameters
    ----------
    path : path-like
        The dataset folder.
    area_std_rel : float, optional
        Area noise; default :data:`pipeline.vision.points.AREA_STD_REL_FLOOR`.

    Returns
    -------
    Rig

    Raises
    ------
    pipeline.io.dataset.DatasetError, ValueError
        Not a dataset, an unusable robot, fewer than 3 points, unreachable points.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        ds = load_dataset(path, on_bad_frame="drop")
    robot = robot_from_dataset(ds)
    model = CameraModel.from_dataset(ds)
    noise = ds.noise or {}
    pixel_std = float(noise.get("pixel_std") if noise.get("pixel_std") is not None else defaults.PIXEL_STD)
    js = noise.get("joint_std")
    joint_std = float(np.max(np.asarray(js, float))) if js is not None else defaults.JOINT_STD

    by_point: dict[int, dict] = {}
    for f in ds.frames:
        by_point.setdefault(int(f.point), {})[f.session] = f
    points = sorted(by_point)
    q_rec = {s: {p: by_point[p][s].joints for p in points if s in by_point[p] and by_point[p][s].joints is not None}
             for s in ("planned", "actual")}
    if ds.grid is not None:
        grid_all = np.asarray(ds.grid, float)
        idx = [p for p in points if p < len(grid_all)]
    else:
        idx = sorted(q_rec["planned"])
        if not idx:
            raise ValueError("the dataset has neither a grid nor planned joints to place the points")
        grid_all = None
    if len(idx) < 3:
        raise ValueError(f"the dataset has {len(idx)} usable grid point(s); need at least 3")
    R_tool, grid, seeds_p = [], [], []
    for p in idx:
        q = q_rec["planned"].get(p)
        if q is not None:
            T = robot.fk(np.asarray(q, float))
            R_tool.append(T[:3, :3])
            grid.append(grid_all[p] if grid_all is not None else T[:3, 3])
            seeds_p.append(np.asarray(q, float))
        else:
            R_tool.append(defaults.DEFAULT_R_PLANNED_TOOL)
            grid.append(grid_all[p])
            seeds_p.append(None)
    grid = np.array(grid, float)
    R_tool = np.array(R_tool, float)

    # the displacement: from the encoder pairs, else the pipeline's estimate
    both = [p for p in idx if p in q_rec["planned"] and p in q_rec["actual"]]
    if len(both) >= 3:
        pp, cp = encoder_points(robot, np.array([q_rec["planned"][p] for p in both], float), max(joint_std, 1e-7))
        pa, ca = encoder_points(robot, np.array([q_rec["actual"][p] for p in both], float), max(joint_std, 1e-7))
        T = estimate_weighted(pp, pa, cp, ca).T_planned_actual
        how = f"estimated from {len(both)} encoder pairs"
    else:
        T = np.asarray(run_pipeline(path).best()["T_planned_actual"], float)
        how = "basecal run's estimate"

    def seeded(seeds):
        return None if any(s is None for s in seeds) else np.array(seeds, float)

    qp = _solve_joints(robot, grid, R_tool, np.eye(4), seeded(seeds_p))
    qa = _solve_joints(robot, grid, R_tool, invert_T(T), seeded([q_rec["actual"].get(p) for p in idx]))
    name = ds.name or Path(path).name
    return Rig(
        name=name, K=np.asarray(model.K, float), T_base_camera=np.asarray(model.T_base_camera, float),
        image_size=tuple(int(v) for v in ds.camera.image_size), shape=model.shape, radius=float(model.radius),
        A0=float(model.A0), z0=float(model.z0), robot=robot, grid=grid, R_planned_tool=R_tool,
        T_planned_actual=T, T_nominal=T.copy(), q_planned=qp, q_actual=qa, pixel_std=pixel_std,
        joint_std=joint_std, area_std_rel=float(AREA_STD_REL_FLOOR if area_std_rel is None else area_std_rel),
        image_noise_std=0.01, source=f"dataset:{Path(path)} (displacement {how})",
        full_grid=grid, full_R_planned_tool=R_tool, full_q_planned=qp,
    )


def rig_at(rig: Rig, param: str, value) -> Rig:
    """The rig with one figure changed (a sweep level).

    Parameters
    ----------
    rig : Rig
    param : str
        A key of :data:`SWEEP_PARAMS` (or an alias).
    value : float or int
        ``n_points``: a preset takes ``pipeline.defaults.default_grid(n)``, a
        recorded rig its first ``n`` points. ``displacement``: the nominal
        displacement's translation and rotation vector scaled by ``value``.

    Returns
    -------
    Rig
        Joints re-solved where the grid or the displacement changed.
    """
    param = _canonical(param)
    if param in ("pixel_std", "joint_std", "area_std_rel", "image_noise_std"):
        v = float(value)
        if not v > 0 and param != "image_noise_std":
            raise ValueError(f"{param} must be > 0, got {value}")
        return dataclasses.replace(rig, **{param: v})
    if param == "n_points":
        n = int(value)
        if n < 3:
            raise ValueError(f"n_points must be >= 3, got {n}")
        if rig.full_grid is not None:
            if n > len(rig.full_grid):
                raise ValueError(f"the recorded rig has {len(rig.full_grid)} points; cannot simulate {n}")
            grid, R_tool, seeds = rig.full_grid[:n], rig.full_R_planned_tool[:n], rig.full_q_planned[:n]
            qp = seeds
        else:
            grid = defaults.default_grid(n)
            R_tool = np.broadcast_to(defaults.DEFAULT_R_PLANNED_TOOL, (n, 3, 3)).copy()
            qp = _solve_joints(rig.robot, grid, R_tool, np.eye(4))
        qa = _solve_joints(rig.robot, grid, R_tool, invert_T(rig.T_planned_actual))
        return dataclasses.replace(rig, grid=grid, R_planned_tool=R_tool, q_planned=qp, q_actual=qa)
    if param == "displacement":
        s = float(value)
        T = exp_se3(s * log_se3(rig.T_nominal))
        qa = _solve_joints(rig.robot, rig.grid, rig.R_planned_tool, invert_T(T), rig.q_actual)
        return dataclasses.replace(rig, T_planned_actual=T, q_actual=qa)
    raise ValueError(f"cannot sweep {param!r}")
