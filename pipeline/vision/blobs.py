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

import cv2
import numpy as np
from skimage import measure

from pipeline.vision.limb import _MAD_TO_SIGMA, _edge_silhouette, build_tables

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

#: The ``reason`` codes a :class:`BlobRejected` may carry.
REJECT_REASONS = (
    "empty_image",
    "no_target",
    "low_contrast",
    "touches_border",
    "ambiguous",
    "saturated",
    "too_small",
    "not_round",
)

_MIN_COMPONENT_PX = 3  # detection components smaller than this are noise
_MAX_BG_SAMPLES = 6000  # background pixels used for the local surface fit


# --------------------------------------------------------------------------
# public records
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class BlobParams:
    """Tuning of :func:`extract_blob`.

    Attributes
    ----------
    colour_mode : {'luminance', 'max', 'mean'}
        How a colour image becomes grey: BT.601 luminance (default), the
        brightest channel, or the channel mean.
    channel_order : {'rgb', 'bgr'}
        Channel order of colour arrays (only matters for ``'luminance'``).
    background_scale_px : float
        Diameter (px) of the grey opening that estimates the coarse
        background; must exceed the target's diameter (it is enlarged
        automatically when a candidate is nearly as large).
    detect_sigma : float
        Detection threshold above the background, in units of the robust
        spread of the background-subtracted image (noise plus texture).
    min_contrast : float
        Least accepted ``quality.contrast`` (plateau over local noise).
    level_fraction : float
        Fraction of the plateau at which the silhouette is taken (0.5: half
        level).
    centroid_method : {'edge', 'contour', 'coverage', 'intensity'}
        Centroid estimator: the centre of the edge ellipse (default: the
        silhouette's centre, whatever the shading; the contour centroid where
        the edge cannot be measured), polygon moments of the half-level
        contour (follows the shading), coverage-weight moments, or background-
        subtracted intensity moments (for comparison).
    area_method : {'edge', 'gradient', 'level'}
        Area (and ellipse) estimator: the limb-model fit of the edge (default:
        the true silhouette for any shading, blur up to 2 px), the radial
        max-gradient rays alone, or the half-level coverage moment (exact for
        flat targets, biased low where the rim is darker than the centre).
    ambiguity_ratio : float
        A rival blob whose area at the target's half level is at least this
        fraction of the target's makes the image ``'ambiguous'``; a smaller
        or dimmer one (a reflection) is ignored and reported in
        ``quality.second_best_ratio``.
    min_circularity : float
        Least accepted ``4 pi A / P²`` (0.85 rejects a square, 0.80, and a
        2:1 ellipse, 0.84; a 1.5:1 ellipse, 0.94, passes).
    reject_saturated : bool
        Reject (``'saturated'``) a blob with more than
        ``saturated_fraction_max`` of its pixels at the saturation level;
        when False it is accepted with ``quality.saturated=True``.
    saturated_fraction_max : float
        See ``reject_saturated``.
    saturation_level : float or None
        The clipped value; None: the integer dtype's maximum, 1.0 for a float
        image within [0, 1], none for other float images.
    reject_border : bool
        Reject a blob whose half-level region touches the image border.
    max_candidates : int
        At most this many detection components (the largest) are examined.
    limb_model : {'auto', 'flat'}
        The edge fit's limb models: the flat, shaded and asymmetric ones, chosen
        by their significance (default, for a sphere), or the flat one alone (a
        printed disc, whose edge is a step: on small, sharpened dots the shaded
        terms take up the ringing of the edge and only add noise).
    polarity : {'bright', 'dark'}
        The target is brighter than its surroundings (default: the sphere
        target) or darker (printed dots on white paper).  A dark target is
        measured on the inverted image (integer images: ``max - value``; float
        images within [0, 1]: ``1 - value``; other float images: ``-value``),
        so every step above holds unchanged; its saturation is the black
        level (the inverted dtype maximum), ``saturation_level`` is ignored.
    """

    colour_mode: str = "luminance"
    channel_order: str = "rgb"
    background_scale_px: float = 96.0
    detect_sigma: float = 5.0
    min_contrast: float = 8.0
    level_fraction: float = 0.5
    centroid_method: str = "edge"
    area_method: str = "edge"
    ambiguity_ratio: float = 0.5
    min_circularity: float = 0.85
    reject_saturated: bool = True
    saturated_fraction_max: float = 0.1
    saturation_level: float | None = None
    reject_border: bool = True
    max_candidates: int = 16
    polarity: str = "bright"
    limb_model: str = "auto"

    def __post_init__(self) -> None:
        if self.limb_model not in ("auto", "flat"):
            raise ValueError(f"limb_model must be 'auto' or 'flat', not {self.limb_model!r}")
        if self.polarity not in ("bright", "dark"):
            raise ValueError(f"polarity must be 'bright' or 'dark', not {self.polarity!r}")
        if self.colour_mode not in ("luminance", "max", "mean"):
            raise ValueError(f"colour_mode must be 'luminance', 'max' or 'mean', not {self.colour_mode!r}")
        if self.channel_order not in ("rgb", "bgr"):
            raise ValueError(f"channel_order must be 'rgb' or 'bgr', not {self.channel_order!r}")
        if self.centroid_method not in ("coverage", "contour", "intensity", "edge"):
            raise ValueError(
                f"centroid_method must be 'edge', 'coverage', 'contour' or 'intensity', not {self.centroid_method!r}"
            )
        if self.area_method not in ("edge", "gradient", "level"):
            raise ValueError(f"area_method must be 'edge', 'gradient' or 'level', not {self.area_method!r}")
        if not 0.0 < self.level_fraction < 1.0:
            raise ValueError(f"level_fraction must lie in (0, 1), got {self.level_fraction}")
        if not 0.0 < self.ambiguity_ratio <= 1.0:
            raise ValueError(f"ambiguity_ratio must lie in (0, 1], got {self.ambiguity_ratio}")
        if self.background_scale_px <= 0 or self.detect_sigma <= 0:
            raise ValueError("background_scale_px and detect_sigma must be positive")
        if self.max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")


