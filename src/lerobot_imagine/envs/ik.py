"""Damped-least-squares inverse kinematics for one PIPER arm's tool centre point.

The scripted experts plan in Cartesian space (tool position and yaw, gripper pointing
down) and turn each target into the six joint targets the simulator takes.  IK runs on a
scratch ``MjData`` so the simulation state is never touched.
"""

from __future__ import annotations

import mujoco
import numpy as np

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")


def tool_down_rotation(yaw: float) -> np.ndarray:
    """Tool frame pointing straight down; ``yaw`` turns it about the world z axis.

    Columns are the tool axes in world coordinates: x = (cos, sin, 0), z = -world z,
    y = z × x, which is also the direction along which the fingers open.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


class ArmIK:
    """IK of one arm's ``<side>_tcp`` site over its six hinge joints."""

    def __init__(self, model: mujoco.MjModel, side: str, damping: float = 1e-3):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site(f"{side}_tcp").id
        joints = [model.joint(f"{side}_{name}") for name in ARM_JOINTS]
        self.qpos_adr = np.array([j.qposadr[0] for j in joints])
        self.dof_adr = np.array([j.dofadr[0] for j in joints])
        self.lower = np.array([j.range[0] for j in joints])
        self.upper = np.array([j.range[1] for j in joints])
        self.damping = damping
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def tool_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: (position, rotation matrix) of the tool for joints ``q``."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(
        self,
        q_init: np.ndarray,
        pos: np.ndarray,
        rot: np.ndarray,
        iterations: int = 30,
        tolerance: float = 1e-4,
    ) -> np.ndarray:
        """Joint angles that put the tool at ``pos`` with orientation ``rot``.

        Starts from ``q_init`` (warm start), stays inside the joint ranges, and returns the
        best solution found after ``iterations`` damped Newton steps.
        """
        q = np.clip(np.asarray(q_init, dtype=float), self.lower, self.upper)
        error = np.zeros(6)
        for _ in range(iterations):
            cur_pos, cur_rot = self.tool_pose(q)
            error[:3] = pos - cur_pos
            # Orientation error as the rotation vector of rot · cur_rotᵀ.
            quat_err = np.zeros(4)
            mujoco.mju_mat2Quat(quat_err, (rot @ cur_rot.T).ravel())
            mujoco.mju_quat2Vel(error[3:], quat_err, 1.0)
            if np.linalg.norm(error[:3]) < tolerance and np.linalg.norm(error[3:]) < 10 * tolerance:
                break
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jac = np.vstack([self._jacp[:, self.dof_adr], self._jacr[:, self.dof_adr]])
            step = jac.T @ np.linalg.solve(jac @ jac.T + self.damping * np.eye(6), error)
            q = np.clip(q + step, self.lower, self.upper)
        return q
