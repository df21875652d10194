"""The camera stage on real photographs of a dot grid: where the model and the photographs differ, and why.

Input is a folder as ROS-Industrial's ``industrial_calibration`` writes it
(:func:`load_cal_folder`): ``cal_data.yaml`` with the nominal intrinsics, the
grid (rows, cols, spacing) and the image list, ``images/``, and ``poses/`` when
the robot's poses were recorded.  Every image's dots are found and measured
(:func:`pipeline.vision.dotgrid.find_dot_grid`); the PnP pose of the grid gives a
reference depth for every dot; depth from each dot's area is compared with it.

The model and its stages
------------------------
The *nominal* model is the paper's: the nominal pinhole ``K`` (no distortion),
and depth from area by eq 17 (a disc facing the camera; its constant, the dot
radius, calibrated on other images).  Its departures from the photographs are
measured stage by stage, in the vocabulary of ``basecal diagnose``:

``image``
    Physically meaningful statistics of the dots and the paper: contrast, the
    edge blur (PSF sigma of the edge fit), the paper's brightness against the
    field radius (vignetting), the share of dots whose surrounding paper clips
    at white.  Descriptive; the nominal image model (a linear sensor, uniform
    light, nothing clipped) is departed from where ``significant``.
``centroid`` (px)
    RMS length of the PnP reprojection residual of the held-out images, each
    with its own pose and the camera fitted on the other images.
``area`` (%)
    RMS of ``log(A_measured / A_model)`` (relative area) of the held-out dots,
    the model's area from the reference pose.
``depth`` (mm)
    RMS of depth from area minus the reference depth, held-out dots.

The reference pose of every image is PnP under the camera the ``centroid``
stage's verdict selects, fitted on all images (with no verdict: the nominal
camera); ``reference`` in the output says which.

Noise floors
------------
The same statistic on synthetic dots (:func:`render_dot`: a disc of the
measured size, blur, contrast and noise, 8 x 8 supersampled) measured by the
same extractor, repeated: what the extraction alone would give on a perfect
model.  ``ratio`` = gap / floor; a stage is ``significant`` when the ratio
passes both a chi-square test (0.1 %) and :data:`SIGNIFICANT_RATIO` (the floor
is a simulation, with its own uncertainty).

Candidate effects
-----------------
Each a named switch of the model (:data:`EFFECTS`, a registry), fitted on the
training images (or dots) and scored on the held-out ones (leave one image
out; a folder of one image: two folds of alternate dots):

``radial_distortion`` (k1, k2), ``tangential_distortion`` (p1, p2),
``focal_error`` (fx, fy), ``principal_point_offset`` (cx, cy): the camera,
fitted by ``cv2.calibrateCamera`` from the nominal K (stage ``centroid``; it
also moves the areas: the distortion's local magnification).
``disc_tilt`` (none): a tilted disc images to an ellipse whose area falls with
the cosine of the tilt (and grows off the axis), which eq 17 ignores; the PnP
normal of the image gives the tilt (stage ``area``).
``edge_bias`` (b, px): the silhouette's edge lies ``b`` px outside (inside)
the printed disc's image, whatever the depth: a threshold bias of the image
chain (sharpening, clipping, gamma).  A printing bias (ink spread, mm) scales
with the dot and is the calibrated radius itself, so it is not separable.
``vignetting`` (beta, px): the edge moves with the local paper level (the
fall-off towards the field's edge, and where the white clips less).
``blur_pixelisation`` (none): the extractor's own bias for dots of this
size and blur, simulated (:func:`extraction_bias`), subtracted.

The area-stage effects are linear in the equivalent radius
``sqrt(A / pi) = r rho + b + beta f - delta``, (``rho``: the model's image radius
of a 1 mm disc at the reference pose, ``f``: the paper's darkening over the
dot's contrast, ``delta``: the simulated bias), so each is one least-squares
fit on the training dots.

Ranking and verdict: every candidate alone is scored by its held-out shrink
``1 - excess_after / excess_before`` (``excess = sqrt(gap^2 - floor^2)``) at its
stage, with a BIC-like score ``n ln(gap_before^2 / gap_after^2) - k ln(n_train)``.
The verdict is built greedily, stage by stage in chain order: the best
candidate is added while its score is positive and it removes at least
:data:`MIN_STEP_SHRINK` of the remaining excess.  ``unexplained`` is the share of
each stage's excess that remains after the verdict; what remains is reported
as such, never forced onto a candidate.

The folder and its dots are read in :mod:`synth.diagnosis.dotgrid_measure`; the
synthetic dots, the candidate effects and the fits in
:mod:`synth.diagnosis.dotgrid_model`; their names are re-exported here.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from cameras.transforms import kabsch, make_T
from pipeline.vision.dotgrid import GridSpec, grid_pose  # GridSpec: re-exported (dg.GridSpec, as before the split)
from synth.diagnosis.dotgrid_measure import (
    _CLIPPED_REL,
    CalFolder,
    CalImage,
    FolderError,
    Measured,
    _Img,
    _images,
    load_cal_folder,
    measure_folder,
    read_image,
)
from synth.diagnosis.dotgrid_model import (
    _SIM_SCALES,
    EFFECTS,
    Effect,
    ModelSpec,
    _Context,
    _fit_camera,
    _Ref,
    extraction_bias,
    register,
    render_dot,
)

__all__ = [
    "FolderError",
    "CalImage",
    "CalFolder",
    "load_cal_folder",
    "read_image",
    "Measured",
    "measure_folder",
    "Effect",
    "EFFECTS",
    "register",
    "ModelSpec",
    "render_dot",
    "extraction_bias",
    "diagnose",
    "export_basecal",
    "SIGNIFICANT_RATIO",
    "MIN_STEP_SHRINK",
]

#: A stage is significant only when its gap is at least this many times its floor.
SIGNIFICANT_RATIO = 1.5
#: A candidate joins the verdict only when it removes at least this share of the remaining excess.
MIN_STEP_SHRINK = 0.05
_CHI2_P = 1e-3  # the chi-square test's false-alarm rate
STAGES = ("image", "centroid", "area", "depth")


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _gaps(res: dict) -> dict:
    return {"centroid": _rms(res["centroid"]), "area": 100.0 * _rms(res["area"]), "depth": _rms(res["depth"])}


def _excess(gap: float, floor: float) -> float:
    return math.sqrt(max(gap * gap - floor * floor, 0.0))


# =========================================================================== the diagnosis
def _floors(ctx: _Context) -> dict:
    """Noise floors of the centroid (px), area (%) and depth (mm) stages: the simulated extractor at each
    image's conditions (its median dot size and shape, blur, contrast and noise)."""
    c2, a2, d2, w = [], [], [], []
    mid = list(_SIM_SCALES).index(1.0)
    for k, im in enumerate(ctx.imgs):
        sim = ctx.sims[k]
        if not np.isfinite(sim["area_std"][mid]):
            continue
        sel = im.ok & im.small
        n = int(sel.sum())
        dof = max(1.0 - 6.0 / (2.0 * max(int(im.ok.sum()), 4)), 0.1)  # the pose's six parameters
        c2.append(float(sim["centroid_ms"][mid]) * dof)
        var_a = float(sim["area_std"][mid]) ** 2
        a2.append(var_a)
        z = ctx.refs[k].p_camera[sel, 2]
        d2.append(float(np.mean((0.5 * z) ** 2)) * var_a)
        w.append(n)
    w = np.array(w, float)
    return {"centroid": math.sqrt(np.average(c2, weights=w)), "area": 100.0 * math.sqrt(np.average(a2, weights=w)),
            "depth": math.sqrt(np.average(d2, weights=w))}


