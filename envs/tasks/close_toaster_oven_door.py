"""CloseToasterOvenDoor (doors): push the toaster oven's door shut.

Success (RoboCasa): the door joint <= 0.005 of its range (`appliances.TO_RANGE`, 1.0 rad). The toaster oven stands
on the counter run `appliances.TOASTER_Y` at a random place (`appliances.TOASTER_XY`); its door hinges about y at
the front face's bottom and starts 0.90-1.00 open (RoboCasa's start for closing a door), tipped down toward the
robot. Only the door's horizontal handle bar (16 mm square, near its top edge) collides with the fingers.

Expert (CloseFridge's push, in the vertical plane): closed gripper pointing down, the ee level with the handle: to a
stand-off 10 cm in front of the bar (-x), onto its front face once level with it within LEVEL, then along the door's
arc `lead` ahead of the door's angle (the door stops at its joint limit), pressing DEPTH past the bar and rising no
faster than LEVEL above it; once shut, back off and up.
goal: [0] expert gain, [1] push lead along the arc (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import appliances as ap
from envs import ik
from envs.tasks import base

GAIN = (0.30, 0.45)  # expert ee gain range
NOISE = 0.02        # expert action noise scale
LEAD = 0.2          # push target's lead along the arc (rad; 3 cm at the bar)
DEPTH = 0.03        # ... and how far past the contact point the target presses (m)
SIDE = 0.016        # finger half thickness (x) + 1 cm: stand-off of the ee from the bar's face when touching (m)
LATERAL = 0.03      # go onto the bar once within this of the contact point along y (m) ...
LEVEL = 0.012       # ... and this in height: coming in higher, the fingers land on top of the bar and press it down
CLOSED = 0.005      # success: door open <= this (normalised)
START = ((-0.66, -0.58), (-0.06, 0.06), (-0.06, 0.06), (0.0, 0.08))   # robot x (from the bar), y (from the bar),
                                                                      # yaw, torso ranges (m, rad)
HALF = 0.008        # the bar's half size (m)


def door_open(ctx, d):
    """The door's opening, 0 (shut) .. 1 (on its stop) of appliances.TO_RANGE."""
    return d.qpos[ctx.ids.fix_q["to_door"]] / ap.TO_RANGE


def bar_offset(angle):
    """The handle bar's centre from the hinge [3] (m, world axes) with the door at `angle` (rad open): opening turns
    the door about -y."""
    lx, lz = -ap.TO_DOOR[0] - ap.TO_HANDLE[0], ap.TO_HANDLE[2]   # the bar in the door frame (m)
    c, s = jp.cos(angle), jp.sin(angle)
    return jp.array([lx * c - lz * s, 0.0, lx * s + lz * c])


def bar_point(ctx, d, angle, off=0.0):
    """World point [3] (m) `off` in front (-x, horizontally) of the handle bar's centre with the door at `angle`
    (rad open). The door body's origin is the hinge."""
    p = d.xpos[ctx.ids.body["to_door"]] + bar_offset(angle)
    return p - jp.array([off, 0.0, 0.0])


class CloseToasterOvenDoor(base.Task):
    name = "CloseToasterOvenDoor"
    category = "doors"
    horizon = 450
    templates = ("Close the toaster oven door.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        (x0, x1), (y0, y1), (w0, w1), (t0, t1) = START
        start = base.uniform(k[4], 0.90, 1.0) * ap.TO_RANGE
        bar_x = layout["toaster_xy"][0] - ap.OVEN[0] + bar_offset(start)[0]
        qpos = base.place_robot(ctx, qpos0, bar_x + base.uniform(k[0], x0, x1),
                                layout["toaster_xy"][1] + ap.TO_DOOR_Y + base.uniform(k[1], y0, y1),
                                base.uniform(k[2], w0, w1), torso=base.uniform(k[3], t0, t1))
        qpos = qpos.at[ctx.ids.fix_q["to_door"]].set(start)
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(LEAD)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        return door_open(ctx, d) <= CLOSED

    def expert(self, ctx, d, info, rng):
        gain, lead = info["goal"][0], info["goal"][1]
        q = d.qpos[ctx.ids.fix_q["to_door"]]
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN
        bar = bar_point(ctx, d, q)
        contact = bar_point(ctx, d, q, HALF + SIDE)
        standoff = bar_point(ctx, d, q, HALF + SIDE + 0.08)
        err = pos - contact
        front = bar[0] - pos[0]                      # ee in front of the bar's centre (m)
        lined = (jp.abs(err[2]) < LEVEL) & (jp.abs(err[1]) < LATERAL)
        on_bar = lined & (front < HALF + SIDE + 0.02) & (front > 0.0)
        push = bar_point(ctx, d, jp.maximum(q - lead, -0.05), HALF + SIDE - DEPTH)
        push = push.at[2].set(jp.minimum(push[2], bar[2] + LEVEL))   # up no faster than the fingers keep the bar
        target = jp.where(on_bar, push, jp.where(lined & (front > 0.0), contact, standoff))
        # Behind the bar (slipped past it or started there): back out below it, to the stand-off.
        target = jp.where(front <= 0.0, standoff.at[2].set(jp.minimum(pos[2], bar[2] - 0.03)), target)
        done = self.success(ctx, d, info)
        target = jp.where(done, bar_point(ctx, d, q, 0.15) + jp.array([0.0, 0.0, 0.06]), target)
        return base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
