"""The measurement of one candidate of the blob extraction, in its own window.

Steps 5 to 11 of the module notes of :mod:`pipeline.vision.blobs`
(:func:`_refine`): the local background (a sigma-clipped quadratic surface,
:func:`_fit_background`), the plateau and the level, the coverage moments,
the half-level contour (:func:`_polygon_moments`: circularity and the contour
centroid), the saturation, the edge silhouette
(:func:`pipeline.vision.limb._edge_silhouette`), the rivals, and the refusals.

Part of :mod:`pipeline.vision.blobs` until it was split by idea (whose
:func:`~pipeline.vision.blobs.extract_blob` and
:func:`~pipeline.vision.blobs.measure_blob` call :func:`_refine`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from skimage import measure

from pipeline.vision.blob_detection import _Cand, _robust_loc_scale
from pipeline.vision.blob_records import Blob, BlobEllipse, BlobParams, BlobQuality, BlobRejected
from pipeline.vision.limb import _edge_silhouette, _median

_MAX_BG_SAMPLES = 6000  # background pixels used for the local surface fit


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def _polygon_moments(c: np.ndarray) -> np.ndarray:
    """Signed raw moments (m00, m10, m01, m20, m11, m02) and perimeter of a closed polygon.

    ``c`` is (K, 2) as (x, y); the last vertex may repeat the first.
    """
    x = c[:, 0]
    y = c[:, 1]
    x2 = np.roll(x, -1)
    y2 = np.roll(y, -1)
    a = x * y2 - x2 * y
    m00 = a.sum() / 2.0
    m10 = ((x + x2) * a).sum() / 6.0
    m01 = ((y + y2) * a).sum() / 6.0
    m20 = ((x * x + x * x2 + x2 * x2) * a).sum() / 12.0
    m02 = ((y * y + y * y2 + y2 * y2) * a).sum() / 12.0
    m11 = ((x * y2 + 2 * x * y + 2 * x2 * y2 + x2 * y) * a).sum() / 24.0
    per = np.hypot(x2 - x, y2 - y).sum()
    return np.array([m00, m10, m01, m20, m11, m02, per])


def _ellipse_from_central(mu20: float, mu11: float, mu02: float) -> tuple[float, float, float]:
    """Semi-axes (major, minor) and angle of the uniform ellipse with these central moments / area."""
    tr = mu20 + mu02
    d = math.sqrt(max(0.0, (mu20 - mu02) ** 2 + 4.0 * mu11 * mu11))
    l1 = max(0.0, (tr + d) / 2.0)
    l2 = max(0.0, (tr - d) / 2.0)
    ang = 0.5 * math.atan2(2.0 * mu11, mu20 - mu02)
    if ang <= -math.pi / 2:
        ang += math.pi
    return 2.0 * math.sqrt(l1), 2.0 * math.sqrt(l2), ang


def _lsq(A: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations (the columns are centred and scaled,
    so they are well conditioned; much faster than an SVD on a busy core)."""
    try:
        return np.linalg.solve(A.T @ A, A.T @ z)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, z, rcond=None)[0]


