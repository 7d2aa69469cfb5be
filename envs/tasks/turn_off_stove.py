"""TurnOffStove (knobs): turn the knob of the burner that is on back to off.

Success (RoboCasa): the chosen knob is off, i.e. not (0.35 <= |angle mod 2pi| <= 2pi - 0.35).
Init turns the chosen knob ON (|angle| in 0.6..1.5 rad, either direction) and leaves the other
three off (|angle| <= 0.1); the robot starts in front of the stove (not of the knob), so the
instruction says which burner. Each knob is a bar (6 x 1.2 x 2.6 cm) on a hinge about z.
Expert: hover above the knob with the gripper pointing down and its fingers across the bar (yaw =
knob angle), descend as the lateral and yaw errors shrink, close on the bar, twist the wrist back
toward 0 (`lead` rad ahead of the knob per step), release below 0.12 rad and lift.
goal: [0] expert gain, [1] chosen knob index (0..3, kitchen_mjcf.KNOB_NAMES order), [2] twist
lead (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp
import numpy as np

from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

GAIN = (0.35, 0.55)        # expert gain range (see open_drawer.GAIN)
NOISE = 0.02               # action noise std (action units)
BAR_GAP = (0.006, 0.020)   # finger gap (m) when closed on the 12 mm bar (0 = closed on nothing)
GRASP_Z = 0.014            # ee height above the knob base (bar is 0..0.026 m)
OFF_TOL = 0.35             # rad, RoboCasa's "off" band half-width
DONE_ANGLE = 0.12          # rad; the expert releases below this


def _knob_q(ctx):
    return jp.asarray(np.array([ctx.ids.fix_q[f"knob{i}"] for i in range(len(km.KNOB_Y))]))


def _knob_body(ctx):
    return jp.asarray(np.array([ctx.ids.body[f"knob{i}"] for i in range(len(km.KNOB_Y))]))


def knob_angle(ctx, d, k):
    """Angle (rad) of knob k (int32 scalar)."""
    return d.qpos[_knob_q(ctx)[k]]


def is_off(angle):
    """RoboCasa's off test: not (0.35 <= |angle mod 2pi| <= 2pi - 0.35)."""
    a = jp.abs(jp.mod(angle, 2 * jp.pi))
    return ~((a >= OFF_TOL) & (a <= 2 * jp.pi - OFF_TOL))


def _wrap(a):
    return jp.arctan2(jp.sin(a), jp.cos(a))


class TurnOffStove(base.Task):
    name = "TurnOffStove"
    category = "knobs"
    horizon = 750
    templates = tuple(f"Turn off the {n} burner of the stove." for n in km.KNOB_NAMES)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 9)
        sy = layout["fixture_y"][km.COUNTER_FIXTURES.index("stove")]
        knob = jax.random.randint(k[0], (), 0, len(km.KNOB_Y)).astype(jp.int32)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], -0.2, -0.12),
                                sy + base.uniform(k[2], -0.1, 0.1), base.uniform(k[3], -0.06, 0.06))
        others = base.uniform(k[4], -0.1, 0.1, (len(km.KNOB_Y),))
        sign = jp.where(jax.random.bernoulli(k[5]), 1.0, -1.0)
        angles = others.at[knob].set(sign * base.uniform(k[6], 0.6, 1.5))
        qpos = qpos.at[_knob_q(ctx)].set(angles)
        qpos = base.park_objects(ctx, qpos, layout, k[7])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[8], GAIN[0], GAIN[1]))
        goal = goal.at[1].set(knob.astype(jp.float32)).at[2].set(base.uniform(k[8], 0.3, 0.5))
        return qpos, goal, knob

    def _knob(self, info):
        return info["goal"][1].astype(jp.int32)

    def success(self, ctx, d, info):
        return is_off(knob_angle(ctx, d, self._knob(info)))

    def expert(self, ctx, d, info, rng):
        gain, lead = info["goal"][0], info["goal"][2]
        k = self._knob(info)
        th = knob_angle(ctx, d, k)
        c = d.xpos[_knob_body(ctx)[k]]
        pos, mat = ik.ee_pose(d, ctx.ids)
        grasp = c + jp.array([0.0, 0.0, GRASP_Z])
        err = pos - grasp
        lateral = jp.linalg.norm(err[:2])
        # gripper yaw about world z (0 = fingers across a knob at angle 0); the gripper and the
        # bar are both symmetric under a half turn, so compare modulo pi
        g_yaw = jp.arctan2(mat[1, 0], mat[0, 0]) - jp.arctan2(base.DOWN[1, 0], base.DOWN[0, 0])
        yaw_err = jp.abs(_wrap(2 * (g_yaw - th)) / 2)
        gap = base.finger_gap(ctx, d)
        tight = (lateral < 0.008) & (jp.abs(err[2]) < 0.008) & (yaw_err < 0.1)
        loose = (lateral < 0.02) & (jp.abs(err[2]) < 0.02) & (yaw_err < 0.25)
        held = loose & (gap > BAR_GAP[0]) & (gap < BAR_GAP[1])
        done = jp.abs(th) < DONE_ANGLE
        s = jp.maximum(lateral / 0.016, yaw_err / 0.2)
        approach = grasp + jp.array([0.0, 0.0, 0.08]) * jp.clip(2.0 * s - 1.0, 0.0, 1.0)
        lift = c + jp.array([0.0, 0.0, 0.12])
        target = jp.where(done, lift, approach)
        yaw = jp.where(held & ~done, th - jp.clip(th, -lead, lead), th)
        close = (~done) & (tight | (loose & (gap < 0.07) & (gap > BAR_GAP[0])))
        return base.ee_action(ctx, d, target, base.rz(yaw) @ base.DOWN, close, gain, rng, NOISE)
