"""Monte-Carlo accuracy sweeps of the base-displacement estimators.

A sweep varies one figure of a *rig* (camera, robot, grid, displacement and
noise; :mod:`synth.accuracy.rig`, whose names are re-exported here) over levels and, at every level, runs many trials of the whole
measurement chain, each estimator on the same draws. Two levels of realism:

``measurement``
    Noise is drawn directly on what the sensors report, from the rig's exact
    geometry: each blob's centroid ``(u, v)`` (``N(0, pixel_std)`` px) and
    area (``N(0, area_std_rel * A)`` px², the depth-from-area noise) around the
    exact silhouette of :mod:`cameras.silhouette`, and each encoder reading
    (``N(0, joint_std)`` rad) around the true joints. Points and covariances
    follow as in :mod:`pipeline.vision.points`; everything is vectorised over the
    trials (10,000 trials, all six estimators: about 4 s on one core here).
``image``
    Every trial renders both sessions' images with :func:`synth.generate.generate`
    (pyrender) and runs ``basecal run``'s own stages on them (the manifest
    validated, :func:`pipeline.vision.targets.extract_targets` on the in-memory
    images, :func:`pipeline.vision.points.measure_camera_points`,
    :func:`pipeline.robot.encoders.measure_encoder_points`,
    :func:`pipeline.estimation.pairs.pair_points`), then the library
    estimators. About 2.2 s a trial here (36 frames), so a few hundred trials
    a level; the difference from the measurement level is what the images and
    the extraction add.

The estimators are the registered ones (:data:`pipeline.estimation.estimators.ESTIMATORS`):
each contributes its rows (:attr:`~pipeline.estimation.estimators.Estimator.sweep`:
which data it runs on), collected by :func:`sweep_rows` in registration order;
an estimator registered later (one class) appears in the sweeps too. The six
rows of the built-in ones (:data:`ESTIMATORS` lists the current rows), as
``basecal run`` reports them:

``camera``, ``encoders``
    ``"weighted"``, :func:`pipeline.estimation.estimators.estimate_weighted` (the
    exact robust ML, library defaults) on one sensor's pairs.
``fused``
    ``"fused"`` (:class:`pipeline.estimation.ml.FusedML`): what ``basecal run``
    reports as the fused estimate, by the same code: both sensors' robust
    fits, their consistency test (:mod:`pipeline.estimation.consistency`), then
    the Gaussian ML over both sensors' pairs less the pairs those fits flagged,
    or, where the sensors disagree (one draw in a thousand on consistent
    data), the fallback to one sensor (tested against
    :func:`pipeline.estimation.stages.fuse_sensors` on the same pairs).
``weighted``
    ``"weighted-gaussian"``, the Gaussian maximum-likelihood estimate from both
    sensors: the weighted estimator with ``loss="linear"`` and no outlier
    rejection (the noise is Gaussian by construction) on one pair a grid
    point, each the information-weighted mean of the two sensors' points
    (what both sensors say about the same point; the fused row instead
    takes the two sensors' pairs as independent measurements).
``paper``
    ``"paper"``, :func:`pipeline.estimation.estimators.estimate_paper_gauss_newton`
    (eqs 4-6), unweighted, on the baseline sensor's pairs (the camera by
    default); its covariance the sandwich under the points' covariances.
``closed_form``
    ``"closed-form"``, unweighted Kabsch (:func:`pipeline.estimation.estimators.estimate_closed_form`;
    scipy's ``Rotation.align_vectors`` is the peer implementation, tested
    equal) on the baseline sensor's pairs; its covariance the sandwich too.

At the measurement level every row runs its estimator's vectorised
``estimate_batch`` over the trials: the same estimator as the single
estimate (the weighted ML's single estimate is its batch of one; tested on
draws to 1e-6 sigma for every row); ``backend="library"`` runs ``estimate``
trial by trial instead.

Each estimator is scored against the Cramér-Rao bound (:mod:`synth.accuracy.crlb`)
of the data it uses: camera, encoders, or both (fused).

Reproducibility and scale-out
-----------------------------
Level ``l`` of sweep ``s`` is split into chunks of ``chunk_size`` trials; chunk
``c`` draws from ``np.random.SeedSequence(seed).spawn(...)[s].spawn(...)[l].spawn(...)[c]``.
A chunk is a pure function of ``(rig, level, trials, seed sequence)``, so the
results depend on ``seed`` and ``chunk_size`` only: not on the scheduler
(in-process, a ``dask.distributed`` ``LocalCluster`` with ``scheduler='local'``,
or a cluster at ``'tcp://HOST:PORT'``), the number of workers or the order
chunks finish in.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from cameras.silhouette import disc_ellipse, disc_from_ellipse, sphere_ellipse, sphere_from_ellipse
from cameras.transforms import apply_T, invert_T, log_se3
from pipeline import defaults
from pipeline.estimation.estimators import ESTIMATORS as REGISTRY
from pipeline.estimation.estimators import get_estimator, inverse_sym3
from pipeline.estimation.pairs import pair_points
from pipeline.io.dataset import validate_manifest
from pipeline.robot import robot_from_dataset
from pipeline.robot.encoders import encoder_points, measure_encoder_points
from pipeline.robot.kinematics import zebra_zero_like
from pipeline.run import noise_from_dataset
from pipeline.vision.points import CameraModel, measure_camera_points
from pipeline.vision.targets import extract_targets
from synth.accuracy import crlb
from synth.accuracy.rig import PRESETS, SWEEP_PARAMS, Rig, _canonical, preset_rig, rig_at, rig_from_dataset
from synth.generate import GeneratorConfig, generate

__all__ = [
    "ESTIMATORS",
    "ESTIMATOR_INFO",
    "SENSOR_BOUNDS",
    "SWEEP_PARAMS",
    "PRESETS",
    "LEVELS",
    "DEFAULT_CHUNK_SIZE",
    "Rig",
    "Sweep",
    "SweepResults",
    "preset_rig",
    "rig_from_dataset",
    "rig_at",
    "parse_sweep",
    "parse_points",
    "true_blobs",
    "rig_bounds",
    "MeasurementDraws",
    "draw_measurements",
    "camera_points_batch",
    "SweepRow",
    "sweep_rows",
    "estimate_all_batch",
    "estimate_all_library",
    "ChunkTask",
    "simulate_chunk",
    "summarise_level",
    "run_sweeps",
    "client_for",
]

#: The bound each data source is scored against.
SENSOR_BOUNDS = {"camera": "camera", "encoders": "encoders", "both": "fused", "per_point": "fused"}


LEVELS = ("measurement", "image")

#: Trials a chunk (the unit of work and of seeding).
DEFAULT_CHUNK_SIZE = 1000
#: Trials a chunk at the image level.
DEFAULT_IMAGE_CHUNK_SIZE = 4

# =========================================================================== sweep specs
@dataclass(frozen=True)
class Sweep:
    """One figure swept over levels.

    Attributes
    ----------
    param : str
        A key of :data:`SWEEP_PARAMS`.
    values : tuple of float (int for ``n_points``)
    """

    param: str
    values: tuple

    @property
    def unit(self) -> str:
        return SWEEP_PARAMS[self.param][0]

    @property
    def description(self) -> str:
        return SWEEP_PARAMS[self.param][2]


def parse_sweep(spec: str) -> Sweep:
    """Parse ``NAME=LO:HI:N`` (N log-spaced levels), ``NAME=LO:HI:N:lin`` or ``NAME=V1,V2,...``.

    Examples
    --------
    ``pixel_std=0.1:3:8`` is 8 levels from 0.1 to 3 px, log-spaced;
    ``joint_std=1e-4,3e-4,1e-3``; ``n_points=6,12,18,50``; ``displacement=0.5:2:4``.

    Raises
    ------
    ValueError
        A malformed spec, an unknown figure, non-positive log-spaced bounds.
    """
    if "=" not in spec:
        raise ValueError(f"a sweep is NAME=LO:HI:N or NAME=V1,V2,...; got {spec!r}")
    name, _, rhs = spec.partition("=")
    param = _canonical(name)
    kind = SWEEP_PARAMS[param][1]
    rhs = rhs.strip()
    try:
        if ":" in rhs:
            parts = rhs.split(":")
            if len(parts) not in (3, 4):
                raise ValueError
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
            scale = parts[3].strip().lower() if len(parts) == 4 else "log"
            if n < 1 or scale not in ("log", "lin"):
                raise ValueError
            if scale == "log":
                if not (lo > 0 and hi > 0):
                    raise ValueError(f"log-spaced levels need LO, HI > 0 in {spec!r}")
                vals = np.geomspace(lo, hi, n) if n > 1 else np.array([lo])
            else:
                vals = np.linspace(lo, hi, n) if n > 1 else np.array([lo])
        else:
            vals = np.array([float(v) for v in rhs.split(",") if v.strip()])
            if len(vals) == 0:
                raise ValueError
    except ValueError as exc:
        msg = str(exc) or f"a sweep is NAME=LO:HI:N[:lin] or NAME=V1,V2,...; got {spec!r}"
        raise ValueError(msg) from None
    if kind is int:
        out = tuple(dict.fromkeys(int(round(v)) for v in vals))
    else:
        out = tuple(float(v) for v in vals)
    if param != "image_noise_std" and any(v <= 0 for v in out):
        raise ValueError(f"{param} levels must be > 0, got {list(out)}")
    return Sweep(param, out)


def parse_points(text: str) -> Sweep:
    """``"6,12,18,50"`` as a sweep of the number of grid points."""
    return parse_sweep(f"n_points={text}")


# =========================================================================== exact sensor readings
def true_blobs(rig: Rig) -> dict:
    """The noiseless blobs and joints of a rig.

    Returns
    -------
    dict
        ``uv`` (2, N, 2) px and ``area`` (2, N) px² of the exact silhouettes,
        session 0 planned and 1 actual; ``c_camera`` (2, N, 3) mm; ``q`` (2, N, n) rad.
    """
    T_cb = invert_T(rig.T_base_camera)
    x_actual = apply_T(invert_T(rig.T_planned_actual), rig.grid)
    c = np.stack([apply_T(T_cb, rig.grid), apply_T(T_cb, x_actual)])
    ell = (sphere_ellipse if rig.shape == "sphere" else disc_ellipse)(rig.K, c.reshape(-1, 3), rig.radius)
    n = rig.n_points
    return {"uv": ell.centre_uv.reshape(2, n, 2), "area": ell.area.reshape(2, n), "c_camera": c,
            "q": np.stack([rig.q_planned, rig.q_actual])}


def rig_bounds(rig: Rig) -> dict:
    """Cramér-Rao bounds (6, 6) of ``xi`` for the camera, the encoders and both (fused).

    The measurement-level noise model of the rig (:mod:`synth.accuracy.crlb`).
    """
    tb = true_blobs(rig)
    info = {}
    for s in (0, 1):
        info[("camera", s)] = crlb.camera_point_information(
            rig.K, rig.T_base_camera, tb["c_camera"][s], rig.radius, rig.shape, rig.pixel_std,
            area_std_rel=rig.area_std_rel)
        info[("encoders", s)] = crlb.encoder_point_information(rig.robot, tb["q"][s], rig.joint_std)
    out = {}
    for sensor in ("camera", "encoders"):
        out[sensor] = crlb.pose_crlb(rig.grid, rig.T_planned_actual, info[(sensor, 0)], info[(sensor, 1)])
    out["fused"] = crlb.pose_crlb(
        rig.grid, rig.T_planned_actual,
        crlb.fused_point_information(info[("camera", 0)], info[("encoders", 0)]),
        crlb.fused_point_information(info[("camera", 1)], info[("encoders", 1)]))
    return out


def _sym(C: np.ndarray) -> np.ndarray:
    return 0.5 * (C + np.swapaxes(C, -1, -2))


# =========================================================================== points (vectorised pipeline.vision.points)
def _soa_inv3(H):
    """Inverse of a 3x3 matrix given as nested lists of (P,) component arrays."""
    (a, b, c), (d, e, f), (g, h, i) = H
    A, B, C = e * i - f * h, c * h - b * i, b * f - c * e
    D, E, F = f * g - d * i, a * i - c * g, c * d - a * f
    G, Hh, I = d * h - e * g, b * g - a * h, a * e - b * d
    inv_det = 1.0 / (a * A + b * D + c * G)
    return [[A * inv_det, B * inv_det, C * inv_det], [D * inv_det, E * inv_det, F * inv_det],
            [G * inv_det, Hh * inv_det, I * inv_det]]


def _soa_cov(J, s2) -> np.ndarray:
    """``J diag(s2) J^T`` (P, 3, 3) from a 3 x k nested list of (P,) arrays and k variances."""
    P = len(J[0][0])
    k = len(J[0])
    out = np.empty((P, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            acc = J[i][0] * J[j][0] * s2[0]
            for l in range(1, k):
                acc = acc + J[i][l] * J[j][l] * s2[l]
            out[:, i, j] = acc
            if j != i:
                out[:, j, i] = acc
    return out


def camera_points_batch(rig: Rig, uv: np.ndarray, area: np.ndarray, pixel_std: float, area_std: np.ndarray):
    """Vectorised :func:`pipeline.vision.points.camera_points` (silhouette depth, no distortion).

    The centre is :func:`cameras.silhouette.sphere_from_ellipse` (or
    ``disc_from_ellipse``); the covariance uses the inverse of the analytic
    Jacobian of the silhouette (the library differentiates numerically; they
    agree to about 1e-6 relative, tested).

    Parameters
    ----------
    rig : Rig
    uv : (P, 2) float, px
    area : (P,) float, px²
    pixel_std : float, px
    area_std : (P,) float, px²

    Returns
    -------
    p_base : (P, 3) float, mm
    cov_base : (P, 3, 3) float, mm²
    """
    K = rig.K
    fx, sk, fy = K[0, 0], K[0, 1], K[1, 1]
    R0 = float(rig.radius)
    if rig.shape == "sphere":
        c = sphere_from_ellipse(K, uv, area, R0)
        X, Y, Z = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
        q = Z * Z - R0 * R0
        s = X * X + Y * Y + q
        a_n = np.pi * R0 * R0 * np.sqrt(s) / (q * np.sqrt(q))
        zq = Z / q
        w = (Z * Z + R0 * R0) / (q * q)
        m0 = [zq, 0.0 * zq, -X * w]  # d m_x / d(X, Y, Z)
        m1 = [0.0 * zq, zq, -Y * w]
        ff = fx * fy * a_n
        hA = [ff * X / s, ff * Y / s, ff * (Z / s - 3.0 * zq)]
    else:
        c = disc_from_ellipse(K, uv, area, R0)
        X, Y, Z = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
        iz = 1.0 / Z
        m0 = [iz, 0.0 * iz, -X * iz * iz]
        m1 = [0.0 * iz, iz, -Y * iz * iz]
        hA = [0.0 * iz, 0.0 * iz, -2.0 * np.pi * fx * fy * R0 * R0 * iz**3]
    H = [[fx * m0[k] + sk * m1[k] for k in range(3)], [fy * m1[k] for k in range(3)], hA]
    J = _soa_inv3(H)  # d c / d(u, v, A), camera frame
    Rb = rig.T_base_camera[:3, :3]
    JR = [[Rb[i, 0] * J[0][j] + Rb[i, 1] * J[1][j] + Rb[i, 2] * J[2][j] for j in range(3)] for i in range(3)]
    sA2 = np.asarray(area_std, float) ** 2
    cov = _soa_cov(JR, [pixel_std**2, pixel_std**2, sA2])
    return c @ Rb.T + rig.T_base_camera[:3, 3], cov


def _fuse_points(p1, C1, p2, C2):
    """Information-weighted mean of two independent measurements of the same points.

    Parameters
    ----------
    p1, p2 : (..., 3) float, mm
    C1, C2 : (..., 3, 3) float, mm²

    Returns
    -------
    p : (..., 3) float, mm
    C : (..., 3, 3) float, mm²
        ``(C1^-1 + C2^-1)^-1``.
    """
    I1, I2 = inverse_sym3(C1), inverse_sym3(C2)
    C = inverse_sym3(I1 + I2)
    b = (I1 @ p1[..., None] + I2 @ p2[..., None])
    return (C @ b)[..., 0], _sym(C)


@dataclass
class MeasurementDraws:
    """Point pairs of M trials, both sensors (planned-session points in the planned frame,
    actual-session points in the actual frame).

    Attributes
    ----------
    cam_pp, cam_pa, enc_pp, enc_pa : (M, N, 3) float, mm
    cam_cp, cam_ca, enc_cp, enc_ca : (M, N, 3, 3) float, mm²
    ok : (M,) bool
        False where a draw is unusable (a non-positive area).
    """

    cam_pp: np.ndarray
    cam_pa: np.ndarray
    cam_cp: np.ndarray
    cam_ca: np.ndarray
    enc_pp: np.ndarray
    enc_pa: np.ndarray
    enc_cp: np.ndarray
    enc_ca: np.ndarray
    ok: np.ndarray

    def __len__(self) -> int:
        return len(self.ok)

    def trial(self, m: int) -> "MeasurementDraws":
        """Trial ``m`` alone (batch of one)."""
        return MeasurementDraws(*(getattr(self, f.name)[m : m + 1] for f in dataclasses.fields(self)))

    def labels(self, name: str) -> list[str]:
        """The sensor of every pair of :meth:`sensor` ``(name)`` (``both``: the camera's, then the encoders')."""
        n = self.cam_pp.shape[1]
        if name == "both":
            return ["camera"] * n + ["encoders"] * n
        return [name] * n if name in ("camera", "encoders") else ["both"] * n

    def sensor(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(pp, pa, cp, ca)`` of ``camera``, ``encoders`` or ``both`` (stacked along the points)."""
        if name == "camera":
            return self.cam_pp, self.cam_pa, self.cam_cp, self.cam_ca
        if name == "encoders":
            return self.enc_pp, self.enc_pa, self.enc_cp, self.enc_ca
        if name == "both":
            return (np.concatenate([self.cam_pp, self.enc_pp], 1), np.concatenate([self.cam_pa, self.enc_pa], 1),
                    np.concatenate([self.cam_cp, self.enc_cp], 1), np.concatenate([self.cam_ca, self.enc_ca], 1))
        if name == "per_point":
            pp, cp = _fuse_points(self.cam_pp, self.cam_cp, self.enc_pp, self.enc_cp)
            pa, ca = _fuse_points(self.cam_pa, self.cam_ca, self.enc_pa, self.enc_ca)
            return pp, pa, cp, ca
        raise ValueError(f"unknown sensor {name!r}")


