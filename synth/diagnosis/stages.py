"""Where the gap lies: the recorded data against the nominal simulator, stage by stage.

Every frame with both a blob and joint readings is re-simulated with the
manifest's model (:mod:`synth.diagnosis.forward`) and compared along both
sensor chains:

=================  ========  =====================================================================
stage              chain     statistic (median over frames, a robust figure)
=================  ========  =====================================================================
``image``          camera    photometric trends the nominal model has none of, in units of the noise (:mod:`.photometric`)
``centroid``       camera    ``|uv_measured - uv_predicted|``, px
``area``           camera    ``|A_measured / A_predicted - 1|``, relative
``depth``          camera    ``|z_camera - z_encoders|`` in the camera frame, mm
``camera_point``   camera    ``|p_camera - p_encoders|`` in the base frame, mm
``encoder_point``  encoders  residual norms of the encoder-only rigid fit, mm: kinematic errors
                             leave residuals that a rigid transform cannot absorb
``transform``      both      camera-only against encoder-only ``T_planned_actual``, Mahalanobis (sigma)
=================  ========  =====================================================================

Each statistic's noise floor is the same statistic on nominal simulations
with the stated noise, repeated (:func:`null_statistics`): truth points made
rigidly consistent with the encoder-only estimate, encoder points drawn with
their covariances, blobs drawn with the centroid and area noise. A stage is
significant when its gap exceeds the floor by :data:`SIGNIFICANCE_SD`
standard deviations of the null and by the factor :data:`MIN_RATIO`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cameras.transforms import apply_T, invert_T
from pipeline.estimation.consistency import disagreement
from pipeline.estimation.estimators import estimate_weighted
from pipeline.vision.points import camera_points
from synth.diagnosis.forward import Prediction, RigModel, project_targets

__all__ = ["STAGES", "StageGap", "Observations", "observe", "stage_statistics", "null_statistics", "stage_gaps",
           "SIGNIFICANCE_SD", "MIN_RATIO", "NULL_REPEATS"]

#: The stages in data-flow order: ``(name, chain, unit)``.
STAGES = (
    ("image", "camera", "sigma"),
    ("centroid", "camera", "px"),
    ("area", "camera", "relative"),
    ("depth", "camera", "mm"),
    ("camera_point", "camera", "mm"),
    ("encoder_point", "encoders", "mm"),
    ("transform", "both", "sigma"),
)
GEOMETRIC = ("centroid", "area", "depth", "camera_point", "encoder_point", "transform")

#: A gap is significant beyond the null's mean plus this many of its standard deviations ...
SIGNIFICANCE_SD = 4.0
#: ... and this factor of its mean (a large sample makes a tiny gap "significant" otherwise).
MIN_RATIO = 1.25
#: Nominal simulations for the noise floors.
NULL_REPEATS = 60


@dataclass(frozen=True, eq=False)
class Observations:
    """The frames seen by both sensors, with everything the diagnosis compares.

    Attributes
    ----------
    frames, points : (N,) int
    sessions : (N,) str
    joints : (N, n) float, rad
    uv : (N, 2) float, px
        Measured centroids.
    area : (N,) float, px²
    area_std : (N,) float, px²
    pixel_std : float, px
    p_encoders : (N, 3) float, mm, base frame
        Nominal forward kinematics of the readings.
    cov_encoders : (N, 3, 3) float, mm²
    p_camera_base : (N, 3) float, mm, base frame
        The camera's points (nominal camera model).
    z_camera : (N,) float, mm
        Their depths in the camera frame.
    quality : dict of str to (N,) float
        Blob photometry: ``plateau``, ``background``, ``contrast``, ``noise_std``,
        ``edge_blur_px``, ``edge_width_px``.
    pairs : list of (int, int)
        Indices (into the N frames) of a planned and an actual frame of one grid point.
    run : pipeline.run.RunResult
    """

    frames: np.ndarray
    points: np.ndarray
    sessions: np.ndarray
    joints: np.ndarray
    uv: np.ndarray
    area: np.ndarray
    area_std: np.ndarray
    pixel_std: float
    p_encoders: np.ndarray
    cov_encoders: np.ndarray
    p_camera_base: np.ndarray
    z_camera: np.ndarray
    quality: dict
    pairs: list
    run: object

    def __len__(self) -> int:
        return len(self.frames)


def observe(run) -> Observations:
    """The frames of a :class:`pipeline.run.RunResult` that both sensors saw.

    Raises
    ------
    ValueError
        Fewer than 3 grid points seen by both sensors at both bases.
    """
    if run.camera is None or run.encoders is None:
        raise ValueError("the diagnosis needs both sensors: images and joint readings")
    cam, enc = run.camera, run.encoders
    bl = run.blobs.by_frame()
    ci = {int(f): k for k, f in enumerate(cam.frames)}
    ei = {int(f): k for k, f in enumerate(enc.frames)}
    by_index = {f.index: f for f in run.ds.frames}
    frames = [f for f in sorted(set(ci) & set(ei))]
    k_c = [ci[f] for f in frames]
    k_e = [ei[f] for f in frames]
    q = {k: np.array([getattr(bl[f].quality, k) for f in frames], float)
         for k in ("plateau", "background", "contrast", "noise_std", "edge_blur_px", "edge_width_px")}
    pos = {f: k for k, f in enumerate(frames)}
    pairs = [(pos[a.index], pos[b.index]) for a, b in run.ds.pairs() if a.index in pos and b.index in pos]
    if len(pairs) < 3:
        raise ValueError(f"only {len(pairs)} grid point(s) seen by both sensors at both bases; the diagnosis needs 3")
    return Observations(
        frames=np.array(frames, int), points=np.array([by_index[f].point for f in frames], int),
        sessions=np.array([by_index[f].session for f in frames]), joints=enc.joints[k_e],
        uv=cam.centroid_uv[k_c], area=cam.area_px2[k_c], area_std=cam.area_std_px2[k_c], pixel_std=cam.pixel_std,
        p_encoders=enc.p_base[k_e], cov_encoders=enc.cov_base[k_e], p_camera_base=cam.p_base[k_c],
        z_camera=cam.p_camera[k_c, 2], quality=q, pairs=pairs, run=run,
    )


@dataclass(frozen=True, eq=False)
class StageGap:
    """One stage's gap against its noise floor.

    Attributes
    ----------
    stage, chain, unit : str
    gap : float
        The statistic on the recorded data.
    noise_floor : float
        Its mean on nominal simulations.
    null_sd : float
        Its standard deviation there.
    significant : bool
    residuals : dict of str to ndarray
        Per-frame residual fields, for the plots.
    heldout : bool or None
        For a stage after a correction: whether ``gap`` is measured on
        held-out points (each frame with the effects fitted without its grid
        point) or in-sample; None for a stage before any correction.
    """

    stage: str
    chain: str
    unit: str
    gap: float
    noise_floor: float
    null_sd: float
    significant: bool
    residuals: dict = field(default_factory=dict)
    heldout: bool | None = None

    @property
    def ratio(self) -> float:
        return float(self.gap / self.noise_floor) if self.noise_floor > 0 else float("inf")

    @property
    def threshold(self) -> float:
        return max(self.noise_floor + SIGNIFICANCE_SD * self.null_sd, MIN_RATIO * self.noise_floor)

    def to_json(self) -> dict:
        return {"stage": self.stage, "chain": self.chain, "gap": self.gap, "unit": self.unit,
                "noise_floor": self.noise_floor, "null_sd": self.null_sd, "threshold": self.threshold,
                "ratio": self.ratio, "significant": self.significant,
                **({} if self.heldout is None else {"heldout": self.heldout})}


def _fit_residuals(pp, pa, cp, ca):
    """Residual norms (mm) of the weighted rigid fit of pairs, and its estimate and covariance."""
    res = estimate_weighted(pp, pa, cp, ca)
    return res.residual_norms_mm, res.T_planned_actual, res.covariance


def stage_statistics(obs: Observations, rig: RigModel, uv, area, p_enc, cov_enc, p_cam, z_cam,
                     pred: Prediction | None = None, model=None, keep: bool = False) -> dict:
    """Every geometric stage's statistic for one set of measurements.

    Parameters
    ----------
    obs : Observations
        For the pairing and the noise figures.
    rig : RigModel
        The simulator's model.
    uv, area : (N, 2), (N,) float
        Measured blobs.
    p_enc, cov_enc : (N, 3), (N, 3, 3) float
        Encoder points (base frame).
    p_cam : (N, 3) float
        Camera points (base frame).
    z_cam : (N,) float
        Their camera-frame depths.
    pred : Prediction, optional
        ``project_targets(rig, p_enc)`` when already computed.
    keep : bool
        Also return the per-frame residual fields.

    Returns
    -------
    dict of str to float (and ``"_fields"`` with the residual fields when ``keep``)
    """
    pred = project_targets(rig, p_enc) if pred is None else pred
    d_uv = uv - pred.centroid_uv
    rel = area / pred.area_px2 - 1.0
    dz = z_cam - pred.p_camera[:, 2]
    dp = p_cam - p_enc
    i_p = [a for a, _ in obs.pairs]
    i_a = [b for _, b in obs.pairs]
    rn_e, T_e, C_e = _fit_residuals(p_enc[i_p], p_enc[i_a], cov_enc[i_p], cov_enc[i_a])
    out = {
        "centroid": float(np.median(np.linalg.norm(d_uv, axis=1))),
        "area": float(np.median(np.abs(rel))),
        "depth": float(np.median(np.abs(dz))),
        "camera_point": float(np.median(np.linalg.norm(dp, axis=1))),
        "encoder_point": float(np.median(rn_e)),
    }
    if model is not None:
        out["transform"] = float(np.sqrt(disagreement(*model, T_e, C_e)[2]))
    if keep:
        out["_fields"] = {"uv": uv, "d_uv": d_uv, "area_rel": rel, "depth_mm": dz, "camera_point_mm": dp,
                          "encoder_residual_mm": rn_e, "pairs": np.array(obs.pairs)}
    return out


def _camera_fit(obs: Observations, model, uv, area, area_std):
    """Camera points from blobs and the camera-only estimate ``(T, covariance)``."""
    p, C = camera_points(model, uv, area, pixel_std=obs.pixel_std, area_std_px2=area_std)
    i_p = [a for a, _ in obs.pairs]
    i_a = [b for _, b in obs.pairs]
    res = estimate_weighted(p[i_p], p[i_a], C[i_p], C[i_a])
    return p, C, res.T_planned_actual, res.covariance


def null_statistics(obs: Observations, rig: RigModel, camera_model, rng: np.random.Generator,
                    repeats: int = NULL_REPEATS) -> dict[str, np.ndarray]:
    """(see below; ``camera_model`` None: the camera-point stages are left out)"""
    return _null(obs, rig, camera_model, rng, repeats)


def _null(obs, rig, camera_model, rng, repeats):
    """Each stage's statistic on nominal simulations of this rig with its stated noise.

    The simulated truth: every grid point where the encoders put it at the
    planned base, and the encoder-only estimate's image of it at the actual
    base (so the two sessions are exactly rigid); measurements drawn about it
    with the encoder points' covariances, the centroid one-sigma and each
    blob's area one-sigma.

    Returns
    -------
    dict of str to (repeats,) float
    """
    i_p = np.array([a for a, _ in obs.pairs])
    i_a = np.array([b for _, b in obs.pairs])
    _, T_e, _ = _fit_residuals(obs.p_encoders[i_p], obs.p_encoders[i_a], obs.cov_encoders[i_p], obs.cov_encoders[i_a])
    truth = obs.p_encoders.copy()
    truth[i_a] = apply_T(invert_T(T_e), truth[i_p])  # rigid, as the nominal model says
    true_blobs = project_targets(rig, truth)
    L = np.linalg.cholesky(obs.cov_encoders + 1e-12 * np.eye(3))
    out: dict[str, list] = {}
    n = len(obs)
    for _ in range(repeats):
        p_enc = truth + np.einsum("nij,nj->ni", L, rng.normal(size=(n, 3)))
        uv = true_blobs.centroid_uv + obs.pixel_std * rng.normal(size=(n, 2))
        area = true_blobs.area_px2 + obs.area_std * rng.normal(size=n)
        if camera_model is None:
            p_cam, z_cam, model = p_enc, true_blobs.p_camera[:, 2], None
        else:
            p_cam, _, T_c, C_c = _camera_fit(obs, camera_model, uv, area, obs.area_std)
            z_cam, model = apply_T(invert_T(camera_model.T_base_camera), p_cam)[:, 2], (T_c, C_c)
        st = stage_statistics(obs, rig, uv, area, p_enc, obs.cov_encoders, p_cam, z_cam, model=model)
        for k, v in st.items():
            out.setdefault(k, []).append(v)
    return {k: np.array(v) for k, v in out.items()}


def stage_gaps(obs: Observations, rig: RigModel, rng: np.random.Generator, *, repeats: int = NULL_REPEATS,
               image_gap: StageGap | None = None, camera_chain: bool = True) -> list[StageGap]:
    """Every stage's gap, noise floor and significance, in data-flow order.

    Parameters
    ----------
    obs : Observations
    rig : RigModel
        The nominal model.
    rng : np.random.Generator
        For the nominal simulations.
    repeats : int
    image_gap : StageGap, optional
        The image stage (:mod:`synth.diagnosis.photometric`), computed apart.
    camera_chain : bool
        Include the stages built on the camera's 3-D points (depth,
        camera_point, transform); False when ``rig`` is not the model the
        run's camera points were made with (a simulator with effects added).

    Returns
    -------
    list of StageGap
    """
    run = obs.run
    camera_model = run.camera.model
    est = run.estimates.get("camera")
    model = None if est is None else (est.result.T_planned_actual, est.result.covariance)
    real = stage_statistics(obs, rig, obs.uv, obs.area, obs.p_encoders, obs.cov_encoders, obs.p_camera_base,
                            obs.z_camera, model=model, keep=True)
    fields = real.pop("_fields")
    null = null_statistics(obs, rig, camera_model if camera_chain else None, rng, repeats)
    out = [image_gap] if image_gap is not None else []
    for name, chain, unit in STAGES:
        if name == "image" or name not in real or name not in null:  # e.g. no camera-only estimate: no transform
            continue
        if not camera_chain and name in ("depth", "camera_point"):
            continue
        mu, sd = float(np.mean(null[name])), float(np.std(null[name], ddof=1))
        g = StageGap(name, chain, unit, float(real[name]), mu, sd, False, fields)
        out.append(StageGap(name, chain, unit, g.gap, mu, sd, g.gap > g.threshold, fields))
    return out
