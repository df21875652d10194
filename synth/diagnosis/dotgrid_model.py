"""The model side of ``basecal dotgrid``: the synthetic dots, the candidate effects, the fits and their scores.

:func:`render_dot` and :func:`extraction_bias` simulate the extractor on
synthetic dots (the noise floors, the blur bias); :class:`ModelSpec` says which
parts of the image-to-depth model are modelled and :class:`Effect` (registered
in :data:`EFFECTS` by :func:`register`) switches one on; ``_Context`` fits a model
on the training images (or dots) of each fold (``_folds``) and scores it on the
held-out ones.  The stages and the effects are described in
:mod:`synth.diagnosis.dotgrid`, which re-exports these names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from cameras.distortion import distort_pixels, undistort_pixels
from pipeline.vision.blobs import BlobRejected, extract_blob
from pipeline.vision.dotgrid import (
    DOT_PARAMS,
    area_law_depth_mm,
    calibrate_intrinsics,
    disc_model_area_px2,
    disc_model_depth_mm,
    grid_pose,
)
from synth.diagnosis.dotgrid_measure import _Img

__all__ = ["Effect", "EFFECTS", "register", "ModelSpec", "render_dot", "extraction_bias"]

_SIM_DRAWS = 16  # synthetic dots a condition, for the floors and the blur bias
_SIM_SCALES = (0.6, 0.8, 1.0, 1.25, 1.6)  # the blur bias table's radii, times an image's median dot radius
_SS = 8  # supersampling of the synthetic dots
_CLIP_SIGMA = 4.0  # area fits: training dots beyond this many robust sigmas are left out


# =========================================================================== synthetic dots
def render_dot(radius_px: float, *, blur_px: float, paper: float, ink: float, noise: float,
               rng: np.random.Generator, axis_ratio: float = 1.0, size: int | None = None):
    """A synthetic printed dot: a dark ellipse on paper, blurred, pixel-integrated, noisy, 8-bit.

    Parameters
    ----------
    radius_px : float
        Equivalent radius ``sqrt(a b)``, px.
    blur_px : float
        Gaussian PSF sigma before the pixels integrate, px.
    paper, ink : float
        Grey levels of the paper and of the dot.
    noise : float
        Gaussian noise sigma, grey levels.
    rng : numpy.random.Generator
    axis_ratio : float
        Minor over major axis (a tilted dot), major along u.
    size : int, optional
        Image side, px (default about 5 radii).

    Returns
    -------
    image : (size, size) uint8
    centre_uv : (2,) float, px
    area_px2 : float
        The exact silhouette area, ``pi a b``.
    """
    n = int(size or max(15, 2 * int(math.ceil(2.5 * radius_px)) + 5))
    c = 0.5 * (n - 1) + rng.uniform(-0.5, 0.5, 2)
    a = radius_px / math.sqrt(axis_ratio)
    b = radius_px * math.sqrt(axis_ratio)
    y, x = (np.mgrid[0 : n * _SS, 0 : n * _SS] + 0.5) / _SS - 0.5
    inside = ((x - c[0]) / a) ** 2 + ((y - c[1]) / b) ** 2 <= 1.0
    img = np.where(inside, ink, paper).astype(np.float32)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px * _SS)
    img = img.reshape(n, _SS, n, _SS).mean(axis=(1, 3)) + rng.normal(0.0, noise, (n, n))
    return np.clip(np.round(img), 0, 255).astype(np.uint8), c, math.pi * a * b


def _simulate(radius_px, blur_px, contrast, noise, rng, axis_ratio=1.0, draws=_SIM_DRAWS):
    """Relative area errors and centroid errors (px) of the extractor on synthetic dots."""
    noise = max(float(noise), 0.3)
    ink = 230.0 - min(200.0, contrast * noise)
    e_a, e_c = [], []
    for _ in range(draws):
        img, c, area = render_dot(radius_px, blur_px=blur_px, paper=230.0, ink=ink, noise=noise, rng=rng,
                                  axis_ratio=axis_ratio)
        try:
            b = extract_blob(img, params=DOT_PARAMS, min_area_px2=1.0)
        except BlobRejected:
            continue
        e_a.append(b.area_px2 / area - 1.0)
        e_c.append(b.centroid_uv - c)
    return np.array(e_a), np.array(e_c).reshape(-1, 2)


def extraction_bias(radii_px, *, blur_px: float, contrast: float, noise: float, rng: np.random.Generator,
                    axis_ratio: float = 1.0) -> dict:
    """The extractor's own errors on synthetic dots (:func:`render_dot`) of given radii.

    Parameters
    ----------
    radii_px : sequence of float
        Equivalent radii, px.
    blur_px, contrast, noise : float
        The conditions: PSF sigma (px), plateau over noise, noise (grey levels).
    rng : numpy.random.Generator
    axis_ratio : float
        Minor over major axis of the dots.

    Returns
    -------
    dict
        ``radii`` (M,) px; ``bias`` (M,) px, the mean of ``sqrt(A_measured / pi) - r``;
        ``area_std`` (M,), the relative area's standard deviation; ``centroid_ms``
        (M,) px^2, the mean squared centroid error (both axes).
    """
    radii = np.asarray(radii_px, float)
    bias, astd, cms = [], [], []
    for r in radii:
        e_a, e_c = _simulate(float(r), blur_px, contrast, noise, rng, axis_ratio=axis_ratio)
        ok = e_a.size > 1
        bias.append(float(r) * (math.sqrt(1.0 + float(np.mean(e_a))) - 1.0) if ok else 0.0)
        astd.append(float(np.std(e_a)) if ok else math.nan)
        cms.append(float(np.mean(np.sum(e_c**2, axis=1))) if ok else math.nan)
    return {"radii": radii, "bias": np.array(bias), "area_std": np.array(astd), "centroid_ms": np.array(cms)}


# =========================================================================== held-out folds
def _folds(imgs: list[_Img]) -> list[tuple[list[np.ndarray], list[np.ndarray]]]:
    """(train masks, test masks) a fold, one mask an image: leave one image out; one image: alternate dots."""
    n = len(imgs)
    if n >= 2:
        folds = []
        for h in range(n):
            tr = [im.ok.copy() if k != h else np.zeros_like(im.ok) for k, im in enumerate(imgs)]
            te = [im.ok.copy() if k == h else np.zeros_like(im.ok) for k, im in enumerate(imgs)]
            folds.append((tr, te))
        return folds
    im = imgs[0]
    rows, cols = np.divmod(np.arange(len(im.ok)), im.cols)
    parity = (rows + cols) % 2 == 0
    return [([im.ok & parity], [im.ok & ~parity]), ([im.ok & ~parity], [im.ok & parity])]


# =========================================================================== effects and models
@dataclass(frozen=True)
class ModelSpec:
    """Which parts of the image-to-depth model are modelled (the nominal model: none).

    Attributes
    ----------
    dist_terms : frozenset of str
        Distortion coefficients fitted (``k1 k2``, ``p1 p2``).
    fit_focal, fit_centre : bool
        Camera matrix entries fitted.
    area_model : {'law', 'disc'}
        Eq 17 (a facing disc) or the tilted disc.
    edge_bias, vignetting, blur : bool
        The area-stage terms (see the module notes).
    """

    dist_terms: frozenset = frozenset()
    fit_focal: bool = False
    fit_centre: bool = False
    area_model: str = "law"
    edge_bias: bool = False
    vignetting: bool = False
    blur: bool = False

    @property
    def camera_key(self) -> tuple:
        return (tuple(sorted(self.dist_terms)), self.fit_focal, self.fit_centre)

    @property
    def dist_model(self) -> str:
        t = self.dist_terms
        return {frozenset(): "none", frozenset({"k1", "k2"}): "k1k2", frozenset({"p1", "p2"}): "p1p2",
                frozenset({"k1", "k2", "p1", "p2"}): "k1k2p1p2"}[frozenset(t)]


@dataclass(frozen=True)
class Effect:
    """A candidate unmodelled effect: a switch of the :class:`ModelSpec`.

    Attributes
    ----------
    name : str
    stage : str
        The stage it is scored at (``centroid`` or ``area``).
    params : tuple of str
        What it fits (its count is the parsimony penalty's ``k``).
    description : str
    change : dict
        The :class:`ModelSpec` fields it sets (a frozenset is added to the field's).
    """

    name: str
    stage: str
    params: tuple
    description: str
    change: dict = field(default_factory=dict)

    def apply(self, spec: ModelSpec) -> ModelSpec:
        """The model with this effect modelled too."""
        kw = {k: (getattr(spec, k) | v if isinstance(v, frozenset) else v) for k, v in self.change.items()}
        return replace(spec, **kw)


#: The candidate effects by name, in registration order.
EFFECTS: dict[str, Effect] = {}


def register(effect: Effect) -> Effect:
    """Add a candidate to :data:`EFFECTS` (a new effect is one call, no caller changes)."""
    EFFECTS[effect.name] = effect
    return effect


for _e in (
    Effect("radial_distortion", "centroid", ("k1", "k2"),
           "radial lens distortion (OpenCV k1, k2)", {"dist_terms": frozenset({"k1", "k2"})}),
    Effect("tangential_distortion", "centroid", ("p1", "p2"),
           "decentring (tangential) lens distortion (OpenCV p1, p2)", {"dist_terms": frozenset({"p1", "p2"})}),
    Effect("focal_error", "centroid", ("fx", "fy"), "the nominal focal lengths are wrong", {"fit_focal": True}),
    Effect("principal_point_offset", "centroid", ("cx", "cy"), "the nominal principal point is wrong",
           {"fit_centre": True}),
    Effect("disc_tilt", "area", (), "tilted discs image to smaller ellipses (cos of the tilt), which eq 17 ignores",
           {"area_model": "disc"}),
    Effect("edge_bias", "area", ("b_px",),
           "the dot's edge is found b px off the printed disc's, whatever the depth (threshold bias)",
           {"edge_bias": True}),
    Effect("vignetting", "area", ("beta_px",),
           "the edge moves with the local paper level (fall-off towards the field's edge, clipping)",
           {"vignetting": True}),
    Effect("blur_pixelisation", "area", (), "the extractor's own bias for dots of this size and blur (simulated)",
           {"blur": True}),
):
    register(_e)


@dataclass(frozen=True, eq=False)
class _Camera:
    K: np.ndarray
    dist: np.ndarray

    @property
    def ideal(self) -> bool:
        return not np.any(self.dist)


def _fit_camera(spec: ModelSpec, imgs, masks, K0, image_size) -> _Camera:
    if spec.camera_key == ((), False, False):
        return _Camera(K0, np.zeros(5))
    sel = [k for k, m in enumerate(masks) if m.sum() >= 6]
    cal = calibrate_intrinsics([imgs[k].p_target for k in sel], [imgs[k].uv for k in sel], image_size, K0,
                               model=spec.dist_model if spec.dist_model != "p1p2" else "k1k2p1p2",
                               fit_focal=spec.fit_focal, fit_centre=spec.fit_centre, used=[masks[k] for k in sel])
    dist = cal.dist.copy()
    if spec.dist_model == "p1p2":  # tangential alone: refit with k1, k2 held at zero
        dist = _fit_tangential(imgs, masks, sel, cal.K, image_size)
    return _Camera(cal.K, dist)


def _fit_tangential(imgs, masks, sel, K, image_size) -> np.ndarray:
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
             | cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_PRINCIPAL_POINT)
    obj = [np.asarray(imgs[k].p_target, np.float32)[masks[k]] for k in sel]
    img = [np.asarray(imgs[k].uv, np.float32)[masks[k]] for k in sel]
    _, _, d, _, _ = cv2.calibrateCamera(obj, img, tuple(image_size), K.copy(), np.zeros(5), flags=flags)
    return np.ravel(d)[:5].astype(np.float64)


def _mag(cam: _Camera, uv_ideal: np.ndarray) -> np.ndarray:
    """The distortion's local area magnification at ideal pixels (1 for an ideal pinhole)."""
    if cam.ideal:
        return np.ones(len(uv_ideal))
    h = 0.5
    du = distort_pixels(cam.K, cam.dist, uv_ideal + [h, 0]) - distort_pixels(cam.K, cam.dist, uv_ideal - [h, 0])
    dv = distort_pixels(cam.K, cam.dist, uv_ideal + [0, h]) - distort_pixels(cam.K, cam.dist, uv_ideal - [0, h])
    return np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]) / (4 * h * h)


