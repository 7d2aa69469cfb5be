"""Differential IK on the MJX Jacobian (one world; vmap for a batch).

The end-effector delta (world frame) becomes a joint-target delta by damped least squares with a
small null-space pull toward the home posture; the result is ADDED TO THE PREVIOUS CTRL TARGETS
(not to qpos), so that servo lag/gravity sag does not accumulate as drift. Rotations (matrix <-> quaternion
<-> axis-angle) are ``jax.scipy.spatial.transform.Rotation``'s; :func:`wxyz_rotation` reads MuJoCo's quaternion order.
"""
from __future__ import annotations

import jax.numpy as jp
from jax.scipy.spatial.transform import Rotation
from mujoco import mjx

from envs import robot

DAMPING = 0.05       # DLS damping (m / rad)
NULL_GAIN = 0.02     # null-space pull toward ARM_HOME per control step
MAX_DQ = 0.25        # per-step joint-target change bound (rad)
WINDUP = 0.25        # ctrl targets stay within qpos +- WINDUP (rad)


def ee_pose(d, ids) -> tuple[jp.ndarray, jp.ndarray]:
    """End-effector site position [3] (m, world) and rotation matrix [3, 3] (columns = axes)."""
    sid = ids.site["ee"]
    return d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3)


def wxyz_rotation(q) -> Rotation:
    """MuJoCo's scalar-first unit quaternion(s) (w, x, y, z) [..., 4] as a ``Rotation``.

    ``jax.scipy.spatial.transform.Rotation`` stores scipy's scalar-last (x, y, z, w); back to MuJoCo's order:
    ``.as_quat(scalar_first=True)``. Traces under jit / vmap."""
    return Rotation.from_quat(jp.roll(jp.asarray(q), -1, axis=-1))


def arm_delta(m, d, ids, dpos, drot) -> jp.ndarray:
    """Joint-target delta [7] (rad) for an ee displacement dpos [3] (m) and rotation drot [3]
    (axis-angle, rad), both in the world frame."""
    pos, _ = ee_pose(d, ids)
    jacp, jacr = mjx.jac(m, d, pos, ids.body["gripper"])
    jac = jp.concatenate([jacp[ids.arm_v].T, jacr[ids.arm_v].T], 0)  # [6, 7]
    err = jp.concatenate([dpos, drot])
    jjt = jac @ jac.T + DAMPING ** 2 * jp.eye(6)
    dq = jac.T @ jp.linalg.solve(jjt, err)
    pinv = jac.T @ jp.linalg.solve(jjt, jp.eye(6))
    null = jp.eye(7) - pinv @ jac
    q = d.qpos[ids.arm_q]
    dq = dq + null @ (NULL_GAIN * (jp.asarray(robot.ARM_HOME) - q))
    return jp.clip(dq, -MAX_DQ, MAX_DQ)


def apply(prev_ctrl, dq, q, arm_range) -> jp.ndarray:
    """New arm targets: previous ctrl + dq, kept within joint limits and anti-windup bounds."""
    c = jp.clip(prev_ctrl + dq, q - WINDUP, q + WINDUP)
    return jp.clip(c, arm_range[:, 0], arm_range[:, 1])
