"""Serial arms described by a URDF file: forward kinematics and geometric Jacobians.

The dataset format lets the robot be given as ``robot.urdf`` (a URDF file
inside the dataset folder) and ``robot.tip`` (the link at the target centre)
instead of DH rows. :class:`URDFRobot` is the counterpart of
:class:`pipeline.robot.kinematics.DHRobot` for such a robot, with the same
conventions (see ``docs/conventions.md``):

* **The chain.** The links and joints from the URDF's root link down to
  ``tip``. Fixed joints are folded into constant transforms; the actuated
  joints (``revolute``, ``continuous``, ``prismatic``) are the robot's joints.
  Other joint types (``floating``, ``planar``) and ``<mimic>`` joints on the
  chain are refused; joints off the chain (a gripper's fingers, sensors) are
  ignored, whatever their type.
* **Joint order.** The actuated joints in the order met along the chain,
  root side first. A manifest's ``frames[].joints`` give one value a joint in
  that order (see :attr:`URDFRobot.joint_names`).
* **Frames.** ``base -> root -> ... -> tip -> tool``::

      T_base_tool = T_base_link0 @ T_root_tip(q) @ T_flange_tool

  ``T_base_link0`` is the pose of the URDF root link in the base frame (the
  manifest's ``robot.T_base_link0``, default identity); ``T_flange_tool`` the
  pose of the target centre in the ``tip`` link's frame (the manifest's
  ``robot.T_flange_tool``, default identity). ``T_root_tip(q)`` composes each
  joint's ``origin`` (URDF: ``xyz`` then ``rpy`` = ``Rz(y) Ry(p) Rx(r)``) and
  its motion about / along its ``axis`` (URDF default ``1 0 0``; normalised).
* **Units.** URDF files hold lengths in metres (the URDF standard, ROS REP
  103); basecal works in millimetres, so every URDF length (origins, prismatic
  limits) is multiplied by ``urdf_unit_mm`` (default 1000). Joint values are
  rad for revolute and continuous joints and **mm** for prismatic ones (as
  everywhere in basecal; ``noise.joint_std`` of a prismatic joint is then mm).
* **Jacobians** are geometric, of the tool frame in the base frame, rows
  ``[v; omega]``: for a revolute joint with axis ``z_j`` through ``o_j`` (base
  coordinates) the column is ``[z_j x (p - o_j); z_j]``; for a prismatic one
  ``[z_j; 0]``.
* **Limits.** The URDF's ``<limit lower upper>`` are recorded
  (:attr:`URDFRobot.joint_limits`); the kinematics do not enforce them (the
  inverse kinematics keeps its solutions inside the finite ones).

:class:`URDFRobot` is a :class:`pipeline.robot.kinematics.SerialRobot`: the
same ``fk``, ``fk_batch``, ``fk_points``, ``jacobian``, ``jacobian_batch``,
``position_jacobian_batch``, ``fk_jacobian`` as a DH arm, so the encoders,
the inverse kinematics, the replanning and the accuracy sweeps take either.
yourdfpy parses the file (imported only when a URDF is loaded; no meshes are
loaded and no scene graph is built); the kinematics are plain numpy,
vectorised over configurations.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cameras.transforms import check_rigid, exp_so3
from pipeline.io.dataset import DatasetError
from pipeline.robot.kinematics import SerialRobot, _frozen_array

__all__ = [
    "URDFError",
    "URDFJoint",
    "URDFRobot",
    "ACTUATED_TYPES",
    "load_urdf_robot",
]

#: Joint types that move (one value a joint in ``frames[].joints``).
ACTUATED_TYPES = ("revolute", "continuous", "prismatic")
#: Millimetres per URDF length unit (URDF lengths are metres).
URDF_UNIT_MM = 1000.0
#: An axis shorter than this (before normalising) is refused.
_MIN_AXIS_NORM = 1e-9


class URDFError(ValueError):
    """A URDF robot cannot be built; the message names the file and what is wrong.

    Attributes
    ----------
    file : str
        The URDF file (as given).
    field : str
        The manifest field the problem belongs to: ``"robot.urdf"`` (the
        file), ``"robot.tip"`` (the tip link) or ``"frames"`` (joint counts).
    reason : str
        What is wrong, without the file name.
    """

    def __init__(self, file: str, reason: str, field: str = "robot.urdf") -> None:
        self.file = str(file)
        self.reason = reason
        self.field = field
        super().__init__(f"URDF file {self.file!r}: {reason}")


@dataclass(frozen=True, eq=False)
class URDFJoint:
    """One actuated joint of the chain, with the fixed transform before it.

    Attributes
    ----------
    name : str
    type : {"revolute", "continuous", "prismatic"}
    parent, child : str
        The URDF links it joins.
    T_prev_joint : (4, 4) float, mm
        Pose of this joint's frame (at zero motion) in the frame of the previous
        actuated joint's child link (the root link for the first joint): the
        joint's ``origin`` with every fixed joint in between folded in.
    axis : (3,) float
        Unit axis in the joint's frame.
    limits : (2,) float
        ``[lower, upper]`` from the URDF (rad, or mm for prismatic);
        ``-inf`` / ``inf`` where absent (always for continuous joints).
    """

    name: str
    type: str
    parent: str
    child: str
    T_prev_joint: np.ndarray
    axis: np.ndarray
    limits: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_prev_joint", _frozen_array(self.T_prev_joint))
        object.__setattr__(self, "axis", _frozen_array(self.axis))
        object.__setattr__(self, "limits", _frozen_array(self.limits))

    @property
    def revolute(self) -> bool:
        """True for revolute and continuous joints (rotation), False for prismatic."""
        return self.type != "prismatic"


@dataclass(frozen=True, eq=False)
class URDFRobot(SerialRobot):
    """A serial arm from a URDF file, root link to ``tip`` (see the module doc); a :class:`SerialRobot`.

    Build it with :func:`load_urdf_robot` or :meth:`from_dataset`.

    Attributes
    ----------
    name : str
        A label (the manifest's ``robot.name``, else the URDF's robot name).
    path : str
        The URDF file it was loaded from.
    root, tip : str
        First and last link of the chain.
    joints : tuple of URDFJoint, length n
        The actuated joints in chain order (root side first).
    T_tip_after : (4, 4) float, mm
        Fixed transform from the last actuated joint's child link to ``tip``.
    T_base_link0 : (4, 4) float, mm
        Pose of the root link in the base frame.
    T_flange_tool : (4, 4) float, mm
        Pose of the tool (target centre) in the ``tip`` link's frame.
    links : tuple of str
        The chain's links, root to tip.
    urdf_unit_mm : float
        Millimetres per URDF length unit used when loading.
    """

    name: str
    path: str
    root: str
    tip: str
    joints: tuple
    T_tip_after: np.ndarray
    T_base_link0: np.ndarray
    T_flange_tool: np.ndarray
    links: tuple = ()
    urdf_unit_mm: float = URDF_UNIT_MM

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise URDFError(self.path, f"no actuated joint between root link {self.root!r} and tip {self.tip!r}",
                            "robot.tip")
        object.__setattr__(self, "links", tuple(self.links))
        object.__setattr__(self, "T_tip_after", _frozen_array(check_rigid(self.T_tip_after, "T_tip_after")))
        object.__setattr__(self, "T_base_link0", _frozen_array(check_rigid(self.T_base_link0, "T_base_link0")))
        object.__setattr__(self, "T_flange_tool", _frozen_array(check_rigid(self.T_flange_tool, "T_flange_tool")))
        # precomputed stacks for the batched kinematics
        object.__setattr__(self, "_pre", np.stack([j.T_prev_joint for j in self.joints]))
        object.__setattr__(self, "_axes", np.stack([j.axis for j in self.joints]))
        object.__setattr__(self, "_revolute_flags", tuple(j.revolute for j in self.joints))

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    # -- description --------------------------------------------------------- #
    @property
    def n_joints(self) -> int:
        """Number of actuated joints n."""
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the actuated joints, in the order of ``frames[].joints``."""
        return tuple(j.name for j in self.joints)

    @property
    def joint_types(self) -> tuple[str, ...]:
        return tuple(j.type for j in self.joints)

    @property
    def joint_limits(self) -> np.ndarray:
        """(n, 2) float: ``[lower, upper]`` per joint (rad or mm), ``±inf`` where the URDF gives none."""
        return np.array([j.limits for j in self.joints])

    @property
    def reach_mm(self) -> float:
        """Upper bound on the distance from the root link's origin to the tool origin, mm.

        The sum of every fixed offset along the chain (joint origins,
        ``T_tip_after``, ``T_flange_tool``) and of the prismatic joints' largest
        finite travel; for a URDF made from DH rows it equals the DH robot's.
        """
        fixed = sum(float(np.linalg.norm(j.T_prev_joint[:3, 3])) for j in self.joints)
        fixed += float(np.linalg.norm(self.T_tip_after[:3, 3])) + float(np.linalg.norm(self.T_flange_tool[:3, 3]))
        travel = sum(float(np.max(np.abs(j.limits[np.isfinite(j.limits)]), initial=0.0))
                     for j in self.joints if not j.revolute)
        return fixed + travel

    @classmethod
    def from_dataset(cls, ds, *, urdf_unit_mm: float = URDF_UNIT_MM) -> "URDFRobot":
        """The robot of a loaded :class:`pipeline.io.dataset.Dataset` whose robot is a URDF.

        ``robot.urdf`` is read relative to the dataset folder, ``robot.tip``,
        ``robot.T_base_link0`` and ``robot.T_flange_tool`` from the manifest;
        the joint count must match the frames' ``joints``.

        Raises
        ------
        pipeline.io.dataset.DatasetError
            (a ValueError) naming the URDF file (relative to the folder), the
            field (``robot.urdf``, ``robot.tip`` or ``frames[i].joints``) and
            what is wrong; also when the robot has no ``urdf``.
        """
        spec = ds.robot
        if spec.urdf is None:
            raise DatasetError("dataset.json", "the robot has no URDF file", field="robot.urdf")
        rel = spec.urdf
        try:
            robot = load_urdf_robot(
                Path(ds.root) / rel,
                spec.tip,
                T_base_link0=spec.T_base_link0,
                T_flange_tool=spec.T_flange_tool,
                name=spec.name,
                urdf_unit_mm=urdf_unit_mm,
            )
        except URDFError as e:
            raise DatasetError(rel, e.reason, field=e.field) from None
        for f in ds.frames:
            if f.joints is not None and len(f.joints) != robot.n_joints:
                raise DatasetError(
                    rel,
                    f"the chain from {robot.root!r} to {robot.tip!r} has {robot.n_joints} actuated joints "
                    f"({', '.join(robot.joint_names)}) but frames[{f.index}].joints gives {len(f.joints)} values",
                    frame=f.index,
                    field=f"frames[{f.index}].joints",
                )
        return robot

    # -- kinematics (the SerialRobot interface) ------------------------------------ #
    def _motion(self, i: int, q: np.ndarray) -> np.ndarray:
        """(M, 4, 4) motion of joint i by q (M,): rotation about / translation along its axis."""
        a = self._axes[i]
        M = np.zeros(q.shape + (4, 4))
        M[:, 3, 3] = 1.0
        if self._revolute_flags[i]:
            M[:, :3, :3] = exp_so3(q[:, None] * a)
        else:
            M[:, 0, 0] = M[:, 1, 1] = M[:, 2, 2] = 1.0
            M[:, :3, 3] = q[:, None] * a
        return M

    def _chain(self, Q: np.ndarray) -> tuple[np.ndarray, list, list]:
        """``T_base_tool`` (M, 4, 4) and each joint's axis and origin (base frame) as components."""
        M = Q.shape[0]
        T = np.broadcast_to(self.T_base_link0, (M, 4, 4))
        zs, os_ = [], []
        for i in range(self.n_joints):
            T = T @ self._pre[i]  # the joint's frame before its motion
            z = T[:, :3, :3] @ self._axes[i]
            zs.append([z[:, 0], z[:, 1], z[:, 2]])
            os_.append([T[:, 0, 3], T[:, 1, 3], T[:, 2, 3]])
            T = T @ self._motion(i, Q[:, i])
        return T @ (self.T_tip_after @ self.T_flange_tool), zs, os_


