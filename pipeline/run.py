"""basecal's main job: a dataset folder in, ``T_planned_actual`` with covariance out.

:func:`run_pipeline` is a short composition of stage functions, each pure and
each returning a typed record (the records are the public API: the CLI, the
accuracy report and the sim-to-real diagnosis consume them):

=====  ===============================================  ======================
stage  function                                         record
=====  ===============================================  ======================
1      :func:`pipeline.io.dataset.load_dataset`          ``Dataset``
2      :func:`pipeline.vision.targets.extract_targets`   ``Blobs``
3a     :func:`pipeline.vision.points.measure_camera_points`  ``CameraPoints``
3b     :func:`pipeline.robot.encoders.measure_encoder_points`  ``EncoderPoints``
4      :func:`pipeline.estimation.pairs.pair_points`     ``PointPairs``
5      :func:`pipeline.estimation.stages.estimate_sensor`  ``SensorEstimate``
5b     :func:`pipeline.estimation.consistency.check_consistency`  ``Consistency``
6      :func:`pipeline.estimation.stages.fuse_sensors`   ``Fusion``
=====  ===============================================  ======================

A bad image costs the camera its frame (the encoders keep the frame's
joints), NaN joints cost the encoders theirs; every refusal is kept with its
reason. :func:`pipeline.io.result.write_result` writes ``result.json`` from
the :class:`RunResult`. Nothing here reads ``truth.json``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline import defaults
from pipeline.estimation.consistency import Consistency, check_consistency
from pipeline.estimation.estimators import DegenerateGeometryError
from pipeline.estimation.pairs import pair_points
from pipeline.estimation.stages import Fusion, estimate_sensor, fuse_sensors
from pipeline.io.dataset import Dataset, load_dataset
from pipeline.io.result import best_estimate, estimate_json, result_to_json, sensors_json, write_result
from pipeline.model import ModelCorrection, apply_model
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import EncoderPoints, measure_encoder_points
from pipeline.vision.points import DEPTH_MODELS, CameraModel, CameraPoints, measure_camera_points, calibrate_depth_scale
from pipeline.vision.targets import Blobs, extract_targets

__all__ = ["RunError", "RunResult", "NoiseModel", "noise_from_dataset", "run_pipeline", "write_result", "SENSORS",
           "DEFAULT_PIXEL_STD", "DEFAULT_JOINT_STD", "result_to_json", "estimate_json"]

SENSORS = ("camera", "encoders", "fused")

#: Centroid one-sigma assumed when the manifest's ``noise.pixel_std`` is absent, px.
DEFAULT_PIXEL_STD = defaults.PIXEL_STD
#: Encoder one-sigma assumed when the manifest's ``noise.joint_std`` is absent, rad.
DEFAULT_JOINT_STD = defaults.JOINT_STD


class RunError(RuntimeError):
    """The run cannot produce an estimate; the message says why and what to fix."""


@dataclass(frozen=True)
class NoiseModel:
    """The sensors' one-sigma figures a run weights with.

    Attributes
    ----------
    pixel_std : float, px
        Centroid one-sigma.
    joint_std : float or list of float, rad
        Encoder one-sigma (one a joint, or one for all).
    pixel_std_source, joint_std_source : str
        ``"manifest"`` or the default that was assumed.
    """

    pixel_std: float
    joint_std: float | list
    pixel_std_source: str
    joint_std_source: str

    def to_json(self) -> dict:
        return {"pixel_std": self.pixel_std, "pixel_std_source": self.pixel_std_source,
                "joint_std": self.joint_std, "joint_std_source": self.joint_std_source}


def noise_from_dataset(ds: Dataset) -> NoiseModel:
    """The manifest's noise figures, with :mod:`pipeline.defaults` where one is absent."""
    noise = ds.noise or {}
    px, jq = noise.get("pixel_std"), noise.get("joint_std")
    return NoiseModel(
        pixel_std=float(px) if px is not None else DEFAULT_PIXEL_STD,
        joint_std=np.asarray(jq, float).tolist() if jq is not None else DEFAULT_JOINT_STD,
        pixel_std_source="manifest" if px is not None else "default (manifest has no noise.pixel_std)",
        joint_std_source="manifest" if jq is not None else "default (manifest has no noise.joint_std)",
    )