def _significant(gap: float, floor: float, n: int) -> tuple[float, bool]:
    from scipy.stats import chi2

    ratio = gap / floor if floor > 0 else math.inf
    crit = math.sqrt(chi2.ppf(1.0 - _CHI2_P, max(n, 1)) / max(n, 1))
    return ratio, bool(ratio > max(crit, SIGNIFICANT_RATIO))


def _image_stage(m: Measured, imgs: list[_Img]) -> list[dict]:
    """Image statistics: contrast, edge blur, vignetting (paper level against field radius), clipping."""
    W, H = m.image_size
    half_diag = 0.5 * math.hypot(W, H)
    bl, co, clipped, rr, paper = [], [], [], [], []
    for g, im in zip(m.grids, imgs):
        ok = im.ok
        bl.append(np.asarray(g.edge_blur_px)[ok & np.isfinite(g.edge_blur_px)])
        co.append(np.asarray(g.contrast)[ok])
        clipped.append((np.asarray(g.background) <= _CLIPPED_REL * np.asarray(g.contrast) * np.asarray(g.noise_std))[ok])
        rr.append(np.hypot(im.uv[ok, 0] - 0.5 * (W - 1), im.uv[ok, 1] - 0.5 * (H - 1)) / half_diag)
        paper.append(np.asarray(g.background)[ok])
    bl, co, clipped, rr, paper = (np.concatenate(x) for x in (bl, co, clipped, rr, paper))
    rows = [
        {"stage": "image", "statistic": "edge_blur", "value": float(np.median(bl)), "unit": "px",
         "nominal": None, "note": "median PSF sigma of the dots' edge fit (the pixel excluded)"},
        {"stage": "image", "statistic": "contrast", "value": float(np.median(co)), "unit": "",
         "nominal": None, "note": "median dot depth over the local noise"},
        {"stage": "image", "statistic": "clipped_paper", "value": float(100.0 * clipped.mean()), "unit": "%",
         "nominal": 0.0, "significant": bool(clipped.mean() > 0.01),
         "note": "dots whose surrounding paper reads white (clipped): their edge profile is cut on one side"},
    ]
    un = ~clipped
    if un.sum() >= 10 and np.ptp(rr[un]) > 0.1:
        # inverted paper level (0 = white) against the squared field radius: darkening a unit r^2
        A = np.column_stack([np.ones(un.sum()), rr[un] ** 2])
        c0, c1 = np.linalg.lstsq(A, paper[un], rcond=None)[0]
        resid = paper[un] - A @ [c0, c1]
        se = float(np.sqrt(np.sum(resid**2) / max(un.sum() - 2, 1) / np.sum((rr[un] ** 2 - np.mean(rr[un] ** 2)) ** 2)))
        rows.append({"stage": "image", "statistic": "vignetting", "value": float(c1), "unit": "grey levels",
                     "nominal": 0.0, "significant": bool(c1 > 3.0 * se),
                     "note": "the paper's darkening from the centre to the image corner (unclipped paper)"})
    return rows


