"""Planned tool trajectories in the planned frame, and their reachability.

A trajectory is the pose ``T_planned_desired(t)`` the tool must follow, in the
``planned`` base frame (the world frame during planning; the paper's
``p_bd(t)``, ``R_bd(t)``), together with its velocity: the tool-origin
velocity ``v`` (mm/s) and the angular velocity ``omega`` (rad/s), both in
planned coordinates (the twist order ``[v, omega]`` of the conventions).

Three kinds:

* :class:`CircleTrajectory`: the paper's task (section 6), a circle in the
  xz-plane, ``p_bd(t) = c + [r sin(w t), 0, r cos(w t)]``, r = 75 mm,
  w = pi/5 rad/s, with a constant (or given) tool orientation;
  :func:`default_circle` is one reachable by the Zebra-Zero-like arm from the
  planned base and from the default actual base (checked in the tests).
* :class:`CartesianTrajectory`: sampled positions (and optional quaternions
  ``[w, x, y, z]``) interpolated by cubic splines (a rotation spline for the
  orientation), e.g. read from a CSV by :func:`load_trajectory_csv`.
* :class:`JointTrajectory`: joint angles planned at the planned base,
  ``theta_bd(t)``, turned into Cartesian ones by forward kinematics (the
  paper's eq 18, ``p_bd = k(theta_bd)``) and eq 19 for the velocity.

:func:`check_reachable` follows a trajectory with inverse kinematics (each
sample started from the previous solution, so that the arm keeps one branch)
from a given base pose and raises :class:`TrajectoryError` with the time and
the reason where a sample is out of reach, the Jacobian is singular, or the IK
has to jump branch.

Everything is pure numpy/scipy; nothing here writes files.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cameras.transforms import R_to_quat, invert_T, make_T
from pipeline.robot.kinematics import IKError, SerialRobot, ik, ik_position, wrap_angles, zebra_zero_like

__all__ = [
    "CIRCLE_RADIUS_MM",
    "CIRCLE_OMEGA_RAD_S",
    "DEFAULT_CIRCLE_CENTRE",
    "DEFAULT_R_PLANNED_TOOL",
    "ZEBRA_ELBOW_UP_SEED",
    "TrajectoryError",
    "TrajectorySamples",
    "Trajectory",
    "CircleTrajectory",
    "CartesianTrajectory",
    "JointTrajectory",
    "default_circle",
    "load_trajectory_csv",
    "write_trajectory_csv",
    "default_seed",
    "conditioning",
    "singularity_kind",
    "PathCheck",
    "check_reachable",
]

#: The paper's circle radius ``r_o`` (section 6), mm.
CIRCLE_RADIUS_MM = 75.0
#: The paper's circle angular velocity ``omega_o`` (section 6), rad/s.
CIRCLE_OMEGA_RAD_S = math.pi / 5.0
#: Default circle centre in the planned frame, mm: over the middle of the
#: default calibration grid (``pipeline.defaults.default_grid``: x 200..340,
#: y -80..80, z 100..180), in the Zebra-Zero-like arm's well-conditioned
#: elbow-up workspace from the planned base, from
#: ``pipeline.defaults.DEFAULT_T_PLANNED_ACTUAL`` and from the paper's estimate.
DEFAULT_CIRCLE_CENTRE = np.array([270.0, 0.0, 180.0])
#: Default constant tool orientation in the planned frame: tool z up, as at
#: the calibration grid (``pipeline.defaults.DEFAULT_R_PLANNED_TOOL``).
DEFAULT_R_PLANNED_TOOL = np.eye(3)
#: IK seed of the Zebra-Zero-like arm in its elbow-up branch with the wrist
#: bent (rad). The elbow-down branch with the tool up keeps the forearm near
#: vertical, i.e. near the wrist singularity ``q5 = 0``; this branch stays
#: away from it over the default circle.
ZEBRA_ELBOW_UP_SEED = np.array([0.0, 1.2, -1.6, math.pi, -1.5, 0.0])

#: Conditioning (smallest over largest singular value of the scaled Jacobian,
#: see :func:`conditioning`) below which a configuration counts as singular.
SINGULAR_COND = 2.0e-3
#: A joint step between successive IK samples above this (rad, wrapped norm)
#: is a branch jump: the path crossed or grazed a singularity.
BRANCH_JUMP_RAD = 0.5


class TrajectoryError(ValueError):
    """A trajectory cannot be followed: unreachable, singular, or malformed.

    Attributes
    ----------
    t_s : float or None
        The (first) time at which it fails, s; None for a malformed input.
    reason : str
        What fails (``"unreachable"``, ``"singular"``, ``"branch jump"``,
        ``"joint rates"``, ``"tracking lost"``, ``"input"``).
    detail : str
        The human explanation (also the message).
    base : str or None
        Which base the failure refers to (``"planned"``, ``"actual"``).
    """

    def __init__(self, detail: str, *, t_s: float | None = None, reason: str = "input", base: str | None = None):
        self.t_s = None if t_s is None else float(t_s)
        self.reason = reason
        self.detail = detail
        self.base = base
        where = f" from the {base} base" if base else ""
        when = f" at t = {self.t_s:.3f} s" if self.t_s is not None else ""
        msg = f"trajectory {reason}{where}{when}: {detail}" if reason != "input" else detail
        super().__init__(msg)


# --------------------------------------------------------------------------- #
# Samples and trajectories
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class TrajectorySamples:
    """A trajectory evaluated at K times, in the planned frame.

    Attributes
    ----------
    t : (K,) float, s
    p : (K, 3) float, mm
        Desired tool origin ``p_bd(t)`` in the planned frame.
    R : (K, 3, 3) float
        Desired tool orientation ``R_bd(t)`` in the planned frame.
    v : (K, 3) float, mm/s
        ``d p_bd / dt``, planned frame.
    w : (K, 3) float, rad/s
        Desired angular velocity ``omega_bd``, planned frame.
    q : (K, n) float, rad, or None
        The planned joint angles ``theta_bd(t)`` where the trajectory was
        planned in joint space (:class:`JointTrajectory`), else None.
    """

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    v: np.ndarray
    w: np.ndarray
    q: np.ndarray | None = None

    @property
    def T(self) -> np.ndarray:
        """(K, 4, 4) ``T_planned_desired``: the desired tool pose in the planned frame."""
        return make_T(self.R, self.p)

    @property
    def quat(self) -> np.ndarray:
        """(K, 4) desired orientation as ``[w, x, y, z]`` (w >= 0)."""
        return R_to_quat(self.R)


class Trajectory:
    """A desired tool trajectory on ``[0, duration]`` s in the planned frame.

    Subclasses implement :meth:`sample`; times outside ``[0, duration]`` are
    clamped (the trajectory holds its end poses, at zero velocity).
    """

    duration: float

    def sample(self, t: np.ndarray) -> TrajectorySamples:  # pragma: no cover - abstract
        """Evaluate at times ``t`` ((K,) s); returns :class:`TrajectorySamples`."""
        raise NotImplementedError

    def times(self, dt: float, t_end: float | None = None) -> np.ndarray:
        """``0, dt, 2 dt, ...`` up to ``t_end`` (default ``duration``) inclusive, s."""
        t_end = self.duration if t_end is None else float(t_end)
        n = int(math.floor(t_end / dt + 1e-9))
        t = np.arange(n + 1) * dt
        if t_end - t[-1] > 1e-9 * max(1.0, t_end):
            t = np.append(t, t_end)
        return t


def _orientation_field(R_planned_tool) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """A function ``t -> (R (K, 3, 3), omega (K, 3))`` from a constant (3, 3) rotation
    or such a function itself."""
    if callable(R_planned_tool):
        return R_planned_tool
    R0 = np.asarray(R_planned_tool, dtype=float)
    if R0.shape != (3, 3) or not np.allclose(R0.T @ R0, np.eye(3), atol=1e-6) or np.linalg.det(R0) < 0:
        raise TrajectoryError(f"R_planned_tool must be a (3, 3) rotation matrix, got {R0.tolist()}")

    def const(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K = len(t)
        return np.broadcast_to(R0, (K, 3, 3)).copy(), np.zeros((K, 3))

    return const


@dataclass(frozen=True, eq=False)
class CircleTrajectory(Trajectory):
    """The paper's circle in the xz-plane of the planned frame (section 6).

    ``p_bd(t) = centre + [r sin(w t + phase), 0, r cos(w t + phase)]``.

    Parameters
    ----------
    centre : (3,) float, mm
        Circle centre in the planned frame.
    radius : float, mm
        ``r_o`` (the paper: 75 mm).
    omega : float, rad/s
        ``omega_o`` (the paper: pi/5 rad/s, one turn in 10 s).
    R_planned_tool : (3, 3) float or callable
        Constant tool orientation in the planned frame, or a function
        ``t (K,) -> (R (K, 3, 3), omega (K, 3) rad/s, planned frame)`` giving it.
    duration : float, s
        Length of the trajectory; default one turn, ``2 pi / omega``.
    phase : float, rad
        Angle at t = 0 (0: the top of the circle, ``centre + [0, 0, r]``).
    """

    centre: np.ndarray = field(default_factory=lambda: DEFAULT_CIRCLE_CENTRE.copy())
    radius: float = CIRCLE_RADIUS_MM
    omega: float = CIRCLE_OMEGA_RAD_S
    R_planned_tool: object = field(default_factory=lambda: DEFAULT_R_PLANNED_TOOL.copy())
    duration: float = None  # type: ignore[assignment]
    phase: float = 0.0

    def __post_init__(self) -> None:
        c = np.asarray(self.centre, dtype=float).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise TrajectoryError(f"circle centre must be 3 finite numbers (mm), got {self.centre!r}")
        object.__setattr__(self, "centre", c)
        if not (self.radius > 0 and math.isfinite(self.radius)):
            raise TrajectoryError(f"circle radius must be positive, got {self.radius!r} mm")
        if not (self.omega != 0 and math.isfinite(self.omega)):
            raise TrajectoryError(f"circle angular velocity must be non-zero, got {self.omega!r} rad/s")
        if self.duration is None:
            object.__setattr__(self, "duration", 2.0 * math.pi / abs(self.omega))
        if not (self.duration > 0):
            raise TrajectoryError(f"trajectory duration must be positive, got {self.duration!r} s")
        object.__setattr__(self, "_orient", _orientation_field(self.R_planned_tool))

    def sample(self, t: np.ndarray) -> TrajectorySamples:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tc = np.clip(t, 0.0, self.duration)
        moving = (t >= 0.0) & (t <= self.duration)
        a = self.omega * tc + self.phase
        r, w = self.radius, self.omega
        p = self.centre + np.stack([r * np.sin(a), np.zeros_like(a), r * np.cos(a)], axis=1)
        v = np.stack([r * w * np.cos(a), np.zeros_like(a), -r * w * np.sin(a)], axis=1) * moving[:, None]
        R, om = self._orient(tc)  # type: ignore[attr-defined]
        return TrajectorySamples(t, p, np.asarray(R, float), v, np.asarray(om, float) * moving[:, None])


def default_circle(centre: np.ndarray | None = None, **kwargs) -> CircleTrajectory:
    """The paper's circle (r = 75 mm, w = pi/5 rad/s, one turn) at the default centre.

    Parameters
    ----------
    centre : (3,) float, mm, optional
        Default :data:`DEFAULT_CIRCLE_CENTRE` ``[270, 0, 180]``.
    **kwargs
        Passed to :class:`CircleTrajectory` (``radius``, ``omega``,
        ``R_planned_tool``, ``duration``, ``phase``).
    """
    return CircleTrajectory(centre=DEFAULT_CIRCLE_CENTRE if centre is None else centre, **kwargs)


def _check_times(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float).reshape(-1)
    if t.size < 2:
        raise TrajectoryError(f"a sampled trajectory needs at least 2 rows, got {t.size}")
    if not np.all(np.isfinite(t)):
        raise TrajectoryError("trajectory times must be finite")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise TrajectoryError(f"trajectory times must increase strictly; row {bad[0] + 2} has t = {t[bad[0] + 1]} "
                              f"after t = {t[bad[0]]}")
    return t - t[0]


@dataclass(frozen=True, eq=False)
class CartesianTrajectory(Trajectory):
    """Sampled tool poses in the planned frame, interpolated by cubic splines.

    Parameters
    ----------
    t : (K,) float, s
        Strictly increasing sample times; shifted so that the first is 0.
    p : (K, 3) float, mm
        Tool origin in the planned frame.
    quat : (K, 4) float, optional
        Tool orientation ``[w, x, y, z]`` in the planned frame (normalised;
        signs made continuous); interpolated by a rotation spline (continuous
        angular velocity). Without it the orientation is ``R_planned_tool``.
    R_planned_tool : (3, 3) float
        Constant orientation used when ``quat`` is None.
    """

    t: np.ndarray
    p: np.ndarray
    quat: np.ndarray | None = None
    R_planned_tool: np.ndarray = field(default_factory=lambda: DEFAULT_R_PLANNED_TOOL.copy())

    def __post_init__(self) -> None:
        from scipy.interpolate import CubicSpline
        from scipy.spatial.transform import Rotation, RotationSpline

        t = _check_times(self.t)
        p = np.asarray(self.p, dtype=float)
        if p.shape != (len(t), 3) or not np.all(np.isfinite(p)):
            raise TrajectoryError(f"positions must be a finite ({len(t)}, 3) array in mm, got shape {p.shape}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "duration", float(t[-1]))
        object.__setattr__(self, "_ps", CubicSpline(t, p, axis=0))
        if self.quat is not None:
            q = np.asarray(self.quat, dtype=float)
            if q.shape != (len(t), 4) or not np.all(np.isfinite(q)):
                raise TrajectoryError(f"quaternions must be a finite ({len(t)}, 4) array [w, x, y, z], got {q.shape}")
            n = np.linalg.norm(q, axis=1)
            if np.any(n < 1e-9):
                raise TrajectoryError(f"quaternion of row {int(np.argmin(n)) + 1} is zero")
            q = q / n[:, None]
            for k in range(1, len(q)):  # continuous signs
                if q[k] @ q[k - 1] < 0:
                    q[k] = -q[k]
            object.__setattr__(self, "quat", q)
            rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])
            object.__setattr__(self, "_rs", RotationSpline(t, rot) if len(t) >= 2 else None)
            object.__setattr__(self, "_orient", None)
        else:
            object.__setattr__(self, "_orient", _orientation_field(self.R_planned_tool))

    def sample(self, t: np.ndarray) -> TrajectorySamples:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tc = np.clip(t, 0.0, self.duration)
        moving = ((t >= 0.0) & (t <= self.duration))[:, None]
        p = self._ps(tc)  # type: ignore[attr-defined]
        v = self._ps(tc, 1) * moving  # type: ignore[attr-defined]
        if self._orient is None:  # type: ignore[attr-defined]
            R = self._rs(tc).as_matrix()  # type: ignore[attr-defined]
            w_body = self._rs(tc, 1)  # type: ignore[attr-defined]
            w = np.einsum("kij,kj->ki", R, w_body) * moving  # scipy gives body rates; planned frame here
        else:
            R, w = self._orient(tc)  # type: ignore[attr-defined]
            w = np.asarray(w, float) * moving
        return TrajectorySamples(t, p, np.asarray(R, float), v, w)


@dataclass(frozen=True, eq=False)
class JointTrajectory(Trajectory):
    """Joint angles planned at the planned base, ``theta_bd(t)`` (eqs 18-19).

    The Cartesian trajectory is ``T_planned_tool(t) = T_planned_base @ fk(theta_bd(t))``
    (eq 18) with velocity ``J(theta_bd) theta_bd_dot`` (eq 19), the joint
    angles interpolated by a cubic spline.

    Parameters
    ----------
    robot : SerialRobot
    t : (K,) float, s
        Strictly increasing; shifted so that the first is 0.
    q : (K, n) float, rad
    T_planned_base : (4, 4) float, optional
        Where the arm stood during planning (default identity: the planned base).
    """

    robot: SerialRobot
    t: np.ndarray
    q: np.ndarray
    T_planned_base: np.ndarray | None = None

    def __post_init__(self) -> None:
        from scipy.interpolate import CubicSpline

        t = _check_times(self.t)
        q = np.asarray(self.q, dtype=float)
        n = self.robot.n_joints
        if q.shape != (len(t), n) or not np.all(np.isfinite(q)):
            raise TrajectoryError(f"joint angles must be a finite ({len(t)}, {n}) array in rad, got shape {q.shape}")
        q = np.unwrap(q, axis=0)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "duration", float(t[-1]))
        object.__setattr__(self, "_qs", CubicSpline(t, q, axis=0))
        T0 = np.eye(4) if self.T_planned_base is None else np.asarray(self.T_planned_base, float)
        object.__setattr__(self, "T_planned_base", T0)

    def sample(self, t: np.ndarray) -> TrajectorySamples:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tc = np.clip(t, 0.0, self.duration)
        moving = ((t >= 0.0) & (t <= self.duration))[:, None]
        Q = self._qs(tc)  # type: ignore[attr-defined]
        Qd = self._qs(tc, 1) * moving  # type: ignore[attr-defined]
        T0 = self.T_planned_base
        T_base_tool, J = self.robot.fk_jacobian_batch(Q)
        T = T0 @ T_base_tool  # eq 18
        V = (J @ Qd[..., None])[..., 0]  # eq 19, base frame
        v = V[:, :3] @ T0[:3, :3].T
        w = V[:, 3:] @ T0[:3, :3].T
        return TrajectorySamples(t, T[:, :3, 3].copy(), T[:, :3, :3].copy(), v, w, q=Q)


# --------------------------------------------------------------------------- #
# CSV
# --------------------------------------------------------------------------- #
_T_NAMES = {"t", "time", "t_s", "time_s"}
_P_NAMES = (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"))
_Q_NAMES = (("qw", "quat_w", "w"), ("qx", "quat_x"), ("qy", "quat_y"), ("qz", "quat_z"))


def _find(header: list[str], names) -> int | None:
    for i, h in enumerate(header):
        if h in names:
            return i
    return None


def load_trajectory_csv(
    path: str | Path,
    robot: SerialRobot | None = None,
    *,
    R_planned_tool: np.ndarray = DEFAULT_R_PLANNED_TOOL,
) -> Trajectory:
    """Read a user trajectory from a CSV file.

    Two layouts, told apart by the header (or, without one, by the number of
    columns); lines starting with ``#`` are comments:

    * Cartesian, planned frame: ``t, x, y, z`` (s, mm), optionally followed by
      a quaternion ``qw, qx, qy, qz``; without it the orientation is
      ``R_planned_tool``. Headerless: 4 or 8 columns.
    * Joint space, planned at the planned base: ``t, q1, ..., qn`` (s, rad),
      turned into Cartesian by forward kinematics (eq 18). Headerless:
      ``1 + n`` columns (``n = robot.n_joints``, 7 for a 6R arm).

    Parameters
    ----------
    path : str or Path
    robot : SerialRobot, optional
        Needed for joint-space files (default the Zebra-Zero-like preset).
    R_planned_tool : (3, 3) float
        Orientation of a Cartesian trajectory without quaternions.

    Returns
    -------
    CartesianTrajectory or JointTrajectory

    Raises
    ------
    TrajectoryError
        The file is missing or malformed (the message names the row).
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"trajectory file {path} does not exist")
    rows: list[list[str]] = []
    with open(path, newline="") as fh:
        for line in csv.reader(fh):
            if not line or not "".join(line).strip() or line[0].lstrip().startswith("#"):
                continue
            rows.append([c.strip() for c in line])
    if not rows:
        raise TrajectoryError(f"trajectory file {path} has no rows")
    header = None
    try:
        float(rows[0][0])
    except ValueError:
        header = [h.lower() for h in rows[0]]
        rows = rows[1:]
    lens = sorted({len(r) for r in rows})
    if len(lens) > 1:
        raise TrajectoryError(f"{path}: rows have different numbers of columns {lens}")
    for i, r in enumerate(rows):
        for c in r:
            try:
                float(c)
            except ValueError:
                row = i + 1 + (header is not None)
                raise TrajectoryError(f"{path}: row {row}: {c!r} is not a number") from None
    data = np.array([[float(c) for c in r] for r in rows], dtype=float).reshape(len(rows), -1)
    if len(data) < 2:
        raise TrajectoryError(f"{path}: a trajectory needs at least 2 rows of numbers")
    if robot is None:
        robot = zebra_zero_like()
    n = robot.n_joints
    ncol = data.shape[1]
    if header is not None:
        it = _find(header, _T_NAMES)
        if it is None:
            raise TrajectoryError(f"{path}: the header has no time column (t or time): {header}")
        ip = [_find(header, names) for names in _P_NAMES]
        if all(i is not None for i in ip):
            iq = [_find(header, names) for names in _Q_NAMES]
            quat = data[:, iq] if all(i is not None for i in iq) else None
            if quat is None and any(i is not None for i in iq):
                raise TrajectoryError(f"{path}: a quaternion needs all of qw, qx, qy, qz; header {header}")
            return CartesianTrajectory(data[:, it], data[:, ip], quat, R_planned_tool)
        ij = [_find(header, (f"q{j + 1}", f"theta{j + 1}", f"j{j + 1}", f"q{j + 1}_rad")) for j in range(n)]
        if all(i is not None for i in ij):
            return JointTrajectory(robot, data[:, it], data[:, ij])
        raise TrajectoryError(f"{path}: header {header} has neither x, y, z nor q1..q{n} columns")
    if ncol == 4:
        return CartesianTrajectory(data[:, 0], data[:, 1:4], None, R_planned_tool)
    if ncol == 8:
        return CartesianTrajectory(data[:, 0], data[:, 1:4], data[:, 4:8], R_planned_tool)
    if ncol == 1 + n:
        return JointTrajectory(robot, data[:, 0], data[:, 1:])
    raise TrajectoryError(f"{path}: {ncol} columns; expected t,x,y,z (4), t,x,y,z,qw,qx,qy,qz (8) "
                          f"or t,q1..q{n} ({1 + n}), or a header naming them")


