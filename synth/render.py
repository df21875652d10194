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

pyrender is imported inside :class:`TargetRenderer` so that importing this
module is cheap. Rendering needs EGL (``PYOPENGL_PLATFORM=egl``; Mesa's
software EGL on a CPU-only machine). :func:`egl_available` says whether it
works here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = ["RenderOutput", "TargetRenderer", "egl_available", "RenderError", "coverage_centroid", "SPHERE_SUBDIVISIONS",
           "MASK_SUPERSAMPLE"]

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
    """

    radiance: np.ndarray
    coverage: np.ndarray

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
        coverage = self._coverage(K, np.asarray(T_camera_tool, dtype=float))
        return RenderOutput(radiance=radiance, coverage=coverage)

    def _coverage(self, K: np.ndarray, T_camera_tool: np.ndarray) -> np.ndarray:
        """Supersampled silhouette coverage over a window around the target."""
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
            return coverage  # entirely outside the image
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
        sub = (seg[..., 0] > 127).astype(np.float64)
        coverage[v0 : v1 + 1, u0 : u1 + 1] = sub.reshape(h, ss, w, ss).mean(axis=(1, 3))
        return coverage
