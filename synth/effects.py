"""Unmodelled effects: reality's departures from the paper's model, one at a time.

Each effect is a named, parametrised object, off unless asked for, that acts
at one of three stages of the simulator, without the renderer's core knowing
about it:

``camera``
    changes the *true* camera used to render (K, distortion, ``T_base_camera``)
    while the manifest keeps the nominal one;
``robot``
    changes the *true* robot or the encoder readings (joint zero offsets,
    link-length errors) while the manifest keeps the nominal DH table;
``image``
    changes the rendered radiance (blur, vignetting, turbidity) before sensor
    noise and quantisation.

Every effect that is on is written to ``truth.json`` with its parameters
(``Effect.to_json``). A new effect is a subclass registered with
:func:`register`; the generator only calls the stage hooks.

``parse_effect("lens_distortion:k1=-0.2,k2=0.05")`` builds one from the
command line's ``--effect NAME:key=value,...``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cameras.transforms import euler_zyx_to_R, make_T

__all__ = [
    "Effect",
    "TrueCamera",
    "FrameContext",
    "EFFECTS",
    "register",
    "parse_effect",
    "effect_from_json",
    "LensDistortion",
    "CameraTilt",
    "FocalError",
    "JointOffsets",
    "LinkLengthError",
    "Blur",
    "Vignetting",
    "Turbidity",
]


@dataclass(frozen=True)
class TrueCamera:
    """The camera as it really is (what the renderer uses).

    Attributes
    ----------
    K : (3, 3) float, px
    dist : (5,) or (k,) float, OpenCV coefficients
    T_base_camera : (4, 4) float
    """

    K: np.ndarray
    dist: np.ndarray
    T_base_camera: np.ndarray


@dataclass(frozen=True)
class FrameContext:
    """What an image effect may know of the frame it acts on.

    Attributes
    ----------
    depth_mm : float
        Depth of the target centre in the true camera frame.
    K : (3, 3) float
        The true camera matrix.
    """

    depth_mm: float
    K: np.ndarray


EFFECTS: dict[str, type["Effect"]] = {}


def register(cls):
    """Class decorator: make an effect available by its ``name``."""
    if cls.name in EFFECTS:
        raise ValueError(f"effect {cls.name!r} registered twice")
    EFFECTS[cls.name] = cls
    return cls


@dataclass(frozen=True)
class Effect:
    """Base class. Subclasses are frozen dataclasses whose fields are the parameters."""

    name: ClassVar[str] = ""
    stage: ClassVar[str] = ""
    doc: ClassVar[str] = ""

    def camera(self, cam: TrueCamera) -> TrueCamera:
        """Return the true camera after this effect (camera stage)."""
        return cam

    def robot_rows(self, rows: list[dict]) -> list[dict]:
        """Return the true DH rows after this effect (robot stage)."""
        return rows

    def encoder_bias(self, n_joints: int) -> np.ndarray:
        """Reading minus true joint angle, rad, added to every encoder reading (robot stage)."""
        return np.zeros(n_joints)

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        """Return the radiance after this effect (image stage)."""
        return radiance

    def to_json(self) -> dict:
        """``{"name": ..., "stage": ..., "params": {...}}`` for truth.json."""
        params = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            params[f.name] = list(map(float, v)) if isinstance(v, (tuple, list, np.ndarray)) else float(v)
        return {"name": self.name, "stage": self.stage, "params": params}


@register
@dataclass(frozen=True)
class LensDistortion(Effect):
    """Brown-Conrady lens distortion the manifest does not declare."""

    name: ClassVar[str] = "lens_distortion"
    stage: ClassVar[str] = "camera"
    k1: float = -0.1
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def camera(self, cam: TrueCamera) -> TrueCamera:
        d = np.zeros(max(5, len(cam.dist)))
        d[: len(cam.dist)] = cam.dist
        d[:5] += [self.k1, self.k2, self.p1, self.p2, self.k3]
        return dataclasses.replace(cam, dist=d)


@register
@dataclass(frozen=True)
class CameraTilt(Effect):
    """The camera is rotated about its own centre from its nominal mounting.

    ``T_base_camera_true = T_base_camera @ R(rz, ry, rx)``, ZYX angles in rad,
    about the camera's own axes (rx tilts about x, ry about y, rz rolls about
    the optical axis).
    """

    name: ClassVar[str] = "camera_tilt"
    stage: ClassVar[str] = "camera"
    rx: float = 0.0
    ry: float = 0.0
    rz: float = 0.0

    def camera(self, cam: TrueCamera) -> TrueCamera:
        T_cam_camtrue = make_T(euler_zyx_to_R([self.rz, self.ry, self.rx]), np.zeros(3))
        return dataclasses.replace(cam, T_base_camera=np.asarray(cam.T_base_camera) @ T_cam_camtrue)


@register
@dataclass(frozen=True)
class FocalError(Effect):
    """The true focal length differs from the nominal by a relative ``scale`` (0.01 = 1 %)."""

    name: ClassVar[str] = "focal_error"
    stage: ClassVar[str] = "camera"
    scale: float = 0.01

    def camera(self, cam: TrueCamera) -> TrueCamera:
        K = np.array(cam.K, dtype=float)
        K[0, 0] *= 1.0 + self.scale
        K[1, 1] *= 1.0 + self.scale
        return dataclasses.replace(cam, K=K)


@register
@dataclass(frozen=True)
class JointOffsets(Effect):
    """Encoder zero offsets: every reading is ``q_true + offset_j`` (rad).

    Give them one a joint as ``q1..q6``; unnamed joints have no offset.
    """

    name: ClassVar[str] = "joint_offsets"
    stage: ClassVar[str] = "robot"
    q1: float = 0.0
    q2: float = 0.0
    q3: float = 0.0
    q4: float = 0.0
    q5: float = 0.0
    q6: float = 0.0

    def encoder_bias(self, n_joints: int) -> np.ndarray:
        b = np.array([self.q1, self.q2, self.q3, self.q4, self.q5, self.q6], dtype=float)
        out = np.zeros(n_joints)
        out[: min(6, n_joints)] = b[: min(6, n_joints)]
        return out


@register
@dataclass(frozen=True)
class LinkLengthError(Effect):
    """The true DH lengths differ from the nominal: ``a_j += da_j``, ``d_j += dd_j`` (mm).

    Parameters are named ``a1..a6`` and ``d1..d6`` (1-based joint numbers).
    """

    name: ClassVar[str] = "link_length_error"
    stage: ClassVar[str] = "robot"
    a1: float = 0.0
    a2: float = 0.0
    a3: float = 0.0
    a4: float = 0.0
    a5: float = 0.0
    a6: float = 0.0
    d1: float = 0.0
    d2: float = 0.0
    d3: float = 0.0
    d4: float = 0.0
    d5: float = 0.0
    d6: float = 0.0

    def robot_rows(self, rows: list[dict]) -> list[dict]:
        out = []
        for j, row in enumerate(rows):
            row = dict(row)
            if j < 6:
                row["a"] = float(row["a"]) + getattr(self, f"a{j + 1}")
                row["d"] = float(row["d"]) + getattr(self, f"d{j + 1}")
            out.append(row)
        return out


@register
@dataclass(frozen=True)
class Blur(Effect):
    """Gaussian blur of the image (defocus, motion), ``sigma`` px."""

    name: ClassVar[str] = "blur"
    stage: ClassVar[str] = "image"
    sigma: float = 1.0

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        import cv2

        if self.sigma <= 0:
            return radiance
        return cv2.GaussianBlur(radiance, (0, 0), sigmaX=self.sigma, borderType=cv2.BORDER_REPLICATE)


@register
@dataclass(frozen=True)
class Vignetting(Effect):
    """Radial fall-off ``1 - strength * (r / r_corner)^2`` about the principal point."""

    name: ClassVar[str] = "vignetting"
    stage: ClassVar[str] = "image"
    strength: float = 0.3

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        h, w = radiance.shape
        cx, cy = ctx.K[0, 2], ctx.K[1, 2]
        v, u = np.mgrid[0:h, 0:w]
        r2 = (u - cx) ** 2 + (v - cy) ** 2
        r2max = max((u0 - cx) ** 2 + (v0 - cy) ** 2 for u0 in (0.0, w - 1.0) for v0 in (0.0, h - 1.0))
        return radiance * (1.0 - self.strength * r2 / r2max)


@register
@dataclass(frozen=True)
class Turbidity(Effect):
    """Water turbidity: attenuation and backscatter along the line of sight.

    ``L = L0 * exp(-c z) + backscatter * (1 - exp(-c z))``, with ``c`` the
    attenuation coefficient (1/m) and z the target depth; the target's contrast
    falls with distance, and ``glow_sigma`` (px) spreads forward scatter.
    """

    name: ClassVar[str] = "turbidity"
    stage: ClassVar[str] = "image"
    c_per_m: float = 0.5
    backscatter: float = 0.2
    glow_sigma: float = 0.0

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        import cv2

        t = float(np.exp(-self.c_per_m * ctx.depth_mm / 1000.0))
        out = radiance * t + self.backscatter * (1.0 - t)
        if self.glow_sigma > 0:
            out = cv2.GaussianBlur(out, (0, 0), sigmaX=self.glow_sigma, borderType=cv2.BORDER_REPLICATE)
        return out


def parse_effect(spec: str) -> Effect:
    """Build an effect from ``NAME`` or ``NAME:key=value,key=value``.

    A value may carry a ``_deg`` key suffix (``rx_deg=0.5``) to be given in degrees.

    Raises
    ------
    ValueError
        Unknown effect or parameter, or a value that is not a number.
    """
    name, _, rest = spec.partition(":")
    name = name.strip()
    if name not in EFFECTS:
        raise ValueError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
    cls = EFFECTS[name]
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq:
            raise ValueError(f"effect {name}: expected key=value, got {item!r}")
        scale = 1.0
        if key.endswith("_deg") and key[:-4] in fields:
            key, scale = key[:-4], np.pi / 180.0
        if key not in fields:
            raise ValueError(f"effect {name} has no parameter {key!r}; it has: {', '.join(sorted(fields))}")
        try:
            kwargs[key] = float(value) * scale
        except ValueError:
            raise ValueError(f"effect {name}: parameter {key} must be a number, got {value!r}") from None
    return cls(**kwargs)


def effect_from_json(d: dict) -> Effect:
    """Inverse of :meth:`Effect.to_json`."""
    if d.get("name") not in EFFECTS:
        raise ValueError(f"unknown effect {d.get('name')!r}")
    return EFFECTS[d["name"]](**{k: float(v) for k, v in d.get("params", {}).items()})
