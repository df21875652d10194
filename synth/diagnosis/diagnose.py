"""``basecal diagnose``: where the sim-to-real gap lies, which unmodelled effect causes it, how far it shrinks.

:func:`diagnose` runs ``basecal run``'s stages on a recorded folder (never its
``truth.json``), then

1. **where** (:mod:`synth.diagnosis.stages`): every stage's gap against the
   nominal simulator, with its noise floor and significance; the first
   significant stage in data-flow order is where the gap lies;
2. **which** (:mod:`synth.diagnosis.candidates`, :mod:`synth.diagnosis.photometric`):
   every candidate effect of the vocabulary fitted on some grid points and
   scored on the others; the best enters the verdict when it saves held-out
   cost beyond its parameters' penalty, shrinks the gap and is of a size a
   real rig has (:data:`PRACTICAL_MAGNITUDE` of its realistic minimum); when
   one is not enough, pairs are tried;
3. **how far**: the gap at every stage before and after the verdict's
   effects (after: on held-out points for every per-frame stage, each frame
   with the effects fitted without its grid point; in-sample for the two
   global rigid fits, ``encoder_point`` and ``transform``), and the share of
   the first significant stage's gap above its noise floor that remains
   (``unexplained``). A gap that no candidate explains stays unexplained; it
   is never forced onto the nearest candidate.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.io.dataset import DatasetWarning
from pipeline.run import run_pipeline
from synth.diagnosis.candidates import CandidateFit, fit_candidate, fold_of_points, geometric_candidates, whitening
from synth.diagnosis.forward import RigModel, predict_blobs
from synth.diagnosis.photometric import (PHOTOMETRIC, fit_combination, heldout_gaps, image_stage, measure_photometry,
                                        photometric_candidates)
from synth.diagnosis.stages import StageGap, observe, stage_gaps, stage_statistics
from synth.model_from_effects import model_from_effects

__all__ = ["Diagnosis", "CandidateReport", "diagnose", "PRACTICAL_MAGNITUDE", "MIN_SCORE", "MIN_SHRINK",
           "PAIR_GAIN", "PAIR_TOP"]

#: A fitted effect counts only when at least this fraction of the smallest size a real rig has.
PRACTICAL_MAGNITUDE = 0.5
#: Least held-out score (cost saved beyond the BIC penalty) for the verdict.
MIN_SCORE = 10.0
#: Least held-out shrink of the gap for the verdict.
MIN_SHRINK = 0.3
#: A pair enters the verdict when its score beats both its singles' by this much (and it explains the gap:
#: its held-out gap within the stage's significance threshold).
PAIR_GAIN = 10.0
#: Pairs are formed from this many best single candidates.
PAIR_TOP = 4
#: Stages whose statistic the candidates' held-out predictions give directly.
HELDOUT_STAGES = ("centroid", "area")


@dataclass(frozen=True, eq=False)
class CandidateReport:
    """A candidate as ``diagnosis.json`` lists it."""

    fit: CandidateFit
    stage: str
    gap_before: float
    gap_after: float

    @property
    def shrink(self) -> float:
        return float(1.0 - self.gap_after / self.gap_before) if self.gap_before > 0 else 0.0

    @property
    def practical(self) -> bool:
        return all(m >= PRACTICAL_MAGNITUDE for m in self.fit.magnitudes)

    @property
    def credible(self) -> bool:
        """Enough to enter the verdict."""
        return (self.fit.score >= MIN_SCORE and self.shrink >= MIN_SHRINK and self.practical
                and self.fit.heldout.get("physics") is None)

    def to_json(self) -> dict:
        e = self.fit.effects
        return {
            "effect": self.fit.name,
            "params": e[0].values() if len(e) == 1 else {x.name: x.values() for x in e},
            "stage": self.stage, "gap_before": self.gap_before, "gap_after": self.gap_after, "shrink": self.shrink,
            "score": self.fit.score, "k": self.fit.k, "magnitude": list(self.fit.magnitudes),
            "credible": self.credible, "physics": self.fit.heldout.get("physics"),
        }


@dataclass(frozen=True, eq=False)
class Diagnosis:
    """The record of a diagnosis (``diagnosis.json`` is :meth:`to_json`).

    Attributes
    ----------
    stages : list of StageGap
    first_stage : str or None
        The first significant stage; None when no stage is significant.
    candidates : list of CandidateReport
        Best first.
    verdict : list of CandidateReport
        The effects that explain the gap (empty when none does, or no gap).
    after : list of StageGap
        Every stage with the verdict's effects in the simulator (empty without
        a verdict); each says whether it is measured on held-out points.
    unexplained : float
        Share of the first significant stage's gap above its noise floor that
        remains with the verdict's effects, on held-out points where the stage
        is per-frame (1 when nothing explains it, 0 without a gap).
    transform : dict
        The camera-only estimate before and after the verdict's effects,
        against the encoder-only one.
    run : pipeline.run.RunResult
    """

    stages: list
    first_stage: str | None
    candidates: list
    verdict: list
    after: list
    unexplained: float
    transform: dict
    run: object = None
    notes: list = field(default_factory=list)
    obs: object = None
    rig: object = None

    def to_json(self) -> dict:
        return {
            "dataset": self.run.dataset if self.run is not None else None,
            "stages": [g.to_json() for g in self.stages],
            "first_stage": self.first_stage,
            "candidates": [c.to_json() for c in self.candidates],
            "verdict": [c.fit.name for c in self.verdict],
            "unexplained": self.unexplained,
            "after": [g.to_json() for g in self.after],
            "transform": self.transform,
            "notes": self.notes,
        }

    def effects(self) -> list:
        """The verdict's fitted effects, in order."""
        return [e for c in self.verdict for e in c.fit.effects]