def _pose_consistency(imgs: list[_Img], refs: list[_Ref]) -> dict | None:
    """Hand-eye check where the robot's poses were recorded: T_base_target through each image."""
    have = [k for k, im in enumerate(imgs) if im.T_base_flange is not None]
    if len(have) < 3:
        return None
    R_g, t_g, R_t, t_t = [], [], [], []
    T_ct = []
    for k in have:
        T = imgs[k].T_base_flange
        R_g.append(T[:3, :3])
        t_g.append(T[:3, 3])
        # the target pose in the camera from the reference (its dots' camera coordinates)
        P, Q = imgs[k].p_target[imgs[k].ok], refs[k].p_camera[imgs[k].ok]
        R, t, _ = kabsch(Q, P)  # Q ~ R P + t
        T_ct.append(make_T(R, t))
        R_t.append(R)
        t_t.append(T_ct[-1][:3, 3])
    try:
        R_fc, t_fc = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=cv2.CALIB_HAND_EYE_PARK)
    except cv2.error:
        return None
    T_fc = make_T(R_fc, np.ravel(t_fc))
    T_bt = [imgs[k].T_base_flange @ T_fc @ T for k, T in zip(have, T_ct)]
    c = np.array([T[:3, 3] for T in T_bt])
    spread = np.linalg.norm(c - np.median(c, axis=0), axis=1)
    return {"n_images": len(have), "T_flange_camera": T_fc.tolist(),
            "target_position_spread_mm": {"rms": _rms(spread), "max": float(spread.max())},
            "per_image_mm": [float(s) for s in spread], "images": [imgs[k].name for k in have]}