def _fit_background(xx, yy, gw, bgm, sigma_floor):
    """Robust quadratic (plane when samples are few) fit of the background samples.

    Returns the surface over the window and the robust std of its residual,
    or ``(None, sigma_floor)`` when there are too few samples.
    """
    nb = int(bgm.sum())
    if nb < 30:
        return None, sigma_floor
    idx = np.flatnonzero(bgm)
    if idx.size > _MAX_BG_SAMPLES:  # a regular subsample keeps big windows fast
        idx = idx[:: int(math.ceil(idx.size / _MAX_BG_SAMPLES))]
    xs = xx.ravel()[idx].astype(np.float64)  # xx, yy are contiguous
    ys = yy.ravel()[idx].astype(np.float64)
    zs = gw.ravel()[idx].astype(np.float64)
    xc, yc = 0.5 * (xx.shape[1] - 1), 0.5 * (xx.shape[0] - 1)
    sc = max(xc, yc, 1.0)
    xn, yn = (xs - xc) / sc, (ys - yc) / sc
    cols = [np.ones_like(xn), xn, yn]
    if nb >= 120:
        cols += [xn * xn, xn * yn, yn * yn]
    A = np.column_stack(cols)
    keep = np.ones(zs.size, bool)
    coef = np.zeros(A.shape[1])
    coef[0] = float(_median(zs))
    # sigma clipping; the scale is the MAD on the first round (a generous 4 sigma),
    # then the clipped std corrected for the 3-sigma truncation (/0.98658), which,
    # unlike the MAD, is not quantised by integer grey levels
    for it in range(4):
        if keep.sum() < 2 * A.shape[1]:
            break
        coef = _lsq(A[keep], zs[keep])
        r = zs - A @ coef
        if it == 0:
            s = 4.0 / 3.0 * _robust_loc_scale(r)[1]
        else:
            s = float(r[keep].std()) / 0.98658
        new_keep = np.abs(r) < 3.0 * max(s, sigma_floor)
        if it >= 1 and np.array_equal(new_keep, keep):
            break  # a fixed point: the rounds left would repeat this one to the bit
        keep = new_keep
    resid = zs - A @ coef
    noise = float(resid[keep].std()) / 0.98658 if keep.sum() >= 10 else 0.0
    noise = max(noise, sigma_floor)
    xw = ((xx - xc) / sc).astype(np.float32)
    yw = ((yy - yc) / sc).astype(np.float32)
    c = coef.astype(np.float32)
    surf = c[0] + c[1] * xw + c[2] * yw
    if c.size == 6:
        surf = surf + c[3] * xw * xw + c[4] * xw * yw + c[5] * yw * yw
    return surf.astype(np.float32), noise


def _fmt_uv(uv) -> str:
    return f"({uv[0]:.1f}, {uv[1]:.1f})"


# --------------------------------------------------------------------------
# one candidate in its window
# --------------------------------------------------------------------------


