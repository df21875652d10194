"""Extraction of the bright calibration target (sphere or facing disc) from an image.

The camera is fixed to the robot base and sees a bright target on the
end-effector.  :func:`extract_blob` finds that target and measures

* its sub-pixel centroid ``(u, v)`` (OpenCV convention: the centre of the
  top-left pixel is at ``(0, 0)``, u right, v down),
* its projected area in px² (depth follows from the area law of the dataset),
* the silhouette ellipse (centre, semi-axes, orientation), and
* a quality record (contrast, roundness, border contact, saturation, rival
  blobs).

Method (and why)
----------------
1. **Grey level.**  Colour images are reduced to luminance (ITU-R BT.601
   weights ``0.299 R + 0.587 G + 0.114 B``; RGB channel order by default, as
   read by imageio/PIL; ``BlobParams.channel_order='bgr'`` for arrays from
   ``cv2.imread``).  The dataset contract says the target is *brighter*, which
   is a statement about luminance; ``colour_mode='max'`` (max channel) or
   ``'mean'`` are available.  An alpha channel is ignored.  Work is in float32.
2. **Coarse background** (for detection only).  The image is block-averaged by
   a factor of up to 8 (``cv2.resize`` INTER_AREA), grey-opened with a disc
   larger than the target (``background_scale_px``, enlarged automatically
   when a candidate is nearly as big, or from ``expected_area``) and
   bilinearly upsampled.  An opening removes every bright structure smaller
   than its structuring element and follows gradients and vignetting, so one
   threshold above it works under uneven illumination.
3. **Detection.**  ``D = grey - background``; pixels above
   ``median(D) + max(detect_sigma * sigma, 0.1 * max excess)`` (``sigma``: the
   MAD of ``D``, which holds noise *and* background texture) form candidates
   via ``cv2.connectedComponentsWithStats`` (8-connected, at least 3 px).
4. **Choice.**  The candidate with the largest ``area * peak`` is the target
   (or, with ``expected_area``, the one nearest to it in log area).  Rivals
   are measured at the target's half level: a rival whose half-level area is
   at least ``ambiguity_ratio`` times the target's is a second comparable
   blob (``'ambiguous'``); a smaller or dimmer one (a reflection) is ignored
   and its ratio recorded in ``quality.second_best_ratio``.  With
   ``expected_area`` a rival only counts when its own area is within the same
   ratio of the expected one.
5. **Local background.**  In a window around the target (the only part of
   the image the refinement touches) a quadratic surface is fitted, with
   sigma clipping, to the pixels at least 3 px away from every candidate.
   It removes the local gradient and vignetting curvature, and the bias the
   target itself gives the coarse estimate.  The clipped residual std (not
   the MAD, which integer grey levels quantise) is the local noise.
6. **Level.**  The plateau ``P`` is the median of the target's interior
   beyond the edge band (step 7; at first, of its pixels above 0.75 of the
   95th percentile), which is free of edge pixels and so unbiased under
   noise.  The level is ``level_fraction * P`` (one half).  The half-level
   region gives the rivals' comparison (step 4), the roundness (step 11) and
   the first guess of the edge (step 8).
7. **Level area** (``area_method='level'``, the coverage moment).  Each pixel
   gets a weight: 1 in the interior of the half-level region, 0 far outside,
   and ``D / P`` (not clipped, so zero-mean noise stays zero-mean) in a band
   of ``2.5 sigma_e + 0.5`` px either side of the region's boundary,
   ``sigma_e`` being the edge blur measured from the 25 %/75 % pixel counts.
   For an anti-aliased edge of a *flat* target the band pixels' values are
   their partial coverage, and for a blurred one the band holds the whole
   blurred flux, so the weight sum is the area (0.1 % on discs of radius >=
   10 px).  But the flux is divided by the plateau: where the brightness falls
   towards the rim (a shaded sphere), the area is biased low, -16 % with the
   rim at 30 % of the centre, -3 % for basecal's own renders (rim ~70 %), and
   the fraction depends on the shading.
8. **Edge area** (``area_method='edge'``, the default): the true silhouette,
   whatever the shading.  For any shading the silhouette is where the
   intensity steps down to the background; that step, blurred by the PSF and
   the pixel, is what is fitted (the rays and the limb model:
   :mod:`pipeline.vision.limb`).

   a. *Rays.*  From the coverage centroid ``M = 2 pi R`` radial rays (64 to
      180) sample the background-subtracted window bilinearly every 0.25 px
      (``cv2.remap``); each profile is smoothed by 0.5 px and differentiated,
      and the outermost strong maximum of ``-dI/dr`` (above 0.3 of the ray's
      largest and 4 times the derivative's noise; parabola through the peak)
      is the edge point.  Rays that disagree with their neighbours are
      dropped; ``cv2.fitEllipseDirect`` of the points is the first ellipse,
      the gradient peaks' width a first PSF.  (``area_method='gradient'``
      stops here: the area of the edge curve, ``1/2 sum r^2 dtheta``, plus
      the ``pi s^2`` by which a blurred curved edge's gradient maximum lies
      inside it.  Unbiased on flat discs, but the gradient maximum of a shaded
      rim lies inside the silhouette too: -3 % at R = 12 px, rim 30 %.)
   b. *Limb model.*  The pixels from ``3 s + 1.5`` px outside to
      ``min(max(4 s + 3, 5), 0.7 R)`` px inside that ellipse (``s``: the blur
      across the edge, PSF and pixel) are modelled as a background (a constant
      and a gradient) plus ``sum_j c_j(theta) B_j(d)``: ``d`` the distance
      inside the ellipse, and ``B_j`` the pixel average of the Gaussian-blurred
      (PSF ``sigma``) basis ``j``: a step (the rim's own brightness), a
      square-root ramp ``sqrt(d (1 - d / 2R))`` and a linear ramp ``d``.
      A step plus the square-root ramp is *exactly* a Lambertian sphere's
      ``ambient + k cos(theta) = a + b sqrt(1 - (r / R)^2)`` for any rim
      brightness (0 % included), and the linear ramp takes up other shading
      (a gamma-encoded renderer output, specular wings, a tilted light).  The
      pixel is the exact box, a trapezoid along the normal, so the blurred
      bases are second differences of tabulated antiderivatives
      (``E[(u + Z)_+^(p+2)]``); a blurred curved edge lies ``(sigma^2 + 1/12)
      / 2R`` inside its 1-D profile, which the model includes.  Fitted by
      Levenberg-Marquardt: the ellipse (5), ``sigma`` (as its variance, which
      reaches a sharp edge in one step) and, by linear least squares at every
      step, the shading and background coefficients.
   c. *Model choice.*  Three nested models: *flat* (the step, its height
      varying to the second harmonic around the rim), *shaded* (plus the two
      ramps, constant around the rim) and *asymmetric* (the ramps to the first
      harmonic, for a light off the axis; one Levenberg-Marquardt step from
      the shaded fit).  The shaded model is taken where its terms are
      significant (F test of the residuals: weight 0 below F = 3, 1 above 6)
      and change the area significantly (|t| of the area change against the
      variances: 0 below 1.5, 1 above 3) -- or where F > 10-20, the flat limb
      being plainly wrong; the asymmetric terms in proportion to their own F.
      Where the flat fit's edge is wider than the rays' (blur at low contrast,
      or a shaded rim), the pixels are chosen again for it.
      A flat target keeps the flat fit's precision (and its unbiasedness for
      any symmetric PSF); a shaded one gets its silhouette.
   d. *Fallback.*  Fewer than half the rays with an edge, fewer than 60 pixels
      near it, or a fit that leaves the rays' ellipse (centre by more than R/4,
      area by more than -30 % / +40 %): the level area (``quality.area_method``
      says which was used).

   Measured (``benchmarks/bench_blob_accuracy.py``; 8-bit, contrast 100
   sigma, R = 8 to 30 px; bias +- spread of area / silhouette): flat discs,
   sharp or with a PSF of sigma 0.5 to 2 px, |bias| <= 0.1 %, spread <= 0.25
   % (level: the same); Lambertian spheres with the rim at 0, 30, 70 % of the
   centre, |bias| <= 0.33 % at R = 8 px, <= 0.1 % from 12 px (level: -29,
   -16, -4.4 to -1.6 %); the same with a 1 px PSF, <= 0.54 % (spread <= 1 %;
   2.8 % for a 0 % rim at R = 8 px), <= 0.15 % from 12 px; gamma-encoded
   shading -0.2 % (rim 30 %), -1.1 % to -0.3 % (rim 0 %); a light 25 deg off
   the axis +0.5 % at 8 px, <= 0.4 % beyond; a specular highlight -3.2 % at
   8 px, -0.7 % at 12, <= 0.05 % beyond; a textured sphere <= 0.11 %.  At
   contrast 20 sigma the spread grows (flat discs <= 0.6 %, rims 70 and 30 %
   <= 1.1 %, a 0 % rim 2.6 % at 8 px, 0.9 % at 12), most where a dark rim is
   also blurred and small (R <= 12 px with a 1 px PSF: the step barely shows;
   1.5 to 15 %).  ``quality.area_std_px2`` is the fit's formal standard
   deviation of the area.  basecal's renders (pyrender, R = 12.7 px): -0.32 %
   +- 0.18 % (level -2.69 %).  Those renders shade a partly covered pixel
   once, at its centre (4x MSAA), which makes the edge pixels of a shaded
   sphere darker than their coverage: the remaining -0.3 % is that (a
   synthetic 4x-MSAA image of a 70 %-rim sphere, R = 12.7 px, gives -0.38 %).  The
   time an image takes is measured by ``benchmarks/bench_blobs.py`` and
   ``benchmarks/bench_extract.py`` (figures in ``benchmarks/results.json``).
9. **Centroid.**  By default (``centroid_method='edge'``) the centre of the
   edge ellipse: the silhouette's centre, which the depth model inverts.  The
   half-level contour's centroid (``'contour'``: polygon moments of the
   marching-squares contour at the level, holes subtracted) follows the
   shading: 0.75 to 2.9 px off for a sphere lit 25 deg off the axis (edge:
   0.04 px), 0.041 against 0.024 px rms on basecal's renders; on sharp flat
   discs and shaded spheres the edge centre is 2 to 4x more precise, on
   textured or gradient backgrounds 3x; only for blurred targets at contrast
   20 sigma is the contour centroid up to 20 % less noisy.  Where
   the edge cannot be measured, the contour centroid.  ``'coverage'`` and
   ``'intensity'`` give the coverage-weight and the background-subtracted
   intensity moments.
10. **Ellipse.**  With the edge area, the edge ellipse (centre, semi-axes,
    angle); with the level area, from the second central moments of the
    coverage weights (less the 1/12 px² variance of a pixel), which for a
    uniform ellipse are ``a²/4`` and ``b²/4``.  ``centre_uv`` is the
    centroid; ``angle_rad`` the direction of the major axis from +u towards
    +v (clockwise on screen, as OpenCV's angles), in ``(-pi/2, pi/2]``.
11. **Roundness.**  ``circularity = 4 pi A / P²`` of the outer half-level
    polygon: 1 for a disc, 0.94 for a 1.5:1 ellipse, 0.84 for 2:1, 0.80 for
    a square (corners cut by the interpolation).  Default limit 0.85.  (The
    edge model is an ellipse: a sphere's or a facing disc's silhouette.)

Saturation
----------
A pixel is saturated when its grey value, or any colour channel, is at the
saturation level: the dtype maximum (255, 65535), 1.0 for a float image
within [0, 1] (other float images: never), or ``saturation_level`` (e.g. 4095
for 12-bit data in 16-bit files).  Where the plateau is clipped the level is
taken from the clipped value, lower than the true half level, and edge
pixels read as more covered than they are: the level area is biased *high*
(+4 % for a sharp disc of radius 12 px whose true plateau is twice the
clipped one).  The edge fit leaves clipped pixels out, and its area stays
within 0.5 % there; the centroid of a symmetric blob stays unbiased.  A blob with
more than ``saturated_fraction_max`` (10 %) of its half-level region
saturated is rejected (``reason='saturated'``) by default; with
``reject_saturated=False`` it is returned with ``quality.saturated=True`` so
that a caller can keep its centroid and down-weight its depth.  A small
specular highlight (under 10 %) is accepted.

Rejections raise :class:`BlobRejected` (a ``ValueError``) with a ``reason``
among :data:`REJECT_REASONS` and a message that says what was seen.

Dark targets, many targets
--------------------------
``BlobParams(polarity='dark')`` measures a target darker than its surroundings
(printed dots on white) on the inverted image, every step above unchanged.
``limb_model='flat'`` keeps the edge fit to the flat limb (a printed disc's
edge is a step; on 6 to 9 px dots sharpened by a real camera the shaded terms
only take up the ringing: 9.4 % area scatter against 5.4 %).  For an image of
many targets, :func:`detect_blobs` returns every candidate of steps 2 and 3 and
:func:`measure_blob` measures any one of them as :func:`extract_blob` measures
its target (steps 5 to 11 in its own window, the other candidates left out of
its fits): :func:`pipeline.vision.dotgrid.find_dot_grid` orders a dot grid with
them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pipeline.vision.blob_detection import _candidate, _detect_once, _prepare, to_grey
from pipeline.vision.blob_records import REJECT_REASONS, Blob, BlobEllipse, BlobParams, BlobQuality, BlobRejected
from pipeline.vision.blob_refine import _refine
from pipeline.vision.limb import build_tables

__all__ = [
    "REJECT_REASONS",
    "Blob",
    "BlobEllipse",
    "BlobParams",
    "BlobQuality",
    "BlobRejected",
    "Detection",
    "build_tables",
    "detect_blobs",
    "extract_blob",
    "measure_blob",
    "to_grey",
]


# --------------------------------------------------------------------------
# main entry
# --------------------------------------------------------------------------


def extract_blob(
    image: np.ndarray,
    *,
    expected_area: float | None = None,
    min_area_px2: float = 20.0,
    params: BlobParams = BlobParams(),
) -> Blob:
    """Find the bright target in an image and measure it.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3|4)
        uint8, uint16 (any integer) or float; colour is reduced to grey as
        ``params.colour_mode`` says (BT.601 luminance by default).
    expected_area : float, optional
        Expected projected area, px².  When given, the candidate nearest to it
        (in log area) is the target and the background opening is made large
        enough for it.
    min_area_px2 : float
        A target smaller than this is rejected (``'too_small'``).
    params : BlobParams
        Tuning; see :class:`BlobParams`.

    Returns
    -------
    Blob
        Centroid, area, ellipse and quality record.

    Raises
    ------
    BlobRejected
        With ``reason`` one of :data:`REJECT_REASONS`.
    ValueError
        For an array that is not an image.
    """
    a, g, sigma_floor, sat_level = _prepare(image, params)
    scale = float(params.background_scale_px)
    if expected_area is not None and expected_area > 0:
        scale = max(scale, 2.5 * math.sqrt(4.0 * expected_area / math.pi))

    for _attempt in range(3):
        d, med_d, _sig, _thr, labels, idx = _detect_once(g, scale, params, sigma_floor)
        cands = [_candidate(d, med_d, labels, int(lab)) for lab in idx[: params.max_candidates]]
        if expected_area is not None and expected_area > 0:
            best = min(cands, key=lambda c: (abs(math.log(c.area / expected_area)), -c.peak))
        else:
            best = max(cands, key=lambda c: c.area * c.peak)
        size = max(best.w, best.h)
        if size <= 0.6 * scale:
            break
        scale = 2.5 * size

    return _refine(a, g, d, med_d, labels, best, cands, int(idx.size), sigma_floor, sat_level,
                   min_area_px2, expected_area, params)


# --------------------------------------------------------------------------
# many targets: every candidate of an image, measured one by one
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Detection:
    """Every detection component of an image (steps 2 and 3 of the module notes),
    each to be measured in its own window by :func:`measure_blob`.

    Attributes
    ----------
    centroid_uv : ndarray, shape (M, 2)
        Pixel centroids of the components above the threshold, px, largest first.
    area_px : ndarray, shape (M,)
        Their pixel counts.
    bbox : ndarray, shape (M, 4)
        Their bounding boxes ``(x, y, width, height)``, px.
    peak : ndarray, shape (M,)
        Their largest excess over the background, grey levels of the image as
        measured (inverted for a dark target).
    threshold : float
        The detection threshold above the coarse background, grey levels.
    noise : float
        The robust spread of the background-subtracted image (noise and texture).
    params : BlobParams
        The tuning the image was detected with (and is measured with).
    """

    centroid_uv: np.ndarray
    area_px: np.ndarray
    bbox: np.ndarray
    peak: np.ndarray
    threshold: float
    noise: float
    params: BlobParams
    _state: tuple = dataclasses.field(repr=False, default=())

    def __len__(self) -> int:
        return len(self.area_px)


def detect_blobs(
    image: np.ndarray, *, background_scale_px: float | None = None, params: BlobParams = BlobParams()
) -> Detection:
    """Every candidate target of an image, for images that hold many (a grid of dots).

    The same detection as :func:`extract_blob` (steps 1 to 3 of the module notes,
    ``params.polarity`` included), at one background scale, keeping every component
    (``params.max_candidates`` does not apply): choosing among them is the caller's
    (e.g. :func:`pipeline.vision.dotgrid.find_dot_grid`).

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3|4)
        As for :func:`extract_blob`.
    background_scale_px : float, optional
        Diameter of the background opening, px (default
        ``params.background_scale_px``); it must exceed the largest target's
        diameter.
    params : BlobParams
        Tuning; :func:`measure_blob` measures with the same.

    Returns
    -------
    Detection

    Raises
    ------
    BlobRejected
        ``'empty_image'`` or ``'no_target'``.
    """
    a, g, sigma_floor, sat_level = _prepare(image, params)
    scale = float(background_scale_px if background_scale_px is not None else params.background_scale_px)
    if not scale > 0:
        raise ValueError(f"background_scale_px must be positive, got {background_scale_px}")
    d, med_d, sig_d, thr, labels, idx = _detect_once(g, scale, params, sigma_floor)
    cands = [_candidate(d, med_d, labels, int(lab)) for lab in idx]

    def ro(x):
        x = np.asarray(x)
        x.setflags(write=False)
        return x

    return Detection(
        centroid_uv=ro(np.array([c.centroid for c in cands], dtype=np.float64).reshape(-1, 2)),
        area_px=ro(np.array([c.area for c in cands], dtype=np.int64)),
        bbox=ro(np.array([(c.x, c.y, c.w, c.h) for c in cands], dtype=np.int64).reshape(-1, 4)),
        peak=ro(np.array([c.peak for c in cands], dtype=np.float64)),
        threshold=float(thr - med_d),
        noise=float(sig_d),
        params=params,
        _state=(a, g, d, med_d, labels, cands, sigma_floor, sat_level),
    )


def measure_blob(detection: Detection, index: int, *, min_area_px2: float = 20.0) -> Blob:
    """Measure one candidate of a :class:`Detection` as :func:`extract_blob` measures its target.

    Steps 5 to 11 of the module notes in the candidate's own window (the other
    candidates are left out of its background and edge fits); no rival is looked
    for, every candidate being a target (``quality.second_best_ratio`` is 0).

    Parameters
    ----------
    detection : Detection
    index : int
        Which candidate (an index into ``detection.centroid_uv``).
    min_area_px2 : float
        As for :func:`extract_blob`.

    Returns
    -------
    Blob

    Raises
    ------
    BlobRejected
        As :func:`extract_blob` (never ``'ambiguous'``); the measurement is on
        the exception where one was made.
    """
    a, g, d, med_d, labels, cands, sigma_floor, sat_level = detection._state
    c = cands[int(index)]
    return _refine(a, g, d, med_d, labels, c, [c], len(cands), sigma_floor, sat_level, min_area_px2, None,
                   detection.params)