@dataclass(frozen=True, eq=False, slots=True)
class BlobEllipse:
    """Silhouette ellipse of a blob.

    Attributes
    ----------
    centre_uv : ndarray, shape (2,)
        Centre, px (OpenCV convention).
    semi_axes : ndarray, shape (2,)
        ``(major, minor)`` semi-axes, px.
    angle_rad : float
        Direction of the major axis from +u towards +v, in ``(-pi/2, pi/2]``.
    """

    centre_uv: np.ndarray
    semi_axes: np.ndarray
    angle_rad: float

    @property
    def axis_ratio(self) -> float:
        """Minor over major semi-axis (1 for a circle)."""
        return float(self.semi_axes[1] / self.semi_axes[0]) if self.semi_axes[0] > 0 else 0.0


@dataclass(frozen=True, slots=True)
class BlobQuality:
    """How trustworthy a blob measurement is.

    Attributes
    ----------
    contrast : float
        Plateau above the local background divided by the local noise.
    noise_std : float
        The local noise, grey levels: the sigma-clipped std of the residual of
        the background fit around the blob (pixel noise plus any background
        texture), floored at the quantisation noise (1/sqrt(12) of a level).
    background : float
        Local background level at the centroid, grey levels.
    plateau : float
        Plateau height above the background, grey levels.
    circularity : float
        ``4 pi A / P²`` of the half-level contour polygon (1 for a disc).
    touches_border : bool
        The half-level region touches the image border.
    saturated : bool
        More than ``saturated_fraction_max`` of the blob is clipped.
    saturated_fraction : float
        Fraction of the half-level region at the saturation level (grey value
        or any colour channel).
    n_candidates : int
        Detection components seen (the target included).
    second_best_ratio : float
        Half-level area of the largest rival over the target's (0: none).
    edge_width_px : float
        Measured 25 %-75 % edge width (about 1.35 sigma of a Gaussian blur).
    area_method : str
        The estimator that gave ``area_px2``: 'edge', 'gradient' or 'level'
        (the level area where the edge could not be measured).
    edge_blur_px : float
        The PSF sigma (px, the pixel excluded) the edge fit found; NaN where
        the edge was not measured.
    limb_shading : float
        Weight (0..1) of the shaded-limb model in the edge fit: 0 for a flat
        target, 1 for a clearly shaded sphere; NaN where not measured.
    area_std_px2 : float
        Formal standard deviation of the edge fit's area (noise only), px²;
        NaN for the other estimators.
    """

    contrast: float
    noise_std: float
    background: float
    plateau: float
    circularity: float
    touches_border: bool
    saturated: bool
    saturated_fraction: float
    n_candidates: int
    second_best_ratio: float
    edge_width_px: float
    area_method: str = "level"
    edge_blur_px: float = math.nan
    limb_shading: float = math.nan
    area_std_px2: float = math.nan


@dataclass(frozen=True, eq=False, slots=True)
class Blob:
    """The measured target.

    Attributes
    ----------
    centroid_uv : ndarray, shape (2,)
        Sub-pixel centroid ``(u, v)``, px, OpenCV convention (centre of the
        top-left pixel at ``(0, 0)``).
    area_px2 : float
        Projected area of the silhouette, px²: of the edge ellipse by default,
        or the half-level coverage moment (see the module notes and
        ``quality.area_method``).
    ellipse : BlobEllipse
        The silhouette ellipse (the edge ellipse, or the coverage moments'
        one; ``pi a b`` equals the area for an elliptical blob).
    quality : BlobQuality
        Quality record.

    Notes
    -----
    Frozen; compared by identity (the fields hold arrays).  The arrays are
    read-only.
    """

    centroid_uv: np.ndarray
    area_px2: float
    ellipse: BlobEllipse
    quality: BlobQuality

    @property
    def radius_px(self) -> float:
        """Radius of the disc of the same area, px."""
        return math.sqrt(self.area_px2 / math.pi)


class BlobRejected(ValueError):
    """No usable target in an image.

    Parameters
    ----------
    reason : str
        One of :data:`REJECT_REASONS`.
    message : str
        What was seen.
    blob : Blob, optional
        The measurement, where one was made (touches_border, ambiguous,
        too_small, low_contrast, saturated, not_round).
    """

    def __init__(self, reason: str, message: str, blob: Blob | None = None):
        if reason not in REJECT_REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message
        self.blob = blob

    def __reduce__(self):  # keep picklable (multiprocessing)
        return (type(self), (self.reason, self.message, self.blob))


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
    med = float(np.median(x))
    mad = float(np.median(np.abs(x - med)))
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
    coef[0] = float(np.median(zs))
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
        keep = np.abs(r) < 3.0 * max(s, sigma_floor)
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
    plateau = float(np.median(core)) if core.size else p95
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
            plateau = float(np.median(dw[interior]))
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
