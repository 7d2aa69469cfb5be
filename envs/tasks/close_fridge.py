"""CloseFridge (doors): push the fridge door shut.

Success (RoboCasa): every fridge door joint <= 0.005 open, normalised as |q| / (pi/2) (here one door, so
q <= 0.0079 rad). The fridge stands beyond the counter's -y end (`kitchen_mjcf.FRIDGE`); its door hinges
about z on the counter side and starts 0.5-1.1 rad open, its free edge toward the robot. Only the door's
vertical handle bar (`kitchen_mjcf.FRIDGE_BAR`, `RADIUS` from the hinge) collides with the fingers.

Expert: closed gripper pointing down, fingertips at `PUSH_Z`: to a point in front of the bar's outer face,
onto it, then along the door's arc `lead` ahead (the door stops at its joint limit), and back off along the
face's normal. The bar's arc is longer than the arm reaches from one place, so the robot starts at the
counter's end (`START`) and, once the door is below `MOVE_AT`, pulls the gripper back and drives to `NEAR`
(the base mode of the action), from where it pushes the rest of the way.
goal: [0] expert gain, [1] push lead along the arc (rad), [2:4] `NEAR`'s xy (m), [4] its yaw (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

RADIUS = km.FRIDGE[1][1] - km.FRIDGE[1][0] - 0.01 - km.FRIDGE_BAR_IN   # the bar's distance from the hinge (m)
PUSH_Z = 1.15       # fingertip height while pushing (m), within the bar (0.95-1.40)
SIDE = 0.016        # finger half thickness + 1 cm: stand-off of the ee from the face when touching (m)
GAIN = (0.30, 0.45)  # expert ee gain range
NOISE = 0.02        # expert action noise scale
LEAD = 0.1          # push target's lead along the arc (rad; 6 cm at the bar)
LATERAL = 0.03      # go onto the face once within this of the stand-off point (xy, m)
CLOSED = 0.005      # success: door open <= this (normalised)
START = ((-0.32, -0.28), (-1.45, -1.39), (-0.25, -0.15))   # robot start x, y, yaw ranges (m, rad)
NEAR = ((-0.36, -0.32), (-1.90, -1.84), (-0.45, -0.35))    # where the robot finishes the push (m, rad)
MOVE_AT = 0.55      # door angle (rad) below which the robot pushes from NEAR
RETRACT = 0.22      # gripper stand-off from the bar while the base drives (m)


def door_open(ctx, d):
    """Fridge door opening, |q| / (pi / 2)."""
    return jp.abs(d.qpos[ctx.ids.fix_q["fridge_door"]]) / (jp.pi / 2)


def face_point(ctx, d, angle, off, radius=RADIUS):
    """World point [3] `off` (m) in front of the door's outer face, `radius` from the hinge, with the door at
    `angle` (rad open), at PUSH_Z."""
    b = ctx.ids.body["fridge_door"]
    p = d.xpos[b] + base.rz(-angle) @ jp.array([-km.FRIDGE_DOOR[0] - off, -radius, 0.0])
    return p.at[2].set(PUSH_Z)


def bar_point(ctx, d, angle, off):
    """World point [3] `off` (m) in front of the handle bar's outer face with the door at `angle` (rad)."""
    return face_point(ctx, d, angle, km.FRIDGE_BAR[0] + off)


class CloseFridge(base.Task):
    name = "CloseFridge"
    category = "doors"
    horizon = 900
    templates = ("Close the fridge door.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 10)
        (x0, x1), (y0, y1), (w0, w1) = START
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], x0, x1), base.uniform(k[1], y0, y1),
                                base.uniform(k[2], w0, w1), torso=base.uniform(k[3], 0.04, 0.12))
        qpos = qpos.at[ctx.ids.fix_q["fridge_door"]].set(base.uniform(k[4], 0.5, 1.1))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        near = jp.array([base.uniform(k[7 + i], *NEAR[i]) for i in range(3)])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(LEAD).at[2:5].set(near)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        return door_open(ctx, d) <= CLOSED

    def expert(self, ctx, d, info, rng):
        gain, lead, near = info["goal"][0], info["goal"][1], info["goal"][2:5]
        q = d.qpos[ctx.ids.fix_q["fridge_door"]]
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN
        normal = base.rz(-q) @ jp.array([-1.0, 0.0, 0.0])   # the outer face's normal (horizontal)
        contact = bar_point(ctx, d, q, SIDE)
        standoff = bar_point(ctx, d, q, SIDE + 0.08)
        # Distance in front of the bar, and along the door from the push point.
        front = (pos - bar_point(ctx, d, q, 0.0)) @ normal
        along = jp.linalg.norm((pos - contact)[:2] - ((pos - contact)[:2] @ normal[:2]) * normal[:2])
        level = jp.abs(pos[2] - PUSH_Z) < 0.03
        on_face = (front < SIDE + 0.03) & (front > -0.02) & (along < LATERAL) & level
        push = bar_point(ctx, d, jp.maximum(q - lead, -0.05), SIDE - 0.01)
        target = jp.where(on_face, push, jp.where((along < LATERAL) & level, contact, standoff))
        # Slipped past the bar (the panel does not collide): up over the bar's top, then out to the stand-off.
        over = km.FRIDGE_BAR[3] + 0.10
        target = jp.where(front < -0.02, jp.where(pos[2] < over - 0.03, pos.at[2].set(over), standoff.at[2].set(over)),
                          target)
        done = door_open(ctx, d) <= CLOSED
        target = jp.where(done, bar_point(ctx, d, q, SIDE + 0.15) + jp.array([0.0, 0.0, 0.08]), target)
        arm = base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
        # Past MOVE_AT the rest of the arc is out of reach from START: pull back, then drive to NEAR.
        bq = d.qpos[ctx.ids.base_q]
        at_near = (jp.linalg.norm(bq[:2] - near[:2]) < 0.03) & (jp.abs(bq[2] - near[2]) < 0.05)
        move = (q < MOVE_AT) & ~at_near & ~done
        retract = bar_point(ctx, d, q, RETRACT)
        back = base.ee_action(ctx, d, retract, mat, jp.bool_(True), gain, rng, NOISE)
        drive = base.base_action(ctx, d, near[:2], near[2])
        pulled = front > RETRACT - 0.04
        return jp.where(move, jp.where(pulled, drive, back), arm)