def _label(f) -> dict:
    return {"frame": int(f.index), "session": f.session, "point": int(f.point), "image": f.image}


def _without_raw_frames(ds: Dataset) -> tuple[Dataset, dict]:
    """``ds`` without its manifest's ``frames`` and ``grid`` lists (see :class:`RunResult`), and the
    session, point and image of each frame the loader dropped, by index, as its manifest entry gives them."""
    frames = ds.manifest.get("frames") if isinstance(ds.manifest, dict) else None
    if not isinstance(frames, list):
        return ds, {}
    dropped = {}
    for i, _ in ds.rejected_frames:
        raw = frames[i] if 0 <= i < len(frames) and isinstance(frames[i], dict) else {}
        dropped[int(i)] = {k: raw.get(k) for k in ("session", "point", "image")}
    manifest = {k: v for k, v in ds.manifest.items() if k not in ("frames", "grid")}
    return replace(ds, manifest=manifest), dropped


def _area_law_info(ds: Dataset, model: CameraModel) -> dict:
    return {"A0": model.A0, "z0": model.z0,
            "source": "manifest" if ds.target.area_law is not None else "derived from target.radius and camera.K"}


@dataclass
class RunResult:
    """Everything a run produced: its stage records, and what it refused.

    ``frames_used`` lists every frame that gave data, with flags ``camera``
    (its image gave a 3-D point) and ``encoders`` (its joints were used).
    ``frames_rejected`` lists what was refused, with ``sensor``: ``"camera"``
    when only the image was unusable (missing, corrupt, wrong size, no single
    clean target, no 3-D point; the joints still count), ``"encoders"`` when
    only the joints were (NaN; the image still counts), or ``"all"`` when the
    loader dropped the whole frame; and the reason, naming file, frame and field.

    ``ds`` is the dataset as loaded but for its manifest's ``frames`` and
    ``grid`` lists, which are left out (the typed ``ds.frames`` and
    ``ds.grid`` hold what the run reads): at 10,000 frames the parsed JSON of
    the frames is ~6 MiB of Python objects, the largest share of a run's
    memory that grows with the frames, and that of 5,000 grid points 0.8 MiB.
    What the run reports of the frames the loader dropped (their session,
    point and image as written) is kept in ``dropped_frames``.
    """

    dataset: str
    name: str
    ds: Dataset
    depth_model: str
    noise: NoiseModel
    area_law: dict
    blobs: Blobs | None = None
    camera: CameraPoints | None = None
    encoders: EncoderPoints | None = None
    pairs: dict = field(default_factory=dict)
    estimates: dict = field(default_factory=dict)
    fusion: Fusion | None = None
    consistency: Consistency | None = None
    requested: tuple = SENSORS
    model: ModelCorrection | None = None
    errors: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    timing_s: dict = field(default_factory=dict)
    dropped_frames: dict = field(default_factory=dict)

    @property
    def sensors(self) -> dict:
        """``result.json``'s ``sensors``: every estimate as JSON, by sensor."""
        return sensors_json(self)

    @property
    def fused(self) -> dict | None:
        return self.sensors.get("fused")

    @property
    def online(self) -> list:
        """The filter's estimate after every update."""
        return [] if self.fusion is None else [st.to_json() for st in self.fusion.result.steps]

    @property
    def trusted(self) -> bool:
        """False when the camera and the encoders disagree (then the fused estimate is a fallback)."""
        return self.consistency is None or self.consistency.consistent

    def best(self) -> dict:
        """The fused estimate, else the first sensor that ran."""
        best = best_estimate(self.sensors, self.requested)
        if best is None:
            raise RunError("no estimate")
        return best

    @property
    def frames_used(self) -> list:
        return list(self.iter_frames_used())

    def iter_frames_used(self):
        """:attr:`frames_used` one at a time (``result.json`` is written from it)."""
        cam = set() if self.camera is None else set(self.camera.frames.tolist())
        enc = set() if self.encoders is None else set(self.encoders.frames.tolist())
        return ({**_label(f), "camera": f.index in cam, "encoders": f.index in enc}
                for f in self.ds.frames if f.index in cam or f.index in enc)

    @property
    def frames_rejected(self) -> list:
        ds, out = self.ds, []
        for i, reason in ds.rejected_frames:
            raw = self.dropped_frames.get(i, {})
            out.append({"frame": int(i), "session": raw.get("session"), "point": raw.get("point"),
                        "image": raw.get("image"), "sensor": "all", "reason": reason})
        by_index = {f.index: f for f in ds.frames}
        out += [{**_label(by_index[i]), "sensor": "encoders", "reason": r} for i, r in ds.rejected_joints]
        if self.blobs is not None:
            out += [{**_label(by_index[t.frame]), "sensor": "camera", "reason": t.message} for t in self.blobs.rejected]
        if self.camera is not None:
            out += [{**_label(by_index[i]), "sensor": "camera", "reason": r} for i, r in self.camera.rejected]
        return sorted(out, key=lambda r: r["frame"])

    def to_json(self) -> dict:
        return result_to_json(self)


