"""Trajectory replanning and kinematic control at a displaced base (paper sections 4 and 5), in one import.

The arm was planned at the ``planned`` base (the world frame during planning)
and stands at the ``actual`` base, ``T_planned_actual`` (the paper's
``T_bb1``) away. Given an estimate of that transform (``result.json`` of
``basecal run``) or the calibration grid itself, the modules of this package
make the tool follow the planned trajectory in the planned frame:

* :mod:`pipeline.replanning.trajectory`: the planned trajectories (the paper's
  circle, CSV files, joint space through eq 18) and the reachability /
  singularity check;
* :mod:`pipeline.replanning.control`: position replanning (section 4, eqs
  20-23, with a damped pseudo-inverse for the redundant 6R arm) and the
  full-pose kinematic control (section 5.3, eqs 38-42, and eq 44);
* :mod:`pipeline.replanning.velocity_space`: the continuous-Newton path solver
  (eqs 25-30) and on it the calibration in the velocity space (eqs 33-37),
  whose calibration frame ``T_planned_c(t)`` (the paper's ``T_c(t)``) feeds
  eq 44;
* :mod:`pipeline.replanning.simulation`: the 1 ms RK4 simulation of the arm at
  its *true* actual base following any of the schemes (``"none"``,
  ``"position"``, ``"pose"``, ``"velocity-space"``), the tracking error
  measured in the planned frame.

This module gathers their public names (what ``basecal replan``,
:mod:`synth.app.replan_cmd`, uses). Frames and units follow
``docs/conventions.md``: mm, rad, s; ``T_a_b`` maps frame b into frame a;
twists ``[v, omega]``; the glossary of the paper's symbols is in
``docs/replanning.md``. The robot is any
:class:`pipeline.robot.kinematics.SerialRobot` (DH or URDF).
"""

from __future__ import annotations

from pipeline.replanning import control, simulation, velocity_space
from pipeline.replanning.control import *  # noqa: F401,F403
from pipeline.replanning.simulation import *  # noqa: F401,F403
from pipeline.replanning.trajectory import TrajectoryError
from pipeline.replanning.velocity_space import *  # noqa: F401,F403

__all__ = ["TrajectoryError"] + list(control.__all__) + list(velocity_space.__all__) + list(simulation.__all__)