def _heldout_gap(obs, stage: str, uv, area) -> float:
    if stage == "centroid":
        return float(np.median(np.linalg.norm(obs.uv - uv, axis=1)))
    return float(np.median(np.abs(obs.area / area - 1.0)))


def _report(obs, fit: CandidateFit, stage: str, nominal) -> CandidateReport:
    before = _heldout_gap(obs, stage, nominal.centroid_uv, nominal.area_px2)
    after = _heldout_gap(obs, stage, fit.heldout["uv"], fit.heldout["area"])
    return CandidateReport(fit, stage, before, after)


def _primary_stage(gaps: list[StageGap]) -> str:
    """The held-out stage candidates are judged on: the first significant of centroid / area, else the larger ratio."""
    by = {g.stage: g for g in gaps}
    sig = [s for s in HELDOUT_STAGES if s in by and by[s].significant]
    if sig:
        return sig[0]
    return max(HELDOUT_STAGES, key=lambda s: by[s].ratio if s in by else 0.0)


def _transform(run) -> dict:
    """The camera-only estimate against the encoder-only one, before any correction."""
    c = run.consistency
    out = {"camera_before_sigma": None if c is None else c.sigma, "camera_after_sigma": None, "camera_after": None}
    for s in ("camera", "encoders"):
        e = run.estimates.get(s)
        out[f"{s}_T_planned_actual"] = None if e is None else e.result.T_planned_actual.tolist()
    return out


