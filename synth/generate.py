"""The synthetic dataset generator (``basecal generate``).

From a configuration (grid, displacement, noise figures, target, camera,
effects) it makes a dataset folder in the format of ``docs/dataset-format.md``:

1. the calibration grid ``p_planned`` and the tool orientation at each point;
2. inverse kinematics of the *true* robot (after any robot effect) for every
   grid point from the planned base and from the actual base
   (``T_actual_tool = T_actual_planned @ T_planned_tool``);
3. encoder readings: true joints, plus any encoder offset, plus
   ``N(0, joint_std)``;
4. images from the *true* camera (after any camera effect) fixed to each
   base: the *true* target (after any target effect) is rendered with
   pyrender, displaced on the image by ``N(0, pixel_std)`` px (the centroid
   noise that ``noise.pixel_std`` states); a camera that is not an ideal
   pinhole (skew, lens distortion, flat port) is made by remapping the pinhole
   render (:class:`synth.render.CameraWarp`); then the image effects, sensor
   noise ``N(0, image_noise_std)`` and quantisation to 8 or 16 bit;
5. ``dataset.json`` with the *nominal* camera, target and robot (what a user
   would believe; it never names an effect), and ``truth.json`` with the true
   transform, true joints, seed, every noise figure, every effect with its
   parameters, the true camera (``camera_true``, with ``port`` behind a flat
   port), the true target (``target_true``, when a target effect is on), the
   true robot, and per frame the exact silhouette's area and centroid in the
   image as rendered. ``docs/effects.md`` says what each effect changes.

Randomness comes from one ``np.random.Generator`` seeded by ``seed``, drawn
in a fixed order, so the same configuration gives the same bytes; effects
draw no random numbers, so a dataset with effects has the same noise as the
one without.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cameras.silhouette import area_law_constant
from cameras.transforms import invert_T, make_T
from pipeline import defaults
from pipeline.io.writer import write_dataset
from pipeline.robot.kinematics import DHRobot, IKError, fk, ik, zebra_zero_like
from synth.effects import Effect, FrameContext, TrueCamera
from synth.render import CameraWarp, TargetRenderer, coverage_centroid

__all__ = ["GeneratorConfig", "GeneratedDataset", "generate", "generate_to_folder", "GENERATOR_VERSION"]

#: Bumped whenever the generator's output for a given configuration changes.
GENERATOR_VERSION = 1


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that defines a synthetic dataset.

    Attributes
    ----------
    n_points : int
        Grid points (frames per session).
    seed : int
    pixel_std : float, px
        One-sigma of the target's image displacement (the centroid noise).
    joint_std : float, rad
        One-sigma of each encoder reading.
    image_noise_std : float
        One-sigma of the sensor noise, in units of full scale.
    T_planned_actual : (4, 4) float
        The true displacement.
    shape : {"sphere", "disc"}
    radius : float, mm
    image_size : (int, int)
        ``(width, height)``, px.
    K : (3, 3) float, px
    T_base_camera : (4, 4) float
    bit_depth : {8, 16}
    effects : tuple of Effect
        Applied in this order at each stage; each effect at most once.
    grid : (N, 3) float or None
        Grid points in the planned frame, mm; None: ``defaults.default_grid(n_points)``.
    write_area_law : bool
        Put the on-axis area law (derived from the nominal camera and radius at
        ``area_law_z0``) in the manifest.
    area_law_z0 : float, mm
    name : str
    """

    n_points: int = 18
    seed: int = 0
    pixel_std: float = defaults.PIXEL_STD
    joint_std: float = defaults.JOINT_STD
    image_noise_std: float = defaults.IMAGE_NOISE_STD
    T_planned_actual: np.ndarray = field(default_factory=lambda: defaults.DEFAULT_T_PLANNED_ACTUAL.copy())
    shape: str = "sphere"
    radius: float = defaults.DEFAULT_TARGET_RADIUS
    image_size: tuple[int, int] = defaults.DEFAULT_IMAGE_SIZE
    K: np.ndarray = field(default_factory=lambda: defaults.DEFAULT_K.copy())
    T_base_camera: np.ndarray = field(default_factory=lambda: defaults.DEFAULT_T_BASE_CAMERA.copy())
    bit_depth: int = 8
    effects: tuple = ()
    grid: np.ndarray | None = None
    write_area_law: bool = True
    area_law_z0: float = 750.0
    name: str = "synthetic"

    def validate(self) -> None:
        """Raise ``ValueError`` naming the option that is out of range."""
        if self.n_points < 3:
            raise ValueError(f"--points must be >= 3, got {self.n_points}")
        for key in ("pixel_std", "joint_std", "image_noise_std"):
            if not getattr(self, key) >= 0:
                raise ValueError(f"{key} must be >= 0, got {getattr(self, key)}")
        if self.shape not in ("sphere", "disc"):
            raise ValueError(f"target shape must be 'sphere' or 'disc', got {self.shape!r}")
        if not self.radius > 0:
            raise ValueError(f"target radius must be > 0 mm, got {self.radius}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit depth must be 8 or 16, got {self.bit_depth}")
        w, h = self.image_size
        if w < 16 or h < 16:
            raise ValueError(f"image size must be at least 16 x 16 px, got {w} x {h}")
        names = []
        for e in self.effects:
            if not isinstance(e, Effect):
                raise ValueError(f"effects must be Effect objects, got {e!r}")
            if e.name in names:
                raise ValueError(f"effect {e.name} is given twice")
            names.append(e.name)


