"""The target's region of interest as a differentiable image model (torch), fitted frame by frame.

Each frame's blob is cropped about its measured edge ellipse
(:mod:`pipeline.vision.blobs`: centre, semi-axes, angle) and every pixel of
the crop is given its distance ``d`` inside the outline (px: ``(1 - rho) /
|grad rho|``, ``rho`` the normalised elliptical radius). The pixels are
averaged in rings of :data:`RING_PX` px of ``d`` (their spread within a ring,
noise, texture and any azimuthal shading, is the ring's variance), and the
ring profile is modelled as

``I(d) = b0 + c_step Phi(x / s) + c_sqrt S(x) + c_quad Q(x)``,  ``x = d + e - s^2 / 2R``

* ``s^2 = v + 1/12``: the PSF variance ``v = sigma^2`` (px²) plus the pixel's
  box taken as its variance; the edge offset ``e`` (px) absorbs a bias of the
  measured outline; a blurred curved outline lies ``s^2 / 2R`` inside the
  profile of a straight one;
* the step is a flat disc, or a sphere's rim; ``S``, ``Q`` are the Gaussian
  blurred Lambertian ramp ``sqrt(1 - rho^2)`` and ``1 - rho^2`` along the
  outline's normal (``rho = 1 - d / R``, ``R = sqrt(a b)``; Gauss-Hermite
  quadrature), so a shaded sphere is a flat target plus its shading, whatever
  the light's strength;
* the ring average of a planar background is its value at the centre ``b0``,
  and of shading that varies around the rim (a light off the axis) its mean.

Per frame: the nonlinear ``(v, e)`` by Levenberg-Marquardt with the linear
coefficients projected out (variable projection: the linear least-squares
solve is inside the differentiated function), its Jacobian by automatic
differentiation (Jacobian-vector products from two reverse passes,
:func:`jvp`), all frames in one batch, from :data:`BLUR_STARTS` (each frame
keeps its best). Pixels far off their ring's profile (a speck, a rival
reflection) are left out before averaging (:data:`CLIP_SIGMA`).

What the photometric diagnosis takes from it (:class:`PatchFit`): the
target's mean radiance above the background over its silhouette ``M`` (its
flux, which the blur keeps: the rings' sum less the background, over ``pi a
b``; a ring off the image takes the model's value), the background ``b0``
and the PSF variance ``v``, each with its one-sigma from the fit's
covariance and the rings' spread. These are what an image-formation effect
changes (a gain or transmission scales ``M`` and the background, veiling
light adds to the background, a blur adds its variance to ``v``), whatever
the target's shading, which stays each frame's own. On synthetic shaded
targets (R = 8 to 20 px; ``tests``): sigma within 0.03 px from 0.3 to 1.5
px, +2 to +3.5 % at 2.5 px (the ring model leaves out the outline's
curvature beyond its shift), a sharp edge 0.12-0.13 px (the pixel's box is
no Gaussian); ``M`` within 0.3 %; the background within 3e-4 of full scale.

torch is imported inside the functions (``basecal run`` does not pay for it).
The model is torch alone, not kornia: the fit is on the ring profile, a
1-D function of ``d`` evaluated in closed form (an error function and
quadrature nodes), so there is no 2-D image to filter or warp, which is what
kornia's operators (``kornia.filters``, ``kornia.geometry``) are for; a 2-D
rendering blurred by ``kornia.filters.gaussian_blur2d`` would fit the same
``v`` through a sampled kernel, which biases a sub-pixel blur (the reason
:mod:`synth.effects` renders blur with the discrete Gaussian).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["PatchFit", "Rings", "ring_profiles", "fit_patches", "jvp", "RING_PX", "PATCH_PAD_PX", "CLIP_SIGMA",
           "LM_ITERATIONS", "PIXEL_VARIANCE", "BLUR_STARTS"]

#: Width of the rings of distance to the outline, px.
RING_PX = 0.25
#: Margin outside the outline that the crop keeps: px, plus four first-guess blur sigmas.
PATCH_PAD_PX = 6.0
#: A pixel further than this many robust sigmas from its ring's profile is left out.
CLIP_SIGMA = 5.0
#: Levenberg-Marquardt iterations (the measured outline and blur are a close start).
LM_ITERATIONS = 12
#: Gauss-Hermite nodes for the blurred shading profiles.
GH_NODES = 16
#: Smallest PSF variance, px² (the parameter is kept at or above it).
MIN_VARIANCE = 1e-4
#: The pixel's box as a Gaussian variance, px².
PIXEL_VARIANCE = 1.0 / 12.0
#: Largest edge offset, px.
MAX_OFFSET_PX = 2.0
#: Starts of the PSF sigma, ``a g + b`` from the measured guess ``g``: a blur far from the start can
#: end in a local minimum (offset and ramps trading against the blur), each frame keeps its best.
BLUR_STARTS = ((1.0, 0.0), (2.0, 0.5), (0.5, 0.0))
#: Linear coefficients: b0, step, sqrt ramp, quadratic ramp.
N_LINEAR = 4


@dataclass(frozen=True, eq=False)
class PatchFit:
    """The fitted ring-profile model of every frame.

    Attributes
    ----------
    mean_radiance : (N,) float, full scale
        ``M``: the target's mean radiance above the background over its silhouette.
    background : (N,) float, full scale
        The background about the target (its value at the centre).
    variance : (N,) float, px²
        PSF variance ``sigma^2`` (the pixel's box excluded).
    mean_radiance_std, background_std, variance_std : (N,) float
        One-sigma of each, from the fit's covariance (ring variances as measured).
    radius_px : (N,) float, px
        ``sqrt(a b)`` of the measured outline.
    offset_px : (N,) float, px
        The fitted edge offset ``e``.
    rings_d : (N, B) float, px
        Ring distances inside the outline (NaN where a ring is empty).
    rings_data, rings_residual : (N, B) float, full scale
        Ring means and data minus model.
    coef : (N, 4) float
        ``b0, c_step, c_sqrt, c_quad``.
    cost : (N,) float
        Weighted sum of squared ring residuals.
    """

    mean_radiance: np.ndarray
    background: np.ndarray
    variance: np.ndarray
    mean_radiance_std: np.ndarray
    background_std: np.ndarray
    variance_std: np.ndarray
    radius_px: np.ndarray
    offset_px: np.ndarray
    rings_d: np.ndarray
    rings_data: np.ndarray
    rings_residual: np.ndarray
    coef: np.ndarray
    cost: np.ndarray

    def __len__(self) -> int:
        return len(self.mean_radiance)


class Rings(NamedTuple):
    """One frame's ring profile.

    Attributes
    ----------
    d : (B,) float, px
        Mean distance inside the outline of each ring's pixels (NaN where empty).
    mean, var : (B,) float
        Mean (full scale) and variance of its pixels (the within-ring slope removed).
    count : (B,) float
        Pixels used.
    area : (B,) float, px²
        Pixel centres the ring has, were the image unbounded.
    first_px : float
        Inner edge of the first ring (rings are :data:`RING_PX` wide), px.
    """

    d: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    count: np.ndarray
    area: np.ndarray
    first_px: float


def _ring_means(k: np.ndarray, d: np.ndarray, val: np.ndarray, nb: int):
    cnt = np.bincount(k, minlength=nb).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return cnt, np.bincount(k, val, minlength=nb) / cnt, np.bincount(k, d, minlength=nb) / cnt


def _detrended(k, d, val, cnt, mean, dm):
    """Each pixel's value less the ring profile interpolated at its own distance (the within-ring slope removed)."""
    good = cnt > 0
    return val - np.interp(d, dm[good], mean[good])


def ring_profiles(image: np.ndarray, centre_uv, semi_axes, angle_rad: float, blur_px: float, full_scale: float):
    """One frame's ring profile about its measured outline.

    Parameters
    ----------
    image : (H, W) float
        Grey levels.
    centre_uv : (2,) float, px
    semi_axes : (2,) float, px
        ``a >= b``.
    angle_rad : float
        Major axis from +u towards +v.
    blur_px : float
        First guess of the PSF sigma (NaN: 0.5 px).
    full_scale : float
        Grey level of full scale.

    Returns
    -------
    Rings
        From :data:`PATCH_PAD_PX` (+ 4 sigma) outside the outline to the centre.
    """
    blur = 0.5 if not np.isfinite(blur_px) else float(np.clip(blur_px, 0.0, 4.0))
    a, b = max(float(semi_axes[0]), 1.0), max(float(semi_axes[1]), 1.0)
    pad = PATCH_PAD_PX + 4.0 * blur
    h, w = image.shape
    cu, cv = float(centre_uv[0]), float(centre_uv[1])
    half = int(math.ceil(a + pad)) + 1
    u0, u1 = max(int(round(cu)) - half, 0), min(int(round(cu)) + half + 1, w)
    v0, v1 = max(int(round(cv)) - half, 0), min(int(round(cv)) + half + 1, h)
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)

    def inside_distance(uu, vv):
        px, py = uu - cu, vv - cv
        xn = (ca * px + sa * py) / a
        yn = (-sa * px + ca * py) / b
        rho = np.sqrt(xn * xn + yn * yn) + 1e-12
        grad = np.maximum(np.sqrt((xn / a) ** 2 + (yn / b) ** 2) / rho, 1.0 / a)
        return ((1.0 - rho) / grad).ravel()

    R = math.sqrt(a * b)
    lo = -pad
    nb = int(math.ceil((R - lo) / RING_PX)) + 1
    vv, uu = np.mgrid[v0:v1, u0:u1]
    d = inside_distance(uu, vv)
    val = (image[v0:v1, u0:u1].astype(np.float64) / full_scale).ravel()
    cu0, cv0 = int(round(cu)), int(round(cv))
    vf, uf = np.mgrid[cv0 - half:cv0 + half + 1, cu0 - half:cu0 + half + 1]
    kf = np.floor((inside_distance(uf, vf) - lo) / RING_PX).astype(int)
    area = np.bincount(kf[(kf >= 0) & (kf < nb)], minlength=nb).astype(float)
    k = np.floor((d - lo) / RING_PX).astype(int)
    inside = (k >= 0) & (k < nb)
    k, d, val = k[inside], d[inside], val[inside]
    cnt, mean, dm = _ring_means(k, d, val, nb)
    # leave out the pixels far off their ring's profile (a speck, a rival reflection), then average again
    dev = _detrended(k, d, val, cnt, mean, dm)
    noise = 1.4826 * float(np.median(np.abs(dev)))
    keep = np.abs(dev) <= CLIP_SIGMA * max(noise, 1e-6)
    k, d, val = k[keep], d[keep], val[keep]
    cnt, mean, dm = _ring_means(k, d, val, nb)
    dev = _detrended(k, d, val, cnt, mean, dm)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.bincount(k, dev * dev, minlength=nb) / cnt
    dm[cnt == 0] = np.nan
    return Rings(dm, mean, var, cnt, area, lo)


