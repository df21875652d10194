"""Headless rendering of the calibration target with pyrender + trimesh.

The renderer draws one target (a sphere, or a disc facing along the tool z
axis) seen by an ideal pinhole camera, in the OpenCV camera frame of
``docs/conventions.md``. It returns

* ``radiance``: (H, W) float image in [0, 1] (anti-aliased, 4x MSAA), the
  target lit by a light at the camera plus its own emission, on a flat
  background level; image-formation effects and sensor noise are added later
  by :mod:`synth.effects` and :mod:`synth.generate`;
* ``coverage``: (H, W) float in [0, 1], the exact silhouette: the fraction of
  each pixel covered by the target, from a separate segmentation pass (no
  shading, no multisampling) rendered at :data:`MASK_SUPERSAMPLE` times the
  resolution over a window around the target and averaged back. Its sum is
  the silhouette area in px² and its first moments the true centroid (a
  pixel-centre mask alone is off by up to 2 % in area for a 13 px radius);
  ``mask`` is ``coverage >= 0.5``.

A camera that is not an ideal pinhole (skewed pixels, lens distortion, a
flat refractive port) is rendered by remapping a pinhole render:
:class:`CameraWarp` gives the pinhole matrix to render with and, for each
output pixel, where to sample that render (radiance and coverage alike).

pyrender is imported inside :class:`TargetRenderer` so that importing this
module is cheap. Rendering needs EGL (``PYOPENGL_PLATFORM=egl``; Mesa's
software EGL on a CPU-only machine). :func:`egl_available` says whether it
works here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from cameras.distortion import is_ideal, undistort_pixels
from cameras.refraction import FlatPort, paraxial_pinhole, unproject_flat_port

__all__ = ["RenderOutput", "TargetRenderer", "CameraWarp", "egl_available", "RenderError", "coverage_centroid",
           "SPHERE_SUBDIVISIONS", "MASK_SUPERSAMPLE"]

#: Icosphere subdivisions of the sphere mesh: 5 gives 20480 faces, whose
#: silhouette area is within 0.02 % of the true sphere's.
SPHERE_SUBDIVISIONS = 5

#: Sub-samples a pixel side of the silhouette pass (64 samples a pixel).
MASK_SUPERSAMPLE = 8

#: Segments of the disc's polygon.
DISC_SEGMENTS = 512

# OpenGL camera axes (x right, y up, z backwards) in the OpenCV camera frame.
_T_CV_GL = np.diag([1.0, -1.0, -1.0, 1.0])


class RenderError(RuntimeError):
    """Rendering is not possible here (no EGL) or the request is invalid."""


@dataclass(frozen=True)
class RenderOutput:
    """One rendered frame.

    Attributes
    ----------
    radiance : (H, W) float64 in [0, 1]
    coverage : (H, W) float64 in [0, 1], exact silhouette coverage of each pixel
    silhouette : (h * MASK_SUPERSAMPLE, w * MASK_SUPERSAMPLE) bool or None
        The supersampled silhouette over the window the coverage came from:
        its sample ``k`` along u sits at ``u = u0 - 0.5 + (k + 0.5) / MASK_SUPERSAMPLE``.
    silhouette_origin : (int, int) or None
        ``(u0, v0)``, the window's first pixel.
    """

    radiance: np.ndarray
    coverage: np.ndarray
    silhouette: np.ndarray | None = None
    silhouette_origin: tuple[int, int] | None = None

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels at least half covered."""
        return self.coverage >= 0.5

    @property
    def mask_area_px2(self) -> float:
        """Silhouette area, px² (sum of the coverage)."""
        return float(self.coverage.sum())

    @property
    def mask_centroid_uv(self) -> np.ndarray:
        """Silhouette centroid ``(u, v)``, px, OpenCV convention."""
        return coverage_centroid(self.coverage)


def coverage_centroid(coverage: np.ndarray) -> np.ndarray:
    """Centroid ``(u, v)`` (px) of a coverage image; NaN when empty."""
    total = coverage.sum()
    if total <= 0:
        return np.array([np.nan, np.nan])
    v, u = np.indices(coverage.shape)
    return np.array([(coverage * u).sum() / total, (coverage * v).sum() / total])


