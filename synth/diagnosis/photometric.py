"""The photometric part of the diagnosis: the ``image`` stage, and the image-formation candidates.

No simulator renders a real scene's look, so nothing here compares pixels
with basecal's renders. Each frame's target is measured through a
differentiable image model of its region of interest
(:mod:`synth.diagnosis.patches`: the measured outline, a blurred step and
Lambertian ramps, a planar background), which gives three physical figures a
frame:

* ``M``: the target's mean radiance above the background (full scale), used as ``ln M``;
* ``B``: the background about the target (full scale);
* ``v``: the PSF variance (px²).

They are set against each frame's covariates: the target's depth ``z`` and
distance ``d`` in the camera frame (mm, from the encoders through the
nominal model) and its field position about the principal point (``x, y``
over the farthest image corner's radius ``r_c``, ``rho^2 = x^2 + y^2``).

The nominal model and its nuisances
-----------------------------------
What the manifest says nothing of is a nuisance, shared by all frames, never
per frame (a free brightness a frame would absorb every effect):

* ``ln M = m0 - beta ln(d / d_mean) + phi rho^2 + ax x + ay y``: the light.
  Its fall-off with distance, ``beta`` in [0, :data:`BETA_MAX`] (0: far
  lamps; 2: a point light at the camera); the phase angle's dimming of a
  shaded sphere off the axis, ``|phi| <= PHASE_MAX (r_c / f)^2``
  (:data:`PHASE_MAX`; a Lambertian sphere lit along the optical axis loses
  ``theta^2 / 2``); a lamp to one side (``ax``, ``ay``);
* ``B = b0 + bx x + by y``: a fixed scene behind, lit unevenly;
* ``v = v0 + vr rho^2``: the lens's own PSF, softer off the axis (field
  curvature, coma; a flat port's astigmatism; a resampled image).

The candidates add their physics to it (:class:`PhotometricModel`):

* ``vignetting`` (strength ``s``): ``g = 1 - s rho^2`` multiplies the target
  *and* the background: a function of field position about the principal
  point, not of depth. The target's share is what the phase nuisance cannot
  take; the background's is the clean signature.
* ``turbidity`` (``c``, ``V``, ``k``): ``t = exp(-c z)`` attenuates the
  target and the background, veiling light ``V (1 - t)`` adds to the
  background, forward scatter adds ``(k z)^2`` to ``v``. The attenuation
  alone is nearly collinear with the light's fall-off with distance (the
  lamp is unknown), so turbidity is seen by its veiling light changing the
  background with the target's depth and its blur growing with depth; ``c``
  is fixed by the background's change only in product with ``V - b0``.
* ``defocus_blur`` (``z_focus``, ``gain``): adds ``(gain |1/z - 1/z_focus|)^2``
  to ``v``: blur changing with depth, brightness untouched.

The ``image`` stage
-------------------
A *signature* model adds smooth trends of every channel in depth and field
radius to the nominal one (``ln M``: ``z, z^2``; ``B``: ``rho^2, z, z^2``;
``v``: ``z, z^2, z^3``; both fitted linearly, robustly, the nominal
within its bounds). The gap is the size of those trends: the RMS over frames
of the departure of the signature fit from the nominal fit, every channel in
each frame's own scale ``sqrt(e^2 + tau^2)`` (below), combined over the
channels (unit :data:`UNIT`, ``sigma``: brightness, background and blur
have no common physical unit, and their noise differs by renderer). Its
noise floor is the same statistic on nominal simulations: the nominal fit
plus residuals drawn from the signature fit's residuals, inflated by
``sqrt(n / (n - p))`` for the ``p`` parameters each channel fitted (a residual
bootstrap over frames: it keeps the measured noise, texture and shading
scatter, and draws it independently of depth and field position, so any
trend is destroyed), repeated :data:`~synth.diagnosis.stages.NULL_REPEATS`
times; significance as :class:`~synth.diagnosis.stages.StageGap` has it
(``SIGNIFICANCE_SD`` and ``MIN_RATIO``). With effects in the simulator
(``image_stage(..., effects=...)``) the gap is that of the signature fit
from the nominal model with those effects, the nuisances refitted. The
per-frame fields kept for the plots: the measurements, both fits, their
departures, the covariates and the ring-profile residuals.

The candidates
--------------
Fitted with cross-validation by grid point (the geometric candidates' folds,
:func:`synth.diagnosis.candidates.fold_of_points`): the nominal nuisances
and the effect's parameters on the training points, the held-out points
predicted. The cost of a frame is scipy's soft-L1 (scale
:data:`~synth.diagnosis.candidates.LOSS_SCALE`) of each channel's residual
over ``sqrt(e^2 + tau^2)``: ``e`` the frame's formal one-sigma from the patch
fit, ``tau`` the channel's scatter beyond it (measured about the signature
fit, so the same for every candidate and no smaller than what the data
show). ``score = C_nominal - C_effect - k ln(3 n)``; the minimiser is
scipy's trust-region least squares with the model's analytic Jacobian
(:meth:`PhotometricModel.predict`), within physical bounds, the realistic
range as a prior, from several starts. ``gap_before`` / ``gap_after``: the
image stage's statistic of the held-out predictions without and with the
effect against the signature fit (:func:`heldout_gaps`). What is
identified: vignetting's strength; turbidity's scatter and the veiling
light's change of the background with depth, ``(V - b0)(1 - t)`` (``c`` and
``V`` apart only through the target's attenuation, which the light's
fall-off shares); defocus's blur at the frames' depths (over a working
volume a few tenths of its distance deep, focus, gain and the lens's own
PSF trade off along the barely curved ``v(1/z)``).

Rules of physics on top of the score (:func:`physics_check`; a candidate
that breaks one is kept in the list but not credible, the reason in
``heldout["physics"]``):

* no channel may get worse on the held-out points by more than
  :data:`CHANNEL_SLACK` (a vignetting that makes the target's brightness
  worse to explain the background is a lit background plane, not a lens);
* ``vignetting`` must save cost in the background channel, or in the
  target's where the background is too dark to see it, and the target must
  dim with the background: either the vignetting saves cost in the target's
  brightness too (:data:`AGREE_SHARE` of what it saves in the background's),
  or the target's own field term fitted with it does not
  brighten it off the axis by more than :data:`PHASE_AGREE` of its bound (a
  backdrop lit by a lamp at the camera darkens off the axis, while the
  lamp's fall-off on the target is the distance term's);
* ``turbidity`` must save cost in the background (veiling) or blur (scatter)
  channel, not only in the target's brightness (a lamp's fall-off);
* ``defocus_blur`` must save cost in the blur channel.

Extraction under image effects
------------------------------
On the wide-field rig (depths 400-540 mm, targets 18-24 px in radius, 2 x 32
frames), blob areas and centroids against the rendered silhouettes: nominal
-0.10 % (area), 0.016 px (median centroid error); vignetting 0.34 -0.12 %,
0.016 px; turbidity (scatter 0.7-1.5 px) -0.03 %, 0.025 px; defocus (1-2 px)
-0.05 %, 0.044 px, of which +0.02 to +0.04 px outward from the principal
point: image effects of realistic size do not bias extraction (the edge fit
measures the silhouette whatever the blur), so the geometric stages and
candidates need no photometric correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.io.dataset import read_image
from pipeline.vision.blobs import to_grey
from synth.diagnosis.candidates import LOSS_SCALE, CandidateFit, fit_candidate, fold_of_points, magnitude
from synth.diagnosis.forward import RigModel, project_targets
from synth.diagnosis.patches import PatchFit, fit_patches, ring_profiles
from synth.diagnosis.stages import NULL_REPEATS, Observations, StageGap
from synth.effects import DefocusBlur, Turbidity, Vignetting

__all__ = ["Photometry", "measure_photometry", "PhotometricModel", "image_stage", "fit_photometric", "fit_combination",
           "photometric_candidates", "physics_check", "heldout_gaps", "photometric_magnitude", "PHOTOMETRIC",
           "PHASE_MAX", "BETA_MAX", "CHANNEL_SLACK", "CHANNELS", "NUISANCE", "N_NUISANCE", "UNIT"]

#: The image-formation candidates of the vocabulary.
PHOTOMETRIC = (Vignetting, Turbidity, DefocusBlur)
#: Channels of the per-frame measurements.
CHANNELS = ("ln_M", "B", "v")
#: Largest fall-off of the target's brightness with distance, ``d^-beta`` (0: far lamps; 2: a point
#: light at the camera). Not below 0: a lamp does not make a farther target brighter.
BETA_MAX = 3.0
#: Largest phase-angle term of the target's brightness, in units of ``(r_c / f)^2``: half, what a
#: Lambertian sphere lit along the optical axis loses at the corner (``1 - theta^2 / 2``).
PHASE_MAX = 0.5
#: With vignetting fitted, the target's own field term may brighten it off the axis by at most this
#: fraction of the phase bound (at the bound: the target stays bright where the background dims).
PHASE_AGREE = 0.5
#: ... unless the vignetting explains the target's brightness too: this share of what it saves in the background.
AGREE_SHARE = 0.1
#: A channel may get worse on the held-out points by this much robust cost (one frame's 2 sigma).
CHANNEL_SLACK = 4.0
#: The smallest defocus blur a real rig has (the realistic range at the default rig's working distance), px.
DEFOCUS_MIN_SIGMA_PX = 0.25
#: Background too dark to show vignetting: below this many of its own noise figures.
DARK_BACKGROUND = 20.0
#: The image stage's unit: its departures are in each frame's own noise (formal and excess).
UNIT = "sigma"
#: Starts of each candidate's fit.
STARTS = 3


# =========================================================================== measurements
@dataclass(frozen=True, eq=False)
class Photometry:
    """Per-frame photometric measurements and their covariates (frames as in :class:`Observations`).

    Attributes
    ----------
    y : (N, 3) float
        ``ln M`` (M full scale), ``B`` (full scale), ``v`` (px²); NaN where not measured.
    err : (N, 3) float
        Their formal one-sigma from the patch fit.
    ok : (N,) bool
        Frames with all three measured.
    z_mm, dist_mm : (N,) float, mm
        Depth and distance of the target centre in the nominal camera frame (from the encoders).
    x, y_field : (N,) float
        Field position of the measured centroid about the principal point, over ``r_c``.
    rho2 : (N,) float
        ``x^2 + y_field^2``.
    r_corner_px : float
        Radius of the farthest image corner from the principal point, px.
    focal_px : float
    radius_px : (N,) float, px
    patches : PatchFit
    points : (N,) int
        Grid points (for the folds).
    uv : (N, 2) float, px
        The measured centroids.
    """

    y: np.ndarray
    err: np.ndarray
    ok: np.ndarray
    z_mm: np.ndarray
    dist_mm: np.ndarray
    x: np.ndarray
    y_field: np.ndarray
    rho2: np.ndarray
    r_corner_px: float
    focal_px: float
    radius_px: np.ndarray
    patches: PatchFit
    points: np.ndarray
    uv: np.ndarray

    def __len__(self) -> int:
        return len(self.y)


def _full_scale(img: np.ndarray, params) -> float:
    if params.saturation_level is not None:
        return float(params.saturation_level)
    return float(np.iinfo(img.dtype).max) if np.issubdtype(img.dtype, np.integer) else 1.0


def measure_photometry(obs: Observations, rig: RigModel) -> Photometry:
    """Read every frame's image, fit its patch model, and set the measurements against their covariates.

    Parameters
    ----------
    obs : Observations
    rig : RigModel
        The nominal model (depths and the principal point).

    Returns
    -------
    Photometry
    """
    run = obs.run
    ds = run.ds
    blobs = run.blobs.by_frame()
    by_index = {f.index: f for f in ds.frames}
    params = run.blobs.params
    sign = -1.0 if params.polarity == "dark" else 1.0
    rings, radius, blur = [], [], []
    full = 1.0
    for f in obs.frames:
        b = blobs[int(f)]
        img = read_image(ds, by_index[int(f)])
        full = _full_scale(img, params)
        grey = to_grey(img, params)
        if sign < 0:
            grey = full - grey
        e = b.ellipse
        rings.append(ring_profiles(grey, e.centre_uv, e.semi_axes, e.angle_rad, b.quality.edge_blur_px, full))
        radius.append(math.sqrt(float(e.semi_axes[0]) * float(e.semi_axes[1])))
        blur.append(b.quality.edge_blur_px)
    pf = fit_patches(rings, np.array(radius), np.array(blur))
    K = np.asarray(rig.camera.K, float)
    w, h = ds.camera.image_size
    cx, cy = K[0, 2], K[1, 2]
    rc = max(math.hypot(u - cx, v - cy) for u in (0.0, w - 1.0) for v in (0.0, h - 1.0))
    x = (obs.uv[:, 0] - cx) / rc
    yf = (obs.uv[:, 1] - cy) / rc
    p_cam = project_targets(rig, obs.p_encoders).p_camera
    with np.errstate(invalid="ignore", divide="ignore"):
        lnM = np.log(pf.mean_radiance)
        y = np.column_stack([lnM, pf.background, pf.variance])
        err = np.column_stack([pf.mean_radiance_std / pf.mean_radiance, pf.background_std, pf.variance_std])
    ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(err), axis=1) & (pf.mean_radiance > 0)
    return Photometry(y=y, err=err, ok=ok, z_mm=p_cam[:, 2], dist_mm=np.linalg.norm(p_cam, axis=1), x=x, y_field=yf,
                      rho2=x * x + yf * yf, r_corner_px=float(rc), focal_px=float(0.5 * (K[0, 0] + K[1, 1])),
                      radius_px=np.array(radius), patches=pf, points=np.asarray(obs.points), uv=np.asarray(obs.uv))


# =========================================================================== linear fits (stage)
def _zeta(ph: Photometry) -> np.ndarray:
    z = ph.z_mm[ph.ok]
    return (ph.z_mm - z.mean()) / max(float(z.std()), 1e-9)


def _designs(ph: Photometry, signature: bool) -> list[np.ndarray]:
    """Per-channel linear designs of the nominal (phase free) or the signature model."""
    one = np.ones(len(ph))
    lnd = np.log(ph.dist_mm / np.mean(ph.dist_mm[ph.ok]))
    zt = _zeta(ph)
    m = [one, lnd, ph.rho2, ph.x, ph.y_field]
    b = [one, ph.x, ph.y_field]
    v = [one, ph.rho2]
    if signature:
        m += [zt, zt ** 2]
        b += [ph.rho2, zt, zt ** 2]
        v += [zt, zt ** 2, zt ** 3]
    return [np.column_stack(c) for c in (m, b, v)]


def _robust_lstsq(X: np.ndarray, y: np.ndarray, s: np.ndarray, iters: int = 6, bounds=None) -> np.ndarray:
    """Weighted least squares with soft-L1 reweighting (scale LOSS_SCALE of ``s``), within ``bounds`` if given."""
    from scipy.optimize import lsq_linear

    w = 1.0 / s ** 2
    beta = np.zeros(X.shape[1])
    for _ in range(iters):
        sw = np.sqrt(w)
        if bounds is None:
            beta, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
        else:
            beta = lsq_linear(X * sw[:, None], y * sw, bounds=bounds, method="bvls").x
        z2 = ((y - X @ beta) / s) ** 2
        w = 1.0 / (s ** 2 * np.sqrt(1.0 + z2 / LOSS_SCALE ** 2))
    return beta


def _excess_scatter(r: np.ndarray, e: np.ndarray) -> float:
    """``tau`` with ``median(r^2 / (e^2 + tau^2))`` the chi-square(1) median: scatter beyond the formal errors."""
    med = 0.4549364
    f = lambda t: np.median(r ** 2 / (e ** 2 + t ** 2)) - med  # noqa: E731
    if f(0.0) <= 0:
        return 0.0
    hi = max(float(np.median(np.abs(r))) * 3.0, 1e-12)
    while f(hi) > 0:
        hi *= 2.0
    lo = 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    return hi


def _phase_bound(ph: Photometry) -> float:
    return PHASE_MAX * (ph.r_corner_px / ph.focal_px) ** 2


def _brightness_bounds(ph: Photometry, n_columns: int):
    """Bounds of the ``ln M`` design's coefficients: the fall-off ``-beta`` and the phase term as the candidates'."""
    lo, hi = np.full(n_columns, -np.inf), np.full(n_columns, np.inf)
    lo[1], hi[1] = -BETA_MAX, 0.0
    lo[2], hi[2] = -_phase_bound(ph), _phase_bound(ph)
    return lo, hi


def _linear_fits(ph: Photometry, Y: np.ndarray, S: np.ndarray, signature: bool) -> np.ndarray:
    """(N, 3) fitted channels of the linear nominal or signature model (fitted on ``ph.ok`` frames).

    The nominal model's light fall-off and phase term are held within their bounds, as the candidates' are.
    """
    out = np.full(Y.shape, np.nan)
    k = ph.ok
    for c, X in enumerate(_designs(ph, signature)):
        bounds = _brightness_bounds(ph, X.shape[1]) if c == 0 and not signature else None
        out[:, c] = X @ _robust_lstsq(X[k], Y[k, c], S[k, c], bounds=bounds)
    return out


def _scales(ph: Photometry) -> tuple[np.ndarray, np.ndarray]:
    """Each channel's excess scatter ``tau`` (3,) and every frame's scale ``sqrt(e^2 + tau^2)`` (N, 3)."""
    k = ph.ok
    e = np.where(np.isfinite(ph.err), ph.err, 1.0)
    sig = _linear_fits(ph, ph.y, np.maximum(e, 1e-12), signature=True)
    tau = np.array([_excess_scatter(ph.y[k, c] - sig[k, c], e[k, c]) for c in range(3)])
    return tau, np.sqrt(e ** 2 + tau ** 2)


def _gap(ph: Photometry, a: np.ndarray, b: np.ndarray, S: np.ndarray) -> float:
    """RMS over frames of the departure of channel predictions ``a`` from ``b`` in each frame's scales ``S``."""
    d = ((a - b) / S)[ph.ok]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _stage_statistic(ph: Photometry, Y: np.ndarray, S: np.ndarray):
    nom = _linear_fits(ph, Y, S, signature=False)
    sig = _linear_fits(ph, Y, S, signature=True)
    return _gap(ph, sig, nom, S), nom, sig