@dataclass
class GeneratedDataset:
    """A generated dataset in memory.

    Attributes
    ----------
    manifest : dict
        The dataset.json content.
    images : dict of str -> ndarray
        Relative path -> (H, W) uint8 or uint16 image.
    truth : dict
        The truth.json content.
    masks : dict of str -> (H, W) float
        Relative image path -> exact silhouette coverage in [0, 1] (not written to disk).
    """

    manifest: dict
    images: dict
    truth: dict
    masks: dict


def _quantise(radiance: np.ndarray, bit_depth: int) -> np.ndarray:
    full = 255 if bit_depth == 8 else 65535
    q = np.rint(np.clip(radiance, 0.0, 1.0) * full)
    return q.astype(np.uint8 if bit_depth == 8 else np.uint16)


def _to_list(a) -> list:
    return np.asarray(a, dtype=float).tolist()


def generate(cfg: GeneratorConfig, *, progress: bool = False) -> GeneratedDataset:
    """Make a synthetic dataset in memory.

    Parameters
    ----------
    cfg : GeneratorConfig
    progress : bool
        Show a progress bar (tqdm) on stderr.

    Returns
    -------
    GeneratedDataset

    Raises
    ------
    ValueError
        A configuration value out of range, or a grid point the robot cannot reach.
    synth.render.RenderError
        No headless EGL rendering here.
    """
    cfg.validate()
    rng = np.random.default_rng(cfg.seed)
    T_planned_actual = np.asarray(cfg.T_planned_actual, dtype=float)
    T_actual_planned = invert_T(T_planned_actual)

    # --- models: nominal (manifest) and true (simulation) ---------------------
    robot_nominal = zebra_zero_like()
    manifest_robot = robot_nominal.to_manifest()
    rows_true = [dict(r) for r in manifest_robot["dh"]]
    for e in cfg.effects:
        rows_true = e.robot_rows(rows_true)
    robot_true = DHRobot.from_manifest({**manifest_robot, "dh": rows_true})
    n_joints = len(rows_true)
    encoder_bias = np.zeros(n_joints)
    for e in cfg.effects:
        encoder_bias = encoder_bias + e.encoder_bias(n_joints)

    K_nominal = np.asarray(cfg.K, dtype=float)
    cam_true = TrueCamera(K=K_nominal.copy(), dist=np.zeros(5), T_base_camera=np.asarray(cfg.T_base_camera, float))
    for e in cfg.effects:
        cam_true = e.camera(cam_true)
    T_camera_base_true = invert_T(cam_true.T_base_camera)
    warp = CameraWarp(cam_true.K, cam_true.dist, cam_true.port, cfg.image_size)
    radius_true = float(cfg.radius)
    for e in cfg.effects:
        radius_true = e.target_radius(radius_true)
    image_effects = [e for e in cfg.effects if e.stage == "image"]

    p_planned = np.asarray(cfg.grid, dtype=float) if cfg.grid is not None else defaults.default_grid(cfg.n_points)
    if p_planned.ndim != 2 or p_planned.shape[1] != 3:
        raise ValueError(f"grid must have shape (N, 3), got {p_planned.shape}")
    n = len(p_planned)

    # --- inverse kinematics of the true robot, both bases ---------------------
    joints_true: dict[str, np.ndarray] = {}
    T_base_tool: dict[str, list[np.ndarray]] = {}
    for session, T_base_planned in (("planned", np.eye(4)), ("actual", T_actual_planned)):
        qs, Ts = [], []
        q_prev = None
        for i, p in enumerate(p_planned):
            T_target = T_base_planned @ make_T(defaults.DEFAULT_R_PLANNED_TOOL, p)
            try:
                res = ik(robot_true, T_target, q0=q_prev)
            except IKError as exc:
                raise ValueError(f"grid point {i} {p.tolist()} is not reachable from the {session} base: {exc}") from exc
            qs.append(res.q)
            Ts.append(fk(robot_true, res.q))
            q_prev = res.q
        joints_true[session] = np.array(qs)
        T_base_tool[session] = Ts

    # --- rendering ---------------------------------------------------------------
    images, masks, frames, frame_truth = {}, {}, [], []
    w, h = cfg.image_size
    bg_level = 0.1
    renderer = TargetRenderer(cfg.image_size, cfg.shape, radius_true, background_level=bg_level)
    K_render = warp.K_render
    total = 2 * n
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="rendering", unit="frame", leave=False)
    try:
        for session in ("planned", "actual"):
            for i in range(n):
                # draws in a fixed order: joints, then image displacement, then sensor noise
                q_read = joints_true[session][i] + encoder_bias + rng.normal(0.0, cfg.joint_std, n_joints)
                duv = rng.normal(0.0, cfg.pixel_std, 2)
                T_camera_tool = T_camera_base_true @ T_base_tool[session][i]
                z = T_camera_tool[2, 3]
                T_render = T_camera_tool.copy()
                T_render[0, 3] += z * duv[0] / K_render[0, 0]
                T_render[1, 3] += z * duv[1] / K_render[1, 1]
                normal = T_render[:3, 2] if cfg.shape == "disc" else None
                out = warp.apply(renderer.render(K_render, T_render), T_render[:3, 3], bg_level, normal)
                radiance, coverage = out.radiance, out.coverage
                ctx = FrameContext(depth_mm=float(z), K=cam_true.K)
                for e in image_effects:
                    radiance = e.image(radiance, ctx)
                noise = rng.normal(0.0, cfg.image_noise_std, radiance.shape) if cfg.image_noise_std > 0 else 0.0
                img = _quantise(radiance + noise, cfg.bit_depth)
                rel = f"{session}/{i:03d}.png"
                images[rel] = img
                masks[rel] = coverage
                frames.append(
                    {"session": session, "point": i, "image": rel, "joints": [float(x) for x in q_read]}
                )
                area_true = float(coverage.sum())
                frame_truth.append(
                    {
                        "image": rel,
                        "pixel_offset": [float(duv[0]), float(duv[1])],
                        "mask_area_px2": area_true,
                        "mask_centroid_uv": coverage_centroid(coverage).tolist() if area_true > 0 else None,
                        "p_camera_true": _to_list(T_camera_tool[:3, 3]),
                    }
                )
                if bar is not None:
                    bar.update(1)
    finally:
        renderer.close()
        if bar is not None:
            bar.close()

    target = {"shape": cfg.shape, "radius": float(cfg.radius)}
    if cfg.write_area_law:
        A0 = float(area_law_constant(K_nominal, cfg.shape, cfg.radius, cfg.area_law_z0))
        target["area_law"] = {"A0": A0, "z0": float(cfg.area_law_z0)}
    manifest = {
        "format": "basecal-dataset",
        "version": 1,
        "name": cfg.name,
        "camera": {
            "image_size": [int(w), int(h)],
            "K": _to_list(K_nominal),
            "dist": [0.0, 0.0, 0.0, 0.0, 0.0],
            "T_base_camera": _to_list(cfg.T_base_camera),
        },
        "target": target,
        "robot": manifest_robot,
        "grid": _to_list(p_planned),
        "noise": {"pixel_std": float(cfg.pixel_std), "joint_std": float(cfg.joint_std)},
        "frames": frames,
    }
    camera_true = {
        "K": _to_list(cam_true.K),
        "dist": _to_list(cam_true.dist),
        "T_base_camera": _to_list(cam_true.T_base_camera),
    }
    if cam_true.port is not None:
        p = cam_true.port
        camera_true["port"] = {"distance_mm": p.d, "glass_mm": p.t, "n_air": p.n_air, "n_glass": p.n_glass,
                               "n_water": p.n_water}
    truth = {
        "T_planned_actual": _to_list(T_planned_actual),
        "joints_true": {s: _to_list(joints_true[s]) for s in ("planned", "actual")},
        "generator": {"name": "basecal", "version": GENERATOR_VERSION, "renderer": "pyrender"},
        "seed": int(cfg.seed),
        "noise": {
            "pixel_std": float(cfg.pixel_std),
            "joint_std": float(cfg.joint_std),
            "image_noise_std": float(cfg.image_noise_std),
            "bit_depth": int(cfg.bit_depth),
        },
        "effects": [{**e.to_json(), "stage": e.stage, "in_vocabulary": e.in_vocabulary} for e in cfg.effects],
        "camera_true": camera_true,
        "robot_true": {**manifest_robot, "dh": rows_true},
        "encoder_bias": _to_list(encoder_bias),
        "frames": frame_truth,
    }
    if any(e.stage == "target" for e in cfg.effects):
        truth["target_true"] = {"shape": cfg.shape, "radius": radius_true}
    return GeneratedDataset(manifest=manifest, images=images, truth=truth, masks=masks)


def generate_to_folder(out: str | Path, cfg: GeneratorConfig, *, overwrite: bool = False, progress: bool = False):
    """Generate and write a dataset folder atomically; returns ``(GeneratedDataset, seconds)``."""
    t0 = time.perf_counter()
    ds = generate(cfg, progress=progress)
    write_dataset(out, ds.manifest, ds.images, truth=ds.truth, overwrite=overwrite)
    return ds, time.perf_counter() - t0
