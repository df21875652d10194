"""The robot subsystem: kinematic models (standard DH, URDF) and the one way to
build a dataset's robot.

:func:`robot_from_dataset` is what ``basecal run``, ``replan`` and ``report``
(and the diagnosis) use, so a dataset that one of them accepts, all accept.
"""

from __future__ import annotations

from pipeline.robot.kinematics import DHRobot, DHRow
from pipeline.robot.urdf import URDFRobot

__all__ = ["robot_from_dataset", "DHRobot", "URDFRobot"]


def robot_from_dataset(ds) -> DHRobot | URDFRobot:
    """The robot a loaded dataset describes.

    Parameters
    ----------
    ds : pipeline.io.dataset.Dataset
        Loaded and validated; its ``robot`` has DH rows (``robot.dh``, which win
        when both are given) or a URDF file with a tip link.

    Returns
    -------
    DHRobot or URDFRobot
        Built from the validated rows (mm, rad) and the manifest's
        ``T_base_link0`` / ``T_flange_tool``; a URDF from its file inside the
        dataset folder.

    Raises
    ------
    pipeline.io.dataset.DatasetError
        Naming the file and field (``robot.urdf``, ``robot.tip``,
        ``frames[i].joints``) when the URDF cannot be used.
    """
    spec = ds.robot
    if spec.dh is None:
        return URDFRobot.from_dataset(ds)
    return DHRobot(
        name=spec.name or "robot",
        rows=tuple(DHRow(*map(float, row)) for row in spec.dh_table),
        T_base_link0=spec.T_base_link0,
        T_flange_tool=spec.T_flange_tool,
    )