def image_stage(obs: Observations, rig: RigModel, ds=None, rng: np.random.Generator | None = None, *,
                photometry: Photometry | None = None, repeats: int = NULL_REPEATS, effects=()) -> StageGap:
    """The ``image`` stage: photometric trends the nominal model has none of (module notes).

    Parameters
    ----------
    obs : Observations
        Read when ``photometry`` is not given.
    rig : RigModel
        The nominal model.
    ds : Dataset, optional
        Unused (the images are read through ``obs.run.ds``); kept for the stage functions' signature.
    rng : np.random.Generator
        For the residual bootstrap (default seeded 0).
    photometry : Photometry, optional
        :func:`measure_photometry` when already measured.
    repeats : int
    effects : sequence of Effect, optional
        Image effects (of :data:`PHOTOMETRIC`) in the simulator at their
        given parameters, the nuisances refitted: the gap that remains with
        them (the floor is the nominal one).

    Returns
    -------
    StageGap
        ``stage="image"``, ``chain="camera"``, unit :data:`UNIT`; ``residuals``
        holds the per-frame fields (``photometry`` the record itself).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    ph = measure_photometry(obs, rig) if photometry is None else photometry
    tau, S = _scales(ph)
    gap, nom, sig = _stage_statistic(ph, ph.y, S)
    k = np.flatnonzero(ph.ok)
    # the signature fit's residuals, each channel's inflated by sqrt(n / (n - p)) for the parameters it fitted
    p = np.array([X.shape[1] for X in _designs(ph, signature=True)])
    res = (ph.y - sig)[k] * np.sqrt(len(k) / np.maximum(len(k) - p, 1))
    null = []
    for _ in range(repeats):
        Y = nom.copy()
        Y[k] += res[rng.integers(0, len(k), len(k))]
        null.append(_stage_statistic(ph, Y, S)[0])
    null = np.array(null)
    mu, sd = float(np.mean(null)), float(np.std(null, ddof=1))
    effects = [e for e in effects if type(e) in PHOTOMETRIC]
    if effects:
        model = PhotometricModel(ph, [type(e) for e in effects])
        nom = model.predict(model.fit(k, S, fixed=model.theta_of(effects)))
        gap = _gap(ph, sig, nom, S)
    fields = {"photometry": ph, "y": ph.y, "nominal": nom, "signature": sig, "departure": (sig - nom) / S, "scale": S,
              "uv": ph.uv, "z_mm": ph.z_mm, "rho2": ph.rho2, "tau": tau, "channels": CHANNELS}
    if ph.patches is not None:
        fields.update(rings_d=ph.patches.rings_d, rings_residual=ph.patches.rings_residual)
    g = StageGap("image", "camera", UNIT, gap, mu, sd, False, fields)
    return StageGap("image", "camera", UNIT, gap, mu, sd, bool(gap > g.threshold), fields)


# =========================================================================== the candidates' model
#: Nominal nuisances (the bounds: the phase term's per rig, the PSF variance's at 0).
NUISANCE = ("m0", "beta", "phi", "ax", "ay", "b0", "bx", "by", "v0", "vr")
#: Their number: the effects' parameters follow them in a parameter vector.
N_NUISANCE = len(NUISANCE)
#: Their typical sizes (the minimiser's scaling).
_NUISANCE_SCALE = np.array([0.1, 0.3, 0.05, 0.05, 0.05, 0.01, 0.01, 0.01, 0.05, 0.05])
#: Function evaluations of one fit.
MAX_NFEV = 60


@dataclass(frozen=True)
class _Spec:
    """A free parameter of a candidate: the effect's field, bounds, prior scale, starts."""

    effect: str
    name: str
    lo: float
    hi: float
    prior: float
    starts: tuple
    xscale: float