# --------------------------------------------------------------------------- #
# Loading
# --------------------------------------------------------------------------- #
def _parse(path: str):
    """The yourdfpy model of a URDF file (no meshes, no scene graph)."""
    try:
        xml_root = ET.parse(path).getroot()  # strict: yourdfpy would silently "recover" a broken file
    except ET.ParseError as e:
        raise URDFError(path, f"is not valid XML ({e})") from None
    except OSError as e:
        raise URDFError(path, f"cannot be read ({e.strerror or e})") from None
    if xml_root.tag != "robot":
        raise URDFError(path, f"root element is <{xml_root.tag}>, expected <robot>")
    for k, el in enumerate(xml_root.findall("joint")):
        label = f"joint {el.get('name')!r}" if el.get("name") else f"<joint> number {k + 1}"
        if not el.get("name"):
            raise URDFError(path, f"{label} has no name attribute")
        for tag in ("parent", "child"):
            sub = el.find(tag)
            if sub is None or not sub.get("link"):
                raise URDFError(path, f"{label} has no <{tag} link=...>")
    import yourdfpy  # here, so that DH-only runs do not import it

    try:
        model = yourdfpy.URDF.load(
            path,
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        )
    except Exception as e:  # yourdfpy raises whatever the malformed element triggers
        raise URDFError(path, f"cannot be parsed as URDF ({type(e).__name__}: {e})") from None
    return model.robot


