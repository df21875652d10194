"""The robot interface, and standard-DH arms: forward kinematics, geometric Jacobians, inverse kinematics.

Every robot basecal handles, a DH arm (:class:`DHRobot`, here) or a URDF one
(:class:`pipeline.robot.urdf.URDFRobot`), is a :class:`SerialRobot`: one
interface that the encoders, the accuracy sweeps, the inverse kinematics and
the replanning use without asking which kind it is:

* ``fk(q)`` (4, 4), ``fk_batch(Q)`` (M, 4, 4): ``T_base_tool``;
* ``fk_points(Q)``: tool origins, (M, 3) or (3,);
* ``jacobian(q)`` (6, n), ``jacobian_batch(Q)`` (M, 6, n), ``position_jacobian(q)``,
  ``position_jacobian_batch(Q)`` (M, 3, n), and ``fk_jacobian(q)``,
  ``fk_jacobian_batch(Q)`` (pose and Jacobian in one pass), ``fk_points_covariance(Q, joint_std)``
  (tool origins and the joint noise propagated to them);
* ``n_joints``, ``joint_limits`` ((n, 2) or None), ``revolute`` ((n,) bool),
  ``reach_mm``, ``T_base_link0``, ``T_flange_tool``.

A subclass provides only its chain (:meth:`SerialRobot._chain`: the tool pose
and each joint's axis and a point on it); the rest is shared.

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

from cameras.transforms import check_rigid, log_so3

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

#: IK: extra damped steps taken once within tolerance (a margin against rounding).
_POLISH_STEPS = 2
#: IK: a start is abandoned after this many accepted steps in a row that each
#: lowered the squared residual by less than ``_STALL_REL`` (relative).
_STALL_STEPS = 8
_STALL_REL = 1e-6


# --------------------------------------------------------------------------- #
# The robot interface
# --------------------------------------------------------------------------- #
class SerialRobot:
    """The interface of a serial arm (see the module docstring); DH and URDF robots implement it.

    Subclasses define ``n_joints``, ``joint_limits``, ``reach_mm``,
    ``T_base_link0``, ``T_flange_tool``, the tuple ``_revolute_flags`` (one
    bool a joint) and :meth:`_chain`; they may override :meth:`_chain_one`
    with a faster single-configuration path.
    """

    n_joints: int
    _revolute_flags: tuple

    # -- what a subclass provides ------------------------------------------ #
    def _chain(self, Q: np.ndarray) -> tuple[np.ndarray, list, list]:  # pragma: no cover - abstract
        """The chain of M configurations Q (M, n).

        Returns ``T_base_tool`` (M, 4, 4) and, for every joint j, its axis
        ``zs[j]`` and a point on it ``os[j]`` in the base frame, each as three
        components ((M,) arrays, or floats where constant).
        """
        raise NotImplementedError

    def _chain_points(self, Q: np.ndarray) -> tuple[list, list, list]:
        """:meth:`_chain` with the tool origin only, as three components (no pose assembled)."""
        T, zs, os_ = self._chain(Q)
        return [T[:, 0, 3], T[:, 1, 3], T[:, 2, 3]], zs, os_

    def _chain_one(self, q: np.ndarray) -> tuple[np.ndarray, list, list]:
        """:meth:`_chain` of one configuration q (n,): ``T_base_tool`` (4, 4), components as floats."""
        T, zs, os_ = self._chain(q[None])
        return T[0], [[float(np.ravel(c)[0]) for c in v] for v in zs], [[float(np.ravel(c)[0]) for c in v] for v in os_]

    @property
    def revolute(self) -> np.ndarray:
        """(n,) bool: True for a rotating joint (rad), False for a prismatic one (mm)."""
        return np.array(self._revolute_flags, dtype=bool)

    # -- shared ---------------------------------------------------------------- #
    def _batch(self, Q, name: str = "Q") -> tuple[np.ndarray, bool]:
        Q = np.asarray(Q, dtype=float)
        single = Q.ndim == 1
        Q2 = Q[None, :] if single else Q
        if Q2.ndim != 2 or Q2.shape[1] != self.n_joints:
            raise ValueError(f"{name} must have shape ({self.n_joints},) or (M, {self.n_joints}), got {Q.shape}")
        return Q2, single

    def _one(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"q must have shape ({self.n_joints},), got {q.shape}")
        return q

    def _jacobian(self, zs: list, os_: list, p) -> list:
        """The geometric Jacobian from the joint axes, as 6 x n components (floats or arrays, as given).

        Column j is ``[z_j x (p - o_j); z_j]`` for a revolute joint and
        ``[z_j; 0]`` for a prismatic one, with ``p`` the tool origin (3 components).
        """
        J: list = [[0.0] * len(zs) for _ in range(6)]
        for j, (z, o, rev) in enumerate(zip(zs, os_, self._revolute_flags)):
            if rev:
                dx, dy, dz = p[0] - o[0], p[1] - o[1], p[2] - o[2]
                J[0][j] = z[1] * dz - z[2] * dy
                J[1][j] = z[2] * dx - z[0] * dz
                J[2][j] = z[0] * dy - z[1] * dx
                J[3][j], J[4][j], J[5][j] = z[0], z[1], z[2]
            else:
                J[0][j], J[1][j], J[2][j] = z[0], z[1], z[2]
        return J

    def fk_batch(self, Q) -> np.ndarray:
        """Tool poses in the base frame: Q (M, n) -> ``T_base_tool`` (M, 4, 4), mm."""
        Q, _ = self._batch(Q)
        return self._chain(Q)[0]

    def fk(self, q) -> np.ndarray:
        """Forward kinematics: q (n,) -> ``T_base_tool`` (4, 4), mm."""
        return self._chain_one(self._one(q))[0]

    def fk_points(self, Q) -> np.ndarray:
        """Tool-origin positions in the base frame: Q (M, n) -> (M, 3), or (n,) -> (3,), mm."""
        Q2, single = self._batch(Q)
        if single:
            return self._chain_one(Q2[0])[0][:3, 3].copy()
        return np.stack(np.broadcast_arrays(*self._chain_points(Q2)[0]), axis=1)

    def jacobian_batch(self, Q) -> np.ndarray:
        """Geometric Jacobians ``[v; omega]`` of the tool in the base frame: Q (M, n) -> (M, 6, n).

        ``v`` in mm/rad (mm/mm for a prismatic joint), ``omega`` in rad/rad (0
        for a prismatic joint), base coordinates, per unit joint rate.
        """
        return self.fk_jacobian_batch(Q)[1]

    def fk_jacobian_batch(self, Q, position_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``T_base_tool`` (M, 4, 4) and the geometric Jacobians (M, 6, n) of Q (M, n), in one pass.

        With ``position_only`` the Jacobians' position rows only, (M, 3, n) (what ``J Sigma_q J^T`` needs).
        """
        Q, _ = self._batch(Q)
        T, zs, os_ = self._chain(Q)
        J = self._jacobian(zs, os_, [T[:, 0, 3], T[:, 1, 3], T[:, 2, 3]])
        return T, _assemble(J[:3] if position_only else J, Q.shape[0])

    def jacobian(self, q) -> np.ndarray:
        """Geometric Jacobian ``[v; omega]`` (6, n) at one configuration q (n,)."""
        return self.fk_jacobian(q)[1]

    def fk_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """``T_base_tool`` (4, 4) and the geometric Jacobian (6, n) of one configuration, in one pass."""
        T, zs, os_ = self._chain_one(self._one(q))
        return T, np.array(self._jacobian(zs, os_, T[:3, 3].tolist()))

    def fk_points_covariance(self, Q, joint_std) -> tuple[np.ndarray, np.ndarray]:
        """Tool origins (M, 3) mm and the covariance ``J_p diag(joint_std^2) J_p^T`` (M, 3, 3) mm^2
        of independent joint noise propagated through the position Jacobian, in one pass.

        ``joint_std``: float or (n,), rad (mm for a prismatic joint).
        """
        Q, _ = self._batch(Q)
        s2 = (np.broadcast_to(np.asarray(joint_std, dtype=float), (self.n_joints,)) ** 2).tolist()
        p, zs, os_ = self._chain_points(Q)
        J = self._jacobian(zs, os_, p)[:3]
        C = [[None] * 3 for _ in range(3)]
        for i in range(3):
            for j in range(i, 3):
                acc = J[i][0] * J[j][0] * s2[0]
                for k in range(1, self.n_joints):
                    acc = acc + J[i][k] * J[j][k] * s2[k]
                C[i][j] = C[j][i] = acc
        return np.stack(np.broadcast_arrays(*p), axis=1), _assemble(C, Q.shape[0])

    def position_jacobian_batch(self, Q) -> np.ndarray:
        """``d p_base_tool / d q``: Q (M, n) -> (M, 3, n), mm/rad (e.g. for ``J Sigma_q J^T``)."""
        return self.fk_jacobian_batch(Q, position_only=True)[1]

    def position_jacobian(self, q) -> np.ndarray:
        """``d p_base_tool / d q`` (3, n) at one configuration, mm/rad."""
        return self.jacobian(q)[:3]