def _specs(cls) -> list[_Spec]:
    if cls is Vignetting:
        return [_Spec("vignetting", "strength", 0.0, 0.95, 0.5, (0.05, 0.3, 0.6), 0.1)]
    if cls is Turbidity:
        # the veiling light starts at the background's level (no change of it with depth)
        return [_Spec("turbidity", "c_per_m", 0.0, 8.0, 2.0, (0.3, 1.0, 3.0), 0.5),
                _Spec("turbidity", "veiling", 0.0, 1.0, 0.2, (None, None, None), 0.05),
                _Spec("turbidity", "scatter_px_per_m", 0.0, 12.0, 3.0, (0.5, 1.5, 3.0), 0.5)]
    if cls is DefocusBlur:  # the focus as its inverse (1/mm): near, inside and far starts, and infinity
        return [_Spec("defocus_blur", "inv_focus", 1e-7, 0.1, math.inf, (1 / 350.0, 1 / 1000.0, 1 / 4000.0), 1e-3),
                _Spec("defocus_blur", "gain", 0.0, 4800.0, 1200.0, (800.0, 800.0, 800.0), 200.0)]
    raise ValueError(f"{cls.name} is not a photometric candidate")


class PhotometricModel:
    """The nominal photometric model with effects added (module notes), with its Jacobian.

    Parameters
    ----------
    ph : Photometry
    classes : sequence of Effect subclasses
        Among :data:`PHOTOMETRIC`; applied as turbidity (the medium), defocus, vignetting (the lens).
    """

    def __init__(self, ph: Photometry, classes=()):
        self.ph = ph
        order = [c for c in PHOTOMETRIC if c in tuple(classes)]
        if len(order) != len(tuple(classes)):
            raise ValueError(f"not photometric candidates: {[c.name for c in classes if c not in PHOTOMETRIC]}")
        self.classes = order
        self.specs = [s for c in order for s in _specs(c)]
        phase = _phase_bound(ph)
        inf = math.inf
        self.lo = np.array([-inf, 0.0, -phase, -inf, -inf, -inf, -inf, -inf, 0.0, -inf] + [s.lo for s in self.specs])
        self.hi = np.array([inf, BETA_MAX, phase, inf, inf, inf, inf, inf, inf, inf] + [s.hi for s in self.specs])
        self.k = len(self.specs)
        self.lnd = np.log(ph.dist_mm / np.mean(ph.dist_mm[ph.ok]))
        self.z_m = ph.z_mm / 1000.0
        self.inv_z = 1.0 / ph.z_mm
        self.disc2 = ph.rho2 + 0.5 * (ph.radius_px / ph.r_corner_px) ** 2  # rho^2 averaged over the silhouette

    def predict(self, theta: np.ndarray, jacobian: bool = False):
        """(N, 3) predictions of ``ln M, B, v``; with ``jacobian``, also their (N, 3, P) derivatives."""
        ph, n, P = self.ph, len(self.ph), len(theta)
        one, x, y, r2 = np.ones(n), ph.x, ph.y_field, ph.rho2
        m0, beta, phi, ax, ay, b0, bx, by, v0, vr = theta[:N_NUISANCE]
        lnM = m0 - beta * self.lnd + phi * r2 + ax * x + ay * y
        Bn = b0 + bx * x + by * y
        v = v0 + vr * r2
        J = np.zeros((n, 3, P))
        J[:, 0, :5] = np.column_stack([one, -self.lnd, r2, x, y])
        J[:, 1, 5:8] = np.column_stack([one, x, y])
        J[:, 2, 8], J[:, 2, 9] = 1.0, r2
        tr, V, gain = one, 0.0, one
        k = N_NUISANCE
        for cls in self.classes:
            if cls is Turbidity:
                c, V, ks = theta[k:k + 3]
                tr = np.exp(-c * self.z_m)
                lnM = lnM - c * self.z_m
                v = v + (ks * self.z_m) ** 2
                J[:, 0, k] = -self.z_m
                J[:, 1, k] = -self.z_m * tr * (Bn - V)  # times the gain below
                J[:, 1, k + 1] = 1.0 - tr
                J[:, 1, 5:8] *= tr[:, None]
                J[:, 2, k + 2] = 2.0 * ks * self.z_m ** 2
                k += 3
            elif cls is DefocusBlur:
                uf, g = theta[k:k + 2]
                du = self.inv_z - uf
                v = v + (g * du) ** 2
                J[:, 2, k] = -2.0 * g * g * du
                J[:, 2, k + 1] = 2.0 * g * du * du
                k += 2
            elif cls is Vignetting:
                s = theta[k]
                gm = np.maximum(1.0 - s * self.disc2, 1e-6)
                lnM = lnM + np.log(gm)
                J[:, 0, k] = -self.disc2 / gm
                gain = 1.0 - s * r2
                kv = k
                k += 1
        B0 = tr * Bn + V * (1.0 - tr)
        B = gain * B0
        J[:, 1, :] *= gain[:, None]
        if Vignetting in self.classes:
            J[:, 1, kv] = -r2 * B0
        pred = np.column_stack([lnM, B, v])
        return (pred, J) if jacobian else pred

    def effects(self, theta: np.ndarray) -> tuple:
        """The fitted effects as :mod:`synth.effects` objects."""
        vals = dict(zip([(s.effect, s.name) for s in self.specs], (float(x) for x in theta[N_NUISANCE:])))
        out = []
        for cls in self.classes:
            if cls is Vignetting:
                out.append(Vignetting(strength=vals[("vignetting", "strength")]))
            elif cls is Turbidity:
                out.append(Turbidity(c_per_m=vals[("turbidity", "c_per_m")], veiling=vals[("turbidity", "veiling")],
                                     scatter_px_per_m=vals[("turbidity", "scatter_px_per_m")]))
            else:
                out.append(DefocusBlur(z_focus=float(min(1.0 / vals[("defocus_blur", "inv_focus")], 1e7)),
                                       gain=vals[("defocus_blur", "gain")]))
        return tuple(out)

    # ------------------------------------------------------------------ fitting
    def _start_nuisance(self, idx, S) -> np.ndarray:
        ph = self.ph
        X = _designs(ph, signature=False)
        th = np.zeros(N_NUISANCE)
        bm = _robust_lstsq(X[0][idx], ph.y[idx, 0], S[idx, 0], bounds=_brightness_bounds(ph, X[0].shape[1]))
        th[0], th[1], th[2], th[3], th[4] = bm[0], -bm[1], bm[2], bm[3], bm[4]
        th[5:8] = _robust_lstsq(X[1][idx], ph.y[idx, 1], S[idx, 1])
        bv = _robust_lstsq(X[2][idx], ph.y[idx, 2], S[idx, 2])
        th[8], th[9] = max(float(bv[0]), 0.0), bv[1]
        return th

    def fit(self, idx: np.ndarray, S: np.ndarray, x0: np.ndarray | None = None,
            fixed: np.ndarray | None = None) -> np.ndarray:
        """Parameters fitted to frames ``idx`` (robust cost over scales ``S``, the realistic range as a prior).

        Parameters
        ----------
        idx : (n,) int
        S : (N, 3) float
            Every frame's channel scales.
        x0 : (N_NUISANCE + k,) float, optional
            The start (default: the linear nominal fit and the candidates' starts).
        fixed : (k,) float, optional
            The effects' parameters held at these values (only the nuisances fitted).

        Returns
        -------
        theta : (N_NUISANCE + k,) float
        """
        if fixed is not None:
            return self._fit_nuisance(idx, S, np.asarray(fixed, float))
        from scipy.optimize import least_squares

        ph = self.ph
        Y, W = ph.y[idx], 1.0 / S[idx]
        prior = np.array([s.prior for s in self.specs])
        pw = np.where(np.isfinite(prior), 1.0 / prior, 0.0)

        def fun(th):
            r = ((Y - self.predict(th)[idx]) * W).ravel()
            return np.concatenate([r, th[N_NUISANCE:] * pw])

        def jac(th):
            _, J = self.predict(th, jacobian=True)
            Jr = -(J[idx] * W[:, :, None]).reshape(-1, len(th))
            Jp = np.zeros((self.k, len(th)))
            Jp[:, N_NUISANCE:] = np.diag(pw)
            return np.vstack([Jr, Jp])

        base = self._start_nuisance(idx, S)
        starts = [x0] if x0 is not None else [
            np.concatenate([base, [base[5] if s.starts[j] is None else s.starts[j] for s in self.specs]])
            for j in range(STARTS if self.k else 1)]
        best, best_cost = None, math.inf
        x_scale = np.concatenate([_NUISANCE_SCALE, [s.xscale for s in self.specs]])
        for x in starts:
            x = np.clip(x, self.lo + 1e-12, self.hi - 1e-12)
            sol = least_squares(fun, x, jac=jac, bounds=(self.lo, self.hi), loss="soft_l1", f_scale=LOSS_SCALE,
                                x_scale=x_scale, max_nfev=MAX_NFEV, method="trf")
            if sol.cost < best_cost:
                best, best_cost = sol.x, sol.cost
        return best

    def _fit_nuisance(self, idx, S, fixed):
        from scipy.optimize import least_squares

        Y, W = self.ph.y[idx], 1.0 / S[idx]
        n = N_NUISANCE

        def full(x):
            return np.concatenate([x, fixed])

        sol = least_squares(lambda x: ((Y - self.predict(full(x))[idx]) * W).ravel(),
                            np.clip(self._start_nuisance(idx, S), self.lo[:n] + 1e-12, self.hi[:n] - 1e-12),
                            jac=lambda x: -(self.predict(full(x), jacobian=True)[1][idx][:, :, :n]
                                            * W[:, :, None]).reshape(-1, n),
                            bounds=(self.lo[:n], self.hi[:n]), loss="soft_l1", f_scale=LOSS_SCALE,
                            x_scale=_NUISANCE_SCALE, max_nfev=MAX_NFEV, method="trf")
        return full(sol.x)

    def theta_of(self, effects) -> np.ndarray:
        """(k,) the effects' parameters in this model's order (the defocus focus as its inverse)."""
        by = {e.name: e for e in effects}
        out = []
        for sp in self.specs:
            e = by[sp.effect]
            out.append(1.0 / e.z_focus if sp.name == "inv_focus" else getattr(e, sp.name))
        return np.array(out, float)