def egl_available() -> bool:
    """True when pyrender can create an offscreen EGL context here."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        import pyrender

        r = pyrender.OffscreenRenderer(8, 8)
        r.delete()
        return True
    except Exception:  # any failure means: no rendering here
        return False


def _disc_mesh(radius: float, segments: int):
    import trimesh

    t = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    verts = np.vstack([[0.0, 0.0, 0.0], np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)], 1)])
    i = np.arange(segments)
    faces = np.stack([np.zeros(segments, int), 1 + i, 1 + (i + 1) % segments], 1)
    return trimesh.Trimesh(vertices=verts, faces=faces, process=False)


class TargetRenderer:
    """Renders the target at given poses in the camera frame.

    Parameters
    ----------
    image_size : (int, int)
        ``(width, height)``, px.
    shape : {"sphere", "disc"}
    radius : float, mm
    target_level : float
        Brightness of the target's emission, in [0, 1] of full scale.
    shading : float
        Strength of the Lambertian shading from a light at the camera, in [0, 1]
        of full scale (the rim of a sphere is darker than its centre by this much).
    background_level : float
        Flat background level in [0, 1].
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        shape: str = "sphere",
        radius: float = 12.0,
        *,
        target_level: float = 0.55,
        shading: float = 0.25,
        background_level: float = 0.1,
    ):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        try:
            import pyrender
            import trimesh
        except Exception as exc:  # pragma: no cover - import failure is environment
            raise RenderError(f"pyrender/trimesh cannot be imported: {exc}") from exc
        if shape not in ("sphere", "disc"):
            raise RenderError(f"target shape must be 'sphere' or 'disc', got {shape!r}")
        if not radius > 0:
            raise RenderError(f"target radius must be > 0 mm, got {radius}")
        self.width, self.height = int(image_size[0]), int(image_size[1])
        self.shape = shape
        self.radius = float(radius)
        self.background_level = float(background_level)
        try:
            self._renderer = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:
            raise RenderError(
                f"cannot create an offscreen EGL context ({exc}); set PYOPENGL_PLATFORM=egl and install Mesa's EGL"
            ) from exc
        if shape == "sphere":
            tm = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=self.radius)
        else:
            tm = _disc_mesh(self.radius, DISC_SEGMENTS)
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[shading, shading, shading, 1.0],
            emissiveFactor=[target_level, target_level, target_level],
            metallicFactor=0.0,
            roughnessFactor=1.0,
            doubleSided=True,
        )
        bg = self.background_level
        self._scene = pyrender.Scene(bg_color=[bg, bg, bg, 1.0], ambient_light=[0.0, 0.0, 0.0])
        self._node = self._scene.add(pyrender.Mesh.from_trimesh(tm, material=material, smooth=(shape == "sphere")))
        self._cam_node = None
        self._light = self._scene.add(pyrender.DirectionalLight(color=[1.0, 1.0, 1.0], intensity=np.pi), pose=_T_CV_GL)
        self._pyrender = pyrender

    def close(self) -> None:
        """Release the EGL context."""
        if getattr(self, "_renderer", None) is not None:
            self._renderer.delete()
            self._renderer = None


    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def render(self, K: np.ndarray, T_camera_tool: np.ndarray) -> RenderOutput:
        """Render the target.

        Parameters
        ----------
        K : (3, 3) float
            OpenCV camera matrix, px.
        T_camera_tool : (4, 4) float
            Target centre (and, for a disc, its normal along tool z) in the camera frame.

        Returns
        -------
        RenderOutput
        """
        pyrender = self._pyrender
        K = np.asarray(K, dtype=float)
        if T_camera_tool[2, 3] <= self.radius:
            raise RenderError(f"target at depth {T_camera_tool[2, 3]:.1f} mm is not in front of the camera")
        # pyrender's intrinsics put the principal point in pixel-edge coordinates:
        # OpenCV's (centre of top-left pixel at 0) is shifted by half a pixel.
        cam = pyrender.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=1.0, zfar=1.0e5
        )
        if self._cam_node is not None:
            self._scene.remove_node(self._cam_node)
        self._cam_node = self._scene.add(cam, pose=_T_CV_GL)
        self._scene.set_pose(self._node, np.asarray(T_camera_tool, dtype=float))
        color, _ = self._renderer.render(self._scene)
        radiance = color[..., 0].astype(np.float64) / 255.0
        coverage, silhouette, origin = self._coverage(K, np.asarray(T_camera_tool, dtype=float))
        return RenderOutput(radiance=radiance, coverage=coverage, silhouette=silhouette, silhouette_origin=origin)

    def _coverage(self, K: np.ndarray, T_camera_tool: np.ndarray):
        """Supersampled silhouette coverage over a window around the target; the binary samples; the window's origin."""
        pyrender = self._pyrender
        ss = MASK_SUPERSAMPLE
        c = T_camera_tool[:3, 3]
        corners = c + self.radius * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        corners = corners[corners[:, 2] > 1.0]
        coverage = np.zeros((self.height, self.width))
        if len(corners) < 8:
            raise RenderError("the target reaches behind the camera")
        uv = (K @ (corners / corners[:, 2:]).T).T[:, :2]
        u0 = int(np.floor(uv[:, 0].min())) - 2
        v0 = int(np.floor(uv[:, 1].min())) - 2
        u1 = int(np.ceil(uv[:, 0].max())) + 2
        v1 = int(np.ceil(uv[:, 1].max())) + 2
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, self.width - 1), min(v1, self.height - 1)
        if u1 < u0 or v1 < v0:
            return coverage, None, None  # entirely outside the image
        w, h = u1 - u0 + 1, v1 - v0 + 1
        # sub-pixel j of window pixel i sits at u = u0 + i - 0.5 + (j + 0.5) / ss
        Kw = np.array(K, dtype=float)
        Kw[0, 0] *= ss
        Kw[1, 1] *= ss
        Kw[0, 2] = (K[0, 2] - u0 + 0.5) * ss - 0.5
        Kw[1, 2] = (K[1, 2] - v0 + 0.5) * ss - 0.5
        cam = pyrender.IntrinsicsCamera(fx=Kw[0, 0], fy=Kw[1, 1], cx=Kw[0, 2] + 0.5, cy=Kw[1, 2] + 0.5,
                                        znear=1.0, zfar=1.0e5)
        self._scene.remove_node(self._cam_node)
        self._cam_node = self._scene.add(cam, pose=_T_CV_GL)
        r = self._renderer
        r.viewport_width, r.viewport_height = w * ss, h * ss
        try:
            seg, _ = r.render(self._scene, flags=pyrender.RenderFlags.SEG, seg_node_map={self._node: (255, 255, 255)})
        finally:
            r.viewport_width, r.viewport_height = self.width, self.height
        silhouette = seg[..., 0] > 127
        coverage[v0 : v1 + 1, u0 : u1 + 1] = silhouette.reshape(h, ss, w, ss).mean(axis=(1, 3))
        return coverage, silhouette, (u0, v0)