def _assemble(rows: list, M: int) -> np.ndarray:
    """(M, r, c) array from an r x c nested list of (M,) arrays or floats (filled component-major,
    where the writes are contiguous, then transposed once)."""
    out = np.empty((len(rows), len(rows[0]), M))
    for i, row in enumerate(rows):
        for j, c in enumerate(row):
            out[i, j] = c
    return np.ascontiguousarray(out.transpose(2, 0, 1))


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
def wrap_angles(q: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) into ``(-pi, pi]``, element-wise; any shape."""
    q = np.asarray(q, dtype=float)
    w = np.pi - np.mod(np.pi - q, 2.0 * np.pi)
    # rounding can land exactly on -pi (e.g. q just above -pi): send it to +pi
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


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


# --------------------------------------------------------------------------- #
# Inverse kinematics
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`ik`.

    Attributes
    ----------
    q : (n,) float, rad
        Joint angles, wrapped into ``(-pi, pi]`` (unless a joint limit needs
        otherwise).
    position_error_mm : float
        ``|p_target - p(q)|`` of the tool origin, mm.
    orientation_error_rad : float
        Angle of ``R_target @ R(q)^T``, rad (0 for a position-only solve).
    iterations : int
        Damped-least-squares iterations spent, over all starts.
    converged : bool
        Both errors within tolerance (always True unless
        ``raise_on_failure=False``).
    """

    q: np.ndarray
    position_error_mm: float
    orientation_error_rad: float
    iterations: int
    converged: bool