def _rho(z2: np.ndarray) -> np.ndarray:
    """scipy's soft_l1, scaled as the geometric candidates' cost: ``2 c^2 (sqrt(1 + z2 / c^2) - 1)``."""
    c2 = LOSS_SCALE ** 2
    return 2.0 * c2 * (np.sqrt(1.0 + z2 / c2) - 1.0)


def photometric_magnitude(effect, ph: Photometry) -> float:
    """How large a fitted effect is against the smallest a real rig has.

    ``vignetting``: ``strength`` over its realistic minimum; ``turbidity``: the
    larger of ``c`` and the scatter over their realistic minima (the veiling
    level alone does nothing); ``defocus_blur``: the RMS blur it adds over
    the frames, over :data:`DEFOCUS_MIN_SIGMA_PX` (its parameters alone say
    nothing: a far focus with a large gain can add no blur).
    """
    if isinstance(effect, DefocusBlur):
        s = np.array([effect.sigma_px(z) for z in ph.z_mm[ph.ok]])
        return float(np.sqrt(np.mean(s * s)) / DEFOCUS_MIN_SIGMA_PX)
    if isinstance(effect, Turbidity):
        return float(max(effect.c_per_m / Turbidity.param("c_per_m").realistic[0],
                         effect.scatter_px_per_m / Turbidity.param("scatter_px_per_m").realistic[0]))
    return magnitude(effect)


