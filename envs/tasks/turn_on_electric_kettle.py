"""TurnOnElectricKettle (buttons): press the kettle's switch lever down.

Success (RoboCasa): the switch lever reached >= 0.95 of its range, where RoboCasa's lever latches "on".
Ours springs back up (0.35 rad travel, 2 cm at its tip), so the event is latched in info["latch"]. The
kettle stands on the side counter (`appliances.SIDE_Y`) at a random place; its lever sits on top of the
handle, pointing at the robot. Expert: closed gripper pointing down: above the lever's tip, down onto it,
push it to its stop, lift off.
goal: [0] expert gain, [1] push depth below the lever's press point (m).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import appliances as ap
from envs.tasks import base

PRESS_AT = 0.012           # contact point from the lever's tip, along it (m)
GAIN = (0.30, 0.45)        # expert ee gain range
NOISE = 0.02               # expert action noise scale
PUSH = 0.04                # press target below the lever's press point (m): past its stop
ALIGNED = 0.012            # xy error (m) below which the gripper goes down onto the lever


def switch_on(ctx, d):
    """The lever's travel, 0..1 of appliances.SWITCH_RANGE."""
    return d.qpos[ctx.ids.fix_q["kettle_switch"]] / ap.SWITCH_RANGE


def press_point(ctx, d):
    """World position [3] of the lever's top surface, PRESS_AT from its tip (m)."""
    b = ctx.ids.body["kettle_switch"]
    return d.xpos[b] + d.xmat[b] @ jp.array([PRESS_AT - ap.SWITCH_LEVER, 0.0, ap.SWITCH_THICK])


class TurnOnElectricKettle(base.Task):
    name = "TurnOnElectricKettle"
    category = "buttons"
    horizon = 450
    templates = ("Turn on the electric kettle.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        kx, ky = layout["kettle_xy"][0], layout["kettle_xy"][1]
        tip_x = kx + ap.SWITCH[0] - ap.SWITCH_LEVER   # lever tip at rest, about (m)
        qpos = base.place_robot(ctx, qpos0, tip_x - 0.68 + base.uniform(k[0], -0.04, 0.04),
                                ky + base.uniform(k[1], -0.08, 0.08), base.uniform(k[2], -0.06, 0.06),
                                torso=base.uniform(k[3], 0.10, 0.18))
        qpos = qpos.at[ctx.ids.fix_q["kettle_switch"]].set(base.uniform(k[4], 0.0, 0.1))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(PUSH)
        return qpos, goal, jp.int32(0)

    def latch(self, ctx, d, info):
        return info["latch"] | (switch_on(ctx, d) >= 0.95)

    def success(self, ctx, d, info):
        return info["latch"]

    def expert(self, ctx, d, info, rng):
        gain, depth = info["goal"][0], info["goal"][1]
        top = press_point(ctx, d)
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN
        above = top + jp.array([0.0, 0.0, 0.06])
        # Down once over the press point; keep pressing while within 2.5 cm of it in xy (no flicker).
        xy = jp.linalg.norm((pos - top)[:2])
        aligned = (xy < ALIGNED) | ((pos[2] < above[2] - 0.01) & (xy < 0.025))
        press = top - jp.array([0.0, 0.0, depth])
        lift = top + jp.array([-0.08, 0.0, 0.15])
        target = jp.where(info["latch"], lift, jp.where(aligned, press, above))
        return base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