class _Clock:
    """Seconds spent in each stage, for ``timing_s``."""

    def __init__(self) -> None:
        self.t0 = self.t = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = now - self.t
        self.t = now

    def total(self) -> dict:
        return {**self.laps, "total": self.t - self.t0}


def _noise_warnings(noise: NoiseModel, camera: bool, encoders: bool) -> list[str]:
    out = []
    if camera and noise.pixel_std_source != "manifest":
        out.append(f"noise.pixel_std absent: assumed {DEFAULT_PIXEL_STD} px")
    if encoders and noise.joint_std_source != "manifest":
        out.append(f"noise.joint_std absent: assumed {DEFAULT_JOINT_STD} rad")
    return out


def _check_options(sensors, depth) -> None:
    for s in sensors:
        if s not in SENSORS:
            raise RunError(f"unknown sensor {s!r}; choose from {', '.join(SENSORS)}")
    if not sensors:
        raise RunError("no sensor selected")
    if depth not in DEPTH_MODELS:
        raise RunError(f"unknown depth model {depth!r}; choose from {', '.join(DEPTH_MODELS)}")


def _estimates(run: RunResult, sensors, reference: bool) -> None:
    """Stages 4-6: pairs, one estimate a sensor, their consistency, the fused estimate (errors kept by sensor).

    Fusing needs both single-sensor fits (their outlier decisions, and the
    consistency test); they are computed then even when not asked for.
    """
    for pts in (run.camera, run.encoders):
        if pts is not None:
            run.pairs[pts.sensor] = pair_points(run.ds, pts)
    for sensor in ("camera", "encoders"):
        if sensor in sensors or ("fused" in sensors and sensor in run.pairs):
            try:
                run.estimates[sensor] = estimate_sensor(run.pairs[sensor], reference=reference and sensor in sensors)
            except (DegenerateGeometryError, ValueError) as exc:
                run.errors[sensor] = f"{sensor}: {exc}"
    if "camera" in run.estimates and "encoders" in run.estimates:
        run.consistency = check_consistency(run.estimates["camera"], run.estimates["encoders"], run.camera,
                                            run.encoders)
    if "fused" in sensors:
        try:
            run.fusion = fuse_sensors(run.pairs, run.estimates, run.consistency)
            run.warnings.extend(run.fusion.warnings)
        except ValueError as exc:
            run.errors["fused"] = f"fused: {exc}"
    run.errors = {s: e for s, e in run.errors.items() if s in sensors}