def fit_photometric(ph: Photometry, classes, folds: np.ndarray | None = None) -> CandidateFit:
    """Fit photometric candidates (one or a combination) with cross-validation by grid point.

    Parameters
    ----------
    ph : Photometry
    classes : sequence of Effect subclasses
        Among :data:`PHOTOMETRIC`.
    folds : (N,) int, optional
        :func:`synth.diagnosis.candidates.fold_of_points` of the frames (computed when absent).

    Returns
    -------
    CandidateFit
        ``heldout``: ``y`` (N, 3) measured, ``nominal`` and ``effect`` (N, 3)
        held-out predictions, ``signature`` (N, 3) the signature fit,
        ``channel_gain`` (3,) held-out cost saved per channel, ``gap_before`` /
        ``gap_after`` (:func:`heldout_gaps`), ``physics`` (None or the broken rule).
    """
    folds = fold_of_points(ph.points) if folds is None else np.asarray(folds)
    tau, S = _scales(ph)
    nominal, model = PhotometricModel(ph), PhotometricModel(ph, classes)
    n = int(ph.ok.sum())
    everything = np.flatnonzero(ph.ok)
    th_full = model.fit(everything, S)
    th_nom_full = nominal.fit(everything, S)
    pred_e, pred_n = np.full(ph.y.shape, np.nan), np.full(ph.y.shape, np.nan)
    for k in np.unique(folds[ph.ok]):
        train = np.flatnonzero(ph.ok & (folds != k))
        test = np.flatnonzero(ph.ok & (folds == k))
        pred_e[test] = model.predict(model.fit(train, S, x0=th_full))[test]
        pred_n[test] = nominal.predict(nominal.fit(train, S, x0=th_nom_full))[test]
    ok = ph.ok
    z_e = ((ph.y - pred_e) / S) ** 2
    z_n = ((ph.y - pred_n) / S) ** 2
    c_e = _rho(z_e[ok]).sum(0)
    c_n = _rho(z_n[ok]).sum(0)
    effects = model.effects(th_full)
    score = float(c_n.sum() - c_e.sum() - model.k * math.log(3 * n))
    sig = _linear_fits(ph, ph.y, S, signature=True)
    held = {"y": ph.y, "nominal": pred_n, "effect": pred_e, "signature": sig, "channel_gain": c_n - c_e,
            "scale": S, "theta": th_full, "theta_nominal": th_nom_full,
            "gap_before": _gap(ph, sig, pred_n, S), "gap_after": _gap(ph, sig, pred_e, S), "stage": "image"}
    held["physics"] = physics_check(ph, classes, held)
    return CandidateFit(effects, model.k, float(c_n.sum()), float(c_e.sum()), score, held,
                        tuple(photometric_magnitude(e, ph) for e in effects))


