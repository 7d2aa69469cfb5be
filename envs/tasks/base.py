"""Task interface and shared pieces for tasks and their scripted experts (one world each; the env
vmaps them).

A task subclasses `Task` and implements:
- `init(ctx, rng, layout, qpos0) -> (qpos [nq], goal f32 [GOAL_DIM], instr int32)`: initial
  state of the task's world (robot placed in front of the target fixture, fixture joints, objects);
  `goal` holds task parameters (target ids, expert timing) read back by `success` and the expert;
- `success(ctx, d, info) -> bool` on privileged state (RoboCasa's definition);
- `latch(ctx, d, info) -> bool` (default: keeps info["latch"]) for latched events (buttons);
- `instruction(instr) -> str`;
- `expert(ctx, d, info, rng) -> action f32 [12]` (privileged, stateless: phase from state).
"""
from __future__ import annotations

import abc

import jax
import jax.numpy as jp
from jax.scipy.spatial.transform import Rotation

from envs import appliances as ap
from envs import ik, robot
from envs import kitchen_mjcf as km
from envs.env import POS_SCALE, ROT_SCALE

GOAL_DIM = 8
# Gripper pointing down at base yaw 0: columns = ee axes in world; fingers open along world y.
DOWN = jp.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class Task(abc.ABC):
    """One task: its name, category, horizon [control steps], templates, init, success and expert."""

    name = ""
    category = ""
    horizon = 450
    templates: tuple = ("",)

    def instruction(self, instr: int) -> str:
        return self.templates[int(instr) % len(self.templates)]

    def latch(self, ctx, d, info):
        return info["latch"]

    @abc.abstractmethod
    def init(self, ctx, rng, layout, qpos0):
        """See the module docstring."""

    @abc.abstractmethod
    def success(self, ctx, d, info):
        """See the module docstring."""

    @abc.abstractmethod
    def expert(self, ctx, d, info, rng):
        """See the module docstring."""


def place_robot(ctx, qpos, x, y, yaw, torso=0.0, arm=robot.ARM_HOME):
    """Writes the robot's base pose (m, rad), torso (m) and arm joints (rad) into qpos."""
    ids = ctx.ids
    qpos = qpos.at[ids.base_q].set(jp.array([x, y, yaw, torso]))
    return qpos.at[ids.arm_q].set(jp.asarray(arm))


def set_free(qpos, adr, pos, yaw=0.0):
    """Sets a free joint at qpos[adr:adr+7] to position pos [3] and a yaw rotation (rad)."""
    quat = jp.array([jp.cos(yaw / 2), 0.0, 0.0, jp.sin(yaw / 2)])
    return qpos.at[adr:adr + 3].set(pos).at[adr + 3:adr + 7].set(quat)


def rz(yaw):
    c, s = jp.cos(yaw), jp.sin(yaw)
    return jp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def base_yaw(ctx, d):
    return d.qpos[ctx.ids.base_q[2]]


def finger_gap(ctx, d):
    """Finger opening (m): 0.08 fully open, ~0 closed on nothing."""
    q = d.qpos[ctx.ids.finger_q]
    return q[0] - q[1]


def ee_action(ctx, d, target_pos, target_mat, close, gain=0.7, rng=None, noise=0.0):
    """12-D arm-mode action moving the ee toward target_pos [3] (m, world) and orientation
    target_mat [3, 3]; close: bool gripper command; small Gaussian noise on the ee deltas."""
    pos, mat = ik.ee_pose(d, ctx.ids)
    rot_b = rz(base_yaw(ctx, d))
    dp = rot_b.T @ (target_pos - pos) * gain / POS_SCALE
    dr = rot_b.T @ Rotation.from_matrix(target_mat @ mat.T).as_rotvec() * gain / ROT_SCALE  # axis-angle (rad)
    if rng is not None:
        dp = dp + noise * jax.random.normal(rng, (3,))
    a = jp.zeros(12)
    a = a.at[5:8].set(jp.clip(dp, -1, 1)).at[8:11].set(jp.clip(dr, -1, 1))
    return a.at[11].set(jp.where(close, 1.0, 0.0))