def _gauss_hermite(n: int):
    x, w = np.polynomial.hermite.hermgauss(n)
    return np.sqrt(2.0) * x, w / np.sqrt(np.pi)  # nodes and weights of E[f(Z)], Z ~ N(0, 1)


def jvp(f, x, t):
    """``J t`` of ``f`` at ``x`` by two reverse-mode passes (the first use of forward mode costs seconds)."""
    import torch

    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        y = f(x)
        u = torch.zeros_like(y, requires_grad=True)
        (g,) = torch.autograd.grad(y, x, u, create_graph=True)
        (jt,) = torch.autograd.grad(g, u, t)
    return jt


def fit_patches(rings, radius_px, blur_px, *, iterations: int = LM_ITERATIONS) -> PatchFit:
    """Fit the ring-profile model (module notes) to every frame at once.

    Parameters
    ----------
    rings : sequence of Rings
        :func:`ring_profiles` of each frame.
    radius_px : (N,) float, px
        ``sqrt(a b)`` of each measured outline.
    blur_px : (N,) float
        First guesses of the PSF sigma (NaN: 0.5 px).
    iterations : int

    Returns
    -------
    PatchFit
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: threads only contend (10x slower on a loaded 2-core machine)
    try:
        guess = np.nan_to_num(np.asarray(blur_px, float), nan=0.5)
        fits = [_fit_patches(torch, rings, radius_px, g, iterations) for a, b in BLUR_STARTS for g in [a * guess + b]]
    finally:
        torch.set_num_threads(threads)
    best = np.argmin(np.stack([f.cost for f in fits]), axis=0)  # each frame's best start
    pick = lambda name: np.stack([getattr(f, name) for f in fits])[best, np.arange(len(best))]  # noqa: E731
    return PatchFit(**{f.name: pick(f.name) for f in dataclasses.fields(PatchFit)})


def _fit_patches(torch, rings, radius_px, blur_px, iterations) -> PatchFit:
    dt = torch.float64
    n = len(rings)
    nb = max(len(r[0]) for r in rings)
    D = np.zeros((n, nb))
    Yd = np.zeros((n, nb))
    Wt = np.zeros((n, nb))
    Dc = np.zeros((n, nb))  # every ring's distance, its centre where empty
    Area = np.zeros((n, nb))
    Good = np.zeros((n, nb), bool)
    for i, (d, mean, var, cnt, area, first) in enumerate(rings):
        m = len(d)
        good = cnt > 1
        Good[i, :m], Area[i, :m] = good, area
        Dc[i, :m] = np.where(good, d, first + (np.arange(m) + 0.5) * RING_PX)
        D[i, :m] = np.where(good, d, 0.0)
        Yd[i, :m] = np.where(good, mean, 0.0)
        noise2 = np.median(var[good]) if good.any() else 1e-6
        # a ring mean's variance: its pixels' spread (noise, texture, azimuthal shading) over their number
        Wt[i, :m] = np.where(good, cnt / np.maximum(np.where(good, var, 0.0), 0.25 * noise2 + 1e-12), 0.0)
    R = torch.tensor(np.asarray(radius_px, float), dtype=dt).view(-1, 1, 1)
    Dt, Y, W = (torch.tensor(x, dtype=dt) for x in (D, Yd, Wt))
    nodes_np, weights_np = _gauss_hermite(GH_NODES)
    nodes, weights = torch.tensor(nodes_np, dtype=dt), torch.tensor(weights_np, dtype=dt)

    def basis(th, D=Dt):
        v, e = th[:, 0:1], th[:, 1:2]
        s = torch.sqrt(torch.clamp(v, min=MIN_VARIANCE) + PIXEL_VARIANCE)
        x = D + e - s * s / (2.0 * R[:, :, 0])  # a blurred curved outline lies s^2 / 2R inside its 1-D profile
        step = 0.5 * (1.0 + torch.erf(x / (s * math.sqrt(2.0))))
        t = (x.unsqueeze(-1) + s.unsqueeze(-1) * nodes) / R  # d / R at the quadrature nodes
        q = torch.clamp(t * (2.0 - t), min=0.0)
        ramp_sqrt = torch.sqrt(q + 1e-30) @ weights
        ramp_quad = q @ weights
        return torch.stack([torch.ones_like(step), step, ramp_sqrt, ramp_quad], dim=-1)  # (n, nb, 4)

    def project(th):
        A = basis(th)
        Aw = A * W.unsqueeze(-1)
        H = Aw.transpose(1, 2) @ A + 1e-12 * torch.eye(N_LINEAR, dtype=dt)
        c = torch.linalg.solve(H, (Aw.transpose(1, 2) @ Y.unsqueeze(-1))).squeeze(-1)
        return torch.sqrt(W) * (Y - (A @ c.unsqueeze(-1)).squeeze(-1)), c

    v0 = np.nan_to_num(np.asarray(blur_px, float), nan=0.5) ** 2
    theta = torch.zeros(n, 2, dtype=dt)
    theta[:, 0] = torch.tensor(np.clip(v0, MIN_VARIANCE, 16.0), dtype=dt)
    r, c = project(theta)
    cost = (r * r).sum(1)
    lam = torch.full((n,), 1e-2, dtype=dt)

    def jacobian(th):
        cols = []
        for j in range(2):
            t = torch.zeros_like(th)
            t[:, j] = 1.0
            cols.append(jvp(lambda x: project(x)[0], th, t))
        return torch.stack(cols, -1)  # (n, nb, 2)

    lo = torch.tensor([MIN_VARIANCE, -MAX_OFFSET_PX], dtype=dt)
    hi = torch.tensor([25.0, MAX_OFFSET_PX], dtype=dt)
    for _ in range(iterations):
        J = jacobian(theta)
        H = J.transpose(1, 2) @ J
        g = (J.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1)
        Hd = H + lam.view(-1, 1, 1) * torch.diag_embed(torch.diagonal(H, dim1=1, dim2=2) + 1e-12)
        step = -torch.linalg.solve(Hd, g.unsqueeze(-1)).squeeze(-1)
        th_new = torch.minimum(torch.maximum(theta + step, lo), hi)
        r_new, c_new = project(th_new)
        cost_new = (r_new * r_new).sum(1)
        ok = cost_new <= cost
        theta = torch.where(ok.view(-1, 1), th_new, theta)
        r = torch.where(ok.view(-1, 1), r_new, r)
        c = torch.where(ok.view(-1, 1), c_new, c)
        cost = torch.where(ok, cost_new, cost)
        lam = torch.where(ok, lam * 0.3, lam * 10.0).clamp(1e-8, 1e8)
    # covariance of (v, e, b0, c_step, c_sqrt, c_quad): the full Jacobian of the unprojected model
    A = basis(theta)
    cols = []
    for j in range(2):
        t = torch.zeros_like(theta)
        t[:, j] = 1.0
        cols.append((jvp(basis, theta, t) @ c.unsqueeze(-1)).squeeze(-1))
    J = torch.cat([torch.stack(cols, -1), A], dim=-1) * torch.sqrt(W).unsqueeze(-1)
    dof = torch.clamp((W > 0).sum(1) - (2 + N_LINEAR), min=1)
    chi2 = cost / dof  # the rings' spread taken as measured, scaled by the fit's reduced chi-square when it is worse
    cov = torch.linalg.pinv(J.transpose(1, 2) @ J) * torch.clamp(chi2, min=1.0).view(-1, 1, 1)
    th, cc = theta.numpy(), c.numpy()
    # the mean radiance over the silhouette from the flux itself (the blur keeps it): data where there
    # are data, the model where a ring has none (off the image), the background taken off
    model_rings = (basis(theta, torch.tensor(Dc, dtype=dt)) @ c.unsqueeze(-1)).squeeze(-1).numpy()
    value = np.where(Good, Yd, model_rings) - cc[:, :1]
    sil = math.pi * np.asarray(radius_px, float) ** 2
    M = np.sum(Area * value, axis=1) / sil
    var_rings = np.where(Good & (Wt > 0), Area ** 2 / np.maximum(Wt, 1e-300), 0.0).sum(1)
    var_M = (var_rings + Area.sum(1) ** 2 * cov[:, 2, 2].numpy()) / sil ** 2
    resid = (r / torch.sqrt(torch.clamp(W, min=1e-300))).numpy() * (Wt > 0)
    Dn = np.where(Wt > 0, D, np.nan)
    return PatchFit(
        mean_radiance=M, background=cc[:, 0], variance=th[:, 0],
        mean_radiance_std=np.sqrt(var_M), background_std=np.sqrt(cov[:, 2, 2].numpy()),
        variance_std=np.sqrt(cov[:, 0, 0].numpy()), radius_px=np.asarray(radius_px, float), offset_px=th[:, 1],
        rings_d=Dn, rings_data=np.where(Wt > 0, Yd, np.nan), rings_residual=resid, coef=cc, cost=cost.numpy(),
    )