def draw_measurements(rig: Rig, n_trials: int, rng: np.random.Generator, *, truth: dict | None = None) -> MeasurementDraws:
    """Draw ``n_trials`` noisy readings of both sensors and turn them into point pairs.

    Draw order (fixed): centroid noise (M, 2, N, 2), area noise (M, 2, N),
    joint noise (M, 2, N, n), all standard normal and scaled.

    Parameters
    ----------
    rig : Rig
    n_trials : int
    rng : numpy.random.Generator
    truth : dict, optional
        :func:`true_blobs` of the rig (computed when absent).

    Returns
    -------
    MeasurementDraws
    """
    tb = true_blobs(rig) if truth is None else truth
    M, N = int(n_trials), rig.n_points
    nj = rig.robot.n_joints
    z_uv = rng.standard_normal((M, 2, N, 2))
    z_a = rng.standard_normal((M, 2, N))
    z_q = rng.standard_normal((M, 2, N, nj))
    uv = tb["uv"][None] + rig.pixel_std * z_uv
    area = tb["area"][None] * (1.0 + rig.area_std_rel * z_a)
    ok = np.all(area > 0, axis=(1, 2))
    area = np.where(area > 0, area, tb["area"][None])  # unusable draws are flagged, kept finite
    s_A = rig.area_std_rel * area  # what the pipeline assumes: a fraction of the measured area
    p_c, C_c = camera_points_batch(rig, uv.reshape(-1, 2), area.reshape(-1), rig.pixel_std, s_A.reshape(-1))
    Q = tb["q"][None] + rig.joint_std * z_q
    p_e, C_e = encoder_points(rig.robot, Q.reshape(-1, nj), rig.joint_std)
    p_c, C_c = p_c.reshape(M, 2, N, 3), C_c.reshape(M, 2, N, 3, 3)
    p_e, C_e = p_e.reshape(M, 2, N, 3), C_e.reshape(M, 2, N, 3, 3)
    return MeasurementDraws(
        cam_pp=p_c[:, 0], cam_pa=p_c[:, 1], cam_cp=C_c[:, 0], cam_ca=C_c[:, 1],
        enc_pp=p_e[:, 0], enc_pa=p_e[:, 1], enc_cp=C_e[:, 0], enc_ca=C_e[:, 1], ok=ok,
    )