def diagnose(path: str | os.PathLike, *, rng: np.random.Generator | None = None, progress=None) -> Diagnosis:
    """Diagnose a recorded dataset folder against its nominal simulator.

    Parameters
    ----------
    path : path-like
        The dataset folder (never its ``truth.json``).
    rng : np.random.Generator, optional
        For the nominal simulations (default seeded 0: the same folder gives the same diagnosis).
    progress : callable, optional
        ``progress(step: str)`` after each fitted candidate (a progress bar's update).

    Returns
    -------
    Diagnosis
    """
    rng = np.random.default_rng(0) if rng is None else rng
    tick = progress or (lambda step: None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        run = run_pipeline(path, reference=False)
    obs = observe(run)
    rig = RigModel.nominal(run.ds)
    photometry = measure_photometry(obs, rig)
    gaps = stage_gaps(obs, rig, rng, image_gap=image_stage(obs, rig, run.ds, rng, photometry=photometry))
    tick("stages")
    sig = [g for g in gaps if g.significant]
    first = sig[0].stage if sig else None
    notes = []
    if first is None:
        return Diagnosis(gaps, None, [], [], [], 0.0, _transform(run), run, notes, obs, rig)
    W, folds = whitening(obs, rig), fold_of_points(obs.points)
    nominal = predict_blobs(rig, obs.joints)
    stage = _primary_stage(gaps)
    by_stage = {g.stage: g for g in gaps}
    singles = []
    for cls in geometric_candidates(rig):
        singles.append(_report(obs, fit_candidate(obs, rig, [cls], W, folds), stage, nominal))
        tick(cls.name)
    for fit in photometric_candidates(photometry, folds, progress=tick):
        singles.append(CandidateReport(fit, "image", *heldout_gaps(fit)))
    # best first; a candidate that breaks a rule of physics (synth.diagnosis.photometric) after the others
    singles.sort(key=lambda c: (c.fit.heldout.get("physics") is not None, -c.fit.score))
    verdict = [singles[0]] if singles and singles[0].credible else []
    candidates = list(singles)
    if not verdict or _still_significant(obs, rig, verdict[0].fit.effects, gaps, rng, photometry):
        # one effect is not enough (none is credible, or the best leaves a significant gap): try pairs
        top = [c for c in singles[:PAIR_TOP] if c.fit.score > 0]
        best_score = verdict[0].fit.score if verdict else -np.inf
        for i, a in enumerate(top):
            for b in top[i + 1:]:
                classes = [type(a.fit.effects[0]), type(b.fit.effects[0])]
                fit = fit_combination(obs, rig, classes, photometry, W, folds)
                pair = (CandidateReport(fit, "image", *heldout_gaps(fit)) if all(c in PHOTOMETRIC for c in classes)
                        else _report(obs, fit, stage, nominal))
                tick(pair.fit.name)
                candidates.append(pair)
                # a pair (the flexible option) must explain the gap: its held-out gap within the noise
                explains = pair.gap_after <= by_stage[pair.stage].threshold
                if pair.credible and explains and pair.fit.score > max(a.fit.score, b.fit.score) + PAIR_GAIN \
                        and pair.fit.score > best_score:
                    verdict, best_score = [pair], pair.fit.score
        candidates.sort(key=lambda c: (c.fit.heldout.get("physics") is not None, -c.fit.score))
    after, unexplained, transform = _after(obs, rig, run, gaps, verdict, rng, path, photometry)
    return Diagnosis(gaps, first, candidates, verdict, after, unexplained, transform, run, notes, obs, rig)


def _still_significant(obs, rig, effects, gaps, rng, photometry) -> bool:
    """Whether a held-out-relevant stage stays significant with ``effects`` in the simulator."""
    image = {g.stage: g for g in gaps}.get("image")
    if image is not None and image.significant and image_stage(obs, rig, rng=rng, photometry=photometry,
                                                               effects=effects).significant:
        return True
    after = stage_gaps(obs, rig.with_effects(effects), rng, repeats=20, camera_chain=False)
    by = {g.stage: g for g in after}
    return any(by[s].significant for s in HELDOUT_STAGES)


def _corrected_run(path, effects):
    """``basecal run --model`` with ``effects`` (its warnings silenced: the diagnosis reports its own)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        return run_pipeline(path, reference=False, model=lambda ds: model_from_effects(ds, list(effects)))


def _heldout_stages(path, obs, verdict) -> dict[str, float]:
    """The per-frame geometric stages on held-out points: each frame measured with the verdict's
    effects as fitted without its fold (its grid point), by ``basecal run --model``.

    Returns ``{stage: statistic}`` for centroid, area, depth and camera_point
    (the statistics of :func:`synth.diagnosis.stages.stage_statistics`, over
    all frames); empty when the verdict has no geometric part or a fold's
    model cannot run.
    """
    held = verdict[0].fit.heldout
    fold_effects, folds = held.get("fold_effects"), held.get("folds")
    if not fold_effects:
        return {}
    image_fx = [e for e in verdict[0].fit.effects if type(e) in PHOTOMETRIC]
    n = len(obs)
    vals = {s: np.full(n, np.nan) for s in ("centroid", "area", "depth", "camera_point")}
    for k, fx in fold_effects.items():
        try:
            fixed = _corrected_run(path, tuple(fx) + tuple(image_fx))
            obs_k = observe(fixed)
        except (ValueError, RuntimeError):
            return {}
        st = stage_statistics(obs_k, RigModel.nominal(fixed.ds), obs_k.uv, obs_k.area, obs_k.p_encoders,
                              obs_k.cov_encoders, obs_k.p_camera_base, obs_k.z_camera, keep=True)
        f = st["_fields"]
        pos = {int(fr): i for i, fr in enumerate(obs_k.frames)}
        for j in np.flatnonzero(folds == k):
            i = pos.get(int(obs.frames[j]))
            if i is None:  # the fold's model loses this frame
                continue
            vals["centroid"][j] = np.linalg.norm(f["d_uv"][i])
            vals["area"][j] = abs(f["area_rel"][i])
            vals["depth"][j] = abs(f["depth_mm"][i])
            vals["camera_point"][j] = np.linalg.norm(f["camera_point_mm"][i])
    return {s: float(np.nanmedian(v)) for s, v in vals.items() if np.isfinite(v).sum() >= max(3, n // 2)}


def _heldout_image_gap(verdict) -> float | None:
    """The image stage's held-out gap with the verdict's photometric effects, if it has any."""
    held = verdict[0].fit.heldout
    ph = held if "gap_after" in held else held.get("photometric")
    return None if ph is None else float(ph["gap_after"])


def _after(obs, rig, run, gaps, verdict, rng, path, photometry):
    """Every stage with the verdict's effects in the model, the unexplained share, the transform before/after.

    The stages after are those of ``basecal run --model`` with the verdict's
    effects, compared with the corrected simulator. Each per-frame stage
    (image, centroid, area, depth, camera_point) is measured on held-out
    points: a frame with the effects fitted without its fold (its grid
    point); ``encoder_point`` and ``transform``, which are global rigid fits
    of all frames, with the effects fitted on all frames (``heldout`` false).
    Their noise floors are the corrected simulator's. The unexplained share
    is the first significant stage's held-out gap above its noise floor,
    after against before.
    """
    by = {g.stage: g for g in gaps}
    first = next(g for g in gaps if g.significant)
    if not verdict:
        return [], 1.0, _transform(run)
    effects = [e for c in verdict for e in c.fit.effects]
    transform = _transform(run)
    try:
        fixed = _corrected_run(path, effects)
        obs2 = observe(fixed)
        after = stage_gaps(obs2, RigModel.nominal(fixed.ds), rng,
                           image_gap=image_stage(obs, rig, rng=rng, photometry=photometry, effects=effects))
        c = fixed.consistency
        transform.update({"camera_after_sigma": None if c is None else c.sigma,
                          "camera_after": None if "camera" not in fixed.estimates
                          else fixed.estimates["camera"].result.T_planned_actual.tolist()})
    except (ValueError, RuntimeError):  # the corrected model cannot run (e.g. an image effect only): predictions only
        after = stage_gaps(obs, rig.with_effects(effects), rng, camera_chain=False,
                           image_gap=image_stage(obs, rig, rng=rng, photometry=photometry, effects=effects))
    held = _heldout_stages(path, obs, verdict)
    image_gap = _heldout_image_gap(verdict)
    if image_gap is not None:
        held["image"] = image_gap
    after = [replace(g, gap=held[g.stage], heldout=True) if g.stage in held else replace(g, heldout=False)
             for g in after]
    after = [replace(g, significant=bool(g.gap > g.threshold)) for g in after]
    a = {g.stage: g for g in after}.get(first.stage)
    if a is None:  # the first stage has no counterpart after (e.g. depth with an image effect only)
        stage = verdict[0].stage
        g0, gap_before, gap_after = by[stage], verdict[0].gap_before, verdict[0].gap_after
    else:
        g0, gap_before, gap_after = first, first.gap, a.gap
    excess_before = max(gap_before - g0.noise_floor, 1e-300)
    excess_after = max(gap_after - g0.noise_floor, 0.0)
    unexplained = float(min(1.0, excess_after / excess_before))
    return after, unexplained, transform
