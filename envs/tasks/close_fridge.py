"""CloseFridge (doors): push the fridge door shut.

Success (RoboCasa): every fridge door joint <= 0.005 open, normalised as |q| / (pi/2) (here one door, so
q <= 0.0079 rad). The fridge stands beyond the counter's -y end (`kitchen_mjcf.FRIDGE`); its door hinges
about z on the counter side and starts 0.5-1.1 rad open, its free edge toward the robot. The door panel
collides with the fingers. Expert: closed gripper pointing down, fingertips at `PUSH_Z`: to a point in
front of the door's outer face `RADIUS` from the hinge, onto the face, then along the door's arc past the
closed pose (the door stops at its joint limit), and back off along the face's normal.
goal: [0] expert gain, [1] push lead along the arc (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

RADIUS = 0.25       # push point's distance from the hinge, along the door (m)
PUSH_Z = 1.0        # fingertip height while pushing (m)
SIDE = 0.016        # finger half thickness + 1 cm: stand-off of the ee from the face when touching (m)
GAIN = (0.30, 0.45)  # expert ee gain range
NOISE = 0.02        # expert action noise scale
LATERAL = 0.03      # go onto the face once within this of the stand-off point (xy, m)
CLOSED = 0.005      # success: door open <= this (normalised)


def door_open(ctx, d):
    """Fridge door opening, |q| / (pi / 2)."""
    return jp.abs(d.qpos[ctx.ids.fix_q["fridge_door"]]) / (jp.pi / 2)


def face_point(ctx, d, angle, off):
    """World point [3] `off` (m) in front of the door's outer face, RADIUS from the hinge, with the door at
    `angle` (rad open), at PUSH_Z."""
    b = ctx.ids.body["fridge_door"]
    p = d.xpos[b] + base.rz(-angle) @ jp.array([-km.FRIDGE_DOOR[0] - off, -RADIUS, 0.0])
    return p.at[2].set(PUSH_Z)


class CloseFridge(base.Task):
    name = "CloseFridge"
    category = "doors"
    horizon = 900
    templates = ("Close the fridge door.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], -0.32, -0.28), base.uniform(k[1], -1.45, -1.39),
                                base.uniform(k[2], -0.25, -0.15), torso=base.uniform(k[3], 0.04, 0.12))
        qpos = qpos.at[ctx.ids.fix_q["fridge_door"]].set(base.uniform(k[4], 0.5, 1.1))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(0.2)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        return door_open(ctx, d) <= CLOSED

    def expert(self, ctx, d, info, rng):
        gain, lead = info["goal"][0], info["goal"][1]
        q = d.qpos[ctx.ids.fix_q["fridge_door"]]
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN
        normal = base.rz(-q) @ jp.array([-1.0, 0.0, 0.0])   # the outer face's normal (horizontal)
        contact = face_point(ctx, d, q, SIDE)
        standoff = face_point(ctx, d, q, SIDE + 0.08)
        # Distance in front of the face, and along it from the push point.
        front = (pos - face_point(ctx, d, q, 0.0)) @ normal
        along = jp.linalg.norm((pos - contact)[:2] - ((pos - contact)[:2] @ normal[:2]) * normal[:2])
        on_face = (front < SIDE + 0.03) & (along < LATERAL) & (jp.abs(pos[2] - PUSH_Z) < 0.03)
        push = face_point(ctx, d, jp.maximum(q - lead, -0.05), SIDE - 0.01)
        near = (along < LATERAL) & (jp.abs(pos[2] - PUSH_Z) < 0.03)
        target = jp.where(on_face, push, jp.where(near, contact, standoff))
        done = door_open(ctx, d) <= CLOSED
        target = jp.where(done, face_point(ctx, d, q, SIDE + 0.15) + jp.array([0.0, 0.0, 0.08]), target)
        return base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
