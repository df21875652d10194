"""The records of the blob extraction: its tuning, its measurement and its refusals.

:class:`BlobParams` tunes :func:`pipeline.vision.blobs.extract_blob` (and
:func:`pipeline.vision.blobs.detect_blobs`); a measured target is a
:class:`Blob` (centroid, area, its :class:`BlobEllipse` and its
:class:`BlobQuality`); an image without a usable target raises
:class:`BlobRejected`, whose ``reason`` is one of :data:`REJECT_REASONS`.

Part of :mod:`pipeline.vision.blobs` until it was split by idea (which
re-exports every name here; its module notes give the method and why).
Records only: no image work.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["REJECT_REASONS", "Blob", "BlobEllipse", "BlobParams", "BlobQuality", "BlobRejected"]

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