# =========================================================================== the estimators (the registry)
@dataclass(frozen=True)
class SweepRow:
    """One row of a sweep: a registered estimator on one kind of data.

    Attributes
    ----------
    name : str
        The row's name in the results (``camera``, ``fused``, ...).
    estimator : str
        The name in :data:`pipeline.estimation.estimators.ESTIMATORS`.
    data : str
        ``camera``, ``encoders``, ``both``, ``per_point`` or ``baseline``.
    label : str
    options : dict
        For the estimator's ``estimate_batch`` / ``estimate``.
    """

    name: str
    estimator: str
    data: str
    label: str
    options: dict = field(default_factory=dict)

    def source(self, baseline_sensor: str) -> str:
        """The data this row runs on, with ``baseline`` resolved."""
        return baseline_sensor if self.data == "baseline" else self.data


def sweep_rows() -> tuple[SweepRow, ...]:
    """The rows of the accuracy sweeps: every registered estimator's (:attr:`Estimator.sweep`), in
    registration order. Registering an estimator (one class) adds its rows."""
    rows = []
    for est in REGISTRY.values():
        for name, data, label, options in est.sweep_rows():
            if data not in SENSOR_BOUNDS and data != "baseline":
                raise ValueError(f"estimator {est.name!r}: sweep data {data!r} is not one of "
                                 f"{sorted(SENSOR_BOUNDS) + ['baseline']}")
            rows.append(SweepRow(name, est.name, data, label, dict(options)))
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise ValueError(f"two sweep rows share a name: {names}")
    return tuple(rows)