def write_trajectory_csv(path: str | Path, samples: TrajectorySamples, *, joints: bool = False) -> Path:
    """Write samples as a CSV readable by :func:`load_trajectory_csv`.

    Parameters
    ----------
    path : str or Path
    samples : TrajectorySamples
    joints : bool
        Write ``t, q1..qn`` (needs ``samples.q``) instead of ``t, x, y, z, qw, qx, qy, qz``.
    """
    path = Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        if joints:
            if samples.q is None:
                raise ValueError("these samples carry no joint angles")
            w.writerow(["t"] + [f"q{j + 1}" for j in range(samples.q.shape[1])])
            for k in range(len(samples.t)):
                w.writerow([repr(float(samples.t[k]))] + [repr(float(x)) for x in samples.q[k]])
        else:
            w.writerow(["t", "x", "y", "z", "qw", "qx", "qy", "qz"])
            Q = samples.quat
            for k in range(len(samples.t)):
                w.writerow([repr(float(x)) for x in (samples.t[k], *samples.p[k], *Q[k])])
    return path


# --------------------------------------------------------------------------- #
# Conditioning, singularities, reachability
# --------------------------------------------------------------------------- #
def _scale_length(robot: SerialRobot) -> float:
    """Length (mm) that makes the angular Jacobian rows comparable to the linear ones."""
    return max(0.5 * robot.reach_mm, 1.0)