class CameraWarp:
    """Images of a real camera (skew, lens distortion, flat port) from renders of an ideal pinhole.

    Render the target with the pinhole :attr:`K_render` at the camera's centre
    (the air camera's, behind a port), then :meth:`apply` the warp: every
    output pixel samples the render where its ray goes. Its ray is found by
    removing the skew (``uv -> K0 K^-1 uv``, ``K0`` the matrix without skew)
    and undistorting with ``K0``; behind a port the exact refracted ray in the
    water (:func:`cameras.refraction.unproject_flat_port`) is followed to the
    point nearest the sphere's centre (for a disc: to the disc's plane), and
    the pinhole render is sampled where it sees that point. Near the outline
    that point is the tangent point (on the disc's plane, the outline itself),
    so the silhouette through the port is exact up to second order in the
    angle between the refracted ray and the pinhole ray through the same
    point: within 0.005 px in centroid and 0.1 % in area of a brute-force ray
    trace (``tests/test_effects.py``).

    Parameters
    ----------
    K : (3, 3) float, px
        The true camera matrix (skew allowed); behind a port, the air camera's.
    dist : (n,) float or None
        OpenCV distortion coefficients of the lens.
    port : FlatPort or None
    image_size : (int, int)
        ``(width, height)``, px.

    Attributes
    ----------
    K_render : (3, 3) float, px
        The pinhole to render with: ``K0``, or behind a port its paraxial
        in-water pinhole (so that the render's scale is close to the output's).
    identity : bool
        True when the camera is an ideal pinhole: render with ``K``, no warp.
    """

    def __init__(self, K: np.ndarray, dist: np.ndarray | None, port: FlatPort | None, image_size: tuple[int, int]):
        K = np.asarray(K, dtype=float)
        self.width, self.height = int(image_size[0]), int(image_size[1])
        self.port = port
        skew = float(K[0, 1])
        K0 = K.copy()
        K0[0, 1] = 0.0
        self.identity = skew == 0.0 and is_ideal(dist) and port is None
        self.K_render = K0 if port is None else paraxial_pinhole(K0, port)[0]
        self._static = None
        self._rays = None
        if self.identity:
            return
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        uv = np.stack([u.ravel(), v.ravel()], axis=1)
        if skew != 0.0:
            uv = np.column_stack([uv[:, 0] - skew * (uv[:, 1] - K[1, 2]) / K[1, 1], uv[:, 1]])
        if not is_ideal(dist):
            uv = undistort_pixels(K0, dist, uv)
        if port is None:
            self._static = self._as_maps(uv)
        else:
            # in the water, ray k is the line X(z) = (A_k + z tan_k, z): A = o_xy - o_z tan, tan = w_xy / w_z
            o, w = unproject_flat_port(K0, port, uv)
            tan = w[:, :2] / w[:, 2:3]
            self._rays = (o[:, :2] - o[:, 2:3] * tan, tan)

    def _as_maps(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = (self.height, self.width)
        return uv[:, 0].reshape(shape), uv[:, 1].reshape(shape)

    def maps(self, c_camera: np.ndarray, normal_camera: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Where each output pixel samples the pinhole render.

        Parameters
        ----------
        c_camera : (3,) float, mm, camera frame
            Target centre (as rendered).
        normal_camera : (3,) float or None
            A disc's normal; None for a sphere.

        Returns
        -------
        map_u, map_v : (H, W) float64, px of the render
        """
        if self.identity:
            raise ValueError("CameraWarp.maps: an ideal pinhole needs no warp")
        if self._static is not None:
            return self._static
        c = np.asarray(c_camera, dtype=float)
        if not c[2] > self.port.z_water:
            raise ValueError(f"the target at depth {c[2]} mm is not beyond the port (z > {self.port.z_water} mm)")
        A, tan = self._rays
        if normal_camera is None:  # the ray's point nearest the centre
            z = (c[2] + np.sum((c[:2] - A) * tan, axis=1)) / (1.0 + np.sum(tan * tan, axis=1))
        else:  # the ray's crossing with the disc's plane
            n = np.asarray(normal_camera, dtype=float)
            with np.errstate(divide="ignore", invalid="ignore"):
                z = (n @ c - A @ n[:2]) / (tan @ n[:2] + n[2])
        z = np.where(np.isfinite(z) & (z > self.port.z_water), z, c[2])[:, None]
        f, pp = self.K_render[[0, 1], [0, 1]], self.K_render[:2, 2]
        return self._as_maps(f * (A / z + tan) + pp)

    def apply(
        self, out: RenderOutput, c_camera: np.ndarray, background_level: float, normal_camera: np.ndarray | None = None
    ) -> RenderOutput:
        """The real camera's radiance and coverage from a pinhole render at :attr:`K_render` (see :meth:`maps`).

        The radiance is resampled bilinearly. The coverage is made as the
        renderer makes its own: each output pixel's ``MASK_SUPERSAMPLE``²
        sub-pixels are mapped into the render and look up its supersampled
        silhouette (resampling the render's coverage bilinearly instead would
        bias the centroid by up to 0.02 px where the warp's scale departs from 1).
        """
        import cv2

        if self.identity:
            return out
        map_u, map_v = self.maps(c_camera, normal_camera)
        radiance = cv2.remap(
            out.radiance,
            map_u.astype(np.float32),
            map_v.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=background_level,
        )
        coverage = self._warp_silhouette(out, map_u, map_v)
        return RenderOutput(radiance=radiance, coverage=coverage)

    def _warp_silhouette(self, out: RenderOutput, map_u: np.ndarray, map_v: np.ndarray) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        coverage = np.zeros((self.height, self.width))
        if out.silhouette is None:
            return coverage
        ss = MASK_SUPERSAMPLE
        sil = out.silhouette
        u0, v0 = out.silhouette_origin
        u1, v1 = u0 + sil.shape[1] // ss - 1, v0 + sil.shape[0] // ss - 1
        near = (map_u > u0 - 2) & (map_u < u1 + 2) & (map_v > v0 - 2) & (map_v < v1 + 2)
        if not near.any():
            return coverage
        rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        a0, a1 = max(cols[0] - 1, 0), min(cols[-1] + 1, self.width - 1)
        b0, b1 = max(rows[0] - 1, 0), min(rows[-1] + 1, self.height - 1)
        sub = (np.arange(ss) + 0.5) / ss - 0.5
        us = (np.arange(a0, a1 + 1)[:, None] + sub).ravel()
        vs = (np.arange(b0, b1 + 1)[:, None] + sub).ravel()
        vv, uu = np.meshgrid(vs, us, indexing="ij")
        # the warp is smooth: its bilinear interpolation at 1/ss px is exact to ~1e-6 px
        mu = map_coordinates(map_u, [vv, uu], order=1, mode="nearest")
        mv = map_coordinates(map_v, [vv, uu], order=1, mode="nearest")
        ku = (mu - u0 + 0.5) * ss - 0.5
        kv = (mv - v0 + 0.5) * ss - 0.5
        hit = map_coordinates(sil.astype(np.float64), [kv, ku], order=1, mode="constant", cval=0.0)
        h, w = b1 - b0 + 1, a1 - a0 + 1
        coverage[b0 : b1 + 1, a0 : a1 + 1] = hit.reshape(h, ss, w, ss).mean(axis=(1, 3))
        return coverage
