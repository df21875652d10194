"""basecal's main job: a dataset folder in, ``T_planned_actual`` with covariance out.

Stages, in data-flow order (each one a module of its own):

1. :mod:`pipeline.io.dataset`: load and validate; a frame with NaN joints or a
   bad image is dropped with its reason, the rest go on;
2. :mod:`pipeline.vision.blobs`: the target in every image (rejections keep their reason);
3. :mod:`pipeline.vision.points`: 3-D points with covariances, camera (centroid +
   depth from area) and encoders (forward kinematics);
4. :mod:`pipeline.estimation.estimators`: per sensor, the covariance-weighted robust
   maximum-likelihood estimate from a closed-form start (the default), and
   the paper's Gauss-Newton (eqs 4-6) as the reference;
5. :mod:`pipeline.estimation.fusion`: the Kalman filter over both sensors' pairs in the
   order the frames arrive, with the online estimate after every update.

:func:`run_pipeline` returns a :class:`RunResult`; :func:`write_result`
writes ``result.json`` atomically. Nothing here reads ``truth.json``.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import defaults
from cameras.transforms import R_to_quat, invert_T, log_se3, skew, vec6_from_T
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import encoder_points
from pipeline.io.dataset import DatasetError, load_dataset, read_image
from pipeline.vision.points import (
    DEPTH_MODELS,
    CameraModel,
    camera_points,
    default_area_std,
    self_calibrate_area_law,
    self_calibrate_radius,
)

__all__ = ["RunError", "RunResult", "run_pipeline", "write_result", "SENSORS", "DEFAULT_PIXEL_STD", "DEFAULT_JOINT_STD"]

SENSORS = ("camera", "encoders", "fused")

#: Centroid one-sigma assumed when the manifest's ``noise.pixel_std`` is absent, px.
DEFAULT_PIXEL_STD = defaults.PIXEL_STD
#: Encoder one-sigma assumed when the manifest's ``noise.joint_std`` is absent, rad.
DEFAULT_JOINT_STD = defaults.JOINT_STD

#: Chi-square tail probability below which a point set is "collinear within its
#: noise": the perpendicular scatter about its best-fit line is no larger than
#: the points' own covariances explain, so the rotation about that line is
#: fixed by noise alone (the estimators' purely geometric test passes noisy
#: points that are nominally collinear).
COLLINEAR_NOISE_P = 1.0e-3

#: Filter-vs-batch difference (sigma) above which a run warns.
BATCH_DISAGREEMENT_SIGMA = 3.0

RESULT_FORMAT = "basecal-result"
RESULT_VERSION = 1

COVARIANCE_DOC = (
    "covariance of xi = [rho (mm), omega (rad)] with T = exp_se3(xi) @ T_hat, "
    "exp_se3(xi) = [[exp(omega), rho], [0, 1]]; order [x, y, z, rx, ry, rz]; "
    "translation_covariance_mm2 is the covariance of T's translation itself"
)


class RunError(RuntimeError):
    """The run cannot produce an estimate; the message says why and what to fix."""


@dataclass
class RunResult:
    """Everything a run produced (``to_json`` gives result.json).

    ``frames_used`` lists every frame that gave data, with flags ``camera``
    (its image gave a target) and ``encoders`` (its joints were used).
    ``frames_rejected`` lists what was refused, with ``sensor``: ``"camera"``
    when only the image was unusable (missing, corrupt, wrong size, no single
    clean target; the joints still count), ``"encoders"`` when only the joints
    were (NaN; the image still counts), or ``"all"`` when the loader dropped
    the whole frame (NaN elsewhere in it, or NaN joints in a frame without an
    image); and the reason, naming file, frame and field.
    """

    dataset: str
    name: str
    sensors: dict
    frames_used: list
    frames_rejected: list
    depth_model: str
    area_law: dict
    noise: dict
    online: list
    warnings: list = field(default_factory=list)
    timing_s: dict = field(default_factory=dict)

    @property
    def fused(self) -> dict | None:
        return self.sensors.get("fused")

    def best(self) -> dict:
        """The fused estimate, else the first sensor that ran."""
        for key in ("fused", "encoders", "camera"):
            if key in self.sensors:
                return self.sensors[key]
        raise RunError("no estimate")

    def to_json(self) -> dict:
        best = self.best()
        return {
            "format": RESULT_FORMAT,
            "version": RESULT_VERSION,
            "dataset": self.dataset,
            "name": self.name,
            "source": best["source"],
            "T_planned_actual": best["T_planned_actual"],
            "translation_mm": best["translation_mm"],
            "euler_zyx_rad": best["euler_zyx_rad"],
            "quaternion_wxyz": best["quaternion_wxyz"],
            "covariance": best["covariance"],
            "covariance_parameterisation": COVARIANCE_DOC,
            "std": best["std"],
            "sensors": self.sensors,
            "frames": {"used": self.frames_used, "rejected": self.frames_rejected},
            "depth_model": self.depth_model,
            "area_law": self.area_law,
            "noise": self.noise,
            "online": self.online,
            "warnings": self.warnings,
            "timing_s": self.timing_s,
        }


def _pose_json(T: np.ndarray, cov: np.ndarray) -> dict:
    T = np.asarray(T, float)
    cov = np.asarray(cov, float)
    G = np.hstack([np.eye(3), -skew(T[:3, 3])])  # d t / d xi
    return {
        "T_planned_actual": T.tolist(),
        "translation_mm": T[:3, 3].tolist(),
        "euler_zyx_rad": vec6_from_T(T)[3:].tolist(),
        "quaternion_wxyz": R_to_quat(T[:3, :3]).tolist(),
        "covariance": cov.tolist(),
        "std": np.sqrt(np.clip(np.diag(cov), 0, None)).tolist(),
        "translation_covariance_mm2": (G @ cov @ G.T).tolist(),
    }


def _estimate_json(res, points: list[int], source: str) -> dict:
    out = _pose_json(res.T_planned_actual, res.covariance)
    out.update(
        {
            "source": source,
            "method": res.method,
            "iterations": int(res.iterations),
            "converged": bool(res.converged),
            "n_pairs": len(points),
            "residuals": [
                {
                    "point": int(p),
                    "residual_mm": np.asarray(res.residuals_mm[k]).tolist(),
                    "norm_mm": float(res.residual_norms_mm[k]),
                    "mahalanobis": None if res.mahalanobis is None else float(res.mahalanobis[k]),
                    "inlier": bool(res.inliers[k]),
                }
                for k, p in enumerate(points)
            ],
            "rms_residual_mm": float(np.sqrt(np.mean(np.square(res.residual_norms_mm)))),
            "history": [np.asarray(h).tolist() for h in res.history],
            "cost_history": [float(c) for c in res.cost_history],
        }
    )
    return out


def _noise_degeneracy(p: np.ndarray, C: np.ndarray, name: str) -> str | None:
    """Why points ``p`` (N, 3) with covariances ``C`` (N, 3, 3) cannot fix a rotation
    given their noise (collinear within the noise), or None."""
    from scipy.stats import chi2

    n = len(p)
    w = 1.0 / np.maximum(np.trace(C, axis1=1, axis2=2), 1e-12)  # precise points steer the line
    c = p - (w @ p) / w.sum()
    u = np.linalg.svd(np.sqrt(w)[:, None] * c, full_matrices=False)[2][0]
    P = np.eye(3) - np.outer(u, u)
    r = c @ P
    stat = float(sum(r[k] @ np.linalg.pinv(P @ C[k] @ P, hermitian=True) @ r[k] for k in range(n)))
    dof = 2 * (n - 2)
    if dof <= 0 or stat < chi2.ppf(1.0 - COLLINEAR_NOISE_P, dof):
        return (f"need at least 3 non-collinear grid points; the {n} points in {name} lie on a line "
                f"within their noise (chi-square {stat:.3g} on {dof} dof): the rotation about it is undetermined "
                "(degenerate geometry); add grid points off that line")
    return None


def _per_point(parts) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each grid point's measurements over the sensors (``pairs_of`` tuples), combined
    by information weighting: ``p_planned, p_actual, cov_planned, cov_actual``."""
    acc: dict[int, list] = {}
    for pts, pp, pa, cp, ca in parts:
        for k, pt in enumerate(pts):
            acc.setdefault(pt, []).append((pp[k], pa[k], cp[k], ca[k]))
    out = []
    for j in (0, 1):  # planned, actual
        P, C = [], []
        for pt in sorted(acc):
            Ck = np.linalg.inv(sum(np.linalg.inv(m[2 + j]) for m in acc[pt]))
            P.append(Ck @ sum(np.linalg.inv(m[2 + j]) @ m[j] for m in acc[pt]))
            C.append(Ck)
        out += [np.array(P).reshape(-1, 3), np.array(C).reshape(-1, 3, 3)]
    return out[0], out[2], out[1], out[3]