def conditioning(robot: SerialRobot, J: np.ndarray) -> tuple[float, np.ndarray]:
    """Conditioning of a Jacobian and its weakest joint direction.

    The angular rows (when present) are scaled by half the arm's reach so
    that mm and rad balance; the conditioning is ``sigma_min / sigma_max``
    of that matrix (1: isotropic, 0: singular).

    Parameters
    ----------
    robot : SerialRobot
    J : (6, n) or (3, n) float
        Geometric Jacobian (or its position rows).

    Returns
    -------
    cond : float
    v_min : (n,) float
        Right singular vector of the smallest singular value: the joint
        motion the arm cannot turn into tool motion at a singularity.
    """
    Js = np.array(J, dtype=float)
    if Js.shape[0] == 6:
        Js[3:] *= _scale_length(robot)
    _, s, Vt = np.linalg.svd(Js)
    k = min(Js.shape) - 1
    return float(s[k] / s[0]) if s[0] > 0 else 0.0, Vt[k]


def singularity_kind(v_min: np.ndarray) -> str:
    """Name the singularity from the null joint motion of a 6R arm with a spherical wrist.

    Parameters
    ----------
    v_min : (n,) float
        From :func:`conditioning`.

    Returns
    -------
    str
        ``"wrist (joints 4 and 6 aligned)"``, ``"elbow (arm stretched or folded)"``,
        ``"shoulder (wrist centre on the joint-1 axis)"`` or ``"rank-deficient Jacobian"``.
    """
    v = np.abs(np.asarray(v_min, float))
    if len(v) != 6:
        return "rank-deficient Jacobian"
    share = v**2 / max(float(v @ v), 1e-300)
    if share[3] + share[5] > 0.8 and share[4] < 0.2:
        return "wrist (joints 4 and 6 aligned)"
    if share[0] > 0.3:
        return "shoulder (wrist centre on the joint-1 axis)"
    if share[1] + share[2] > 0.5:
        return "elbow (arm stretched or folded)"
    return "rank-deficient Jacobian"


