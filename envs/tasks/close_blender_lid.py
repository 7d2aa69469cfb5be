"""CloseBlenderLid (doors): put the blender's lid on its jar.

Success (RoboCasa's blender): the lid within 0.04 m of its closed pose, tilted less than 7 degrees, and the gripper
farther than 0.15 m from the lid. The blender stands on the counter run `appliances.BLENDER_Y` at a random place
(`appliances.BLENDER_XY`); its lid (a square plate with a knob on top, the free body `lid`) starts on the counter
beside it (either side, random yaw), and the robot stands between the lid and the blender with its torso raised.
Expert (`envs.tasks.pick_place.expert`): pinch the knob from above, lift the lid over the jar's rim, carry it above
the jar, lower it to 4 mm above its closed height, wait until it is still, release, retreat up and back.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial lid origin, [4] grasp yaw, [5:7] place xy = the jar's
xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import appliances as ap
from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

POS_TOL = 0.04            # RoboCasa: the lid within this of its closed position (m)
TILT_COS = float(jp.cos(jp.deg2rad(7.0)))   # ... and tilted less than 7 degrees
FAR = 0.15                # ... and the gripper farther than this from the lid (m)
PLACE_Z = ap.LID_CLOSED_Z + 0.004   # lid origin at release (m): the plate 4 mm above the jar's top
PLACE_TOL = (0.012, 0.008)          # release within 12 mm (xy) / 8 mm (z) of the place point
SETTLE = 0.05                       # ... and once the lid moves slower than this (m/s)
NEAR = 0.006                        # close once the ee is this near the knob's grasp point (m)
CARRY_Z = ap.LID_CLOSED_Z + 0.05    # lid origin while carrying (m): the plate 5 cm over the jar's top
RETREAT = jp.array([-0.22, 0.0, 0.10])
LID_REST_Z = km.COUNTER_Z + 2 * ap.LID_PLATE[1] + ap.LID_GRIP   # lid origin when it lies on the counter (m)
START = ((0.0, 0.04), (0.05, 0.15), (-0.06, 0.06), (0.20, 0.28))   # robot x, y (from the blender toward the
                                                                   # lid), yaw, torso ranges (m, rad)


def closed_pose(info):
    """The lid origin's closed position [3] (m, world): centred on the jar's top."""
    return jp.concatenate([info["layout"]["blender_xy"], jp.array([ap.LID_CLOSED_Z])])


def lid_closed(ctx, d, info):
    """bool: the lid within POS_TOL of its closed pose and tilted less than 7 degrees (the gripper aside)."""
    b = ctx.ids.body["lid"]
    near = jp.linalg.norm(d.xpos[b] - closed_pose(info)) < POS_TOL
    return near & (d.xmat[b].reshape(3, 3)[2, 2] > TILT_COS)


class CloseBlenderLid(base.Task):
    name = "CloseBlenderLid"
    category = "doors"
    horizon = 900
    templates = ("Place the lid on the blender.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 10)
        bxy = layout["blender_xy"]
        side = jp.where(jax.random.bernoulli(k[0]), 1.0, -1.0)
        (x0, x1), (y0, y1), (w0, w1), (t0, t1) = START
        yaw = base.uniform(k[3], w0, w1)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], x0, x1), bxy[1] + side * base.uniform(k[2], y0, y1),
                                yaw, torso=base.uniform(k[4], t0, t1))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        lid = jp.array([base.uniform(k[6], 0.56, 0.64), bxy[1] + side * base.uniform(k[7], 0.19, 0.24),
                        LID_REST_Z + 0.002])
        lid_yaw = base.uniform(k[8], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.lid_q, lid, lid_yaw)
        goal = pick_place.make_goal(k[9], lid.at[2].add(-0.002), lid_yaw, yaw, bxy)
        return qpos, goal, jp.int32(0)

    def success(self, ctx, d, info):
        far = base.gripper_far(ctx, d, d.xpos[ctx.ids.body["lid"]], FAR)
        return lid_closed(ctx, d, info) & far

    def expert(self, ctx, d, info, rng):
        return pick_place.expert(ctx, d, info, rng, "lid", PLACE_Z, CARRY_Z, 0.0, RETREAT,
                                 lid_closed(ctx, d, info), PLACE_TOL, SETTLE, NEAR)