def __getattr__(name: str):
    # ESTIMATORS and ESTIMATOR_INFO follow the registry (an estimator registered later appears)
    if name == "ESTIMATORS":
        return tuple(r.name for r in sweep_rows())
    if name == "ESTIMATOR_INFO":
        return {r.name: {"label": r.label, "data": r.data, "estimator": r.estimator} for r in sweep_rows()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def estimate_all_batch(draws: MeasurementDraws, baseline_sensor: str = "camera", rows=None) -> dict:
    """Every sweep row's estimator on every trial of ``draws``, vectorised (``estimate_batch``).

    Returns
    -------
    dict
        row name -> ``(T (M, 4, 4), cov (M, 6, 6), ok (M,) bool, seconds)``.
    """
    out = {}
    for row in sweep_rows() if rows is None else rows:
        src = row.source(baseline_sensor)
        pp, pa, cp, ca = draws.sensor(src)
        est = get_estimator(row.estimator)
        opts = dict(row.options)
        if est.needs_sensors and src == "both":
            opts["sensors"] = draws.labels(src)
        t0 = time.perf_counter()
        res = est.estimate_batch(pp, pa, cp, ca, **opts)
        out[row.name] = (res.T_planned_actual, res.covariance, res.ok & draws.ok, time.perf_counter() - t0)
    return out


def estimate_all_library(pairs: dict, baseline_sensor: str = "camera", rows=None) -> dict:
    """Every sweep row's estimator on one trial, one problem at a time (``estimate``).

    Parameters
    ----------
    pairs : dict
        ``camera`` and ``encoders``: ``(pp (N, 3), pa (N, 3), cp (N, 3, 3), ca (N, 3, 3), points list)``;
        a sensor with fewer than 3 pairs makes its estimators fail.

    Returns
    -------
    dict
        row name -> ``(T (4, 4) or None, cov (6, 6) or None, seconds)``; None where the estimator raised.
    """
    cam, enc = pairs["camera"], pairs["encoders"]

    def both():
        # the arrival order of basecal run: the pair of point i completes with its actual frame,
        # camera measurement first, then the encoders'
        out = [[], [], [], []]
        labels.clear()
        for i in sorted(set(cam[4]) | set(enc[4])):
            for name, src in (("camera", cam), ("encoders", enc)):
                if i in src[4]:
                    k = src[4].index(i)
                    for j in range(4):
                        out[j].append(src[j][k])
                    labels.append(name)
        return tuple(np.array(o) for o in out)

    def per_point():
        # one pair a grid point: the information-weighted mean of the sensors that saw it
        out = [[], [], [], []]
        for i in sorted(set(cam[4]) | set(enc[4])):
            srcs = [src for src in (cam, enc) if i in src[4]]
            ks = [src[4].index(i) for src in srcs]
            for j, (pj, Cj) in enumerate(((0, 2), (1, 3))):
                p, C = srcs[0][pj][ks[0]], srcs[0][Cj][ks[0]]
                for src, k in zip(srcs[1:], ks[1:]):
                    p, C = _fuse_points(p, C, src[pj][k], src[Cj][k])
                out[pj].append(p)
                out[Cj].append(C)
        return tuple(np.array(o) for o in out)

    labels: list = []
    sources = {"camera": lambda: cam[:4], "encoders": lambda: enc[:4], "both": both, "per_point": per_point}
    out = {}
    for row in sweep_rows() if rows is None else rows:
        t0 = time.perf_counter()
        src = row.source(baseline_sensor)
        est = get_estimator(row.estimator)
        try:
            data = sources[src]()
            opts = dict(row.options)
            if est.needs_sensors and src == "both":
                opts["sensors"] = list(labels)
            r = est.estimate(*data, **opts)
            T, cov = r.T_planned_actual, r.covariance
        except (ValueError, np.linalg.LinAlgError):
            T, cov = None, None
        out[row.name] = (T, cov, time.perf_counter() - t0)
    return out


def _draw_pairs(draws: MeasurementDraws, m: int) -> dict:
    n = draws.cam_pp.shape[1]
    pts = list(range(n))
    return {
        "camera": (draws.cam_pp[m], draws.cam_pa[m], draws.cam_cp[m], draws.cam_ca[m], pts),
        "encoders": (draws.enc_pp[m], draws.enc_pa[m], draws.enc_cp[m], draws.enc_ca[m], pts),
    }


# =========================================================================== image level
def _image_trial_pairs(rig: Rig, seed: int) -> dict:
    """Render one trial (both sessions) and extract its point pairs with ``basecal run``'s own stages.

    The generated manifest is validated (:func:`pipeline.io.dataset.validate_manifest`)
    and read as ``basecal run`` reads a folder: noise figures
    (:func:`pipeline.run.noise_from_dataset`), camera model and robot from it,
    targets in the in-memory images (:func:`pipeline.vision.targets.extract_targets`,
    one process: a trial may run in a worker already), camera and encoder points
    (:func:`pipeline.vision.points.measure_camera_points`,
    :func:`pipeline.robot.encoders.measure_encoder_points`) and their pairs
    (:func:`pipeline.estimation.pairs.pair_points`).
    """
    if rig.robot != zebra_zero_like():
        raise ValueError("the image level renders with the generator's robot (zebra-zero-like) only")
    if not np.allclose(rig.R_planned_tool, defaults.DEFAULT_R_PLANNED_TOOL):
        raise ValueError("the image level needs the generator's tool orientation (target facing the camera)")
    cfg = GeneratorConfig(
        n_points=rig.n_points, seed=int(seed), pixel_std=rig.pixel_std, joint_std=rig.joint_std,
        image_noise_std=rig.image_noise_std, T_planned_actual=rig.T_planned_actual, shape=rig.shape,
        radius=rig.radius, image_size=tuple(rig.image_size), K=rig.K, T_base_camera=rig.T_base_camera,
        grid=rig.grid, write_area_law=True, area_law_z0=rig.z0, name="montecarlo",
    )
    gen = generate(cfg)
    ds = validate_manifest(gen.manifest, ".", check_images=False, on_bad_frame="drop")
    noise = noise_from_dataset(ds)
    blobs = extract_targets(ds, images=gen.images, workers=1)
    points = {"camera": measure_camera_points(CameraModel.from_dataset(ds), blobs, pixel_std=noise.pixel_std),
              "encoders": measure_encoder_points(robot_from_dataset(ds), ds, joint_std=noise.joint_std)}
    out = {}
    for sensor, pts in points.items():
        pr = pair_points(ds, pts)
        out[sensor] = (pr.p_planned, pr.p_actual, pr.cov_planned, pr.cov_actual, [int(i) for i in pr.points])
    return out


# =========================================================================== chunks
@dataclass(frozen=True)
class ChunkTask:
    """One unit of work: ``n_trials`` trials of one level drawn from ``seed``."""

    rig: Rig
    n_trials: int
    seed: np.random.SeedSequence
    level: str = "measurement"
    baseline_sensor: str = "camera"
    backend: str = "batch"
    key: tuple = ()
    rows: tuple = field(default_factory=lambda: sweep_rows())


def simulate_chunk(task: ChunkTask) -> dict:
    """Run one chunk of trials: a pure function of the task (so any scheduler gives the same numbers).

    Returns
    -------
    dict
        ``key``; ``e`` (M, E, 6): ``[t_hat - t_true (mm), log(R_true R_hat^T) (rad)]``
        per trial and sweep row (``task.rows`` order); ``nees`` (M, E);
        ``ok`` (M, E) bool; ``seconds`` (E,) estimator time; ``simulate_s``.
    """
    rig = task.rig
    M, E = task.n_trials, len(task.rows)
    e = np.full((M, E, 6), np.nan)
    nv = np.full((M, E), np.nan)
    okm = np.zeros((M, E), bool)
    secs = np.zeros(E)
    t0 = time.perf_counter()
    sim_s = 0.0
    if task.level == "measurement":
        rng = np.random.default_rng(task.seed)
        draws = draw_measurements(rig, M, rng)
        sim_s = time.perf_counter() - t0
        if task.backend == "batch":
            res = estimate_all_batch(draws, task.baseline_sensor, task.rows)
            for j, row in enumerate(task.rows):
                T, cov, ok, s = res[row.name]
                e_t, e_r, xi = crlb.pose_errors(rig.T_planned_actual, T)
                e[:, j, :3], e[:, j, 3:] = e_t, e_r
                nv[:, j] = crlb.nees(xi, cov)
                okm[:, j] = ok & np.all(np.isfinite(e[:, j]), axis=1)
                secs[j] = s
        else:
            for m in range(M):
                _fill_library(task, _draw_pairs(draws, m), m, e, nv, okm, secs, ok_draw=bool(draws.ok[m]))
    elif task.level == "image":
        seeds = task.seed.generate_state(M, dtype=np.uint32)
        for m in range(M):
            ts = time.perf_counter()
            pairs = _image_trial_pairs(rig, int(seeds[m]))
            sim_s += time.perf_counter() - ts
            _fill_library(task, pairs, m, e, nv, okm, secs)
    else:
        raise ValueError(f"level must be one of {LEVELS}, got {task.level!r}")
    e[~okm] = np.nan
    nv[~okm] = np.nan
    return {"key": task.key, "e": e, "nees": nv, "ok": okm, "seconds": secs, "simulate_s": sim_s,
            "wall_s": time.perf_counter() - t0}


def _fill_library(task, pairs, m, e, nv, okm, secs, ok_draw=True):
    res = estimate_all_library(pairs, task.baseline_sensor, task.rows)
    for j, row in enumerate(task.rows):
        T, cov, s = res[row.name]
        secs[j] += s
        if T is None or not ok_draw:
            continue
        e_t, e_r, xi = crlb.pose_errors(task.rig.T_planned_actual, T)
        e[m, j, :3], e[m, j, 3:] = e_t[0], e_r[0]
        nv[m, j] = crlb.nees(xi, cov[None])[0]
        okm[m, j] = bool(np.all(np.isfinite(e[m, j])))


# =========================================================================== statistics
def _bound_key(row: SweepRow, baseline_sensor: str) -> str:
    return SENSOR_BOUNDS[row.source(baseline_sensor)]


def _se(eff: float, s: np.ndarray) -> float:
    """Monte-Carlo standard error of ``eff = bound / mean(s)``."""
    if len(s) < 2 or not s.mean() > 0:
        return float("nan")
    return float(eff * s.std(ddof=1) / (s.mean() * math.sqrt(len(s))))


def summarise_level(rig: Rig, e: np.ndarray, nees_values: np.ndarray, ok: np.ndarray, bounds: dict,
                    baseline_sensor: str = "camera", seconds: np.ndarray | None = None, rows=None) -> dict:
    """Statistics of one level: RMSE, bias, CRLB, efficiency, NEES for every estimator.

    Parameters
    ----------
    rig : Rig
    e : (M, E, 6) float
        Errors (translation mm, rotation rad) of :func:`simulate_chunk`.
    nees_values : (M, E) float
    ok : (M, E) bool
    bounds : dict
        :func:`rig_bounds`.
    baseline_sensor : str
    seconds : (E,) float, optional
    rows : tuple of SweepRow, optional
        The rows of ``e``'s second axis (default :func:`sweep_rows`).

    Returns
    -------
    dict
        ``crlb`` (per bound: ``cov_xi``, ``var_t_mm2``, ``var_r_rad2``, ``rmse_t_mm``,
        ``rmse_r_rad``) and ``estimators`` (per estimator: ``n_ok``, ``n_failed``,
        ``bound``, ``bias_*``, ``mse_*``, ``rmse_t_mm``, ``rmse_r_rad``,
        ``crlb_rmse_*``, ``efficiency_t``, ``efficiency_r`` (traces) with
        Monte-Carlo standard errors ``*_se``, ``efficiency_axes`` (6), ``nees``
        (:func:`synth.accuracy.crlb.nees_consistency`)), ``checks``.
    """
    out_b = {}
    var = {}
    for key, C in bounds.items():
        ct, cr = crlb.error_bounds(C, rig.T_planned_actual)
        v = np.concatenate([np.diag(ct), np.diag(cr)])
        var[key] = v
        out_b[key] = {"cov_xi": np.asarray(C).tolist(), "var_t_mm2": v[:3].tolist(), "var_r_rad2": v[3:].tolist(),
                      "rmse_t_mm": float(np.sqrt(v[:3].sum())), "rmse_r_rad": float(np.sqrt(v[3:].sum()))}
    ests = {}
    rows = sweep_rows() if rows is None else rows
    for j, row in enumerate(rows):
        name = row.name
        good = ok[:, j]
        x = e[good, j]
        n = int(good.sum())
        bkey = _bound_key(row, baseline_sensor)
        v = var[bkey]
        d = {"label": row.label, "bound": bkey, "n_ok": n, "n_failed": int(len(good) - n)}
        if n >= 1:
            mse = np.mean(x**2, axis=0)
            st, sr = np.sum(x[:, :3] ** 2, axis=1), np.sum(x[:, 3:] ** 2, axis=1)
            mt, mr = float(st.mean()), float(sr.mean())
            eff_t = float(v[:3].sum() / mt) if mt > 0 else float("nan")
            eff_r = float(v[3:].sum() / mr) if mr > 0 else float("nan")
            d.update({
                "bias_t_mm": np.mean(x[:, :3], axis=0).tolist(), "bias_r_rad": np.mean(x[:, 3:], axis=0).tolist(),
                "mse_t_mm2": mse[:3].tolist(), "mse_r_rad2": mse[3:].tolist(),
                "rmse_t_mm": math.sqrt(mt), "rmse_r_rad": math.sqrt(mr),
                "crlb_rmse_t_mm": float(np.sqrt(v[:3].sum())), "crlb_rmse_r_rad": float(np.sqrt(v[3:].sum())),
                "efficiency_t": eff_t, "efficiency_r": eff_r,
                "efficiency_t_se": _se(eff_t, st),
                "efficiency_r_se": _se(eff_r, sr),
                "efficiency_axes": crlb.efficiency(v, mse).tolist(),
                "nees": crlb.nees_consistency(nees_values[good, j]),
            })
        else:
            d.update({"rmse_t_mm": float("nan"), "rmse_r_rad": float("nan"), "efficiency_t": float("nan"),
                      "efficiency_r": float("nan"), "nees": crlb.nees_consistency(np.array([]))})
        if seconds is not None:
            d["seconds"] = float(seconds[j])
        ests[name] = d
    if not all(k in ests for k in ("fused", "camera", "encoders")):
        return {"crlb": out_b, "estimators": ests, "checks": {}}
    f, c, en = ests["fused"], ests["camera"], ests["encoders"]
    checks = {
        "fused_below_single_t": bool(f["rmse_t_mm"] < min(c["rmse_t_mm"], en["rmse_t_mm"])),
        "fused_below_single_r": bool(f["rmse_r_rad"] < min(c["rmse_r_rad"], en["rmse_r_rad"])),
        "fused_over_best_single_t": f["rmse_t_mm"] / min(c["rmse_t_mm"], en["rmse_t_mm"]),
        "fused_over_best_single_r": f["rmse_r_rad"] / min(c["rmse_r_rad"], en["rmse_r_rad"]),
    }
    return {"crlb": out_b, "estimators": ests, "checks": checks}


# =========================================================================== running sweeps
@dataclass
class SweepResults:
    """What :func:`run_sweeps` produced.

    Attributes
    ----------
    data : dict
        JSON-able results (``setup``, ``sweeps``, optional ``reference``,
        ``timing``): what :mod:`synth.accuracy.report` writes.
    raw : dict
        ``(sweep index, level index)`` -> ``{"e", "nees", "ok"}`` arrays of every
        trial (and ``("reference", s, l)`` for the image level's measurement reference).
    """

    data: dict
    raw: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return self.data


def client_for(scheduler):
    """``(client, close)`` for a scheduler spec (``"local"``: a LocalCluster on all cores; ``"tcp://..."``;
    a ``distributed.Client``); ``(None, None)`` in-process. ``close()`` shuts down what was started here."""
    if scheduler is None or scheduler in ("sync", "inprocess", "none", "synchronous"):
        return None, None
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - dask is a dependency
        raise ValueError(f"scheduler {scheduler!r} needs dask.distributed: {exc}") from None
    if isinstance(scheduler, Client):
        return scheduler, None
    if scheduler == "local":
        import logging

        import dask

        # distributed's default MALLOC_TRIM_THRESHOLD_ (64 KiB) hands every large temporary back to
        # the OS and page-faults it in again: workers ran at half speed. Keep freed memory instead.
        environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}),
                   "MALLOC_TRIM_THRESHOLD_": 1 << 30, "MALLOC_MMAP_THRESHOLD_": 1 << 28}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
            cluster = LocalCluster(n_workers=os.cpu_count() or 1, threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)

        def close():
            client.close()
            cluster.close()

        return client, close
    if isinstance(scheduler, str) and scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        client = Client(scheduler)
        return client, client.close
    raise ValueError(f"scheduler must be 'local', 'tcp://HOST:PORT' or None (in-process), got {scheduler!r}")