def _refine(a, g, d, med_d, labels, best: _Cand, cands, n_candidates, sigma_floor, sat_level,
            min_area_px2, expected_area, params: BlobParams) -> Blob:
    h, w = g.shape
    margin = int(max(8, min(32, math.ceil(0.5 * max(best.w, best.h)))))
    x0 = max(0, best.x - margin)
    y0 = max(0, best.y - margin)
    x1 = min(w, best.x + best.w + margin)
    y1 = min(h, best.y + best.h + margin)
    gw = g[y0:y1, x0:x1]
    lw = labels.window(x0, y0, x1, y1)
    wh, ww = gw.shape
    yy, xx = np.mgrid[0:wh, 0:ww].astype(np.float32)

    # ---- local background: robust quadratic surface on pixels away from every candidate
    ker = np.ones((3, 3), np.uint8)
    seeds = (lw > 0).astype(np.uint8)
    bgm = cv2.dilate(seeds, ker, iterations=3) == 0
    surf, noise = _fit_background(xx, yy, gw, bgm, sigma_floor)
    if surf is None:  # the window is all target: fall back to the coarse background
        surf = (g[y0:y1, x0:x1] - d[y0:y1, x0:x1] + np.float32(med_d)).astype(np.float32)
    dw = gw - surf

    # ---- plateau, level, region, edge band (two passes: the second takes the
    # plateau from the interior beyond the edge band, which is free of edge pixels)
    comp = lw == best.label
    vals = dw[comp]
    p95 = float(np.percentile(vals, 95))
    core = vals[vals > 0.75 * p95]
    plateau = float(_median(core)) if core.size else p95
    pk_idx = int(np.argmax(np.where(comp, dw, -np.inf)))
    py, px = divmod(pk_idx, ww)
    for _pass in range(2):
        if not plateau > 0:
            raise BlobRejected(
                "low_contrast", f"blob at {_fmt_uv(best.centroid)} is not brighter than its surroundings"
            )
        level = params.level_fraction * plateau
        half = (dw > level).view(np.uint8)
        if not half[py, px]:
            half = half.copy()
            half[py, px] = 1
        _, hl = cv2.connectedComponents(half, connectivity=8, ltype=cv2.CV_32S)
        region = hl == hl[py, px]
        r8 = region.view(np.uint8)
        n_above = int(region.sum())
        # edge width from the 25 % / 75 % pixel counts over the perimeter
        near = cv2.dilate(r8, ker, iterations=4).view(bool)
        n25 = int(((dw > 0.25 * plateau) & near).sum())
        n75 = int((region & (dw > 0.75 * plateau)).sum())
        edge_w = max(0.0, (n25 - n75) / (2.0 * math.sqrt(math.pi * max(n_above, 1))))
        # band half-width: 2.5 sigma of the edge blur (a 25-75 % width is 1.349 sigma)
        kf = min(12.0, max(1.0, 2.5 * edge_w / 1.349)) + 0.5
        din = cv2.distanceTransform(r8, cv2.DIST_L2, cv2.DIST_MASK_5)
        interior = din > kf
        if _pass == 0:
            if int(interior.sum()) < 8:  # small blob: its deepest pixels
                interior = din >= max(1.0, float(din.max()) - 1.5)
            plateau = float(_median(dw[interior]))
    dout = cv2.distanceTransform(1 - r8, cv2.DIST_L2, cv2.DIST_MASK_5)
    band = (region & ~interior) | ((dout <= kf) & ~region)
    touches = bool(
        (x0 == 0 and region[:, 0].any())
        or (y0 == 0 and region[0, :].any())
        or (x1 == w and region[:, -1].any())
        or (y1 == h and region[-1, :].any())
    )

    # ---- coverage weights: 1 inside, D / P in the edge band, 0 outside
    wgt = region.astype(np.float32)
    wgt[band] = np.clip(dw[band] / plateau, -0.5, 1.5)
    m00 = float(wgt.sum())
    if m00 <= 0:
        raise BlobRejected("low_contrast", f"blob at {_fmt_uv(best.centroid)} has no measurable area")
    cx = float((wgt * xx).sum()) / m00
    cy = float((wgt * yy).sum()) / m00
    dx = xx - cx
    dy = yy - cy
    mu20 = float((wgt * dx * dx).sum()) / m00 - 1.0 / 12.0
    mu02 = float((wgt * dy * dy).sum()) / m00 - 1.0 / 12.0
    mu11 = float((wgt * dx * dy).sum()) / m00
    area = m00

    # ---- half-level contour of the region (and its holes): circularity and the
    # contour centroid.  Pixels outside the region are capped just below the level,
    # which removes every other island but keeps the values the crossings between
    # region and neighbours are interpolated from (those neighbours are below the
    # level anyway: the region is 8-connected).
    below = np.float32(level - 1e-3 * abs(plateau))
    vals_c = np.where(region, dw, np.minimum(dw, below))
    pad = np.pad(vals_c, 1, mode="constant", constant_values=below)
    contours = measure.find_contours(pad, level, fully_connected="high")
    moms = [_polygon_moments(c[:, ::-1] - 1.0) for c in contours if len(c) >= 4]
    if moms:
        moms = np.array(moms)
        outer = moms[int(np.argmax(np.abs(moms[:, 0])))]
        tot = moms[:, :6].sum(axis=0) * math.copysign(1.0, outer[0])
        perim = float(outer[6])
        circ = 4.0 * math.pi * abs(outer[0]) / (perim * perim) if perim > 0 else 0.0
        poly_c = (tot[1] / tot[0], tot[2] / tot[0]) if tot[0] > 0 else (cx, cy)
    else:
        circ, poly_c = 0.0, (cx, cy)

    # ---- saturated pixels (the edge fit leaves them out)
    sw = a[y0:y1, x0:x1]
    if sw.ndim == 3:
        sat_px = (sw[:, :, : min(3, sw.shape[2])] >= sat_level).any(axis=2)
    else:
        sat_px = sw >= sat_level

    # ---- edge-based silhouette
    level_area = area
    edge = None
    if params.area_method != "level" or params.centroid_method == "edge":
        others = (lw > 0) & (lw != best.label)
        valid = ~sat_px
        if others.any():
            valid &= cv2.dilate(others.view(np.uint8), ker, iterations=2) == 0
        major0, minor0, ang0 = _ellipse_from_central(mu20, mu11, mu02)
        edge = _edge_silhouette(dw, valid, cx, cy, major0, minor0, ang0, max(0.3, edge_w / 1.349), noise,
                                "gradient" if params.area_method == "gradient" else "edge",
                                shaded=params.limb_model == "auto")
    area_used = "level"
    if edge is not None and params.area_method != "level":
        area = edge["area"]
        area_used = edge["method"]

    if params.centroid_method == "edge" and edge is not None:
        cx, cy = edge["centre"]
    elif params.centroid_method in ("contour", "edge"):
        cx, cy = float(poly_c[0]), float(poly_c[1])
    elif params.centroid_method == "intensity":
        zone = region | (dout <= kf + 1.0)
        iw = np.where(zone, dw, 0.0)
        s = float(iw.sum())
        if s > 0:
            cx = float((iw * xx).sum()) / s
            cy = float((iw * yy).sum()) / s

    if edge is not None and params.area_method != "level":
        major, minor, ang = edge["axes"]
    else:
        major, minor, ang = _ellipse_from_central(mu20, mu11, mu02)
    cuv = np.array([cx + x0, cy + y0], dtype=np.float64)
    cuv.setflags(write=False)
    ell_c = cuv.copy()
    ell_c.setflags(write=False)
    axes = np.array([major, minor])
    axes.setflags(write=False)

    # ---- saturation
    sat_frac = float((sat_px & region).sum()) / max(n_above, 1)
    saturated = sat_frac > params.saturated_fraction_max

    # ---- rivals at the target's level (in the coarse-background image)
    lev_glob = level + med_d
    rival_best = None
    for c in cands:
        if c.label == best.label:
            continue
        sl = (slice(c.y, c.y + c.h), slice(c.x, c.x + c.w))
        c.half_area = float(((labels.window(c.x, c.y, c.x + c.w, c.y + c.h) == c.label) & (d[sl] > lev_glob)).sum())
        if rival_best is None or c.half_area > rival_best.half_area:
            rival_best = c
    ratio = (rival_best.half_area / level_area) if (rival_best is not None and level_area > 0) else 0.0
    amb = params.ambiguity_ratio
    ambiguous = rival_best is not None and ratio >= amb
    if ambiguous and expected_area is not None and expected_area > 0:
        # with a size prior, only a rival that could itself be the target counts
        rel = rival_best.half_area / expected_area
        ambiguous = amb <= rel <= 1.0 / amb and ratio <= 1.0 / amb

    bg_level = float(surf[min(max(int(round(cy)), 0), wh - 1), min(max(int(round(cx)), 0), ww - 1)])
    quality = BlobQuality(
        contrast=float(plateau / noise),
        noise_std=float(noise),
        background=bg_level,
        plateau=float(plateau),
        circularity=float(circ),
        touches_border=touches,
        saturated=bool(saturated),
        saturated_fraction=sat_frac,
        n_candidates=int(n_candidates),
        second_best_ratio=float(ratio),
        edge_width_px=float(edge_w),
        area_method=area_used,
        edge_blur_px=float(edge["sigma"]) if edge is not None else math.nan,
        limb_shading=float(edge["shading"]) if edge is not None else math.nan,
        area_std_px2=float(edge["area_std"]) if edge is not None and area_used == "edge" else math.nan,
    )
    blob = Blob(centroid_uv=cuv, area_px2=float(area), ellipse=BlobEllipse(ell_c, axes, float(ang)), quality=quality)

    where = _fmt_uv(cuv)
    if touches and params.reject_border:
        raise BlobRejected("touches_border", f"blob of {area:.0f} px^2 at {where} touches the image border", blob)
    if ambiguous:
        raise BlobRejected(
            "ambiguous",
            f"two bright blobs of {area:.0f} and {rival_best.half_area:.0f} px^2 at {where} and "
            f"{_fmt_uv(rival_best.centroid)}: ambiguous (runner-up/target area {ratio:.2f}, "
            f"limit {params.ambiguity_ratio:g})",
            blob,
        )
    if area < min_area_px2:
        raise BlobRejected("too_small", f"blob of {area:.1f} px^2 at {where} is smaller than {min_area_px2:g} px^2", blob)
    if quality.contrast < params.min_contrast:
        raise BlobRejected(
            "low_contrast",
            f"blob at {where}: plateau {plateau:.3g} over noise {noise:.3g} = contrast {quality.contrast:.1f} "
            f"< {params.min_contrast:g}",
            blob,
        )
    if saturated and params.reject_saturated:
        raise BlobRejected(
            "saturated",
            f"blob of {area:.0f} px^2 at {where}: {100 * sat_frac:.0f} % of its pixels at the saturation "
            f"level {sat_level:g} (> {100 * params.saturated_fraction_max:g} %)",
            blob,
        )
    if circ < params.min_circularity:
        raise BlobRejected(
            "not_round",
            f"blob of {area:.0f} px^2 at {where} has circularity {circ:.2f} < {params.min_circularity:g} "
            f"(axes {major:.1f} x {minor:.1f} px)",
            blob,
        )
    return blob
