"""The detection of the blob extraction: grey levels, coarse background, candidates.

Steps 1 to 3 of the module notes of :mod:`pipeline.vision.blobs`: the image as
measured (inverted for a dark target), its grey levels (:func:`to_grey`), the
quantisation noise floor and the saturation level (:func:`_prepare`); the
coarse background and the threshold above it, whose 8-connected components
(:func:`_label`, labelled inside the bounding box of the mask only) are the
candidates (:func:`_detect_once`, :func:`_candidate`).

Part of :mod:`pipeline.vision.blobs` until it was split by idea (which
re-exports :func:`to_grey` and calls these stages).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.vision.blob_records import BlobParams, BlobRejected
from pipeline.vision.limb import _MAD_TO_SIGMA, _median

__all__ = ["to_grey"]

_MIN_COMPONENT_PX = 3  # detection components smaller than this are noise


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


def _saturation_level(a: np.ndarray, params: BlobParams) -> float:
    """The clipped value: the override, the integer dtype's maximum, or 1.0 for a
    float image within [0, 1] (no saturation test for other float images).  ``a`` is
    the image as measured (inverted for a dark target, whose override is ignored)."""
    if params.saturation_level is not None and params.polarity == "bright":
        return float(params.saturation_level)
    if np.issubdtype(a.dtype, np.integer):
        return float(np.iinfo(a.dtype).max)
    return 1.0 if float(np.nanmax(a)) <= 1.0 else math.inf


def to_grey(image: np.ndarray, params: BlobParams = BlobParams()) -> np.ndarray:
    """Convert an image to a float32 grey image.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, C) with C in {1, 3, 4}
        uint8, uint16, other integer, or float.
    params : BlobParams
        ``colour_mode`` and ``channel_order`` are used.

    Returns
    -------
    ndarray, shape (H, W), float32
        Grey levels in the units of the input (not rescaled).
    """
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        return np.ascontiguousarray(a, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W) or (H, W, 1|3|4), got shape {a.shape}")
    rgb = np.ascontiguousarray(a[:, :, :3], dtype=np.float32)
    if params.colour_mode == "luminance":
        code = cv2.COLOR_RGB2GRAY if params.channel_order == "rgb" else cv2.COLOR_BGR2GRAY
        return cv2.cvtColor(rgb, code)
    if params.colour_mode == "max":
        return np.maximum(np.maximum(rgb[:, :, 0], rgb[:, :, 1]), rgb[:, :, 2])
    return rgb.mean(axis=2)


def _robust_loc_scale(x: np.ndarray) -> tuple[float, float]:
    """Median and MAD-based sigma of a 1-D float array."""
    med = float(_median(x))
    mad = float(_median(np.abs(x - med)))
    return med, _MAD_TO_SIGMA * mad


def _coarse_background(g: np.ndarray, scale_px: float) -> np.ndarray:
    """Grey opening of the block-averaged image, upsampled to full size."""
    h, w = g.shape
    f = int(max(1, min(8, scale_px // 12, min(h, w) // 8)))
    hs, ws = max(1, h // f), max(1, w // f)
    small = cv2.resize(g, (ws, hs), interpolation=cv2.INTER_AREA) if f > 1 else g
    k = int(math.ceil(scale_px / f)) | 1
    k = max(3, min(k, (2 * max(hs, ws)) | 1))
    se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    opened = cv2.morphologyEx(small, cv2.MORPH_OPEN, se, borderType=cv2.BORDER_REPLICATE)
    if min(hs, ws) >= 3:
        opened = cv2.blur(opened, (3, 3), borderType=cv2.BORDER_REPLICATE)
    if opened.shape == g.shape:
        return opened
    # INTER_LINEAR resizing maps pixel centres, so block centres land where they belong
    return cv2.resize(opened, (w, h), interpolation=cv2.INTER_LINEAR)


class _Labels:
    """Connected components of a mask, labelled only inside the bounding box of
    its set pixels (usually a small part of the image, so labelling is cheap)."""

    def __init__(self, lab: np.ndarray, stats: np.ndarray, centroids: np.ndarray, x0: int, y0: int):
        self.lab, self.stats, self.centroids, self.x0, self.y0 = lab, stats, centroids, x0, y0

    def window(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Labels of image rows y0:y1, columns x0:x1 (0 outside the labelled box)."""
        h, w = self.lab.shape
        ax0, ay0 = max(x0, self.x0), max(y0, self.y0)
        ax1, ay1 = min(x1, self.x0 + w), min(y1, self.y0 + h)
        if ax0 == x0 and ay0 == y0 and ax1 == x1 and ay1 == y1:
            return self.lab[y0 - self.y0 : y1 - self.y0, x0 - self.x0 : x1 - self.x0]
        out = np.zeros((y1 - y0, x1 - x0), np.int32)
        if ax1 > ax0 and ay1 > ay0:
            out[ay0 - y0 : ay1 - y0, ax0 - x0 : ax1 - x0] = self.lab[
                ay0 - self.y0 : ay1 - self.y0, ax0 - self.x0 : ax1 - self.x0
            ]
        return out