class IKError(RuntimeError):
    """The IK found no joint configuration reaching the target.

    Attributes
    ----------
    result : IKResult
        The best attempt (``converged`` False): how far it stayed.
    """

    def __init__(self, message: str, result: IKResult):
        super().__init__(message)
        self.result = result


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """6-vector ``[p_target - p, log(R_target @ R^T)]`` (mm, rad), base frame.

    Its derivative along a joint motion ``dq`` is ``-J @ dq`` to first order
    (``J`` from :func:`jacobian`), which the IK uses.
    """
    T_target = np.asarray(T_target, dtype=float)
    T = np.asarray(T, dtype=float)
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    e[3:] = log_so3(T_target[:3, :3] @ T[:3, :3].T)
    return e


def _limits(robot: SerialRobot) -> np.ndarray | None:
    """The robot's joint limits for the IK: None when there are none (or none is finite)."""
    lim = robot.joint_limits
    if lim is None or not np.any(np.isfinite(lim)):
        return None
    return np.asarray(lim, dtype=float)


def _wrap_joints(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """Revolute joints wrapped into ``(-pi, pi]``; prismatic ones (mm) as they are."""
    return np.where(robot.revolute, wrap_angles(q), q)


def _joint_distance(robot: SerialRobot, q: np.ndarray, q0: np.ndarray) -> float:
    return float(np.linalg.norm(_wrap_joints(robot, q - q0)))


def _finish_angles(robot: SerialRobot, q: np.ndarray) -> np.ndarray:
    """Wrap into (-pi, pi]; where that leaves a joint's limits, try the 2pi shifts."""
    qw = _wrap_joints(robot, q)
    lim = _limits(robot)
    if lim is None:
        return qw
    out = qw.copy()
    for i in range(len(q)):
        for cand in (qw[i], qw[i] + 2 * np.pi, qw[i] - 2 * np.pi, q[i]):
            if lim[i, 0] <= cand <= lim[i, 1]:
                out[i] = cand
                break
    return out


def _within_limits(robot: SerialRobot, q: np.ndarray) -> bool:
    lim = _limits(robot)
    return lim is None or bool(np.all((q >= lim[:, 0]) & (q <= lim[:, 1])))


def _start_range(lim: np.ndarray | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the IK draws its restarts: the joint limits, ``(-pi, pi)`` where a joint has none."""
    if lim is None:
        return np.full(n, -np.pi), np.full(n, np.pi)
    return np.where(np.isfinite(lim[:, 0]), lim[:, 0], -np.pi), np.where(np.isfinite(lim[:, 1]), lim[:, 1], np.pi)


def _damped_step(JtJ: np.ndarray, g: np.ndarray, damping: float, q: np.ndarray, lim: np.ndarray | None) -> np.ndarray:
    """Solve ``(J^T J + damping I) dq = J^T r``; joints at a limit that the step
    would push further out are frozen (an active set) and the rest re-solved."""
    n = len(g)
    free = np.ones(n, dtype=bool)
    dq = np.zeros(n)
    for _ in range(n):
        idx = np.flatnonzero(free)
        if idx.size == 0:
            return np.zeros(n)
        dq = np.zeros(n)
        dq[idx] = np.linalg.solve(JtJ[np.ix_(idx, idx)] + damping * np.eye(idx.size), g[idx])
        if lim is None:
            return dq
        out = free & (((q <= lim[:, 0]) & (dq < 0)) | ((q >= lim[:, 1]) & (dq > 0)))
        if not out.any():
            return dq
        free &= ~out
    return dq


def _lm_solve(
    robot: SerialRobot,
    T_target: np.ndarray,
    q_start: np.ndarray,
    use_rot: bool,
    w_rot: float,
    tol_mm: float,
    tol_rad: float,
    max_iter: int,
    use_limits: bool = True,
) -> tuple[np.ndarray, float, float, int]:
    """One Levenberg-Marquardt descent; returns (q, pos_err_mm, rot_err_rad, iterations).

    With ``use_limits`` the iterates are kept inside the joint limits (a
    projected, active-set descent); without, the limits are ignored.
    """
    lim = _limits(robot) if use_limits else None
    n = robot.n_joints
    rows = slice(0, 6) if use_rot else slice(0, 3)
    W = np.array([1.0, 1.0, 1.0, w_rot, w_rot, w_rot])[rows]

    def residual(q: np.ndarray) -> tuple[np.ndarray, float, float]:
        e = pose_error(T_target, robot.fk(q)) if use_rot else np.concatenate(
            [T_target[:3, 3] - robot.fk_points(q), np.zeros(3)]
        )
        pe = float(np.linalg.norm(e[:3]))
        re = float(np.linalg.norm(e[3:]))
        return e[rows] * W, pe, re

    q = np.clip(q_start, lim[:, 0], lim[:, 1]) if lim is not None else q_start.copy()
    r, pe, re = residual(q)
    cost = float(r @ r)
    mu = 1e-3
    it = 0
    polish = 0  # steps taken after reaching the tolerance, for a safety margin
    slow = 0  # consecutive accepted steps that hardly lowered the cost
    while it < max_iter:
        if pe <= tol_mm and re <= tol_rad:
            if polish >= _POLISH_STEPS or (pe <= 1e-3 * tol_mm and re <= 1e-3 * tol_rad):
                break
            polish += 1
        if slow >= _STALL_STEPS:
            break
        J = robot.jacobian(q)[rows] * W[:, None]
        JtJ = J.T @ J
        g = J.T @ r
        scale = max(float(np.trace(JtJ)) / n, 1e-12)
        improved = False
        while it < max_iter:
            it += 1
            dq = _damped_step(JtJ, g, mu * scale, q, lim)
            q_new = q + dq
            if lim is not None:
                q_new = np.clip(q_new, lim[:, 0], lim[:, 1])
            r_new, pe_new, re_new = residual(q_new)
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                slow = slow + 1 if cost_new > (1.0 - _STALL_REL) * cost else 0
                q, r, pe, re, cost = q_new, r_new, pe_new, re_new, cost_new
                mu = max(mu / 3.0, 1e-12)
                improved = True
                break
            mu *= 4.0
            if mu > 1e8 or (polish and mu > 1.0):
                break
        if not improved:
            break  # stalled: a local minimum of the residual (or out of iterations)
    return q, pe, re, it


def ik(
    robot: SerialRobot,
    T_base_tool_target: np.ndarray,
    q0: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-6,
    tol_rad: float = 1e-8,
    max_iter: int = 200,
    restarts: int = 12,
    rng: np.random.Generator | int | None = None,
    raise_on_failure: bool = True,
) -> IKResult:
    """Numerical inverse kinematics for a tool pose.

    Damped least squares (Levenberg-Marquardt) on the 6-D pose error
    ``[p_target - p(q), log(R_target R(q)^T)]``, with the rotation part
    weighted by a length (half the arm's reach) so that mm and rad balance.
    The first start is ``q0`` (or, without it, zero / the middle of the
    joint limits); when it fails, ``restarts`` further starts drawn uniformly
    from the joint limits (or ``(-pi, pi]``) with ``rng`` are tried and, of
    those that converge, the one closest to ``q0`` (in wrapped joint
    distance) is returned (without ``q0``: the first that converges). With
    joint limits each start descends freely first and, when that lands
    outside the limits, again within them (projected, active-set steps).

    Without ``q0`` the branch (shoulder, elbow, wrist flip) is whichever the
    descent falls into, and may differ between neighbouring targets; pass the
    previous solution as ``q0`` for a consistent branch along a path.

    Parameters
    ----------
    robot : SerialRobot
        A DH or URDF robot.
    T_base_tool_target : (4, 4) float, mm
        The wanted tool pose in the robot's base frame.
    q0 : (n,) float, rad, optional
        Start and preferred solution (e.g. the current configuration).
    tol_mm : float
        Tolerance on the tool-origin position error, mm.
    tol_rad : float
        Tolerance on the tool orientation error, rad.
    max_iter : int
        Iterations per start.
    restarts : int
        Extra starts tried when the first one fails.
    rng : numpy.random.Generator or int or None
        Source of the restart configurations; ``None`` means a fixed seed
        (0), so that the result is deterministic.
    raise_on_failure : bool
        When False, return the best attempt with ``converged=False``
        instead of raising.

    Returns
    -------
    IKResult
        ``q`` (n,) rad wrapped into ``(-pi, pi]``; errors of ``fk(robot, q)``.

    Raises
    ------
    IKError
        No start reached the target; the message gives how far the best
        attempt stayed (mm and rad), the error carries it as ``.result``.
    ValueError
        ``T_base_tool_target`` is not rigid, or ``q0`` has the wrong shape.
    """
    return _ik(robot, T_base_tool_target, q0, False, tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure)


def _ik(
    robot: SerialRobot,
    T_base_tool_target: np.ndarray,
    q0: np.ndarray | None,
    position_only: bool,
    tol_mm: float,
    tol_rad: float,
    max_iter: int,
    restarts: int,
    rng: np.random.Generator | int | None,
    raise_on_failure: bool,
) -> IKResult:
    """The solver behind :func:`ik` and :func:`ik_position` (``position_only``: 3-D error)."""
    T_target = check_rigid(T_base_tool_target, "T_base_tool_target")
    n = robot.n_joints
    if q0 is not None:
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (n,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be a finite array of shape ({n},), got {q0.shape}")
    if tol_mm <= 0 or tol_rad <= 0:
        raise ValueError("tol_mm and tol_rad must be positive")
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(0 if rng is None else rng)
    use_rot = not position_only
    w_rot = max(0.5 * robot.reach_mm, 1.0)
    lim = _limits(robot)
    lo, hi = _start_range(lim, n)

    def descend(q_start: np.ndarray, use_limits: bool) -> tuple[np.ndarray, float, float, int, bool]:
        q, pe, re, it = _lm_solve(robot, T_target, q_start, use_rot, w_rot, tol_mm, tol_rad, max_iter, use_limits)
        q = _finish_angles(robot, q)
        # re-measure after wrapping (a 2pi shift changes fk by rounding only)
        T = robot.fk(q)
        pe = float(np.linalg.norm(T_target[:3, 3] - T[:3, 3]))
        re = float(np.linalg.norm(log_so3(T_target[:3, :3] @ T[:3, :3].T))) if use_rot else 0.0
        ok = pe <= tol_mm and re <= tol_rad and _within_limits(robot, q)
        return q, pe, re, it, ok

    def attempt(q_start: np.ndarray) -> tuple[np.ndarray, float, float, int, bool]:
        if lim is None:
            return descend(q_start, False)
        # a free descent is faster and often lands inside the limits anyway;
        # when it does not, descend again from the same start within them
        q, pe, re, it, ok = descend(q_start, False)
        if ok:
            return q, pe, re, it, ok
        q, pe, re, it2, ok = descend(q_start, True)
        return q, pe, re, it + it2, ok

    first = q0 if q0 is not None else 0.5 * (lo + hi)
    q, pe, re, total, ok = attempt(first)
    if ok:
        return IKResult(q, pe, re, total, True)
    best = (q, pe, re)
    solutions = []
    for _ in range(restarts):
        start = rng.uniform(lo, hi) if lim is not None else rng.uniform(-np.pi, np.pi, size=n)
        q, pe, re, it, ok = attempt(start)
        total += it
        if ok:
            solutions.append((q, pe, re))
            if q0 is None:
                break
        elif pe + w_rot * re < best[1] + w_rot * best[2]:
            best = (q, pe, re)
    if solutions:
        ref = q0 if q0 is not None else np.zeros(n)
        q, pe, re = min(solutions, key=lambda s: _joint_distance(robot, s[0], ref))
        return IKResult(q, pe, re, total, True)
    q, pe, re = best
    result = IKResult(q, pe, re, total, False)
    if raise_on_failure:
        what = "point" if position_only else "pose"
        raise IKError(
            f"IK did not reach the target {what} at p_base = {np.round(T_target[:3, 3], 3).tolist()} mm: "
            f"best attempt stayed {pe:.6g} mm and {re:.3g} rad away "
            f"(tolerances {tol_mm:g} mm, {tol_rad:g} rad) after {1 + restarts} starts and {total} iterations "
            f"(the arm reaches at most {robot.reach_mm:.1f} mm from its link0 origin)",
            result,
        )
    return result


def ik_position(
    robot: SerialRobot,
    p_base: np.ndarray,
    q0: np.ndarray | None = None,
    R_base_tool: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-6,
    tol_rad: float = 1e-8,
    max_iter: int = 200,
    restarts: int = 12,
    rng: np.random.Generator | int | None = None,
    raise_on_failure: bool = True,
) -> IKResult:
    """IK for a tool-origin position, with or without a tool orientation.

    Parameters
    ----------
    robot : SerialRobot
        A DH or URDF robot.
    p_base : (3,) float, mm
        Wanted tool origin in the base frame.
    q0 : (n,) float, rad, optional
        Start and preferred solution.
    R_base_tool : (3, 3) float, optional
        Wanted tool orientation in the base frame; ``None``: position only
        (the orientation is left free, ``orientation_error_rad`` is 0).
    tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure
        As in :func:`ik` (``tol_rad`` applies only with ``R_base_tool``).

    Returns
    -------
    IKResult

    Raises
    ------
    IKError
        The point (or pose) is unreachable.
    """
    p = np.asarray(p_base, dtype=float).reshape(3)
    T = np.eye(4)
    T[:3, 3] = p
    if R_base_tool is not None:
        T[:3, :3] = np.asarray(R_base_tool, dtype=float)
    return _ik(robot, T, q0, R_base_tool is None, tol_mm, tol_rad, max_iter, restarts, rng, raise_on_failure)