def run_pipeline(
    path: str | os.PathLike,
    *,
    sensors: tuple[str, ...] = SENSORS,
    depth: str = "silhouette",
    self_calibrate: bool = False,
    reference: bool = True,
    model=None,
    progress=None,
) -> RunResult:
    """Estimate ``T_planned_actual`` from a dataset folder.

    Parameters
    ----------
    path : path-like
        The dataset folder (``dataset.json`` inside), or the manifest itself.
    sensors : tuple of {"camera", "encoders", "fused"}
        What to estimate; ``fused`` needs both sensors' data.
    depth : {"silhouette", "area-law"}
        Depth model of the camera points.
    self_calibrate : bool
        Calibrate the camera's depth scale from the planned session's frames
        that have both an image and joints (reported in ``area_law``): the
        area-law constant ``A0`` for ``depth="area-law"``, the target's
        effective radius for ``depth="silhouette"``. The camera estimate then
        leans on the encoders for its scale.
    reference : bool
        Also run the paper's Gauss-Newton on each sensor (``paper`` entries).
    model : pipeline.model.ModelCorrection, or callable, optional
        Corrected camera, target and robot parameters to estimate with
        instead of the manifest's (:func:`pipeline.model.apply_model`), or a
        function of the loaded ``Dataset`` that returns one (``basecal run
        --model FILE``); recorded on the result.
    progress : callable, optional
        ``progress(done, total)`` as each image's target is measured (stage 2,
        :func:`pipeline.vision.targets.extract_targets`; a progress bar's update).

    Returns
    -------
    RunResult

    Raises
    ------
    pipeline.io.dataset.DatasetError
        The folder is not a valid dataset.
    RunError
        Too few usable pairs, degenerate geometry, or bad options.
    """
    _check_options(sensors, depth)
    clock = _Clock()
    # images are checked frame by frame by the extraction: a bad one costs the camera its frame only
    ds = load_dataset(path, check_images=False, on_bad_frame="drop")
    correction = model(ds) if callable(model) else model
    try:
        ds = apply_model(ds, correction)
    except ValueError as exc:
        raise RunError(f"--model: {exc}") from None
    ds, dropped = _without_raw_frames(ds)
    noise = noise_from_dataset(ds)
    model = CameraModel.from_dataset(ds)
    run = RunResult(dataset=str(Path(path).resolve()), name=ds.name or Path(path).name, ds=ds, depth_model=depth,
                    noise=noise, area_law=_area_law_info(ds, model), warnings=list(ds.warnings),
                    requested=tuple(sensors), model=correction, dropped_frames=dropped)
    want_camera = "camera" in sensors or "fused" in sensors
    want_encoders = "encoders" in sensors or "fused" in sensors or self_calibrate
    clock.lap("load")
    run.blobs = extract_targets(ds, progress=progress) if want_camera else None
    clock.lap("blobs")
    if want_encoders:
        run.encoders = measure_encoder_points(robot_from_dataset(ds), ds, joint_std=noise.joint_std)
    if self_calibrate:
        try:
            model, info = calibrate_depth_scale(model, run.blobs, run.encoders, [f.index for f in ds.frames_of("planned")], depth)
        except ValueError as exc:
            raise RunError(str(exc)) from None
        run.area_law.update(info)
    if want_camera:
        run.camera = measure_camera_points(model, run.blobs, pixel_std=noise.pixel_std, depth=depth)
    run.warnings += _noise_warnings(noise, want_camera, want_encoders)
    clock.lap("points")
    _estimates(run, sensors, reference)
    clock.lap("estimation")
    run.timing_s = clock.total()
    if not any(s in run.requested for s in run.estimates) and run.fusion is None:
        n_rej = len(run.frames_rejected)
        raise RunError("; ".join(run.errors.values()) + (f"; {n_rej} frame(s) rejected" if n_rej else ""))
    run.warnings.extend(run.errors.values())
    return run
