"""TurnOnSinkFaucet (levers): swing the faucet lever on.

Success (RoboCasa): faucet handle joint in (0.40, pi) rad. The lever points at the robot and
turns about z; positive angles swing its tip toward -y. Expert: closed gripper pointing down
goes to the +y side of the lever near its tip, then pushes it along the arc to ~0.8 rad and lifts.
goal: [0] expert gain, [1] final angle (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

PIVOT_LOCAL = jp.array([0.92, 0.17, 0.955 - km.COUNTER_Z])  # in the sink body frame (m)
RADIUS = 0.12        # contact radius on the lever (m)
SIDE = 0.028         # lever half width + finger half width (m)
GAIN = (0.30, 0.45)  # expert ee gain range (higher gains ring: each delta lands on servo targets that lag)
NOISE = 0.02         # expert action noise scale
ON_ANGLE = 0.40      # success: the lever past this angle (rad), below pi (RoboCasa)
LATERAL = 0.03       # descend onto the lever once within this of the contact point (xy, m); the arm
                     # ends ~2.5 cm short of it when the robot stands furthest back


def lever_angle(ctx, d):
    return d.qpos[ctx.ids.fix_q["faucet_handle"]]


class TurnOnSinkFaucet(base.Task):
    name = "TurnOnSinkFaucet"
    category = "levers"
    horizon = 600
    templates = ("Turn on the sink faucet.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 6)
        sy = layout["fixture_y"][km.COUNTER_FIXTURES.index("sink")]
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], 0.0, 0.06),
                                sy + 0.12 + base.uniform(k[1], -0.08, 0.08),
                                base.uniform(k[2], -0.06, 0.06))
        qpos = qpos.at[ctx.ids.fix_q["faucet_handle"]].set(base.uniform(k[3], 0.0, 0.15))
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[5], *GAIN)).at[1].set(0.85)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        a = lever_angle(ctx, d)
        return (a > ON_ANGLE) & (a < jp.pi)

    def expert(self, ctx, d, info, rng):
        gain, final = info["goal"][0], info["goal"][1]
        pivot = d.xpos[ctx.ids.body["sink"]] + PIVOT_LOCAL
        th = lever_angle(ctx, d)
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN

        def point(angle, side):
            return pivot + base.rz(angle) @ jp.array([-RADIUS, side, 0.0])

        contact = point(th, SIDE + 0.01)
        above = contact + jp.array([0.0, 0.0, 0.08])
        lateral = jp.linalg.norm((pos - contact)[:2])
        low = pos[2] < contact[2] + 0.02
        done = th >= final
        push = point(jp.minimum(th + 0.35, final + 0.1), SIDE - 0.01)
        target = jp.where(lateral > LATERAL, jp.where(low, pos + jp.array([0, 0, 0.05]), above),
                          jp.where(low, push, contact))
        target = jp.where(done, point(th, SIDE + 0.04) + jp.array([0.0, 0.0, 0.12]), target)
        return base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