@dataclass(frozen=True, eq=False)
class _Ref:
    """The reference geometry of one image: dot centres in the camera frame and the normal."""

    p_camera: np.ndarray
    normal: np.ndarray
    rms_px: float


def _unit_radius(spec: ModelSpec, cam: _Camera, ref: _Ref) -> np.ndarray:
    """rho: the model's equivalent image radius (px) of a 1 mm dot at the reference pose."""
    p = ref.p_camera
    uv_ideal = p[:, :2] / p[:, 2:3] * cam.K[[0, 1], [0, 1]] + cam.K[:2, 2]
    if spec.area_model == "disc":
        a1 = disc_model_area_px2(cam.K, p, ref.normal, 1.0)
    else:
        a1 = math.pi * cam.K[0, 0] * cam.K[1, 1] / p[:, 2] ** 2
    return np.sqrt(a1 * _mag(cam, uv_ideal) / math.pi)


def _design(spec: ModelSpec, rho: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Columns of the equivalent-radius model: r rho [+ b] [+ beta f]."""
    cols = [rho]
    if spec.edge_bias:
        cols.append(np.ones_like(rho))
    if spec.vignetting:
        cols.append(np.nan_to_num(f, nan=0.0))
    return np.column_stack(cols)


@dataclass(frozen=True, eq=False)
class _Fitted:
    spec: ModelSpec
    cam: _Camera
    coef: np.ndarray  # r (mm), [b (px)], [beta (px)]
    n_train: int

    @property
    def radius_mm(self) -> float:
        return float(self.coef[0])

    def params(self) -> dict:
        out = {}
        if self.spec.dist_terms:
            for k, i in (("k1", 0), ("k2", 1), ("p1", 2), ("p2", 3)):
                if k in self.spec.dist_terms:
                    out[k] = float(self.cam.dist[i])
        if self.spec.fit_focal:
            out["fx"], out["fy"] = float(self.cam.K[0, 0]), float(self.cam.K[1, 1])
        if self.spec.fit_centre:
            out["cx"], out["cy"] = float(self.cam.K[0, 2]), float(self.cam.K[1, 2])
        out["radius_mm"] = float(self.coef[0])
        j = 1
        if self.spec.edge_bias:
            out["b_px"] = float(self.coef[j])
            j += 1
        if self.spec.vignetting:
            out["beta_px"] = float(self.coef[j])
        return out


class _Context:
    """What every fit and score of one folder shares: the images, references, floors, caches."""

    def __init__(self, imgs: list[_Img], K0, image_size, rng: np.random.Generator):
        self.imgs, self.K0, self.image_size = imgs, np.asarray(K0, float), tuple(image_size)
        self.folds = _folds(imgs)
        self._cams: dict = {}
        self.rng = rng
        # the extractor's own errors at each image's conditions (dot size, shape, blur, contrast, noise)
        self.sims = [extraction_bias(im.radius_px * np.array(_SIM_SCALES), blur_px=im.blur, contrast=im.contrast,
                                     noise=im.noise, rng=rng, axis_ratio=im.axis_ratio) for im in imgs]
        self.refs: list[_Ref] = []
        self.ref_label = "nominal camera"

    def set_reference(self, spec: ModelSpec) -> _Camera:
        """PnP of every image under the camera ``spec`` fits on all images."""
        cam = _fit_camera(spec, self.imgs, [im.ok for im in self.imgs], self.K0, self.image_size)
        self.refs = []
        for im in self.imgs:
            pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=im.ok)
            self.refs.append(_Ref(pose.p_camera, pose.normal_camera, pose.rms_px))
        self.ref_cam = cam
        return cam

    def delta(self, k: int, R: np.ndarray) -> np.ndarray:
        return np.interp(R, self.sims[k]["radii"], self.sims[k]["bias"])

    def camera(self, spec: ModelSpec, fold: int) -> _Camera:
        key = (spec.camera_key, fold)
        if key not in self._cams:
            self._cams[key] = _fit_camera(spec, self.imgs, self.folds[fold][0], self.K0, self.image_size)
        return self._cams[key]

    def fit(self, spec: ModelSpec, fold: int) -> _Fitted:
        cam = self.camera(spec, fold)
        train = self.folds[fold][0]
        X, y = [], []
        for k, (im, m) in enumerate(zip(self.imgs, train)):
            sel = m & im.small
            if not sel.any():
                continue
            rho = _unit_radius(spec, cam, self.refs[k])[sel]
            R = np.sqrt(im.area[sel] / math.pi)
            if spec.blur:
                R = R - self.delta(k, R)
            X.append(_design(spec, rho, im.feature_f[sel]))
            y.append(R)
        X, y = np.vstack(X), np.concatenate(y)
        keep = np.ones(len(y), bool)
        for _ in range(3):  # least squares, leaving out gross outliers
            coef = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0]
            r = y - X @ coef
            s = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
            new = np.abs(r) <= _CLIP_SIGMA * max(s, 1e-9)
            if np.array_equal(new, keep):
                break
            keep = new
        return _Fitted(spec, cam, coef, int(keep.sum()))

    def score(self, fitted: _Fitted, fold: int) -> dict:
        """Held-out residuals of one fold: centroid (px, 2-D), log area ratio, depth error (mm), depth (mm)."""
        spec, cam = fitted.spec, fitted.cam
        out = {"centroid": [], "area": [], "depth": [], "z": [], "image": []}
        for k, (im, m) in enumerate(zip(self.imgs, self.folds[fold][1])):
            if not m.any():
                continue
            pose = grid_pose(im.p_target, im.uv, cam.K, cam.dist, used=m)
            out["centroid"].append(np.linalg.norm(pose.residual_uv[m], axis=1))
            sel = m & im.small
            ref = self.refs[k]
            rho = _unit_radius(spec, cam, ref)[sel]
            X = _design(spec, rho, im.feature_f[sel])
            R_meas = np.sqrt(im.area[sel] / math.pi)
            R_model = X @ fitted.coef
            d = self.delta(k, R_model) if spec.blur else 0.0
            out["area"].append(2.0 * np.log(R_meas / (R_model + d)))
            # depth: the corrected area through the model's inverse
            extra = X[:, 1:] @ fitted.coef[1:] if X.shape[1] > 1 else 0.0
            R_true = np.maximum(R_meas - (self.delta(k, R_meas) if spec.blur else 0.0) - extra, 1e-3)
            uv = im.uv[sel]
            if not cam.ideal:
                uv = undistort_pixels(cam.K, cam.dist, uv, strict=False)
            a_ideal = math.pi * R_true**2
            if not cam.ideal:
                a_ideal = a_ideal / _mag(cam, uv)
            if spec.area_model == "disc":
                z = disc_model_depth_mm(uv, a_ideal, fitted.radius_mm, cam.K, pose.normal_camera)
            else:
                z = area_law_depth_mm(a_ideal, fitted.radius_mm, cam.K)
            out["depth"].append(z - ref.p_camera[sel, 2])
            out["z"].append(ref.p_camera[sel, 2])
            out["image"].append(np.full(int(sel.sum()), k))
        return {key: np.concatenate(v) if v else np.zeros(0) for key, v in out.items()}

    def evaluate(self, spec: ModelSpec) -> dict:
        """All folds: held-out residuals (concatenated) and the fitted parameters of each fold."""
        parts, params, n_train = [], [], []
        for f in range(len(self.folds)):
            fitted = self.fit(spec, f)
            parts.append(self.score(fitted, f))
            params.append(fitted.params())
            n_train.append(fitted.n_train)
        res = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        res["params"] = {k: float(np.median([p[k] for p in params])) for k in params[0]}
        res["n_train"] = int(np.median(n_train))
        return res