def _execute(tasks: list, scheduler, on_done: Callable[[dict, ChunkTask], None]) -> list:
    """Run every task; results in task order."""
    client, close = client_for(scheduler)
    results: list = [None] * len(tasks)
    try:
        if client is None:
            for k, tk in enumerate(tasks):
                results[k] = simulate_chunk(tk)
                on_done(results[k], tk)
        else:
            from distributed import as_completed

            futs = client.map(simulate_chunk, tasks, pure=False)
            index = {f.key: k for k, f in enumerate(futs)}
            for fut in as_completed(futs):
                k = index[fut.key]
                results[k] = fut.result()
                on_done(results[k], tasks[k])
    finally:
        if close is not None:
            close()
    return results


def _progress_bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="trial", file=sys.stderr, leave=False)


def run_sweeps(
    rig: Rig,
    sweeps: Sequence[Sweep],
    *,
    trials: int = 10_000,
    level: str = "measurement",
    seed: int = 0,
    scheduler=None,
    chunk_size: int | None = None,
    baseline_sensor: str = "camera",
    backend: str = "batch",
    reference_trials: int | None = None,
    progress: bool = False,
) -> SweepResults:
    """Run Monte-Carlo sweeps and summarise every level.

    Parameters
    ----------
    rig : Rig
        The base rig (:func:`preset_rig` or :func:`rig_from_dataset`).
    sweeps : sequence of Sweep
        Each varies one figure of ``rig``, the others held.
    trials : int
        Trials a level.
    level : {"measurement", "image"}
    seed : int
    scheduler : None, "local", "tcp://HOST:PORT" or a distributed.Client
        None runs in this process; the numbers do not depend on it.
    chunk_size : int, optional
        Trials a chunk (default :data:`DEFAULT_CHUNK_SIZE`, or
        :data:`DEFAULT_IMAGE_CHUNK_SIZE` at the image level); part of the seeding.
    baseline_sensor : {"camera", "encoders", "both", "per_point"}
        The data of the unweighted baselines (``paper``, ``closed_form``).
    backend : {"batch", "library"}
        Measurement level: the vectorised estimators or the library ones trial by trial.
    reference_trials : int, optional
        Image level: also run the measurement level at every level with this
        many trials (default 2,000; 0 for none), so the report can show what
        extraction adds.
    progress : bool
        A progress bar (tqdm) on stderr.

    Returns
    -------
    SweepResults
    """
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}, got {level!r}")
    if baseline_sensor not in SENSOR_BOUNDS:
        raise ValueError(f"baseline_sensor must be one of {tuple(SENSOR_BOUNDS)}, got {baseline_sensor!r}")
    if backend not in ("batch", "library"):
        raise ValueError(f"backend must be 'batch' or 'library', got {backend!r}")
    trials = int(trials)
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    for sw in sweeps:
        if level == "measurement" and sw.param == "image_noise_std":
            raise ValueError("image_noise_std is swept at the image level only (--level image)")
        if level == "image" and sw.param == "area_std_rel":
            raise ValueError("area_std_rel is a measurement-level figure; at the image level the area noise "
                             "comes from the images (sweep image_noise_std)")
    cs = int(chunk_size or (DEFAULT_CHUNK_SIZE if level == "measurement" else DEFAULT_IMAGE_CHUNK_SIZE))
    if cs < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if reference_trials is None:
        reference_trials = 2000 if level == "image" else 0
    t_start = time.perf_counter()
    rows = sweep_rows()

    # ---- levels (rigs and bounds) and tasks
    root = np.random.SeedSequence(seed)
    sweep_seqs = root.spawn(len(sweeps) + 1)  # the last: the image level's measurement reference
    ref_roots = sweep_seqs[-1].spawn(len(sweeps))
    plans = []  # (tag, s, l, rig, n, level, seed sequence)
    for s, sw in enumerate(sweeps):
        lvl_seqs = sweep_seqs[s].spawn(len(sw.values))
        ref_seqs = ref_roots[s].spawn(len(sw.values))
        for l, v in enumerate(sw.values):
            r = rig_at(rig, sw.param, v)
            plans.append(("main", s, l, r, trials, level, lvl_seqs[l]))
            if level == "image" and reference_trials > 0:
                plans.append(("reference", s, l, r, int(reference_trials), "measurement", ref_seqs[l]))
    tasks = []
    for tag, s, l, r, n, lev, sq in plans:
        size = cs if lev == level else DEFAULT_CHUNK_SIZE
        n_chunks = -(-n // size)
        for c, cseq in enumerate(sq.spawn(n_chunks)):
            m = min(size, n - c * size)
            tasks.append(ChunkTask(rig=r, n_trials=m, seed=cseq, level=lev, baseline_sensor=baseline_sensor, rows=rows,
                                   backend=backend if lev == "measurement" else "library", key=(tag, s, l, c)))
    bar = _progress_bar(sum(t.n_trials for t in tasks), progress, f"{level} trials")

    def on_done(res, task):
        if bar is not None:
            bar.update(task.n_trials)

    try:
        results = _execute(tasks, scheduler, on_done)
    finally:
        if bar is not None:
            bar.close()

    # ---- gather per level (chunk order)
    by_level: dict = {}
    for tk, res in zip(tasks, results):
        by_level.setdefault(tk.key[:3], []).append(res)
    sweeps_json, ref_json, raw = [], [], {}
    tot_est = np.zeros(len(rows))
    tot_sim = 0.0
    n_main = 0
    for tag in ("main", "reference"):
        for s, sw in enumerate(sweeps):
            levels = []
            for l, v in enumerate(sw.values):
                parts = by_level.get((tag, s, l))
                if not parts:
                    continue
                r = next(p[3] for p in plans if p[0] == tag and p[1] == s and p[2] == l)
                e = np.concatenate([p["e"] for p in parts])
                nv = np.concatenate([p["nees"] for p in parts])
                ok = np.concatenate([p["ok"] for p in parts])
                secs = np.sum([p["seconds"] for p in parts], axis=0)
                sim = float(sum(p["simulate_s"] for p in parts))
                if tag == "main":
                    tot_est += secs
                    tot_sim += sim
                    n_main += len(e)
                summ = summarise_level(r, e, nv, ok, rig_bounds(r), baseline_sensor, secs, rows)
                summ.update({"index": l, "value": v, "n_trials": int(len(e)), "rig": _level_rig_json(r),
                             "simulate_s": sim})
                levels.append(summ)
                raw[(tag, s, l) if tag == "reference" else (s, l)] = {"e": e, "nees": nv, "ok": ok}
            entry = {"param": sw.param, "unit": sw.unit, "description": sw.description, "values": list(sw.values),
                     "level": level if tag == "main" else "measurement", "levels": levels}
            if levels:
                (sweeps_json if tag == "main" else ref_json).append(entry)
    wall = time.perf_counter() - t_start
    data = {
        "format": "basecal-accuracy",
        "version": 1,
        "setup": {
            "rig": rig.to_json(),
            "level": level,
            "trials": trials,
            "seed": int(seed),
            "chunk_size": cs,
            "scheduler": _scheduler_name(scheduler),
            "backend": backend if level == "measurement" else "library",
            "baseline_sensor": baseline_sensor,
            "estimators": {r.name: {"label": r.label, "data": r.data, "estimator": r.estimator,
                                    "bound": _bound_key(r, baseline_sensor)} for r in rows},
            "reference_trials": int(reference_trials) if level == "image" else 0,
        },
        "sweeps": sweeps_json,
        "timing": {
            "wall_s": wall,
            "trials": n_main,
            "simulate_s": tot_sim,
            "estimators_s": {r.name: float(tot_est[j]) for j, r in enumerate(rows)},
            "per_trial_s": (tot_sim + float(tot_est.sum())) / max(n_main, 1),
        },
    }
    if ref_json:
        data["reference"] = ref_json
    return SweepResults(data=data, raw=raw)


def _scheduler_name(scheduler) -> str:
    if scheduler is None or isinstance(scheduler, str):
        return scheduler or "in-process"
    return f"client:{getattr(scheduler, 'scheduler_info', lambda: {})().get('address', '?')}"


def _level_rig_json(r: Rig) -> dict:
    return {"n_points": r.n_points, "pixel_std": r.pixel_std, "joint_std": r.joint_std,
            "area_std_rel": r.area_std_rel, "image_noise_std": r.image_noise_std,
            "displacement_angle_rad": float(np.linalg.norm(log_se3(r.T_planned_actual)[3:])),
            "displacement_mm": float(np.linalg.norm(r.T_planned_actual[:3, 3]))}
