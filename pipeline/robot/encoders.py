"""Stage 3 (encoders): tool points with covariances from the joint readings.

:func:`measure_encoder_points` is the stage: forward kinematics of every
frame's joints and the covariance ``J Sigma_q J^T``, as an
:class:`EncoderPoints` record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EncoderPoints", "encoder_points", "measure_encoder_points"]


def encoder_points(robot, Q: np.ndarray, joint_std: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool points in the base frame from joint readings, with ``J Sigma_q J^T``.

    Parameters
    ----------
    robot : pipeline.robot.kinematics.SerialRobot
        A DH or URDF robot (the robot interface); a URDF robot takes its
        joints in chain order.
    Q : (N, n) float, rad (mm for a URDF robot's prismatic joints)
    joint_std : float or (n,) float, rad (mm for prismatic joints)

    Returns
    -------
    p_base : (N, 3) float, mm
    cov_base : (N, 3, 3) float, mm²
    """
    return robot.fk_points_covariance(np.atleast_2d(np.asarray(Q, dtype=float)), joint_std)


@dataclass(frozen=True, eq=False)
class EncoderPoints:
    """The record of the encoder-points stage: one entry a frame with joint readings.

    Attributes
    ----------
    frames : (N,) int
        Frame indices (manifest ``frames[]``), in manifest order.
    joints : (N, n) float, rad
        The readings the points came from.
    joint_std : (n,) float, rad
        One-sigma of each joint's reading.
    p_base : (N, 3) float, mm, base frame
        Tool points by forward kinematics.
    cov_base : (N, 3, 3) float, mm²
    robot : DHRobot or URDFRobot
    """

    frames: np.ndarray
    joints: np.ndarray
    joint_std: np.ndarray
    p_base: np.ndarray
    cov_base: np.ndarray
    robot: object

    sensor = "encoders"

    def __len__(self) -> int:
        return len(self.frames)

    def by_frame(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """``{frame: (p_base (3,), cov_base (3, 3))}``."""
        return {int(i): (self.p_base[k], self.cov_base[k]) for k, i in enumerate(self.frames)}


def measure_encoder_points(robot, ds, *, joint_std: float | np.ndarray) -> EncoderPoints:
    """Tool points of every frame that has joint readings.

    Parameters
    ----------
    robot : DHRobot or URDFRobot
        :func:`pipeline.robot.robot_from_dataset`.
    ds : pipeline.io.dataset.Dataset
    joint_std : float or (n,) float, rad
        Floored at 1e-7 rad.

    Returns
    -------
    EncoderPoints
    """
    frames = [f for f in ds.frames if f.joints is not None]
    n = robot.n_joints
    s_q = np.broadcast_to(np.maximum(np.asarray(joint_std, float), 1e-7), (n,)).copy()
    if not frames:
        return EncoderPoints(np.zeros(0, int), np.zeros((0, n)), s_q, np.zeros((0, 3)), np.zeros((0, 3, 3)), robot)
    Q = np.array([f.joints for f in frames], dtype=float)
    p, C = encoder_points(robot, Q, s_q)
    return EncoderPoints(np.array([f.index for f in frames], dtype=int), Q, s_q, p, C, robot)
