"""Standard-DH arms: the robot model, forward kinematics, geometric Jacobians (and the IK, re-exported).

:class:`DHRobot` (one :class:`DHRow` a joint, built from and written to the
manifest's ``robot`` object; :func:`zebra_zero_like` the dataset format's
example arm) is a :class:`SerialRobot` (:mod:`pipeline.robot.serial`, the
interface every robot has, DH or :class:`pipeline.robot.urdf.URDFRobot`); the
module-level forms here (:func:`fk`, :func:`jacobian`, ...) take any of them.
The robot interface and the inverse kinematics (:func:`ik`,
:func:`ik_position`, :class:`IKResult`, :class:`IKError`, :func:`pose_error`,
:func:`wrap_angles`: :mod:`pipeline.robot.inverse`) were part of this module
until it was split by idea; they are re-exported here, so every name it
offered still imports from it.

Conventions (see ``docs/conventions.md`` and the dataset format):

* Standard Denavit-Hartenberg rows, one a joint (all joints revolute)::

      T_link{i-1}_link{i} = Rz(q_i + offset_i) @ Tz(d_i) @ Tx(a_i) @ Rx(alpha_i)

  ``a`` and ``d`` in mm, ``alpha``, ``offset`` and ``q`` in rad.
* Frames: ``base -> link0 -> link1 -> ... -> link_n (= flange) -> tool``;
  ``T_base_link0`` and ``T_flange_tool`` are fixed (default identity), so
  ``T_base_tool = T_base_link0 @ A_1(q_1) @ ... @ A_n(q_n) @ T_flange_tool``.
  ``base`` is whichever base (``planned`` or ``actual``) the robot stands on.
* Jacobians are geometric, of the tool frame in the base frame, rows ordered
  ``[v; omega]`` (the paper's twist order, eq 43): ``v`` (mm/rad) the velocity
  of the tool origin, ``omega`` (rad/rad) the angular velocity, both in base
  coordinates.

Everything is pure numpy on arrays; nothing here reads or writes files. The
DH chain is one function over the joints' columns (:func:`_dh_chain`): on
arrays of M configurations for the batched calls (vectorised over the
configurations, for Monte-Carlo use on thousands of draws), on plain floats
for one configuration (the 1 ms simulation loops and the IK, where numpy's
per-call overhead would dominate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from cameras.transforms import check_rigid
from pipeline.robot.inverse import IKError, IKResult, ik, ik_position, pose_error, wrap_angles
from pipeline.robot.serial import SerialRobot, _assemble

__all__ = [
    "SerialRobot",
    "DHRow",
    "DHRobot",
    "IKResult",
    "IKError",
    "wrap_angles",
    "dh_transform",
    "frames",
    "frames_batch",
    "fk",
    "fk_batch",
    "fk_points",
    "jacobian",
    "jacobian_batch",
    "position_jacobian",
    "position_jacobian_batch",
    "pose_error",
    "ik",
    "ik_position",
    "reach_mm",
    "zebra_zero_like",
]

#: Fields of one DH row in the manifest; ``offset`` may be omitted (0).
_DH_FIELDS = ("a", "alpha", "d", "offset")


# --------------------------------------------------------------------------- #
# Robot description
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class DHRow:
    """One standard DH row: ``Rz(q + offset) @ Tz(d) @ Tx(a) @ Rx(alpha)``.

    Parameters
    ----------
    a : float, mm
        Link length, along the new x axis.
    alpha : float, rad
        Link twist, about the new x axis.
    d : float, mm
        Link offset, along the previous z axis.
    offset : float, rad
        Joint-angle offset added to the encoder reading ``q``.
    """

    a: float
    alpha: float
    d: float
    offset: float = 0.0

    def __post_init__(self) -> None:
        for name in _DH_FIELDS:
            v = getattr(self, name)
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"DH row field {name!r} must be a number, got {v!r}") from None
            if not math.isfinite(fv):
                raise ValueError(f"DH row field {name!r} must be finite, got {v!r}")
            object.__setattr__(self, name, fv)


def _frozen_array(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=float, copy=True)
    x.setflags(write=False)
    return x


@dataclass(frozen=True, eq=False)
class DHRobot(SerialRobot):
    """A serial arm of revolute joints in standard DH form (a :class:`SerialRobot`).

    Parameters
    ----------
    name : str
        A label (the manifest's ``robot.name``).
    rows : tuple of DHRow, length n
        One row a joint, base side first.
    T_base_link0 : (4, 4) float, mm
        Pose of the first DH frame in the base frame (default identity).
    T_flange_tool : (4, 4) float, mm
        Pose of the tool (the target centre) in the last DH frame (default identity).
    joint_limits : (n, 2) float, rad, or None
        ``[lower, upper]`` of each joint (on ``q``, before the DH offset);
        ``None``: unlimited.

    Notes
    -----
    Instances are immutable (their arrays are read-only) and compare equal
    when every field is exactly equal.
    """

    name: str
    rows: tuple
    T_base_link0: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_flange_tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    joint_limits: np.ndarray | None = None

    def __post_init__(self) -> None:
        rows = tuple(self.rows)
        if len(rows) == 0:
            raise ValueError("a DHRobot needs at least one DH row")
        for i, r in enumerate(rows):
            if not isinstance(r, DHRow):
                raise ValueError(f"rows[{i}] must be a DHRow, got {type(r).__name__}")
        object.__setattr__(self, "rows", rows)
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "T_base_link0", _frozen_array(check_rigid(self.T_base_link0, "T_base_link0")))
        object.__setattr__(self, "T_flange_tool", _frozen_array(check_rigid(self.T_flange_tool, "T_flange_tool")))
        if self.joint_limits is not None:
            lim = np.array(self.joint_limits, dtype=float)
            if lim.shape != (len(rows), 2):
                raise ValueError(f"joint_limits must have shape ({len(rows)}, 2), got {lim.shape}")
            if not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
                raise ValueError("joint_limits must be finite with lower < upper for every joint")
            object.__setattr__(self, "joint_limits", _frozen_array(lim))
        # the chain's constants as plain floats (set once here; the instance stays immutable)
        T0, Tft = self.T_base_link0, self.T_flange_tool
        object.__setattr__(self, "_dh", tuple(
            (r.a, math.cos(r.alpha), math.sin(r.alpha), r.d, r.offset) for r in rows))
        object.__setattr__(self, "_base_columns", tuple(tuple(T0[:3, k].tolist()) for k in range(4)))
        tool = None if np.array_equal(Tft, np.eye(4)) else tuple(tuple(Tft[:3, k].tolist()) for k in range(4))
        object.__setattr__(self, "_tool_columns", tool)
        object.__setattr__(self, "_revolute_flags", (True,) * len(rows))

    # -- derived quantities ------------------------------------------------ #
    @property
    def n_joints(self) -> int:
        """Number of joints n."""
        return len(self.rows)

    @property
    def reach_mm(self) -> float:
        """Upper bound on the distance from the link0 origin to the tool origin, mm.

        ``sum_i sqrt(a_i^2 + d_i^2) + |t_flange_tool|``: no configuration puts the
        tool further from the link0 origin (for the Zebra-Zero-like arm, 568 mm,
        reached at ``q = 0``).
        """
        return float(sum(math.hypot(r.a, r.d) for r in self.rows) + np.linalg.norm(self.T_flange_tool[:3, 3]))

    @property
    def dh_array(self) -> np.ndarray:
        """(n, 4) float: columns ``a`` (mm), ``alpha`` (rad), ``d`` (mm), ``offset`` (rad)."""
        return np.array([[r.a, r.alpha, r.d, r.offset] for r in self.rows], dtype=float)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DHRobot):
            return NotImplemented
        lim_eq = (self.joint_limits is None and other.joint_limits is None) or (
            self.joint_limits is not None
            and other.joint_limits is not None
            and np.array_equal(self.joint_limits, other.joint_limits)
        )
        return (
            self.name == other.name
            and self.rows == other.rows
            and np.array_equal(self.T_base_link0, other.T_base_link0)
            and np.array_equal(self.T_flange_tool, other.T_flange_tool)
            and lim_eq
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    # -- kinematics (the SerialRobot interface) ------------------------------ #
    def _chain(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        X, Y, Z, P, zs, os_ = _dh_chain(self, list(Q.T), np.cos, np.sin)
        cols = (X, Y, Z, P)
        T = _assemble([[c[i] for c in cols] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]], Q.shape[0])
        return T, zs, os_

    def _chain_points(self, Q: np.ndarray) -> tuple[list, list, list]:
        X, Y, Z, P, zs, os_ = _dh_chain(self, list(Q.T), np.cos, np.sin)
        return P, zs, os_

    def _chain_one(self, q: np.ndarray) -> tuple[np.ndarray, list, list]:
        X, Y, Z, P, zs, os_ = _dh_chain(self, q.tolist(), math.cos, math.sin)
        T = np.array([[X[0], Y[0], Z[0], P[0]], [X[1], Y[1], Z[1], P[1]], [X[2], Y[2], Z[2], P[2]],
                      [0.0, 0.0, 0.0, 1.0]])
        return T, zs, os_

    def frames_batch(self, Q) -> np.ndarray:
        """All frames of the chain for M configurations, Q (M, n) -> (M, n + 2, 4, 4).

        Index 0: ``T_base_link0``; index i (1..n): ``T_base_link{i}`` (the
        frame after joint i; index n is the flange); index n + 1: ``T_base_tool``.
        """
        Q, _ = self._batch(Q)
        M, n = Q.shape
        cols: list = []
        _dh_chain(self, list(Q.T), np.cos, np.sin, frames=cols)
        return np.stack([_assemble([[c[i] for c in frame] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]], M)
                         for frame in cols], axis=1)

    # -- manifest I/O (dicts only, no files) ------------------------------- #
    @classmethod
    def from_manifest(cls, robot: Mapping[str, Any]) -> "DHRobot":
        """Build a robot from the manifest's ``robot`` object.

        Parameters
        ----------
        robot : mapping
            ``name`` (optional, default ``"robot"``), ``dh`` (list of
            ``{"a", "alpha", "d", "offset"}``; mm / rad; ``offset`` may be
            omitted and is then 0), ``T_base_link0`` and ``T_flange_tool``
            (optional 4x4 nested lists, default identity), and the optional
            extension ``joint_limits`` ((n, 2) nested lists, rad).

        Returns
        -------
        DHRobot

        Raises
        ------
        ValueError
            Naming the offending field (``robot.dh[2].alpha``, ...) when the
            object is malformed, or when it has no ``dh`` (a URDF robot is
            built from its file by :func:`pipeline.robot.robot_from_dataset`
            or :func:`pipeline.robot.urdf.load_urdf_robot`).
        """
        if not isinstance(robot, Mapping):
            raise ValueError(f"robot must be an object, got {type(robot).__name__}")
        if "dh" not in robot:
            if "urdf" in robot:
                raise ValueError("robot.dh is missing: this robot is a URDF file (robot.urdf), which "
                                 "pipeline.robot.robot_from_dataset loads; DHRobot.from_manifest reads DH rows")
            raise ValueError("robot.dh is missing: a robot needs a list of standard DH rows")
        dh = robot["dh"]
        if not isinstance(dh, Sequence) or isinstance(dh, (str, bytes)) or len(dh) == 0:
            raise ValueError(f"robot.dh must be a non-empty list of DH rows, got {dh!r}")
        rows = []
        for i, row in enumerate(dh):
            where = f"robot.dh[{i}]"
            if not isinstance(row, Mapping):
                raise ValueError(f"{where} must be an object with a, alpha, d, offset; got {row!r}")
            unknown = sorted(set(row) - set(_DH_FIELDS))
            if unknown:
                raise ValueError(f"{where} has unknown field(s) {unknown}; expected {list(_DH_FIELDS)}")
            vals = {}
            for name in _DH_FIELDS:
                if name not in row:
                    if name == "offset":
                        vals[name] = 0.0
                        continue
                    raise ValueError(f"{where}.{name} is missing")
                v = row[name]
                if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                    raise ValueError(f"{where}.{name} must be a number, got {v!r}")
                if not math.isfinite(float(v)):
                    raise ValueError(f"{where}.{name} must be finite, got {v!r}")
                vals[name] = float(v)
            rows.append(DHRow(**vals))

        def _T(key: str) -> np.ndarray:
            if robot.get(key) is None:
                return np.eye(4)
            try:
                T = np.array(robot[key], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"robot.{key} must be a 4x4 matrix of numbers") from None
            return check_rigid(T, f"robot.{key}")

        lim = robot.get("joint_limits")
        if lim is not None:
            try:
                lim = np.array(lim, dtype=float)
            except (TypeError, ValueError):
                raise ValueError("robot.joint_limits must be an (n, 2) matrix of numbers") from None
        try:
            return cls(
                name=str(robot.get("name", "robot")),
                rows=tuple(rows),
                T_base_link0=_T("T_base_link0"),
                T_flange_tool=_T("T_flange_tool"),
                joint_limits=lim,
            )
        except ValueError as e:
            if "joint_limits" in str(e):
                raise ValueError(f"robot.{e}") from None
            raise

    def to_manifest(self) -> dict:
        """The manifest's ``robot`` object (JSON-serialisable; inverse of :meth:`from_manifest`).

        Returns
        -------
        dict
            ``name``, ``T_base_link0``, ``dh``, ``T_flange_tool`` and, only
            when set, ``joint_limits``; plain Python floats and lists.
        """
        out: dict = {
            "name": self.name,
            "T_base_link0": self.T_base_link0.tolist(),
            "dh": [{"a": r.a, "alpha": r.alpha, "d": r.d, "offset": r.offset} for r in self.rows],
            "T_flange_tool": self.T_flange_tool.tolist(),
        }
        if self.joint_limits is not None:
            out["joint_limits"] = self.joint_limits.tolist()
        return out


def zebra_zero_like() -> DHRobot:
    """The Zebra-Zero-like 6-DoF arm of the dataset format's example.

    Upper arm 279.4 mm, forearm 228.6 mm (the paper's section 6), spherical
    wrist, flange 60 mm past the wrist centre; ``T_base_link0`` and
    ``T_flange_tool`` identity, no joint limits. At ``q = 0`` the arm is
    stretched along base x with the flange at (568, 0, 0) mm and its z axis
    along base x.

    Returns
    -------
    DHRobot
        Named ``"zebra-zero-like"``.
    """
    h = np.pi / 2
    rows = (
        DHRow(a=0.0, alpha=h, d=0.0, offset=0.0),
        DHRow(a=279.4, alpha=0.0, d=0.0, offset=0.0),
        DHRow(a=0.0, alpha=h, d=0.0, offset=h),
        DHRow(a=0.0, alpha=-h, d=228.6, offset=0.0),
        DHRow(a=0.0, alpha=h, d=0.0, offset=0.0),
        DHRow(a=0.0, alpha=0.0, d=60.0, offset=0.0),
    )
    return DHRobot(name="zebra-zero-like", rows=rows)


def reach_mm(robot: SerialRobot) -> float:
    """``robot.reach_mm``: an upper bound on the distance from the link0 (root) origin to the tool, mm."""
    return robot.reach_mm


# --------------------------------------------------------------------------- #
# Forward kinematics
# --------------------------------------------------------------------------- #
def dh_transform(row: DHRow, q: np.ndarray) -> np.ndarray:
    """Transform(s) ``T_link{i-1}_link{i}`` of one DH row (the definition, as a matrix).

    Parameters
    ----------
    row : DHRow
    q : float or (M,) float, rad
        Joint angle(s), before the row's offset.

    Returns
    -------
    (4, 4) or (M, 4, 4) float64
    """
    q = np.asarray(q, dtype=float)
    th = q + row.offset
    ct, st = np.cos(th), np.sin(th)
    ca, sa = math.cos(row.alpha), math.sin(row.alpha)
    A = np.zeros(th.shape + (4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * ca
    A[..., 0, 2] = st * sa
    A[..., 0, 3] = row.a * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * ca
    A[..., 1, 2] = -ct * sa
    A[..., 1, 3] = row.a * st
    A[..., 2, 1] = sa
    A[..., 2, 2] = ca
    A[..., 2, 3] = row.d
    A[..., 3, 3] = 1.0
    return A


def _dh_chain(robot: DHRobot, qs: list, cos, sin, frames: list | None = None):
    """The DH chain (:func:`dh_transform` composed), column by column: the one FK of a DH arm.

    The current frame is kept as its columns ``X, Y, Z`` (axes) and ``P``
    (origin), each a list of three components; a joint applies ``Rz(theta)``,
    ``Tz(d) Tx(a)`` and ``Rx(alpha)`` to them. The components are floats
    (``qs`` a list of floats, ``cos``/``sin`` from math: one configuration) or
    (M,) arrays (``qs`` the columns of Q, numpy's ``cos``/``sin``: M at once);
    the arithmetic is the same.

    Returns
    -------
    X, Y, Z, P : lists of 3 components
        The tool frame in the base frame (after ``T_flange_tool``).
    zs, os : lists of n lists of 3 components
        Joint i's axis (z of frame i-1) and origin of frame i-1, base frame.
    With ``frames``, each frame's ``(X, Y, Z, P)`` (link0, ..., flange, tool) is appended to it.
    """
    X, Y, Z, P = (list(c) for c in robot._base_columns)
    zs, os_ = [], []
    if frames is not None:
        frames.append((X, Y, Z, P))
    for (a, ca, sa, d, off), q in zip(robot._dh, qs):
        zs.append(Z)
        os_.append(P)
        th = q + off
        c, s = cos(th), sin(th)
        X1 = [c * X[0] + s * Y[0], c * X[1] + s * Y[1], c * X[2] + s * Y[2]]  # Rz(theta)
        Y1 = [c * Y[0] - s * X[0], c * Y[1] - s * X[1], c * Y[2] - s * X[2]]
        # a term with an exactly zero coefficient (a = 0, d = 0, alpha = 0) adds exactly nothing: skipped
        if d != 0.0:
            P = [P[0] + d * Z[0], P[1] + d * Z[1], P[2] + d * Z[2]]  # Tz(d)
        if a != 0.0:
            P = [P[0] + a * X1[0], P[1] + a * X1[1], P[2] + a * X1[2]]  # Tx(a)
        if sa == 0.0 and ca == 1.0:
            Y = Y1
        else:
            Y, Z = (
                [ca * Y1[0] + sa * Z[0], ca * Y1[1] + sa * Z[1], ca * Y1[2] + sa * Z[2]],  # Rx(alpha)
                [ca * Z[0] - sa * Y1[0], ca * Z[1] - sa * Y1[1], ca * Z[2] - sa * Y1[2]],
            )
        X = X1
        if frames is not None:
            frames.append((X, Y, Z, P))
    tool = robot._tool_columns
    if tool is not None:  # T_base_tool = T_base_flange @ T_flange_tool
        cols = []
        for k, f in enumerate(tool):
            cols.append([X[i] * f[0] + Y[i] * f[1] + Z[i] * f[2] + (P[i] if k == 3 else 0.0) for i in range(3)])
        X, Y, Z, P = cols
    if frames is not None:
        frames.append((X, Y, Z, P))
    return X, Y, Z, P, zs, os_


# Module-level forms of the interface (thin: ``fk(robot, q) == robot.fk(q)``), for any SerialRobot.
def frames_batch(robot: DHRobot, Q: np.ndarray) -> np.ndarray:
    """``robot.frames_batch(Q)``: every frame of a DH chain, (M, n + 2, 4, 4)."""
    return robot.frames_batch(Q)


def frames(robot: DHRobot, q: np.ndarray) -> np.ndarray:
    """All frames of a DH chain for one configuration q (n,): (n + 2, 4, 4),
    ``[T_base_link0, T_base_link1, ..., T_base_flange, T_base_tool]``."""
    return robot.frames_batch(robot._one(q)[None])[0]


def fk_batch(robot: SerialRobot, Q: np.ndarray) -> np.ndarray:
    """``robot.fk_batch(Q)``: ``T_base_tool`` (M, 4, 4), mm, of Q (M, n)."""
    return robot.fk_batch(Q)


def fk(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """``robot.fk(q)``: ``T_base_tool`` (4, 4), mm, of q (n,)."""
    return robot.fk(q)


def fk_points(robot: SerialRobot, Q: np.ndarray) -> np.ndarray:
    """``robot.fk_points(Q)``: tool origins (M, 3) or (3,), mm."""
    return robot.fk_points(Q)


def jacobian_batch(robot: SerialRobot, Q: np.ndarray) -> np.ndarray:
    """``robot.jacobian_batch(Q)``: geometric Jacobians ``[v; omega]`` (M, 6, n), base frame."""
    return robot.jacobian_batch(Q)


def jacobian(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """``robot.jacobian(q)``: the geometric Jacobian ``[v; omega]`` (6, n); ``v`` (mm/s) of the tool
    origin and ``omega`` (rad/s) of the tool per unit joint rate, base coordinates."""
    return robot.jacobian(q)


def position_jacobian(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """``robot.position_jacobian(q)``: ``d p_base_tool / d q`` (3, n), mm/rad."""
    return robot.position_jacobian(q)


def position_jacobian_batch(robot: SerialRobot, Q: np.ndarray) -> np.ndarray:
    """``robot.position_jacobian_batch(Q)``: (M, 3, n), mm/rad, e.g. for ``J @ Sigma_q @ J^T``."""
    return robot.position_jacobian_batch(Q)