def load_urdf_robot(
    path: str | os.PathLike,
    tip: str,
    T_base_link0=None,
    T_flange_tool=None,
    *,
    name: str | None = None,
    urdf_unit_mm: float = URDF_UNIT_MM,
) -> URDFRobot:
    """Load the serial chain from a URDF file's root link to ``tip``.

    Parameters
    ----------
    path : path-like
        The URDF file.
    tip : str
        The link at the target centre (with ``T_flange_tool``).
    T_base_link0 : (4, 4) float, mm, optional
        Pose of the URDF root link in the base frame (default identity).
    T_flange_tool : (4, 4) float, mm, optional
        Pose of the tool in the ``tip`` link's frame (default identity).
    name : str, optional
        Label; default the URDF's ``<robot name>``.
    urdf_unit_mm : float
        Millimetres per URDF length unit (1000: the file is in metres).

    Returns
    -------
    URDFRobot

    Raises
    ------
    URDFError (a ValueError)
        Naming the file and what is wrong: missing or unreadable file, not XML
        or not URDF, ``tip`` not a link, a chain that does not reach ``tip``
        from the root (several root links, a link with two parents, a cycle),
        an unsupported joint type or a mimic joint on the chain, a zero axis,
        or no actuated joint on the chain.
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise URDFError(p, "no such file" if not os.path.exists(p) else "not a regular file")
    if not (np.isfinite(urdf_unit_mm) and urdf_unit_mm > 0):
        raise ValueError(f"urdf_unit_mm must be a positive number, got {urdf_unit_mm!r}")
    T_base_link0 = np.eye(4) if T_base_link0 is None else check_rigid(np.asarray(T_base_link0, float), "T_base_link0")
    T_flange_tool = np.eye(4) if T_flange_tool is None else check_rigid(np.asarray(T_flange_tool, float), "T_flange_tool")
    urdf = _parse(p)

    link_names = [lk.name for lk in urdf.links]
    links = set(link_names)
    if not isinstance(tip, str) or tip not in links:
        raise URDFError(p, f"tip {tip!r} is not a link of the URDF (links: {', '.join(link_names)})", "robot.tip")
    parent_joint: dict[str, object] = {}
    for j in urdf.joints:
        for role, ln in (("parent", j.parent), ("child", j.child)):
            if ln not in links:
                raise URDFError(p, f"joint {j.name!r}: its {role} link {ln!r} is not a link of the URDF")
        if j.child in parent_joint:
            raise URDFError(p, f"link {j.child!r} is the child of two joints ({parent_joint[j.child].name!r}, "
                               f"{j.name!r}): not a tree")
        parent_joint[j.child] = j
    roots = [ln for ln in link_names if ln not in parent_joint]
    if not roots:
        raise URDFError(p, "every link has a parent joint: the joints form a cycle, there is no root link")
    root = roots[0]

    # walk up from the tip
    chain = []
    seen = {tip}
    link = tip
    while link in parent_joint:
        j = parent_joint[link]
        chain.append(j)
        link = j.parent
        if link in seen:
            raise URDFError(p, f"the joints above link {tip!r} form a cycle through {link!r}")
        seen.add(link)
    if link != root:
        raise URDFError(
            p,
            f"tip {tip!r} is not reachable from the root link {root!r}: its chain starts at {link!r} "
            f"(the URDF has several root links: {', '.join(roots)})",
            "robot.tip",
        )
    chain.reverse()

    joints: list[URDFJoint] = []
    T_acc = np.eye(4)
    chain_links = [root] + [j.child for j in chain]
    for j in chain:
        T_origin = np.eye(4) if j.origin is None else np.array(j.origin, dtype=float)
        T_origin[:3, 3] *= urdf_unit_mm
        if j.type == "fixed":  # folded in (a mimic tag on it would move nothing)
            T_acc = T_acc @ T_origin
            continue
        if j.type not in ACTUATED_TYPES:
            raise URDFError(p, f"joint {j.name!r} on the chain to {tip!r} has type {j.type!r}; "
                               f"supported: {', '.join(ACTUATED_TYPES)} and fixed")
        if j.mimic is not None:
            raise URDFError(p, f"joint {j.name!r} on the chain to {tip!r} mimics joint {j.mimic.joint!r}: "
                               "mimic joints are not supported (give each joint its own reading)")
        axis = np.array([1.0, 0.0, 0.0] if j.axis is None else j.axis, dtype=float)
        nrm = float(np.linalg.norm(axis))
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or nrm < _MIN_AXIS_NORM:
            raise URDFError(p, f"joint {j.name!r}: axis {axis.tolist()} is not a usable direction")
        scale = urdf_unit_mm if j.type == "prismatic" else 1.0
        lo = hi = None
        if j.type != "continuous" and j.limit is not None:
            lo, hi = j.limit.lower, j.limit.upper
        limits = [-np.inf if lo is None else float(lo) * scale, np.inf if hi is None else float(hi) * scale]
        joints.append(URDFJoint(name=j.name, type=j.type, parent=j.parent, child=j.child,
                                T_prev_joint=T_acc @ T_origin, axis=axis / nrm, limits=limits))
        T_acc = np.eye(4)
    return URDFRobot(
        name=str(name) if name is not None else str(urdf.name or "robot"),
        path=p,
        root=root,
        tip=tip,
        joints=tuple(joints),
        T_tip_after=T_acc,
        T_base_link0=T_base_link0,
        T_flange_tool=T_flange_tool,
        links=tuple(chain_links),
        urdf_unit_mm=float(urdf_unit_mm),
    )