def _frame_label(f) -> dict:
    return {"frame": int(f.index), "session": f.session, "point": int(f.point), "image": f.image}


#: Images from which blob extraction is spread over worker processes.
PARALLEL_MIN_IMAGES = 24

_WORK: tuple | None = None  # (dataset, params) inherited by forked workers


def _measure_one(i: int):
    from pipeline.vision.blobs import BlobRejected, extract_blob

    ds, frames, params = _WORK
    try:
        return extract_blob(read_image(ds, frames[i]), params=params)
    except (BlobRejected, DatasetError) as exc:
        return exc


def _measure_images(ds, frames: list, params) -> list:
    """Blob (or the exception that refused it) for each frame, in order.

    Extraction is CPU-bound Python and numpy (threads contend for the GIL), so
    larger datasets are spread over forked worker processes, which inherit the
    loaded dataset; results come back in frame order whatever the scheduling.
    """
    global _WORK
    import multiprocessing as mp

    _WORK = (ds, frames, params)
    try:
        n_cpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        if len(frames) >= PARALLEL_MIN_IMAGES and n_cpu > 1 and "fork" in mp.get_all_start_methods():
            with mp.get_context("fork").Pool(min(n_cpu, 8)) as pool:
                return pool.map(_measure_one, range(len(frames)), chunksize=max(1, len(frames) // (4 * n_cpu)))
        return [_measure_one(i) for i in range(len(frames))]
    finally:
        _WORK = None


def run_pipeline(
    path: str | os.PathLike,
    *,
    sensors: tuple[str, ...] = SENSORS,
    depth: str = "silhouette",
    self_calibrate: bool = False,
    reference: bool = True,
) -> RunResult:
    """Estimate ``T_planned_actual`` from a dataset folder.

    Parameters
    ----------
    path : path-like
        The dataset folder (``dataset.json`` inside).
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
    from pipeline.vision.blobs import BlobParams, BlobRejected
    from pipeline.estimation.estimators import DegenerateGeometryError, estimate_paper_gauss_newton, estimate_weighted
    from pipeline.estimation.fusion import Measurement, kalman_fuse

    t0 = time.perf_counter()
    for s in sensors:
        if s not in SENSORS:
            raise RunError(f"unknown sensor {s!r}; choose from {', '.join(SENSORS)}")
    if not sensors:
        raise RunError("no sensor selected")
    if depth not in DEPTH_MODELS:
        raise RunError(f"unknown depth model {depth!r}; choose from {', '.join(DEPTH_MODELS)}")
    # images are checked frame by frame below, so that a bad image costs the
    # camera its frame but the encoders keep the frame's joints
    ds = load_dataset(path, check_images=False, on_bad_frame="drop")
    warnings = list(ds.warnings)
    rejected = []
    for i, reason in ds.rejected_frames:
        raw = ds.manifest["frames"][i] if i < len(ds.manifest.get("frames", [])) else {}
        raw = raw if isinstance(raw, dict) else {}
        rejected.append({"frame": int(i), "session": raw.get("session"), "point": raw.get("point"),
                         "image": raw.get("image"), "sensor": "all", "reason": reason})
    for i, reason in ds.rejected_joints:
        f = next(fr for fr in ds.frames if fr.index == i)
        rejected.append({**_frame_label(f), "sensor": "encoders", "reason": reason})
    t_load = time.perf_counter()

    want_camera = "camera" in sensors or "fused" in sensors
    want_encoders = "encoders" in sensors or "fused" in sensors or self_calibrate

    # --- camera: blobs ---------------------------------------------------------
    blobs: dict[int, object] = {}
    params = BlobParams(channel_order="bgr")
    if want_camera:
        with_image = [f for f in ds.frames if f.image is not None]
        for f, out in zip(with_image, _measure_images(ds, with_image, params)):
            if isinstance(out, BlobRejected):
                rejected.append({**_frame_label(f), "sensor": "camera",
                                 "reason": f"{f.image}: frames[{f.index}]: image rejected ({out.reason}): {out.message}"})
            elif isinstance(out, DatasetError):
                rejected.append({**_frame_label(f), "sensor": "camera", "reason": str(out)})
            else:
                blobs[f.index] = out
    t_blobs = time.perf_counter()

    noise = ds.noise or {}
    pixel_std = noise.get("pixel_std")
    joint_std = noise.get("joint_std")
    noise_used = {
        "pixel_std": float(pixel_std) if pixel_std is not None else DEFAULT_PIXEL_STD,
        "pixel_std_source": "manifest" if pixel_std is not None else "default (manifest has no noise.pixel_std)",
        "joint_std": (np.asarray(joint_std, float).tolist() if joint_std is not None else DEFAULT_JOINT_STD),
        "joint_std_source": "manifest" if joint_std is not None else "default (manifest has no noise.joint_std)",
    }
    if pixel_std is None and want_camera:
        warnings.append(f"noise.pixel_std absent: assumed {DEFAULT_PIXEL_STD} px")
    if joint_std is None and want_encoders:
        warnings.append(f"noise.joint_std absent: assumed {DEFAULT_JOINT_STD} rad")
    s_px = max(float(noise_used["pixel_std"]), 1e-3)
    s_q = np.maximum(np.asarray(noise_used["joint_std"], float), 1e-7)

    # --- encoders: points --------------------------------------------------------
    enc: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    robot = None
    if want_encoders:
        robot = robot_from_dataset(ds)  # DatasetError naming the URDF file and field
        with_joints = [f for f in ds.frames if f.joints is not None]
        if with_joints:
            Q = np.array([f.joints for f in with_joints])
            p, C = encoder_points(robot, Q, s_q)
            for k, f in enumerate(with_joints):
                enc[f.index] = (p[k], C[k])

    # --- camera: points ------------------------------------------------------------
    model = CameraModel.from_dataset(ds)
    law = ds.target.area_law
    area_law = {
        "A0": model.A0,
        "z0": model.z0,
        "source": "manifest" if law is not None else "derived from target.radius and camera.K",
    }
    if self_calibrate:
        both = [f for f in ds.frames_of("planned") if f.index in blobs and f.index in enc]
        if len(both) < 2:
            raise RunError("--self-calibrate needs at least 2 planned frames with both a usable image and joints")
        import dataclasses

        both_uv = np.array([blobs[f.index].centroid_uv for f in both])
        both_A = np.array([blobs[f.index].area_px2 for f in both])
        both_p = np.array([enc[f.index][0] for f in both])
        if depth == "area-law":
            A0, z0, rel = self_calibrate_area_law(model, both_A, both_p)
            model = dataclasses.replace(model, A0=A0, z0=z0)
            area_law = {"A0": A0, "z0": z0, "source": f"self-calibrated from {len(both)} planned frames",
                        "rel_rms": rel}
        else:
            radius, rel = self_calibrate_radius(model, both_uv, both_A, both_p)
            area_law["target_radius_mm"] = radius
            area_law["nominal_radius_mm"] = model.radius
            area_law["radius_source"] = f"self-calibrated from {len(both)} planned frames (rel. rms {rel:.2g})"
            model = dataclasses.replace(model, radius=radius)
    cam: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if blobs:
        idx = sorted(blobs)
        uv = np.array([blobs[i].centroid_uv for i in idx])
        A = np.array([blobs[i].area_px2 for i in idx])
        q = [blobs[i].quality for i in idx]
        s_A = default_area_std(A, [x.noise_std for x in q], [x.plateau for x in q], [x.edge_width_px for x in q])
        try:
            p, C = camera_points(model, uv, A, pixel_std=s_px, area_std_px2=s_A, depth=depth)
            for k, i in enumerate(idx):
                cam[i] = (p[k], C[k])
        except ValueError:
            # find the blobs that fail and refuse those alone; the rest (and the encoders) go on
            by_index = {f.index: f for f in ds.frames}
            for k, i in enumerate(idx):
                try:
                    pk, Ck = camera_points(model, uv[k : k + 1], A[k : k + 1], pixel_std=s_px,
                                           area_std_px2=s_A[k : k + 1], depth=depth)
                    cam[i] = (pk[0], Ck[0])
                except ValueError as exc:
                    f = by_index[i]
                    rejected.append({**_frame_label(f), "sensor": "camera",
                                     "reason": f"{f.image}: frames[{f.index}]: no 3-D point from the blob: {exc}"})
    t_points = time.perf_counter()

    # --- pairs ------------------------------------------------------------------------
    by_point: dict[int, dict[str, object]] = {}
    for f in ds.frames:
        by_point.setdefault(f.point, {})[f.session] = f

    def pairs_of(source: dict) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pts, pp, pa, cp, ca = [], [], [], [], []
        for point in sorted(by_point):
            fr = by_point[point]
            if "planned" in fr and "actual" in fr and fr["planned"].index in source and fr["actual"].index in source:
                a, b = source[fr["planned"].index], source[fr["actual"].index]
                pts.append(point)
                pp.append(a[0]); cp.append(a[1]); pa.append(b[0]); ca.append(b[1])  # noqa: E702
        return pts, np.array(pp).reshape(-1, 3), np.array(pa).reshape(-1, 3), np.array(cp).reshape(-1, 3, 3), np.array(ca).reshape(-1, 3, 3)

    results: dict[str, dict] = {}
    errors: dict[str, str] = {}
    for sensor, source in (("camera", cam), ("encoders", enc)):
        if sensor not in sensors:
            continue
        pts, pp, pa, cp, ca = pairs_of(source)
        if len(pts) < 3:
            errors[sensor] = f"{sensor}: only {len(pts)} usable pair(s) of planned/actual frames; need at least 3"
            continue
        try:
            why = _noise_degeneracy(pp, cp, "p_planned") or _noise_degeneracy(pa, ca, "p_actual")
            if why:
                raise DegenerateGeometryError(why)
            res = estimate_weighted(pp, pa, cp, ca)
            entry = _estimate_json(res, pts, sensor)
            if reference:
                ref = estimate_paper_gauss_newton(pp, pa)
                entry["paper"] = _estimate_json(ref, pts, f"{sensor} (paper's Gauss-Newton, eqs 4-6)")
                entry["paper"]["iterations_practical"] = ref.info.get("iterations_practical")
            results[sensor] = entry
        except (DegenerateGeometryError, ValueError) as exc:
            errors[sensor] = f"{sensor}: {exc}"

    online: list[dict] = []
    if "fused" in sensors:
        ms: list = []
        seen: set[int] = set()
        for f in ds.frames:  # arrival order
            seen.add(f.index)
            fr = by_point.get(f.point, {})
            other = fr.get("actual" if f.session == "planned" else "planned")
            if other is None or other.index not in seen:
                continue
            plan, act = (f, other) if f.session == "planned" else (other, f)
            for sensor, source in (("camera", cam), ("encoders", enc)):
                if plan.index in source and act.index in source:
                    ms.append(Measurement(source[plan.index][0], source[act.index][0], source[plan.index][1],
                                          source[act.index][1], sensor, f.point, frame=f.index))
        try:
            gp, ga, gcp, gca = _per_point([pairs_of(cam), pairs_of(enc)])
            if len(gp) < 3:
                raise ValueError(f"only {len(gp)} grid point(s) with a usable pair of planned/actual frames; need at least 3")
            why = _noise_degeneracy(gp, gcp, "p_planned") or _noise_degeneracy(ga, gca, "p_actual")
            if why:
                raise DegenerateGeometryError(why)
            fres = kalman_fuse(ms)
            online = [st.to_json() for st in fres.steps]
            gated = [st.measurement for st in fres.steps if st.gated]
            kept = [st.measurement for st in fres.steps if not st.gated]
            entry = _pose_json(fres.T_planned_actual, fres.covariance)
            entry.update({"source": "fused", "method": "kalman", "n_updates": fres.n_updates,
                          "gated": [{"sensor": m.sensor, "point": int(m.point), "frame": int(m.frame)} for m in gated]})
            for m in gated:
                warnings.append(f"fused: the {m.sensor} measurement of point {m.point} is an outlier against the "
                                "others (innovation beyond the filter's gate) and was left out")
            # the batch weighted estimate on the same data, for comparison
            pp = np.array([m.p_planned for m in kept]); pa = np.array([m.p_actual for m in kept])  # noqa: E702
            cp = np.array([m.cov_planned for m in kept]); ca = np.array([m.cov_actual for m in kept])  # noqa: E702
            # the same objective as the filter: plain weighted least squares, no robust loss
            batch = estimate_weighted(pp, pa, cp, ca, T0=fres.T_planned_actual, loss="linear", outlier_threshold=None)
            entry["batch"] = _estimate_json(batch, [m.point for m in kept], "batch weighted, both sensors")
            d = log_se3(fres.T_planned_actual @ invert_T(batch.T_planned_actual))
            entry["batch_difference_sigma"] = (np.abs(d) / np.sqrt(np.diag(fres.covariance))).tolist()
            if max(entry["batch_difference_sigma"]) > BATCH_DISAGREEMENT_SIGMA:
                warnings.append(f"fused: the filter's estimate is {max(entry['batch_difference_sigma']):.1f} sigma from "
                                "the batch estimate on the same data; inspect the online steps")
            results["fused"] = entry
        except ValueError as exc:
            errors["fused"] = f"fused: {exc}"
    t_est = time.perf_counter()

    if not results:
        used_rej = f"; {len(rejected)} frame(s) rejected" if rejected else ""
        raise RunError("; ".join(errors.values()) + used_rej)
    warnings.extend(errors.values())
    used = [{**_frame_label(f), "camera": f.index in cam, "encoders": f.index in enc}
            for f in ds.frames if f.index in cam or f.index in enc]
    return RunResult(
        dataset=str(Path(path)),
        name=ds.name or Path(path).name,
        sensors=results,
        frames_used=used,
        frames_rejected=sorted(rejected, key=lambda r: r["frame"]),
        depth_model=depth,
        area_law=area_law,
        noise=noise_used,
        online=online,
        warnings=warnings,
        timing_s={
            "load": t_load - t0,
            "blobs": t_blobs - t_load,
            "points": t_points - t_blobs,
            "estimation": t_est - t_points,
            "total": t_est - t0,
        },
    )


def write_result(result: RunResult, out_dir: str | os.PathLike) -> Path:
    """Write ``out_dir/result.json`` atomically (temporary file, then rename)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result.to_json(), indent=1)
    fd, tmp = tempfile.mkstemp(prefix=".result-", suffix=".json", dir=out)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; a result is an ordinary file
        with os.fdopen(fd, "w") as fh:
            fh.write(text + "\n")
        os.replace(tmp, out / "result.json")
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return out / "result.json"