def _label(mask: np.ndarray) -> _Labels:
    """8-connected components with stats (image coordinates) of a uint8 mask."""
    pts = cv2.findNonZero(mask)
    if pts is None:
        return _Labels(np.zeros((1, 1), np.int32), np.zeros((1, 5), np.int32), np.zeros((1, 2)), 0, 0)
    bx, by, bw, bh = cv2.boundingRect(pts)
    _, lab, stats, cents = cv2.connectedComponentsWithStats(
        np.ascontiguousarray(mask[by : by + bh, bx : bx + bw]), connectivity=8, ltype=cv2.CV_32S
    )
    stats = stats.copy()
    stats[:, cv2.CC_STAT_LEFT] += bx
    stats[:, cv2.CC_STAT_TOP] += by
    return _Labels(lab, stats, cents + (bx, by), bx, by)


@dataclass
class _Cand:
    label: int
    x: int
    y: int
    w: int
    h: int
    area: int
    peak: float
    centroid: tuple[float, float]
    half_area: float = 0.0


# --------------------------------------------------------------------------
# detection
# --------------------------------------------------------------------------


def _invert(a: np.ndarray) -> np.ndarray:
    """The image with its polarity reversed (see ``BlobParams.polarity``)."""
    if np.issubdtype(a.dtype, np.integer):
        return np.invert(a)  # max - a (unsigned), max + min - a (signed)
    if a.size and float(np.nanmin(a)) >= 0.0 and float(np.nanmax(a)) <= 1.0:
        return 1.0 - a
    return -a


def _prepare(image: np.ndarray, params: BlobParams):
    """The image as measured (inverted for a dark target), its grey levels, the
    quantisation noise floor and the saturation level; the empty-image refusals."""
    a = np.asarray(image)
    if a.size == 0 or a.ndim < 2 or min(a.shape[:2]) < 3:
        raise BlobRejected("empty_image", f"image of shape {a.shape} holds no pixels to search")
    if a.dtype == bool:
        a = a.astype(np.uint8) * np.uint8(255)
    if params.polarity == "dark":
        a = _invert(a)
    g = to_grey(a, params)
    integer = np.issubdtype(a.dtype, np.integer)
    if not integer and not np.isfinite(g).all():
        finite = np.isfinite(g)
        if not finite.any():
            raise BlobRejected("empty_image", "image holds no finite value")
        g = np.where(finite, g, np.float32(g[finite].min()))
    # the grey image's range (of the stored 8/16-bit grey image: the same values, faster)
    gmin, gmax, _, _ = cv2.minMaxLoc(a if a.ndim == 2 and a.dtype in (np.uint8, np.uint16) else g)
    span = gmax - gmin
    if span <= 0.0 or span <= 1e-9 * max(1.0, abs(gmax)):
        raise BlobRejected("empty_image", f"constant image (every pixel = {gmax:g})")
    # quantisation step: one grey level, or 1/255 of the range of a float image
    quant = 1.0 if integer else span / 255.0
    return a, g, quant / math.sqrt(12.0), _saturation_level(a, params)


def _detect_once(g: np.ndarray, scale: float, params: BlobParams, sigma_floor: float):
    """Steps 2 and 3 at one background scale: the background-subtracted image, its
    median and robust spread, the threshold, the labels and the components of at
    least ``_MIN_COMPONENT_PX`` pixels, largest first."""
    bg = _coarse_background(g, scale)
    d = g - bg
    sub = d[::4, ::4].ravel() if d.size > 40000 else d.ravel()
    med_d, sig_d = _robust_loc_scale(sub)
    sig_d = max(sig_d, sigma_floor)
    dmax = float(cv2.minMaxLoc(d)[1])
    thr = med_d + max(params.detect_sigma * sig_d, 0.1 * (dmax - med_d))
    mask = (d > thr).view(np.uint8)
    labels = _label(mask)
    areas = labels.stats[1:, cv2.CC_STAT_AREA]
    idx = np.nonzero(areas >= _MIN_COMPONENT_PX)[0] + 1
    if idx.size == 0:
        raise BlobRejected(
            "no_target",
            f"nothing above the background + {params.detect_sigma:g} sigma "
            f"(sigma = {sig_d:.3g}, brightest excess {dmax - med_d:.3g}) in more than "
            f"{_MIN_COMPONENT_PX - 1} connected pixels",
        )
    idx = idx[np.argsort(-labels.stats[idx, cv2.CC_STAT_AREA], kind="stable")]
    return d, med_d, sig_d, thr, labels, idx


def _candidate(d: np.ndarray, med_d: float, labels: _Labels, lab: int) -> _Cand:
    x, y, ww, hh, ar = (int(v) for v in labels.stats[lab])
    crop = d[y : y + hh, x : x + ww]
    pk = float(crop[labels.window(x, y, x + ww, y + hh) == lab].max()) - med_d
    cents = labels.centroids
    return _Cand(lab, x, y, ww, hh, ar, pk, (float(cents[lab][0]), float(cents[lab][1])))