#: Joint configurations (rad) at which :func:`default_seed` compares a robot's
#: kinematics with the Zebra-Zero-like arm's.
_RECOGNITION_Q = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.3, -0.7, 1.1, 0.4, -0.9, 0.2],
                           [-1.2, 0.5, -0.4, 2.0, 0.8, -1.5]])


def default_seed(robot: SerialRobot) -> np.ndarray | None:
    """A preferred IK start for ``robot``: :data:`ZEBRA_ELBOW_UP_SEED` for the
    Zebra-Zero-like arm, else None.

    The arm is recognised by its kinematics, whatever describes it (DH rows or
    a URDF): the flange pose ``T_base_link0^-1 fk(q) T_flange_tool^-1`` equals
    the Zebra-Zero-like arm's at a few configurations, to 1e-6 mm / rad.
    """
    if robot.n_joints != 6 or not np.all(robot.revolute):
        return None
    z = zebra_zero_like()
    T = invert_T(robot.T_base_link0) @ robot.fk_batch(_RECOGNITION_Q) @ invert_T(robot.T_flange_tool)
    if np.allclose(T, z.fk_batch(_RECOGNITION_Q), rtol=0, atol=1e-6):
        return ZEBRA_ELBOW_UP_SEED.copy()
    return None


@dataclass(frozen=True)
class PathCheck:
    """Outcome of :func:`check_reachable`.

    Attributes
    ----------
    t : (K,) float, s
    q : (K, n) float, rad
        IK solution at each sample (continuous along the path), in the base
        the check was made from.
    cond : (K,) float
        Jacobian conditioning at each sample (see :func:`conditioning`).
    min_cond : float
    t_min_cond : float, s
    """

    t: np.ndarray
    q: np.ndarray
    cond: np.ndarray
    min_cond: float
    t_min_cond: float


