"""SlideDishwasherRack (drawers): slide the dishwasher's top rack out or in, as the instruction says.

Success (RoboCasa): the top rack's travel >= 0.95 of its range (0.30 m) when the episode asks for "out", <= 0.05
when it asks for "in"; the direction is drawn per episode (instruction 0 = out, 1 = in). The rack starts at the
other end (travel 0..0.05 for out, 0.95..1 for in). The dishwasher stands under the side counter
(`appliances.DW_Y`), its door open flat; only the rack's vertical handle bar (16 mm deep and wide, 10 cm tall)
collides with the fingers. The robot starts in front of the dishwasher.

Expert (the OpenDrawer grasp, `base.bar_grasp_action`): approach the bar from the front with open fingers
straddling it (`base.funnel`), close once it is centred between the pads, move it along the slide axis `lead` past
the goal (the end stop holds the rack), release, back off.
goal: [0] expert gain, [1] lead (m), [2] direction (0 out, 1 in).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import appliances as ap
from envs.tasks import base
from envs.tasks.open_drawer import BAR_GAP, GAIN, NOISE

HANDLE_LOCAL = jp.array(ap.DW_HANDLE)   # handle bar centre in the rack body frame (m)
START = ((-0.27, -0.21), (-0.08, 0.08), (-0.06, 0.06))   # robot x, y (from DW_Y), yaw ranges (m, rad)
OUT, IN = 0.95, 0.05   # success thresholds (fraction of the travel)


def handle_pos(ctx, d):
    return d.xpos[ctx.ids.body["dw_rack"]] + HANDLE_LOCAL


def rack_out(ctx, d):
    """The top rack's travel, 0 (in) .. 1 (out) of appliances.DW_RACK_RANGE."""
    return d.qpos[ctx.ids.fix_q["dw_rack"]] / ap.DW_RACK_RANGE


class SlideDishwasherRack(base.Task):
    name = "SlideDishwasherRack"
    category = "drawers"
    horizon = 450
    templates = ("Slide the dishwasher rack out.", "Slide the dishwasher rack in.")

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        (x0, x1), (y0, y1), (w0, w1) = START
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], x0, x1), ap.DW_Y + base.uniform(k[1], y0, y1),
                                base.uniform(k[2], w0, w1))
        push_in = jax.random.bernoulli(k[3]).astype(jp.int32)
        start = jp.where(push_in == 1, base.uniform(k[4], OUT, 1.0), base.uniform(k[4], 0.0, IN))
        qpos = qpos.at[ctx.ids.fix_q["dw_rack"]].set(start * ap.DW_RACK_RANGE)
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(0.05).at[2].set(push_in)
        return qpos, goal, push_in

    def success(self, ctx, d, info):
        travel = rack_out(ctx, d)
        return jp.where(info["goal"][2] > 0.5, travel <= IN, travel >= OUT)

    def expert(self, ctx, d, info, rng):
        push_in = info["goal"][2] > 0.5
        travel = rack_out(ctx, d)
        done = jp.where(push_in, travel <= 0.01, travel >= 0.99)
        h = handle_pos(ctx, d)
        slide = h + jp.array([jp.where(push_in, info["goal"][1], -info["goal"][1]), 0.0, 0.0])
        return base.bar_grasp_action(ctx, d, h, slide, done, info["goal"][0], rng, NOISE, BAR_GAP)