def base_action(ctx, d, target_xy, target_yaw, gain=2.0):
    """12-D base-mode action driving the base toward target_xy [2] (m) and target_yaw (rad)."""
    ids = ctx.ids
    q = d.qpos[ids.base_q]
    yaw = q[2]
    err_w = target_xy - q[:2]
    c, s = jp.cos(yaw), jp.sin(yaw)
    err_b = jp.array([c * err_w[0] + s * err_w[1], -s * err_w[0] + c * err_w[1]])
    dyaw = jp.arctan2(jp.sin(target_yaw - yaw), jp.cos(target_yaw - yaw))
    a = jp.zeros(12)
    a = a.at[0:2].set(jp.clip(err_b * gain, -1, 1)).at[2].set(jp.clip(dyaw * gain / 1.5, -1, 1))
    return a.at[4].set(1.0)


def funnel(pos, handle, normal, depth, tol_side, tol_up):
    """Approach point for a handle: slides from `handle + depth * normal` (stand-off in front of it)
    to `handle` itself as the ee's lateral error shrinks, continuously (no target switching, so no
    limit cycles). pos, handle [3] (m, world); normal [3] unit, horizontal, pointing from the
    handle toward the approach side; tol_side / tol_up (m): lateral errors (horizontal
    perpendicular to normal / vertical) at which the stand-off is fully kept (half of them lets
    the ee all the way in)."""
    err = pos - handle
    up = jp.array([0.0, 0.0, 1.0])
    side = jp.cross(up, normal)
    s = jp.maximum(jp.abs(err @ side) / tol_side, jp.abs(err @ up) / tol_up)
    return handle + depth * jp.clip(2.0 * s - 1.0, 0.0, 1.0) * normal


def bar_grasp_action(ctx, d, handle, move_to, done, gain, rng, noise, bar_gap):
    """12-D arm action of the vertical-bar grasp (OpenDrawer, SlideDishwasherRack, OpenStandMixerHead): funnel onto
    the bar at `handle` [3] (m, world) from the front (-x) with open fingers straddling it, close once the bar is
    centred between the pads (x within 6 mm; while the fingers are closing, gap < 7 cm, a looser tolerance keeps
    the command: `bar_gap` = (min, max) finger gap (m) when closed on the bar is the grasp's hysteresis), then
    carry it to `move_to` [3] (m, world) while held; once `done`, release and back off."""
    pos, _ = ik.ee_pose(d, ctx.ids)
    mat = rz(base_yaw(ctx, d)) @ DOWN
    err = pos - handle
    gap = finger_gap(ctx, d)
    tight = (jp.abs(err[0]) < 0.006) & (jp.abs(err[1]) < 0.01) & (jp.abs(err[2]) < 0.025)
    loose = (jp.abs(err[0]) < 0.015) & (jp.abs(err[1]) < 0.02) & (jp.abs(err[2]) < 0.04)
    held = loose & (gap > bar_gap[0]) & (gap < bar_gap[1])
    approach = funnel(pos, handle, jp.array([-1.0, 0.0, 0.0]), 0.09, 0.024, 0.04)
    retreat = handle + jp.array([-0.15, 0.0, 0.05])
    target = jp.where(done, retreat, jp.where(held, move_to, approach))
    close = (~done) & (tight | (loose & (gap < 0.07) & (gap > bar_gap[0])))
    return ee_action(ctx, d, target, mat, close, gain, rng, noise)


def gripper_far(ctx, d, point, dist=0.25):
    """True when the ee site is farther than dist (m) from point [3]."""
    pos, _ = ik.ee_pose(d, ctx.ids)
    return jp.linalg.norm(pos - point) > dist


def uniform(rng, lo, hi, shape=()):
    return jax.random.uniform(rng, shape, minval=lo, maxval=hi)


def park_objects(ctx, qpos, layout, rng):
    """Puts the pick object and the mug on the prep counter (distractors), the blender's lid on its jar and the plate
    in its corner of the blender counter (`kitchen_mjcf.PLATE_PARK`)."""
    k = jax.random.split(rng, 4)
    py = layout["fixture_y"][km.COUNTER_FIXTURES.index("prep")]
    z = km.COUNTER_Z
    qpos = set_free(qpos, ctx.ids.obj_q, jp.array(
        [uniform(k[0], 0.72, 0.8), py + uniform(k[1], 0.05, 0.2), z + 0.05]))
    qpos = set_free(qpos, ctx.ids.mug_q, jp.array(
        [uniform(k[2], 0.75, 0.85), py + uniform(k[3], -0.25, -0.1), z + 0.05]))
    lid = jp.concatenate([layout["blender_xy"], jp.array([ap.LID_CLOSED_Z + 0.001])])
    qpos = set_free(qpos, ctx.ids.lid_q, lid)
    return set_free(qpos, ctx.ids.plate_q, jp.array([*km.PLATE_PARK, z + km.PLATE_HALF[2] + 0.001]))
