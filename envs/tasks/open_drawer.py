"""OpenDrawer (drawers): pull the under-counter drawer open.

Success (RoboCasa): drawer joint >= 0.95 of its range (0.30 m). The robot starts in front of
the drawer. Expert (`base.bar_grasp_action`): approach the vertical handle bar (16 mm deep and
wide, 10 cm tall) from the front with open fingers straddling it (`base.funnel`: the stand-off
shrinks continuously with the lateral error, so the target never jumps), close once the bar is
centred between the pads (the finger gap gives the grasp hysteresis), pull along the slide axis
(-x) to the end stop, release, back off.
goal: [0] expert gain, [1] pull lead (m).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base

HANDLE_LOCAL = jp.array([0.3825, 0.0, 0.75])   # handle bar centre in the drawer body frame
# Expert gain range (the ee loop integrates into servo targets: gains above ~0.6 ring) and action
# noise (std, action units; x0.05 m per step).
GAIN = (0.35, 0.55)
NOISE = 0.02
BAR_GAP = (0.010, 0.024)   # finger gap (m) when closed on the 16 mm bar (0 = closed on nothing)


def handle_pos(ctx, d):
    return d.xpos[ctx.ids.body["drawer"]] + HANDLE_LOCAL


def drawer_open(ctx, d):
    return d.qpos[ctx.ids.fix_q["drawer"]] / km.DRAWER_RANGE


class OpenDrawer(base.Task):
    name = "OpenDrawer"
    category = "drawers"
    horizon = 750
    templates = tuple(f"Open the drawer under the {f}." for f in
                      ("stove", "sink", "microwave", "coffee machine", "cutting board"))

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 6)
        y = layout["drawer_y"]
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], -0.32, -0.26),
                                y + base.uniform(k[1], -0.08, 0.08),
                                base.uniform(k[2], -0.06, 0.06))
        qpos = qpos.at[ctx.ids.fix_q["drawer"]].set(base.uniform(k[3], 0.0, 0.05))
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        slot_of_drawer = jp.argmin(jp.abs(layout["fixture_y"] - y)).astype(jp.int32)
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[5], GAIN[0], GAIN[1]))
        goal = goal.at[1].set(0.05)
        return qpos, goal, slot_of_drawer

    def success(self, ctx, d, info):
        return drawer_open(ctx, d) >= 0.95

    def expert(self, ctx, d, info, rng):
        done = drawer_open(ctx, d) >= 0.99
        h = handle_pos(ctx, d)
        pull = h + jp.array([-info["goal"][1], 0.0, 0.0])
        return base.bar_grasp_action(ctx, d, h, pull, done, info["goal"][0], rng, NOISE, BAR_GAP)
