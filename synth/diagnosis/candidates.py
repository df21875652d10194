"""Which effect: fit each candidate unmodelled effect to the recorded blobs, score it on held-out points.

A geometric candidate (camera geometry, target, robot: :mod:`synth.effects`)
changes where the simulator puts every frame's blob. Its free parameters are
fitted by robust least squares (scipy) to the whitened blob residuals of a
subset of the grid points and scored on the others (:data:`FOLDS`-fold
cross-validation by grid point, both sessions of a point in the same fold),
so that a flexible effect cannot win by over-fitting:

* ``score = C_nominal - C_effect - k ln(n)``: the held-out robust cost
  (twice the negative log-likelihood) the effect saves, less a BIC penalty
  for its ``k`` free parameters;
* ``gap_before``, ``gap_after``: a stage's statistic on the held-out
  predictions without and with the effect; ``shrink = 1 - gap_after / gap_before``.

The whitening: each frame's residual ``(du, dv, dA)`` against its covariance
``J C_encoders J^T + diag(s_px^2, s_px^2, s_A^2)`` (``J`` the blob's
derivative with respect to the target centre), so the encoders' noise counts
where it moves the blob.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from synth.diagnosis.forward import RigModel, predict_blobs, project_targets
from synth.diagnosis.stages import Observations
from synth.effects import VOCABULARY, CameraTilt, Effect

__all__ = ["CandidateFit", "FREE_PARAMS", "geometric_candidates", "fit_candidate", "whitening", "FOLDS",
           "magnitude", "fold_of_points"]

#: Cross-validation folds (by grid point).
FOLDS = 4
#: Robust loss scale of the whitened residuals (soft L1 beyond it).
LOSS_SCALE = 3.0
#: Function evaluations of one fit.
MAX_NFEV = 80
#: A fit searches within this many times each parameter's largest realistic value.
FIT_RANGE = 4.0
#: Whitened residual assigned to a frame an effect cannot image (a target behind the port).
UNIMAGEABLE = 1.0e3

#: The parameters each geometric candidate fits; the others keep the class's defaults.
FREE_PARAMS = {
    "radial_distortion": ("k1", "k2"),
    "flat_port_refraction": ("distance_mm",),
    "camera_tilt": ("rx", "ry"),
    "camera_misalignment": ("phi",),
    "focal_error": ("scale",),
    "target_radius_error": ("rel",),
    "encoder_offset": ("q1", "q2", "q3", "q4", "q5", "q6"),
    "link_length_error": ("a1", "a2", "a3", "a4", "a5", "a6", "d1", "d2", "d3", "d4", "d5", "d6"),
}


def geometric_candidates(rig: RigModel) -> list[type]:
    """The vocabulary's geometric effects that can act on this rig."""
    return [VOCABULARY[n] for n in FREE_PARAMS if n in VOCABULARY and rig.supports(VOCABULARY[n])]


def fold_of_points(points: np.ndarray, folds: int = FOLDS) -> np.ndarray:
    """Each frame's fold: grid points dealt round-robin in a fixed shuffled order (seeded by the point set)."""
    uniq = np.unique(points)
    rng = np.random.default_rng(len(uniq))
    order = rng.permutation(len(uniq))
    fold = {int(uniq[i]): k % folds for k, i in enumerate(order)}
    return np.array([fold[int(p)] for p in points])