def physics_check(ph: Photometry, classes, heldout: dict) -> str | None:
    """The first rule of physics (module notes) a fitted candidate breaks, or None."""
    gain = np.asarray(heldout["channel_gain"])
    names = {c.name for c in classes}
    for c, g in zip(CHANNELS, gain):
        if g < -CHANNEL_SLACK:
            return f"makes the {c} channel worse on held-out points ({g:.1f})"
    if ("vignetting" in names and heldout["theta"][NUISANCE.index("phi")] > PHASE_AGREE * _phase_bound(ph)
            and gain[0] < max(CHANNEL_SLACK, AGREE_SHARE * gain[1])):
        return "the target does not dim with the background (a lit backdrop, not the lens)"
    if "vignetting" in names:
        B = ph.y[ph.ok, 1]
        dark = np.median(B) < DARK_BACKGROUND * np.median(heldout["scale"][ph.ok, 1])
        if not (gain[1] > CHANNEL_SLACK or (dark and gain[0] > CHANNEL_SLACK)):
            return "no fall-off of the background with field radius"
    if "turbidity" in names and not (gain[1] > CHANNEL_SLACK or gain[2] > CHANNEL_SLACK):
        return "no veiling light or scatter blur with depth: the target's fall-off alone is the light's"
    if "defocus_blur" in names and not gain[2] > CHANNEL_SLACK:
        return "no change of blur with depth"
    return None


