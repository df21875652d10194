"""Unmodelled effects: reality's departures from the paper's model, one class each.

An effect is a frozen dataclass whose fields are its parameters, registered
with :func:`register`. Each class declares

* ``name``: the canonical name (issue 13's vocabulary), used by
  ``basecal generate --effect`` / ``--effects FILE``, by ``truth.json`` and by
  the diagnosis;
* ``stage``: where it acts (:data:`STAGES`): the camera geometry, the robot,
  the target, or the image formation;
* ``params``: one :class:`Param` a field, with its unit, a *realistic* range
  (magnitudes a real rig has; what :meth:`Effect.draw` samples) and a *hard*
  physical range (values outside it are refused);
* ``in_vocabulary``: True for the diagnosis's candidate effects
  (:data:`VOCABULARY`); False for effects the generator renders but the
  diagnosis must not propose (:data:`OUT_OF_VOCABULARY`), so that it can be
  tested on a cause it does not know.

The generator only calls the stage hooks (:meth:`Effect.camera`,
:meth:`Effect.robot_rows`, :meth:`Effect.encoder_bias`,
:meth:`Effect.target_radius`, :meth:`Effect.image`); the manifest always keeps
the nominal model and never names an effect, ``truth.json`` lists every effect
with its parameters. ``docs/effects.md`` gives each effect's model, what the
manifest and the truth say, and why its ranges are what they are.

Effects as text and as JSON::

    parse_effect("radial_distortion:k1=-0.2,k2=0.05")        # --effect
    load_effects_file("fitted.json")                          # --effects FILE
    effects_to_json([RadialDistortion(k1=-0.11, k2=0.02)])
    # {"effects": [{"effect": "radial_distortion", "params": {"k1": -0.11, "k2": 0.02}}]}
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from cameras.refraction import FlatPort, air_camera_from_paraxial
from cameras.transforms import exp_so3, make_T

__all__ = [
    "STAGES",
    "Param",
    "Effect",
    "EffectError",
    "TrueCamera",
    "FrameContext",
    "EFFECTS",
    "VOCABULARY",
    "OUT_OF_VOCABULARY",
    "RENAMED",
    "register",
    "parse_effect",
    "effect_from_json",
    "effects_from_json",
    "effects_to_json",
    "load_effects_file",
    "effects_table_markdown",
    "RadialDistortion",
    "FlatPortRefraction",
    "CameraTilt",
    "CameraMisalignment",
    "FocalError",
    "TargetRadiusError",
    "Vignetting",
    "Turbidity",
    "DefocusBlur",
    "EncoderOffset",
    "LinkLengthError",
    "DecentredLens",
    "SensorSkew",
]

#: Where an effect acts, and what that means for the manifest.
STAGES = {
    "camera": "camera geometry: the true camera used to render (K, distortion, port, T_base_camera); "
    "the manifest keeps the nominal camera",
    "robot": "robot: the true DH table or the encoder readings; the manifest keeps the nominal robot",
    "target": "target: the true target's size; the manifest keeps the nominal radius",
    "image": "image formation: the rendered radiance, before sensor noise and quantisation",
}

#: Names used before issue 13's vocabulary, and their canonical successors.
RENAMED = {"lens_distortion": "radial_distortion", "joint_offsets": "encoder_offset", "blur": "defocus_blur"}

_DEG = np.pi / 180.0


class EffectError(ValueError):
    """An effect that cannot be built: unknown name or parameter, or a value out of its physical range."""


@dataclass(frozen=True)
class Param:
    """One parameter of an effect.

    Attributes
    ----------
    name : str
        The dataclass field (and JSON key).
    unit : str
        ``"1"`` for a dimensionless number.
    realistic : (float, float)
        Range of magnitudes a real rig has: of ``|value|`` when ``signed``.
    hard : (float, float)
        Physical limits (inclusive); a value outside is refused.
    signed : bool
        The sign is free: :meth:`draw` picks it at random.
    doc : str
    """

    name: str
    unit: str
    realistic: tuple[float, float]
    hard: tuple[float, float]
    signed: bool = False
    doc: str = ""

    def draw(self, rng: np.random.Generator) -> float:
        """A value uniform in the realistic range (magnitude, then sign when signed)."""
        v = float(rng.uniform(*self.realistic))
        if self.signed:
            v = v if rng.random() < 0.5 else -v
        return v

    def is_realistic(self, value: float) -> bool:
        lo, hi = self.realistic
        return bool(lo <= (abs(value) if self.signed else value) <= hi)

    def check(self, effect: str, value) -> float:
        """``value`` as a float, or :class:`EffectError` naming ``effect.name``."""
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise EffectError(f"{effect}.{self.name} must be a number ({self.unit}), got {value!r}")
        v = float(value)
        lo, hi = self.hard
        if not (np.isfinite(v) and lo <= v <= hi):
            unit = "" if self.unit == "1" else f" {self.unit}"
            raise EffectError(f"{effect}.{self.name} = {v:g}{unit} is outside the physical range [{lo:g}, {hi:g}]")
        return v


@dataclass(frozen=True)
class TrueCamera:
    """The camera as it really is (what the renderer uses).

    Attributes
    ----------
    K : (3, 3) float, px
        May have skew ``K[0, 1]``; behind a port, the air camera's matrix.
    dist : (5,) float
        OpenCV coefficients ``[k1, k2, p1, p2, k3]``.
    T_base_camera : (4, 4) float
        Behind a port: the air camera's centre of projection.
    port : FlatPort or None
        A flat refractive port in front of the lens; None: air.
    """

    K: np.ndarray
    dist: np.ndarray
    T_base_camera: np.ndarray
    port: FlatPort | None = None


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


#: Every effect the generator can render, by name.
EFFECTS: dict[str, type["Effect"]] = {}
#: The diagnosis's candidates: issue 13's vocabulary.
VOCABULARY: dict[str, type["Effect"]] = {}
#: Rendered by the generator, never a diagnosis candidate.
OUT_OF_VOCABULARY: dict[str, type["Effect"]] = {}


def register(cls):
    """Class decorator: make an effect available by its ``name``; checks its declaration."""
    if cls.name in EFFECTS:
        raise ValueError(f"effect {cls.name!r} registered twice")
    if cls.stage not in STAGES:
        raise ValueError(f"effect {cls.name!r}: stage {cls.stage!r} is not one of {sorted(STAGES)}")
    fields = [f.name for f in dataclasses.fields(cls)]
    declared = [p.name for p in cls.params]
    if fields != declared:
        raise ValueError(f"effect {cls.name!r}: fields {fields} and declared params {declared} differ")
    for p in cls.params:
        (lo, hi), (hlo, hhi) = p.realistic, p.hard
        if not (0 <= lo if p.signed else True) or not (hlo <= lo <= hi <= hhi):
            raise ValueError(f"effect {cls.name!r}: realistic range of {p.name} {p.realistic} not within {p.hard}")
    EFFECTS[cls.name] = cls
    (VOCABULARY if cls.in_vocabulary else OUT_OF_VOCABULARY)[cls.name] = cls
    return cls


@dataclass(frozen=True)
class Effect:
    """Base class. Subclasses are frozen dataclasses whose fields are the parameters."""

    name: ClassVar[str] = ""
    stage: ClassVar[str] = ""
    params: ClassVar[tuple[Param, ...]] = ()
    in_vocabulary: ClassVar[bool] = True

    def __post_init__(self) -> None:
        for p in self.params:
            p.check(self.name, getattr(self, p.name))

    # --- parameters ----------------------------------------------------------
    @classmethod
    def param(cls, name: str) -> Param:
        """The declaration of one parameter."""
        for p in cls.params:
            if p.name == name:
                return p
        raise EffectError(f"{cls.name} has no parameter {name!r}; it has: {', '.join(p.name for p in cls.params)}")

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "Effect":
        """An instance with every parameter drawn in its realistic range (random sign where signed)."""
        return cls(**{p.name: p.draw(rng) for p in cls.params})

    def is_realistic(self) -> bool:
        """Whether every parameter lies in its realistic range (what :meth:`draw` makes)."""
        return all(p.is_realistic(getattr(self, p.name)) for p in self.params)

    def values(self) -> dict[str, float]:
        return {p.name: float(getattr(self, p.name)) for p in self.params}

    def to_json(self) -> dict:
        """``{"effect": NAME, "params": {...}}``, the entry of an effects file."""
        return {"effect": self.name, "params": self.values()}

    # --- stage hooks -----------------------------------------------------------
    def camera(self, cam: TrueCamera) -> TrueCamera:
        """Return the true camera after this effect (camera stage)."""
        return cam

    def robot_rows(self, rows: list[dict]) -> list[dict]:
        """Return the true DH rows after this effect (robot stage)."""
        return rows

    def encoder_bias(self, n_joints: int) -> np.ndarray:
        """Reading minus true joint angle, rad, added to every encoder reading (robot stage)."""
        return np.zeros(n_joints)

    def target_radius(self, radius_mm: float) -> float:
        """Return the true target radius, mm, given the nominal one (target stage)."""
        return radius_mm

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        """Return the radiance after this effect (image stage)."""
        return radiance


def _gaussian_blur(radiance: np.ndarray, sigma_px: float) -> np.ndarray:
    """A Gaussian blur of variance ``sigma_px**2`` on the pixel grid, exact for any sigma.

    The kernel is the discrete Gaussian ``exp(-t) I_n(t)`` with ``t = sigma**2``
    (the pixel grid's own Gaussian, whose variance is exactly ``t``); a sampled
    continuous Gaussian (OpenCV's) loses most of its variance below 0.5 px
    (sigma 0.3 px blurs as 0.09 px).
    """
    import cv2
    from scipy.special import ive

    if not sigma_px > 1e-3:
        return radiance
    t = float(sigma_px) ** 2
    r = int(np.ceil(5.0 * sigma_px)) + 1
    k = ive(np.arange(-r, r + 1), t)
    k = (k / k.sum()).astype(np.float64)
    src = np.asarray(radiance, dtype=np.float64)
    out = cv2.sepFilter2D(src, -1, k, k, borderType=cv2.BORDER_REPLICATE)
    return out.astype(radiance.dtype, copy=False)


def _add_dist(cam: TrueCamera, index: list[int], values: list[float]) -> TrueCamera:
    d = np.zeros(max(5, len(cam.dist)))
    d[: len(cam.dist)] = cam.dist
    d[index] += values
    return dataclasses.replace(cam, dist=d)


def _rotate_camera(cam: TrueCamera, rotvec_camera: np.ndarray) -> TrueCamera:
    """The camera turned about its own centre by a rotation vector in its own frame (rad)."""
    T_camera_cameratrue = make_T(exp_so3(rotvec_camera), np.zeros(3))
    return dataclasses.replace(cam, T_base_camera=np.asarray(cam.T_base_camera, dtype=float) @ T_camera_cameratrue)


# =========================================================================== vocabulary: camera geometry
@register
@dataclass(frozen=True)
class RadialDistortion(Effect):
    """Radial lens distortion (Brown-Conrady k1, k2) that the manifest does not declare."""

    name: ClassVar[str] = "radial_distortion"
    stage: ClassVar[str] = "camera"
    params: ClassVar[tuple[Param, ...]] = (
        Param("k1", "1", (0.03, 0.25), (-1.0, 1.0), signed=True, doc="r^2 coefficient (normalised coordinates)"),
        Param("k2", "1", (0.0, 0.1), (-1.0, 1.0), signed=True, doc="r^4 coefficient"),
    )
    k1: float = -0.1
    k2: float = 0.0

    def camera(self, cam: TrueCamera) -> TrueCamera:
        return _add_dist(cam, [0, 1], [self.k1, self.k2])


@register
@dataclass(frozen=True)
class FlatPortRefraction(Effect):
    """A flat port in front of the lens, water behind it; the manifest's K is the in-water paraxial pinhole.

    The true camera is a pinhole in air behind the port; the manifest keeps the
    nominal ``K`` and ``T_base_camera``, which are exactly the paraxial
    in-water pinhole of that air camera + port (what a user who calibrated in
    water near the optical axis has): ``K_air`` is the nominal ``K`` with its
    focal lengths divided by ``n_water``, and the air camera's centre lies
    ``-z_virtual`` mm along the optical axis from the nominal centre
    (``cameras.refraction.air_camera_from_paraxial``).
    """

    name: ClassVar[str] = "flat_port_refraction"
    stage: ClassVar[str] = "camera"
    params: ClassVar[tuple[Param, ...]] = (
        Param("distance_mm", "mm", (5.0, 40.0), (0.0, 500.0), doc="centre of projection to the port's inner face"),
        Param("glass_mm", "mm", (5.0, 15.0), (0.0, 100.0), doc="port thickness"),
        Param("n_glass", "1", (1.47, 1.53), (1.0, 2.0), doc="refractive index of the port"),
        Param("n_water", "1", (1.330, 1.345), (1.0, 2.0), doc="refractive index of the water"),
    )
    distance_mm: float = 20.0
    glass_mm: float = 10.0
    n_glass: float = 1.49
    n_water: float = 1.333

    @property
    def port(self) -> FlatPort:
        return FlatPort(d=self.distance_mm, t=self.glass_mm, n_glass=self.n_glass, n_water=self.n_water)

    def camera(self, cam: TrueCamera) -> TrueCamera:
        if cam.port is not None:
            raise EffectError("flat_port_refraction: the camera already has a port")
        K_air, z_virtual = air_camera_from_paraxial(cam.K, self.port)
        T_water_air = make_T(np.eye(3), [0.0, 0.0, -z_virtual])
        return dataclasses.replace(
            cam, K=K_air, port=self.port, T_base_camera=np.asarray(cam.T_base_camera, dtype=float) @ T_water_air
        )


@register
@dataclass(frozen=True)
class CameraTilt(Effect):
    """The optical axis is not perpendicular to the task plane (the paper's assumption A2 broken).

    The camera is turned about its centre by the rotation vector ``(rx, ry, 0)``
    of its own frame: a rotation by ``hypot(rx, ry)`` about an axis
    perpendicular to the optical axis. ``T_base_camera_true = T_base_camera @ R``.
    """

    name: ClassVar[str] = "camera_tilt"
    stage: ClassVar[str] = "camera"
    params: ClassVar[tuple[Param, ...]] = (
        Param("rx", "rad", (0.0, 3.0 * _DEG), (-0.5, 0.5), signed=True, doc="rotation-vector component about camera x"),
        Param("ry", "rad", (0.0, 3.0 * _DEG), (-0.5, 0.5), signed=True, doc="rotation-vector component about camera y"),
    )
    #: Realistic range of the tilt angle ``hypot(rx, ry)``, rad.
    TILT_RANGE: ClassVar[tuple[float, float]] = (0.3 * _DEG, 3.0 * _DEG)
    rx: float = 0.0
    ry: float = 0.0

    @property
    def tilt(self) -> float:
        """The tilt angle, rad."""
        return float(np.hypot(self.rx, self.ry))

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "CameraTilt":
        """Tilt angle uniform in :attr:`TILT_RANGE`, axis direction uniform in the image plane."""
        tilt = rng.uniform(*cls.TILT_RANGE)
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        return cls(rx=float(tilt * np.cos(azimuth)), ry=float(tilt * np.sin(azimuth)))

    def is_realistic(self) -> bool:
        lo, hi = self.TILT_RANGE
        return bool(lo <= self.tilt <= hi)

    def camera(self, cam: TrueCamera) -> TrueCamera:
        return _rotate_camera(cam, np.array([self.rx, self.ry, 0.0]))


@register
@dataclass(frozen=True)
class CameraMisalignment(Effect):
    """The camera is rolled about its optical axis by ``phi`` (the angle phi_c of the paper's eq 11).

    ``T_base_camera_true = T_base_camera @ Rz(phi)``: with square pixels the
    image of the scene turns by ``-phi`` about the principal point.
    """

    name: ClassVar[str] = "camera_misalignment"
    stage: ClassVar[str] = "camera"
    params: ClassVar[tuple[Param, ...]] = (
        Param("phi", "rad", (0.3 * _DEG, 3.0 * _DEG), (-np.pi, np.pi), signed=True, doc="roll about the optical axis"),
    )
    phi: float = 1.0 * _DEG

    def camera(self, cam: TrueCamera) -> TrueCamera:
        return _rotate_camera(cam, np.array([0.0, 0.0, self.phi]))


@register
@dataclass(frozen=True)
class FocalError(Effect):
    """The true focal lengths are ``(1 + scale)`` times the manifest's fx, fy."""

    name: ClassVar[str] = "focal_error"
    stage: ClassVar[str] = "camera"
    params: ClassVar[tuple[Param, ...]] = (
        Param("scale", "1", (0.005, 0.03), (-0.5, 0.5), signed=True, doc="relative error of fx and fy"),
    )
    scale: float = 0.01

    def camera(self, cam: TrueCamera) -> TrueCamera:
        K = np.array(cam.K, dtype=float)
        K[0, 0] *= 1.0 + self.scale
        K[1, 1] *= 1.0 + self.scale
        return dataclasses.replace(cam, K=K)


# =========================================================================== vocabulary: target
@register
@dataclass(frozen=True)
class TargetRadiusError(Effect):
    """The true target radius is ``(1 + rel)`` times the manifest's (rendered true, written nominal)."""

    name: ClassVar[str] = "target_radius_error"
    stage: ClassVar[str] = "target"
    params: ClassVar[tuple[Param, ...]] = (
        Param("rel", "1", (0.01, 0.08), (-0.5, 0.5), signed=True, doc="relative error of the radius"),
    )
    rel: float = 0.03

    def target_radius(self, radius_mm: float) -> float:
        return radius_mm * (1.0 + self.rel)


# =========================================================================== vocabulary: image formation
@register
@dataclass(frozen=True)
class Vignetting(Effect):
    """Radial fall-off of brightness ``1 - strength (r / r_corner)^2`` about the principal point."""

    name: ClassVar[str] = "vignetting"
    stage: ClassVar[str] = "image"
    params: ClassVar[tuple[Param, ...]] = (
        Param("strength", "1", (0.1, 0.5), (0.0, 1.0), doc="fraction of brightness lost at the farthest corner"),
    )
    strength: float = 0.3

    def gain(self, shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
        """(H, W) brightness factor."""
        h, w = shape
        cx, cy = K[0, 2], K[1, 2]
        v, u = np.mgrid[0:h, 0:w]
        r2 = (u - cx) ** 2 + (v - cy) ** 2
        r2max = max((u0 - cx) ** 2 + (v0 - cy) ** 2 for u0 in (0.0, w - 1.0) for v0 in (0.0, h - 1.0))
        return 1.0 - self.strength * r2 / r2max

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        return radiance * self.gain(radiance.shape, ctx.K)


@register
@dataclass(frozen=True)
class Turbidity(Effect):
    """Turbid water: attenuation, veiling light and forward-scatter blur, growing with the depth z.

    ``L = G_s * (L0 t) + veiling (1 - t)`` with ``t = exp(-c z)``, ``G_s`` a
    Gaussian of ``s = scatter_px_per_m * z`` px, z the target's depth (the
    scene behind the target is taken at the same distance).
    """

    name: ClassVar[str] = "turbidity"
    stage: ClassVar[str] = "image"
    params: ClassVar[tuple[Param, ...]] = (
        Param("c_per_m", "1/m", (0.2, 2.0), (0.0, 20.0), doc="beam attenuation coefficient"),
        Param("veiling", "full scale", (0.02, 0.2), (0.0, 1.0), doc="veiling light at infinite distance"),
        Param("scatter_px_per_m", "px/m", (0.5, 3.0), (0.0, 50.0), doc="forward-scatter blur sigma per metre of path"),
    )
    c_per_m: float = 0.5
    veiling: float = 0.1
    scatter_px_per_m: float = 1.0

    def transmission(self, depth_mm: float) -> float:
        return float(np.exp(-self.c_per_m * depth_mm / 1000.0))

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        t = self.transmission(ctx.depth_mm)
        out = _gaussian_blur(radiance * t, self.scatter_px_per_m * ctx.depth_mm / 1000.0)
        return out + self.veiling * (1.0 - t)


@register
@dataclass(frozen=True)
class DefocusBlur(Effect):
    """Defocus: a Gaussian blur of ``sigma = gain |1/z - 1/z_focus|`` px, z the frame's target depth.

    The thin-lens blur disc has diameter ``A f_px |1/z - 1/z_focus|`` (aperture
    ``A`` mm, focal length ``f_px`` px); its sigma is a quarter of that, so
    ``gain = A f_px / 4``.
    """

    name: ClassVar[str] = "defocus_blur"
    stage: ClassVar[str] = "image"
    params: ClassVar[tuple[Param, ...]] = (
        Param("z_focus", "mm", (300.0, 5000.0), (10.0, 1.0e7), doc="distance in focus"),
        Param("gain", "px mm", (400.0, 1200.0), (0.0, 1.0e5), doc="sigma per unit of |1/z - 1/z_focus|"),
    )
    #: Focus distances :meth:`draw` uses, mm: near the camera, or far beyond the working volume.
    NEAR: ClassVar[tuple[float, float]] = (300.0, 500.0)
    FAR: ClassVar[tuple[float, float]] = (1500.0, 5000.0)
    z_focus: float = 400.0
    gain: float = 800.0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> "DefocusBlur":
        """Focus near (300-500 mm) or far (1.5-5 m) with equal odds, never inside the working volume."""
        lo, hi = cls.NEAR if rng.random() < 0.5 else cls.FAR
        return cls(z_focus=float(np.exp(rng.uniform(np.log(lo), np.log(hi)))), gain=cls.param("gain").draw(rng))

    def sigma_px(self, depth_mm: float) -> float:
        return float(self.gain * abs(1.0 / depth_mm - 1.0 / self.z_focus))

    def image(self, radiance: np.ndarray, ctx: FrameContext) -> np.ndarray:
        return _gaussian_blur(radiance, self.sigma_px(ctx.depth_mm))


# =========================================================================== vocabulary: robot
_JOINTS = range(1, 7)


@register
@dataclass(frozen=True)
class EncoderOffset(Effect):
    """Encoder zero offsets: every reading of joint j is ``q_true + qj`` (rad); joints past the sixth have none."""

    name: ClassVar[str] = "encoder_offset"
    stage: ClassVar[str] = "robot"
    params: ClassVar[tuple[Param, ...]] = tuple(
        Param(f"q{j}", "rad", (0.5e-3, 5.0e-3), (-np.pi, np.pi), signed=True, doc=f"zero offset of joint {j}")
        for j in _JOINTS
    )
    q1: float = 0.0
    q2: float = 0.0
    q3: float = 0.0
    q4: float = 0.0
    q5: float = 0.0
    q6: float = 0.0

    def encoder_bias(self, n_joints: int) -> np.ndarray:
        b = np.array([getattr(self, f"q{j}") for j in _JOINTS])
        out = np.zeros(n_joints)
        out[: min(6, n_joints)] = b[: min(6, n_joints)]
        return out


@register
@dataclass(frozen=True)
class LinkLengthError(Effect):
    """The true DH lengths differ from the manifest's: ``a_j += aj``, ``d_j += dj`` (mm, joints 1-6)."""

    name: ClassVar[str] = "link_length_error"
    stage: ClassVar[str] = "robot"
    params: ClassVar[tuple[Param, ...]] = tuple(
        Param(f"{k}{j}", "mm", (0.2, 2.0), (-50.0, 50.0), signed=True, doc=f"error of DH {k} of joint {j}")
        for k in "ad"
        for j in _JOINTS
    )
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


# =========================================================================== out of the vocabulary
@register
@dataclass(frozen=True)
class DecentredLens(Effect):
    """Decentring (tangential) lens distortion p1, p2: lens elements off the optical axis. Not a candidate."""

    name: ClassVar[str] = "decentred_lens"
    stage: ClassVar[str] = "camera"
    in_vocabulary: ClassVar[bool] = False
    params: ClassVar[tuple[Param, ...]] = (
        Param("p1", "1", (5e-4, 3e-3), (-0.1, 0.1), signed=True, doc="OpenCV tangential coefficient p1"),
        Param("p2", "1", (5e-4, 3e-3), (-0.1, 0.1), signed=True, doc="OpenCV tangential coefficient p2"),
    )
    p1: float = 1e-3
    p2: float = 1e-3

    def camera(self, cam: TrueCamera) -> TrueCamera:
        return _add_dist(cam, [2, 3], [self.p1, self.p2])


@register
@dataclass(frozen=True)
class SensorSkew(Effect):
    """A skewed pixel grid: the sensor's v axis leans by ``angle``, ``K[0, 1] = fx tan(angle)``. Not a candidate."""

    name: ClassVar[str] = "sensor_skew"
    stage: ClassVar[str] = "camera"
    in_vocabulary: ClassVar[bool] = False
    params: ClassVar[tuple[Param, ...]] = (
        Param("angle", "rad", (0.05 * _DEG, 0.5 * _DEG), (-0.1, 0.1), signed=True, doc="shear of the pixel grid"),
    )
    angle: float = 0.2 * _DEG

    def camera(self, cam: TrueCamera) -> TrueCamera:
        K = np.array(cam.K, dtype=float)
        K[0, 1] += K[0, 0] * np.tan(self.angle)
        return dataclasses.replace(cam, K=K)


# =========================================================================== text and JSON
def _unknown_effect(name) -> str:
    hint = f" (renamed {RENAMED[name]})" if name in RENAMED else ""
    return f"unknown effect {name!r}{hint}; known: {', '.join(sorted(EFFECTS))}"


def parse_effect(spec: str) -> Effect:
    """Build an effect from ``NAME`` or ``NAME:key=value,key=value`` (``--effect``).

    A parameter in rad may be given in degrees with a ``_deg`` suffix
    (``camera_tilt:rx_deg=0.5``). Parameters not given keep their defaults.

    Raises
    ------
    EffectError
        Unknown effect or parameter, a value that is not a number, or one out
        of its physical range.
    """
    name, _, rest = spec.partition(":")
    name = name.strip()
    if name not in EFFECTS:
        raise EffectError(_unknown_effect(name))
    cls = EFFECTS[name]
    kwargs = {}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq:
            raise EffectError(f"effect {name}: expected key=value, got {item!r}")
        scale = 1.0
        if key.endswith("_deg") and any(p.name == key[:-4] and p.unit == "rad" for p in cls.params):
            key, scale = key[:-4], _DEG
        cls.param(key)  # refuses an unknown parameter
        try:
            kwargs[key] = float(value) * scale
        except ValueError:
            raise EffectError(f"effect {name}: parameter {key} must be a number, got {value!r}") from None
    return cls(**kwargs)


#: Keys an entry of an effects file may have (``stage`` and ``in_vocabulary`` as truth.json writes them).
_ENTRY_KEYS = ("effect", "params", "stage", "in_vocabulary")


def effect_from_json(entry: dict, where: str = "effect") -> Effect:
    """One effect from ``{"effect": NAME, "params": {...}}``; missing parameters keep their defaults.

    ``where`` prefixes every error (the file and the entry's key path).

    Raises
    ------
    EffectError
        One line naming ``where`` and the key: not an object, an unknown key,
        effect or parameter, a value that is not a number or out of range.
    """
    if not isinstance(entry, dict):
        raise EffectError(f"{where}: expected an object {{\"effect\": NAME, \"params\": {{...}}}}, got {entry!r}")
    for k in entry:
        if k not in _ENTRY_KEYS:
            raise EffectError(f"{where}.{k}: unknown key; an entry has 'effect' and 'params'")
    name = entry.get("effect")
    if name not in EFFECTS:
        raise EffectError(f"{where}.effect: {_unknown_effect(name)}")
    cls = EFFECTS[name]
    if "stage" in entry and entry["stage"] != cls.stage:
        raise EffectError(f"{where}.stage: {name} acts on {cls.stage!r}, not {entry['stage']!r}")
    params = entry.get("params", {})
    if not isinstance(params, dict):
        raise EffectError(f"{where}.params: expected an object of parameter values, got {params!r}")
    kwargs = {}
    for key, value in params.items():
        try:
            kwargs[key] = cls.param(key).check(name, value)
        except EffectError as exc:
            raise EffectError(f"{where}.params.{key}: {exc}") from None
    return cls(**kwargs)


def effects_from_json(doc: dict, source: str = "effects") -> tuple[Effect, ...]:
    """The effects of ``{"effects": [entry, ...]}`` (other top-level keys are ignored).

    Raises
    ------
    EffectError
        Naming ``source`` and the key, e.g. ``fit.json: effects[1].params.k9: ...``;
        also for an effect given twice.
    """
    if not isinstance(doc, dict) or not isinstance(doc.get("effects"), list):
        raise EffectError(f"{source}: expected an object with a list \"effects\": [{{\"effect\": NAME, \"params\": {{...}}}}]")
    out: list[Effect] = []
    for i, entry in enumerate(doc["effects"]):
        e = effect_from_json(entry, where=f"{source}: effects[{i}]")
        for j, prev in enumerate(out):
            if prev.name == e.name:
                raise EffectError(f"{source}: effects[{i}].effect: {e.name} is given twice (also effects[{j}])")
        out.append(e)
    return tuple(out)


def effects_to_json(effects) -> dict:
    """``{"effects": [{"effect": NAME, "params": {...}}, ...]}``: what :func:`load_effects_file` reads."""
    return {"effects": [e.to_json() for e in effects]}


def load_effects_file(path: str | Path) -> tuple[Effect, ...]:
    """Read an effects file (``basecal generate --effects FILE``; a truth.json also reads as one).

    Raises
    ------
    EffectError
        One line naming the file and the key at fault.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise EffectError(f"{p}: cannot read the effects file ({exc.strerror or exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise EffectError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    return effects_from_json(doc, source=str(p))


def _fmt(x: float, unit: str) -> str:
    if unit == "rad" and abs(x) < 1.0:
        return f"{x:.4g} ({x / _DEG:.3g} deg)"
    return f"{x:g}"


def effects_table_markdown() -> str:
    """The table of every registered effect and parameter (``docs/effects.md`` carries it verbatim)."""
    rows = ["| effect | stage | in vocabulary | parameter | unit | realistic range | physical range | default |",
            "|---|---|---|---|---|---|---|---|"]
    for name, cls in EFFECTS.items():
        defaults = cls()
        for k, p in enumerate(cls.params):
            lo, hi = p.realistic
            rng = f"±[{_fmt(lo, p.unit)}, {_fmt(hi, p.unit)}]" if p.signed else f"[{_fmt(lo, p.unit)}, {_fmt(hi, p.unit)}]"
            head = (f"`{name}`", cls.stage, "yes" if cls.in_vocabulary else "**no**") if k == 0 else ("", "", "")
            rows.append(
                f"| {' | '.join(head)} | `{p.name}` | {p.unit} | {rng} | [{p.hard[0]:g}, {p.hard[1]:g}] | "
                f"{_fmt(getattr(defaults, p.name), p.unit)} |"
            )
    return "\n".join(rows) + "\n"
