"""PickPlaceCounterToStove (pick-and-place): put the box from the counter into the pan on the stove.

Success (RoboCasa): the object is in the pan (resting on it, centre within `IN_PAN` m of the pan's centre
in xy) and the gripper is far (ee > 0.25 m from the object). "Resting on it": the box's lowest
bounding-box corner lies within `TOUCH` of the pan floor's top (only boxes collide, and the pan floor is the
one surface at that height). The pan stands on a random burner (`envs.layout`, `kitchen_mjcf.BURNERS`); the
box lies on the counter beside the stove (on the side toward the middle of the kitchen), randomly placed and
turned; the robot stands between the two.
Expert (`envs.tasks.pick_place.expert`): grasp from above, lift over the pan's rim, carry, lower, release,
retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw, [5:7] place xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

IN_PAN = 0.07                      # m, RoboCasa's xy tolerance around the pan centre
TOUCH = 0.006                      # m: box bottom within this of the pan floor counts as contact
PAN_TOP_Z = km.COUNTER_Z + km.PAN_Z + 2 * km.PAN_FLOOR_HALF[2]   # pan floor top (m, world)
CARRY_Z = PAN_TOP_Z + 0.11         # box centre while carrying over the rim (m)
PLACE_Z = PAN_TOP_Z + 0.05         # box centre at release (m): bottom ~1.5 cm above the pan floor
RETREAT = (-0.30, 0.0, 0.12)


def pan_top(ctx, d):
    """Centre of the pan floor's top surface [3] (m, world)."""
    return d.xpos[ctx.ids.body["pan"]] + jp.array([0.0, 0.0, 2 * km.PAN_FLOOR_HALF[2]])


def in_pan(ctx, d, info):
    """The box rests in the pan: lowest corner within TOUCH of the floor top, centre within IN_PAN in xy."""
    top = pan_top(ctx, d)
    near = jp.linalg.norm((d.xpos[ctx.ids.body["obj"]] - top)[:2]) < IN_PAN
    return near & (jp.abs(pick_place.bottom_z(ctx, d, info, "obj") - top[2]) < TOUCH)


class PickPlaceCounterToStove(pick_place.BoxTask):
    name = "PickPlaceCounterToStove"
    horizon = 600
    place_z, carry_z, retreat = PLACE_Z, CARRY_Z, RETREAT
    templates = ("Pick the box from the counter and place it in the pan.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 14)
        sy = layout["fixture_y"][km.COUNTER_FIXTURES.index("stove")]
        # The box goes on the side of the stove toward the middle (a random side for a middle slot).
        side = pick_place.middle_side(k[0], sy)
        yaw = base.uniform(k[3], -0.06, 0.06)
        # For a pan on a rear burner (0.86 m in) the base stands 10 cm closer, under the counter's overhang (its
        # front is 0.13 m ahead of base x), so that the arm alone reaches it; closer in, the carry to a front
        # burner drops the box more often (3/32 vs 0/13 seen).
        pan_xy = jp.asarray(km.BURNERS, jp.float32)[layout["pan_burner"]]
        rear = pan_xy[0] > 0.75
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], 0.02, 0.06) + jp.where(rear, 0.1, 0.0),
                                sy + side * base.uniform(k[2], 0.12, 0.18), yaw, torso=0.15)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        obj = jp.array([base.uniform(k[5], 0.46, 0.50), sy + side * base.uniform(k[6], 0.36, 0.42),
                        km.COUNTER_Z + 0.042])
        obj_yaw = base.uniform(k[7], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        pan = pan_xy + jp.array([0.0, sy])
        place = pan + base.uniform(k[8], -0.015, 0.015, (2,))
        goal = pick_place.make_goal(k[9], obj.at[2].set(km.COUNTER_Z + km.OBJ_HALF[2]), obj_yaw, yaw, place)
        return qpos, goal, jp.int32(0)

    def in_target(self, ctx, d, info):
        return in_pan(ctx, d, info)
