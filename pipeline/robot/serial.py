"""The robot interface: :class:`SerialRobot`, what every arm basecal handles is.

A DH arm (:class:`pipeline.robot.kinematics.DHRobot`) or a URDF one
(:class:`pipeline.robot.urdf.URDFRobot`) is a :class:`SerialRobot`: one
interface that the encoders, the accuracy sweeps, the inverse kinematics
(:mod:`pipeline.robot.inverse`) and the replanning use without asking which
kind it is:

* ``fk(q)`` (4, 4), ``fk_batch(Q)`` (M, 4, 4): ``T_base_tool``;
* ``fk_points(Q)``: tool origins, (M, 3) or (3,);
* ``jacobian(q)`` (6, n), ``jacobian_batch(Q)`` (M, 6, n), ``position_jacobian(q)``,
  ``position_jacobian_batch(Q)`` (M, 3, n), and ``fk_jacobian(q)``,
  ``fk_jacobian_batch(Q)`` (pose and Jacobian in one pass), ``fk_points_covariance(Q, joint_std)``
  (tool origins and the joint noise propagated to them);
* ``n_joints``, ``joint_limits`` ((n, 2) or None), ``revolute`` ((n,) bool),
  ``reach_mm``, ``T_base_link0``, ``T_flange_tool``.

A subclass provides only its chain (:meth:`SerialRobot._chain`: the tool pose
and each joint's axis and a point on it); the rest is shared, here. Jacobians
are geometric, of the tool frame in the base frame, rows ordered ``[v; omega]``
(the paper's twist order, eq 43): ``v`` (mm/rad) the velocity of the tool
origin, ``omega`` (rad/rad) the angular velocity, both in base coordinates.

Part of :mod:`pipeline.robot.kinematics` until it was split by idea (which
re-exports :class:`SerialRobot`); :func:`_assemble` builds the (M, r, c)
arrays of the batched calls, for the DH chain too. Pure numpy; no file I/O.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SerialRobot"]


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