def heldout_gaps(fit: CandidateFit) -> tuple[float, float]:
    """``(gap_before, gap_after)``: the image stage's statistic of the held-out predictions without and with the effect."""
    return float(fit.heldout["gap_before"]), float(fit.heldout["gap_after"])


def fit_combination(obs: Observations, rig: RigModel, classes, photometry: Photometry, W=None,
                    folds: np.ndarray | None = None) -> CandidateFit:
    """A combination of candidates, geometric and photometric alike (pairs).

    Geometric effects act on the blobs' geometry, image effects on the
    photometry, and neither on the other's channels (image effects do not
    bias extraction: module notes), so a mixed combination is the two fits
    side by side: costs, parameters and scores add; ``heldout`` has the
    geometric part's ``uv`` and ``area`` and the photometric part's under
    ``"photometric"`` (its ``physics`` too).
    """
    geo = [c for c in classes if c not in PHOTOMETRIC]
    pho = [c for c in classes if c in PHOTOMETRIC]
    if not pho:
        return fit_candidate(obs, rig, geo, W, folds)
    pf = fit_photometric(photometry, pho, folds)
    if not geo:
        return pf
    gf = fit_candidate(obs, rig, geo, W, folds)
    held = {**gf.heldout, "photometric": pf.heldout, "physics": pf.heldout["physics"]}
    return CandidateFit(tuple(gf.effects) + tuple(pf.effects), gf.k + pf.k, gf.cost_nominal + pf.cost_nominal,
                        gf.cost_effect + pf.cost_effect, gf.score + pf.score, held,
                        tuple(gf.magnitudes) + tuple(pf.magnitudes))


def photometric_candidates(ph: Photometry, folds: np.ndarray | None = None, progress=None) -> list[CandidateFit]:
    """Every photometric candidate of :data:`PHOTOMETRIC` fitted alone, best score first."""
    tick = progress or (lambda step: None)
    out = []
    for cls in PHOTOMETRIC:
        out.append(fit_photometric(ph, [cls], folds))
        tick(cls.name)
    return sorted(out, key=lambda f: -f.score)
