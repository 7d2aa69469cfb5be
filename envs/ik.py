"""Differential IK on the MJX Jacobian (one world; vmap for a batch).

The end-effector delta (world frame) becomes a joint-target delta by damped least squares with a
small null-space pull toward the home posture; the result is ADDED TO THE PREVIOUS CTRL TARGETS
(not to qpos), so that servo lag/gravity sag does not accumulate as drift.
"""
from __future__ import annotations

import jax.numpy as jp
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


def quat_to_mat(q):
    """Unit quaternion (w, x, y, z) -> rotation matrix [3, 3]."""
    w, x, y, z = q
    return jp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(r):
    """Rotation matrix [3, 3] -> unit quaternion (w, x, y, z), w >= 0 (branch-free, jit-safe)."""
    t = jp.trace(r)
    qs = jp.stack([
        jp.array([1 + t, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jp.array([r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0],
                  r[0, 2] + r[2, 0]]),
        jp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2],
                  r[1, 2] + r[2, 1]]),
        jp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1],
                  1 - r[0, 0] - r[1, 1] + r[2, 2]])])
    diag = jp.array([t, r[0, 0], r[1, 1], r[2, 2]])
    q = qs[jp.argmax(diag)]
    q = q / jp.linalg.norm(q)
    return q * jp.where(q[0] < 0, -1.0, 1.0)


def rot_log(r):
    """Rotation matrix -> axis-angle vector [3] (rad), stable near 0 and pi."""
    q = mat_to_quat(r)
    s = jp.linalg.norm(q[1:])
    ang = 2 * jp.arctan2(s, q[0])
    return jp.where(s > 1e-8, q[1:] / jp.maximum(s, 1e-8) * ang, 2 * q[1:])


def rot_exp(v):
    """Axis-angle [3] -> rotation matrix [3, 3]."""
    ang = jp.linalg.norm(v)
    axis = v / jp.maximum(ang, 1e-9)
    q = jp.concatenate([jp.cos(ang / 2)[None], jp.sin(ang / 2) * axis])
    return quat_to_mat(q)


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