def whitening(obs: Observations, rig: RigModel, h_mm: float = 0.05) -> np.ndarray:
    """(N, 3, 3) lower-triangular inverse square roots of each frame's ``(u, v, A)`` covariance."""
    n = len(obs)
    J = np.empty((n, 3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h_mm
        a, b = project_targets(rig, obs.p_encoders + d), project_targets(rig, obs.p_encoders - d)
        J[:, :2, j] = (a.centroid_uv - b.centroid_uv) / (2 * h_mm)
        J[:, 2, j] = (a.area_px2 - b.area_px2) / (2 * h_mm)
    S = J @ obs.cov_encoders @ np.transpose(J, (0, 2, 1))
    S[:, 0, 0] += obs.pixel_std**2
    S[:, 1, 1] += obs.pixel_std**2
    S[:, 2, 2] += obs.area_std**2
    return np.linalg.inv(np.linalg.cholesky(S))


def magnitude(effect: Effect) -> float:
    """How large an effect is against the smallest a real rig has: ``max |value| / realistic minimum``."""
    if isinstance(effect, CameraTilt):
        return effect.tilt / effect.TILT_RANGE[0]
    free = FREE_PARAMS.get(effect.name, tuple(p.name for p in effect.params))
    vals = [abs(getattr(effect, p.name)) / p.realistic[0] for p in effect.params if p.name in free and p.realistic[0] > 0]
    return float(max(vals)) if vals else 0.0


def _build(cls, names, theta) -> Effect:
    return cls(**dict(zip(names, (float(t) for t in theta))))


def _rho(z2: np.ndarray) -> np.ndarray:
    """scipy's soft_l1 on squared whitened residuals, scaled: ``2 c^2 (sqrt(1 + z2 / c^2) - 1)``."""
    c2 = LOSS_SCALE**2
    return 2.0 * c2 * (np.sqrt(1.0 + z2 / c2) - 1.0)


@dataclass(frozen=True, eq=False)
class CandidateFit:
    """One candidate (or a combination) fitted and cross-validated.

    Attributes
    ----------
    effects : tuple of Effect
        Fitted on all frames.
    k : int
        Free parameters.
    cost_nominal, cost_effect : float
        Held-out robust costs without and with the effect.
    score : float
        ``cost_nominal - cost_effect - k ln(n)``.
    heldout : dict
        Held-out predictions: ``uv`` (N, 2), ``area`` (N,), frame by frame;
        ``folds`` (N,) int, each frame's fold, and ``fold_effects``, the
        effects fitted without each fold (``{fold: tuple of Effect}``), from
        which every stage can be measured on held-out points.
    magnitudes : tuple of float
        :func:`magnitude` of each fitted effect.
    """

    effects: tuple
    k: int
    cost_nominal: float
    cost_effect: float
    score: float
    heldout: dict = field(default_factory=dict)
    magnitudes: tuple = ()

    @property
    def name(self) -> str:
        return "+".join(e.name for e in self.effects)


def _residuals(obs, rig, W, idx, effects):
    m = rig.with_effects(effects) if effects else rig
    pr = predict_blobs(m, obs.joints[idx])
    r = np.column_stack([obs.uv[idx] - pr.centroid_uv, obs.area[idx] - pr.area_px2])
    return np.einsum("nij,nj->ni", W[idx], r), pr


def _fit(obs, rig, W, idx, classes, x0=None):
    from scipy.optimize import least_squares

    specs = [(cls, FREE_PARAMS[cls.name]) for cls in classes]
    params = [cls.param(n) for cls, names in specs for n in names]
    scale = np.array([p.realistic[1] for p in params])
    # within the physical range and a few times the realistic one (what the prior allows anyway)
    lo = np.array([max(p.hard[0], -FIT_RANGE * p.realistic[1]) for p in params])
    hi = np.array([min(p.hard[1], FIT_RANGE * p.realistic[1]) for p in params])
    if x0 is None:
        x0 = np.array([0.0 if p.hard[0] < 0 < p.hard[1] else 0.5 * sum(p.realistic) for p in params])
    x0 = np.clip(x0, lo + 1e-12 * scale, hi - 1e-12 * scale)

    def effects(theta):
        out, k = [], 0
        for cls, names in specs:
            out.append(_build(cls, names, theta[k:k + len(names)]))
            k += len(names)
        return out

    def fun(theta):
        try:
            r, _ = _residuals(obs, rig, W, idx, effects(theta))
        except ValueError:  # a parameter that puts a target behind the port or the camera
            return np.full(3 * len(idx) + len(theta), UNIMAGEABLE)
        prior = theta / scale  # the realistic range as a prior: a real rig is rarely beyond it
        return np.concatenate([r.ravel(), prior])

    sol = least_squares(fun, x0, x_scale=scale, bounds=(lo, hi), loss="soft_l1", f_scale=LOSS_SCALE,
                        max_nfev=MAX_NFEV, method="trf")
    return effects(sol.x), sol.x


def fit_candidate(obs: Observations, rig: RigModel, classes, W: np.ndarray | None = None,
                  folds: np.ndarray | None = None) -> CandidateFit:
    """Fit one effect (or a combination) with cross-validation by grid point.

    Parameters
    ----------
    obs : Observations
    rig : RigModel
        The nominal model.
    classes : sequence of Effect subclasses
        Geometric candidates (names in :data:`FREE_PARAMS`).
    W : (N, 3, 3) float, optional
        :func:`whitening` (computed when absent).
    folds : (N,) int, optional
        :func:`fold_of_points` (computed when absent).

    Returns
    -------
    CandidateFit
    """
    classes = list(classes)
    W = whitening(obs, rig) if W is None else W
    folds = fold_of_points(obs.points) if folds is None else folds
    n = len(obs)
    uv_ho, area_ho = np.empty((n, 2)), np.empty(n)
    c_nom = c_eff = 0.0
    everything = np.arange(n)
    full, theta = _fit(obs, rig, W, everything, classes)
    fold_effects = {}
    for k in np.unique(folds):
        train, test = np.flatnonzero(folds != k), np.flatnonzero(folds == k)
        fx, _ = _fit(obs, rig, W, train, classes, x0=theta)
        fold_effects[int(k)] = tuple(fx)
        try:
            r_e, pr = _residuals(obs, rig, W, test, fx)
        except ValueError:  # the fold's fit cannot image a held-out frame
            r_e, pr = np.full((len(test), 3), UNIMAGEABLE), _residuals(obs, rig, W, test, [])[1]
        r_0, _ = _residuals(obs, rig, W, test, [])
        c_eff += float(np.sum(_rho(np.sum(r_e**2, axis=1))))
        c_nom += float(np.sum(_rho(np.sum(r_0**2, axis=1))))
        uv_ho[test], area_ho[test] = pr.centroid_uv, pr.area_px2
    kpar = sum(len(FREE_PARAMS[c.name]) for c in classes)
    score = c_nom - c_eff - kpar * np.log(3 * n)
    held = {"uv": uv_ho, "area": area_ho, "folds": np.asarray(folds), "fold_effects": fold_effects}
    return CandidateFit(tuple(full), kpar, c_nom, c_eff, float(score), held, tuple(magnitude(e) for e in full))