def check_reachable(
    robot: SerialRobot,
    traj: Trajectory | TrajectorySamples,
    T_planned_base: np.ndarray | Callable[[np.ndarray], np.ndarray] | None = None,
    *,
    dt: float = 0.05,
    t_end: float | None = None,
    q0: np.ndarray | None = None,
    base: str = "actual",
    position_only: bool = False,
    singular_cond: float = SINGULAR_COND,
    tol_mm: float = 1e-6,
) -> PathCheck:
    """Follow a trajectory with IK from a base pose; raise where it cannot be followed.

    Each sample's IK starts from the previous solution (the first from
    ``q0``, else :func:`default_seed`), so the arm keeps one branch. A
    sample fails when the IK cannot reach it (``"unreachable"``), when the
    Jacobian conditioning falls below ``singular_cond`` or the sign of
    ``det J`` flips between samples (``"singular"``, the crossing located by
    bisection to 1 ms), or when the solution jumps by more than
    :data:`BRANCH_JUMP_RAD` between samples (``"branch jump"``).

    Parameters
    ----------
    robot : SerialRobot
    traj : Trajectory or TrajectorySamples
        Desired tool poses in the planned frame.
    T_planned_base : (4, 4) float, or callable ``t (K,) -> (K, 4, 4)``, optional
        Pose of the base the arm stands on, in the planned frame (identity:
        the planned base; ``T_planned_actual``: the actual base). A callable
        gives a moving calibration frame (``T_c(t)`` of the velocity-space scheme).
    dt : float, s
        Sample spacing when ``traj`` is a Trajectory.
    t_end : float, s, optional
        Last sample time when ``traj`` is a Trajectory (default its duration).
    q0 : (n,) float, rad, optional
        Start of the first IK.
    base : str
        Label for messages (``"planned"`` or ``"actual"``).
    position_only : bool
        Check the tool position only (position replanning, eqs 20-23).
    singular_cond : float
        Conditioning threshold.
    tol_mm : float
        IK position tolerance, mm.

    Returns
    -------
    PathCheck

    Raises
    ------
    TrajectoryError
        With ``t_s`` and ``reason``.
    """
    S = traj.sample(traj.times(dt, t_end)) if isinstance(traj, Trajectory) else traj
    K = len(S.t)
    if callable(T_planned_base):
        TB = np.asarray(T_planned_base(S.t), float)
    else:
        TB = np.broadcast_to(np.eye(4) if T_planned_base is None else np.asarray(T_planned_base, float), (K, 4, 4))
    T_des = S.T
    q_prev = q0 if q0 is not None else default_seed(robot)
    n = robot.n_joints
    Q = np.empty((K, n))
    C = np.empty(K)
    dets = np.empty(K)
    rows = slice(0, 3) if position_only else slice(0, 6)

    def target(k_T_base, T_w):
        return invert_T(k_T_base) @ T_w

    def solve(T_b, q_start):
        if position_only:
            return ik_position(robot, T_b[:3, 3], q_start, tol_mm=tol_mm)
        return ik(robot, T_b, q_start, tol_mm=tol_mm, tol_rad=1e-8)

    for k in range(K):
        T_b = target(TB[k], T_des[k])
        try:
            r = solve(T_b, q_prev)
        except IKError as exc:
            dist = float(np.linalg.norm(T_b[:3, 3] - robot.T_base_link0[:3, 3]))
            raise TrajectoryError(
                f"the tool pose at p_{base} = {np.round(T_b[:3, 3], 1).tolist()} mm ({dist:.0f} mm from the "
                f"arm's first joint; reach {robot.reach_mm:.0f} mm) is out of reach: IK stayed "
                f"{exc.result.position_error_mm:.3g} mm / {exc.result.orientation_error_rad:.3g} rad away",
                t_s=S.t[k], reason="unreachable", base=base,
            ) from None
        q = r.q
        if k > 0:
            q = Q[k - 1] + wrap_angles(q - Q[k - 1])  # keep the path continuous (no 2 pi jumps)
            jump = float(np.linalg.norm(q - Q[k - 1]))
            if jump > BRANCH_JUMP_RAD:
                raise TrajectoryError(
                    f"the IK solution jumps by {jump:.2f} rad between t = {S.t[k - 1]:.3f} s and {S.t[k]:.3f} s: "
                    "the path passes a singularity or leaves the branch it started on",
                    t_s=S.t[k], reason="branch jump", base=base,
                )
        Q[k] = q
        _, J = robot.fk_jacobian(q)
        Jr = J[rows]
        C[k], vmin = conditioning(robot, Jr)
        dets[k] = np.linalg.det(Jr) if Jr.shape[0] == Jr.shape[1] else 1.0
        if C[k] < singular_cond:
            raise TrajectoryError(
                f"{singularity_kind(vmin)} singularity: Jacobian conditioning {C[k]:.2e} "
                f"(threshold {singular_cond:.1e}) at q = {np.round(q, 3).tolist()} rad",
                t_s=S.t[k], reason="singular", base=base,
            )
        if k > 0 and dets[k] * dets[k - 1] < 0:
            t_s = _bisect_sign_change(robot, traj if isinstance(traj, Trajectory) else None, T_planned_base,
                                      S.t[k - 1], S.t[k], Q[k - 1], rows, solve, target)
            raise TrajectoryError(
                f"{singularity_kind(vmin)} singularity: det J changes sign between t = {S.t[k - 1]:.3f} s "
                f"and {S.t[k]:.3f} s (the path crosses a singular configuration)",
                t_s=t_s, reason="singular", base=base,
            )
        q_prev = q
    i = int(np.argmin(C))
    return PathCheck(S.t, Q, C, float(C[i]), float(S.t[i]))


def _bisect_sign_change(robot, traj, T_planned_base, t0, t1, q0, rows, solve, target) -> float:
    """Locate the sign change of ``det J`` between ``t0`` and ``t1`` to 1 ms (or return the midpoint)."""
    if traj is None:
        return 0.5 * (t0 + t1)

    def det_at(t, q_start):
        S = traj.sample(np.array([t]))
        TB = T_planned_base(np.array([t]))[0] if callable(T_planned_base) else (
            np.eye(4) if T_planned_base is None else np.asarray(T_planned_base, float))
        r = solve(target(TB, S.T[0]), q_start)
        _, J = robot.fk_jacobian(r.q)
        return float(np.linalg.det(J[rows])), r.q

    d0, q_a = det_at(t0, q0)
    a, b = t0, t1
    while b - a > 1e-3:
        m = 0.5 * (a + b)
        dm, q_m = det_at(m, q_a)
        if dm * d0 > 0:
            a, q_a = m, q_m
        else:
            b = m
    return 0.5 * (a + b)