def _candidate_rows(ctx: _Context, base: ModelSpec, base_res: dict, floors: dict, stage: str) -> list[dict]:
    rows = []
    n_test = len(base_res[stage])
    for eff in EFFECTS.values():
        if eff.stage != stage:
            continue
        spec = eff.apply(base)
        if spec == base:
            continue
        res = ctx.evaluate(spec)
        g0, g1 = _gaps(base_res)[stage], _gaps(res)[stage]
        e0, e1 = _excess(g0, floors[stage]), _excess(g1, floors[stage])
        k = max(len(eff.params), 1)
        score = n_test * math.log(g0 * g0 / (g1 * g1)) - k * math.log(max(res["n_train"], 2))
        rows.append({"effect": eff.name, "stage": stage, "fits": list(eff.params), "params": dict(res["params"]),
                     "gap_before": g0, "gap_after": g1, "shrink": (1.0 - e1 / e0) if e0 > 0 else 0.0,
                     "score": score, "gaps_after": _gaps(res), "_spec": spec, "_res": res})
    rows.sort(key=lambda r: -r["score"])
    return rows


def diagnose(m: Measured, *, rng: np.random.Generator | None = None, progress: Callable | None = None) -> dict:
    """The diagnosis of a measured folder (see the module notes); a JSON-able dict.

    Parameters
    ----------
    m : Measured
    rng : numpy.random.Generator, optional
        For the synthetic dots of the floors and the blur bias (default seed 0).
    progress : callable, optional
        Called with a short text at each step.

    Returns
    -------
    dict
        ``images`` (per image), ``camera`` (nominal, distortion-only, reference),
        ``depth_models`` (eq 17 and the tilted disc, nominal camera, held out),
        ``stages``, ``first_stage``, ``candidates`` (best first), ``verdict``,
        ``steps`` (the gaps as each verdict effect is added), ``unexplained``
        (per stage), ``pose_consistency`` (with robot poses), ``residuals``
        (for the plots).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    say = progress or (lambda s: None)
    imgs = _images(m)
    folder = m.folder
    say("simulating the extractor at each image's conditions")
    ctx = _Context(imgs, folder.K, m.image_size, rng)
    nominal = ModelSpec()
    ctx.set_reference(nominal)
    nominal_refs = list(ctx.refs)
    floors = _floors(ctx)

    # ---- the centroid stage: the camera
    say("centroid stage: camera candidates")
    steps = []
    spec = nominal
    res = ctx.evaluate(spec)
    steps.append({"added": None, "spec": spec, "res": res})
    cand_rows = []
    verdict = []
    for stage in ("centroid", "area"):
        if stage == "area":
            # the reference: PnP under the camera the centroid stage chose, on all images
            ctx.set_reference(spec)
            ctx.ref_label = "nominal camera" if spec.camera_key == nominal.camera_key else (
                "camera fitted on all images: " + ", ".join(e for e in verdict))
            res = ctx.evaluate(spec)
            steps.append({"added": "(reference: " + ctx.ref_label + ")", "spec": spec, "res": res})
            say("area stage: area candidates")
        first = True
        while True:
            rows = _candidate_rows(ctx, spec, res, floors, stage)
            if first:
                cand_rows += rows
                first = False
            if not rows:
                break
            best = rows[0]
            e0 = _excess(_gaps(res)[stage], floors[stage])
            e1 = _excess(_gaps(best["_res"])[stage], floors[stage])
            if not (best["score"] > 0 and e0 > 0 and (e0 - e1) >= MIN_STEP_SHRINK * e0):
                break
            spec, res = best["_spec"], best["_res"]
            verdict.append(best["effect"])
            steps.append({"added": best["effect"], "spec": spec, "res": res})
    final = res

    # ---- the stage table: the nominal model's gaps, floors, significance
    g_nom = _gaps(steps[0]["res"])
    stages = _image_stage(m, imgs)
    first_stage = next((r["stage"] for r in stages if r.get("significant")), None)
    units = {"centroid": "px", "area": "%", "depth": "mm"}
    unexplained = {}
    for st in ("centroid", "area", "depth"):
        n = len(steps[0]["res"][st])
        ratio, sig = _significant(g_nom[st], floors[st], n)
        stages.append({"stage": st, "chain": "camera", "gap": g_nom[st], "unit": units[st],
                       "noise_floor": floors[st], "ratio": ratio, "significant": sig,
                       "gap_after": _gaps(final)[st]})
        if sig and first_stage is None:
            first_stage = st
        e0, e1 = _excess(g_nom[st], floors[st]), _excess(_gaps(final)[st], floors[st])
        unexplained[st] = (e1 / e0) if e0 > 0 else 0.0
    first_geometric = next((r["stage"] for r in stages if r["stage"] != "image" and r["significant"]), None)

    # ---- the literal tables: PnP per image (nominal, distortion-only, reference); depth models
    say("tables")
    dist_only = replace(nominal, dist_terms=frozenset({"k1", "k2", "p1", "p2"})) if len(imgs) >= 2 else nominal
    cam_d = _fit_camera(dist_only, imgs, [im.ok for im in imgs], folder.K, m.image_size)
    law = _eval_against(ctx, nominal, nominal_refs)
    disc = _eval_against(ctx, replace(nominal, area_model="disc"), nominal_refs)
    images = []
    for k, (im, g) in enumerate(zip(imgs, m.grids)):
        p_nom = grid_pose(im.p_target, im.uv, folder.K, folder.dist, used=im.ok)
        p_d = grid_pose(im.p_target, im.uv, cam_d.K, cam_d.dist, used=im.ok)
        tilt = math.degrees(math.acos(min(1.0, abs(float(p_nom.normal_camera[2])))))
        row = {"image": im.name, "dots_found": int(g.grid.n), "dots_measured": int(im.ok.sum()),
               "rejected": {r: int(sum(1 for x in g.rejected if x == r)) for r in set(g.rejected) if r},
               "depth_mm": float(np.median(p_nom.p_camera[:, 2])), "tilt_deg": tilt,
               "dot_radius_px": float(np.median(np.sqrt(im.area[im.ok & im.small] / math.pi))),
               "edge_blur_px": im.blur, "contrast": im.contrast,
               "pnp_rms_px": {"nominal": p_nom.rms_px, "distortion": p_d.rms_px, "reference": ctx.refs[k].rms_px}}
        for name, r in (("area_law", law), ("disc", disc), ("final", final)):
            e = r["depth"][r["image"] == k]
            row.setdefault("depth_error_mm", {})[name] = {"rms": _rms(e), "mean": float(np.mean(e)) if e.size else
                                                          math.nan}
        images.append(row)

    cand_out = sorted(cand_rows, key=lambda r: -r["score"])
    result = {
        "folder": str(folder.root),
        "grid": {"rows": folder.grid.rows, "cols": folder.grid.cols, "spacing_mm": folder.grid.spacing_mm},
        "image_size": list(m.image_size),
        "n_images": len(imgs),
        "images_without_grid": [{"image": n, "reason": r} for n, r in m.failed],
        "held_out": "leave one image out" if len(imgs) >= 2 else "two folds of alternate dots (one image)",
        "camera": {
            "nominal": {"K": folder.K.tolist(), "dist": folder.dist.tolist()},
            "distortion_only": {"K": cam_d.K.tolist(), "dist": cam_d.dist.tolist(),
                                "note": "k1, k2, p1, p2 fitted on all images with the nominal K held"},
            "reference": {"K": ctx.ref_cam.K.tolist(), "dist": ctx.ref_cam.dist.tolist(), "label": ctx.ref_label},
        },
        "images": images,
        "depth_models": {
            "reference": "PnP, nominal camera",
            "area_law": _model_summary(law),
            "disc": _model_summary(disc),
        },
        "stages": stages,
        "first_stage": first_stage,
        "first_geometric_stage": first_geometric,
        "candidates": [{k: v for k, v in r.items() if not k.startswith("_")} for r in cand_out],
        "verdict": verdict,
        "steps": [{"added": s["added"], **{f"{st}": _gaps(s["res"])[st] for st in ("centroid", "area", "depth")},
                   "depth_relative_pct": 100.0 * _rms(s["res"]["depth"] / s["res"]["z"]),
                   "params": s["res"]["params"]} for s in steps],
        "unexplained": unexplained,
        "noise_floors": floors,
        "pose_consistency": {"nominal": _pose_consistency(imgs, nominal_refs),
                             "reference": _pose_consistency(imgs, ctx.refs)} if len(imgs) >= 3 else None,
        "residuals": _residuals(ctx, steps, imgs),
        "notes": list(folder.notes),
    }
    return result


def _eval_against(ctx: _Context, spec: ModelSpec, refs: list[_Ref]) -> dict:
    """Held-out residuals of ``spec`` against another reference (the nominal PnP for the depth tables)."""
    keep = ctx.refs
    ctx.refs = refs
    try:
        return ctx.evaluate(spec)
    finally:
        ctx.refs = keep


def _model_summary(res: dict) -> dict:
    e = res["depth"]
    return {"depth_rms_mm": _rms(e), "depth_mean_mm": float(np.mean(e)), "depth_rms_pct": 100.0 * _rms(e / res["z"]),
            "area_rms_pct": 100.0 * _rms(res["area"]), "radius_mm": res["params"]["radius_mm"]}


def _residuals(ctx: _Context, steps: list, imgs: list[_Img]) -> dict:
    """Per-dot held-out residuals of the nominal and the final model, for the plots."""
    out = {}
    for label, s in (("nominal", steps[0]), ("final", steps[-1])):
        res = s["res"]
        out[label] = {"area_log": res["area"].tolist(), "depth_mm": res["depth"].tolist(), "z_mm": res["z"].tolist(),
                      "image": res["image"].astype(int).tolist()}
        # centroid residual vectors per image under this model's camera (fitted on the other images)
        vec = []
        for f, (_, te) in enumerate(ctx.folds):
            cam = ctx.camera(s["spec"], f)
            for k, (im, msk) in enumerate(zip(imgs, te)):
                if msk.any():
                    pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=msk)
                    vec += [[float(u), float(v), float(du), float(dv)]
                            for (u, v), (du, dv) in zip(im.uv[msk], pose.residual_uv[msk])]
        out[label]["centroid_uv_duv"] = vec
    # the area residuals' field position (image centre distance), same order as area_log
    W, H = ctx.image_size
    rad = []
    for f, (_, te) in enumerate(ctx.folds):
        for k, (im, msk) in enumerate(zip(imgs, te)):
            sel = msk & im.small
            rad += np.hypot(im.uv[sel, 0] - 0.5 * (W - 1), im.uv[sel, 1] - 0.5 * (H - 1)).tolist()
    out["field_radius_px"] = rad
    return out


# =========================================================================== basecal's own formats
def export_basecal(m: Measured, d: dict, out_dir) -> dict:
    """The folder's camera, target and observations in basecal's formats, where they apply.

    Writes into ``out_dir``:

    ``camera.json``
        ``{"nominal": {...}, "calibrated": {...}}``, each a ``camera`` block of
        ``dataset.json`` (``image_size``, ``K``, ``dist``): the folder's intrinsics
        and the reference camera of the diagnosis.  No ``T_base_camera``: this
        camera rides on the robot; ``T_flange_camera`` (hand-eye) is added when the
        robot's poses were recorded.
    ``target.json``
        A ``target`` block: ``{"shape": "disc", "radius": r, "area_law": {"A0", "z0"}}``
        with ``r`` the printed radius of the verdict's model and eq 17's constant
        (the radius eq 17 fits) at ``z0`` the median reference depth.
    ``observations.json``
        Per image: its copy's path, ``T_base_flange`` (mm, or null),
        ``T_camera_target`` (mm, the reference PnP) and every dot's centre, area
        and whether it was measured.
    ``images/``
        The photographs, copied unchanged.

    Parameters
    ----------
    m : Measured
    d : dict
        :func:`diagnose`'s result.
    out_dir : path-like
        Created when missing.

    Returns
    -------
    dict
        The written paths.
    """
    import shutil

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    size = [int(m.image_size[0]), int(m.image_size[1])]
    cam = {"nominal": {"image_size": size, "K": m.folder.K.tolist(), "dist": m.folder.dist.tolist()},
           "calibrated": {"image_size": size, "K": d["camera"]["reference"]["K"],
                          "dist": d["camera"]["reference"]["dist"], "note": d["camera"]["reference"]["label"]}}
    pc = (d.get("pose_consistency") or {}).get("reference")
    if pc:
        cam["calibrated"]["T_flange_camera"] = pc["T_flange_camera"]
    steps = d["steps"]
    radius = float(steps[-1]["params"]["radius_mm"])
    r_law = float(d["depth_models"]["area_law"]["radius_mm"])
    K = np.asarray(d["camera"]["nominal"]["K"])
    z0 = float(np.median([i["depth_mm"] for i in d["images"]]))
    target = {"shape": "disc", "radius": radius,
              "area_law": {"A0": math.pi * K[0, 0] * K[1, 1] * r_law**2 / z0**2, "z0": z0},
              "note": "radius: the printed dot's, by the verdict's model; area_law: eq 17's constant (the radius eq 17 "
                      "fits), for a disc facing the camera at z0"}
    obs = []
    for g, im in zip(m.grids, m.images):
        dst = out / "images" / Path(im.name).name
        shutil.copyfile(im.path, dst)
        pose = grid_pose(g.points_target(), g.centroid_uv, np.asarray(d["camera"]["reference"]["K"]),
                         np.asarray(d["camera"]["reference"]["dist"]), used=g.ok)
        obs.append({"image": f"images/{dst.name}",
                    "T_base_flange": im.T_base_flange.tolist() if im.T_base_flange is not None else None,
                    "T_camera_target": pose.T_camera_target.tolist(),
                    "dots": {"uv": np.round(g.centroid_uv, 4).tolist(),
                             "area_px2": [None if not np.isfinite(a) else round(float(a), 4) for a in g.area_px2],
                             "measured": g.ok.tolist()}})
    paths = {"camera": out / "camera.json", "target": out / "target.json", "observations": out / "observations.json"}
    grid = {"rows": m.folder.grid.rows, "cols": m.folder.grid.cols, "spacing_mm": m.folder.grid.spacing_mm}
    for key, obj in (("camera", cam), ("target", target), ("observations", {"grid": grid, "images": obs})):
        paths[key].write_text(json.dumps(obj, indent=1, allow_nan=False) + "\n")
    paths["images"] = out / "images"
    return paths
