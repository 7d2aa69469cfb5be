"""PickPlaceCounterToCabinet (pick-and-place): move the box from the counter into the wall cabinet.

Success (RoboCasa): all 8 bounding-box corners of the object inside the cabinet interior box
(`kitchen_mjcf.CAB_INTERIOR`, widened by 5 cm on every side) and the gripper far (ee > 0.25 m
from the object). As in RoboCasa the cabinet door starts open (0.9..1.0 of pi/2 rad). The robot
stands in front of the cabinet (over the prep counter) with its torso raised; the box lies on the
counter edge below, randomly placed and turned.
Expert (`envs.tasks.pick_place.expert`): grasp from above, lift while pitching the gripper 30 deg
forward, carry into the cabinet at shelf height, lower, release, retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw,
[5:7] place xy, [7] noise).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

MARGIN = 0.05                     # m, RoboCasa's tolerance around the interior box
SHELF_Z = km.CAB_INTERIOR[2][0]   # cabinet floor (m)
PITCH = math.radians(30.0)
CARRY_Z = SHELF_Z + 0.10          # box centre while carrying in (m)
PLACE_Z = SHELF_Z + 0.055         # box centre at release (m): bottom ~1 cm above the shelf
RETREAT = (-0.32, 0.0, 0.05)


def interior(ctx, d):
    """Cabinet interior box (lo [3], hi [3]) in the world frame (m)."""
    c = d.xpos[ctx.ids.body["cabinet"]]
    lo = jp.array([r[0] for r in km.CAB_INTERIOR])
    hi = jp.array([r[1] for r in km.CAB_INTERIOR])
    return c + lo, c + hi


def in_cabinet(ctx, d, info):
    lo, hi = interior(ctx, d)
    pts = pick_place.corners(d, ctx.ids.body["obj"], pick_place.obj_half(ctx, info, "obj"))
    return jp.all((pts > lo - MARGIN) & (pts < hi + MARGIN))


class PickPlaceCounterToCabinet(pick_place.BoxTask):
    name = "PickPlaceCounterToCabinet"
    horizon = 750
    place_z, carry_z, pitch, retreat = PLACE_Z, CARRY_Z, PITCH, RETREAT
    templates = ("Pick the box from the counter and place it in the cabinet.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 15)
        cy = layout["cabinet_y"]
        yaw = base.uniform(k[2], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], 0.0, 0.04),
                                cy + base.uniform(k[1], -0.06, 0.06), yaw, torso=0.34)
        qpos = qpos.at[ctx.ids.fix_q["cab_door"]].set(base.uniform(k[3], 0.9, 1.0) * jp.pi / 2)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        # Box on the counter edge (it drops < 1 cm onto the counter at the first steps).
        obj = jp.array([base.uniform(k[5], 0.50, 0.58), cy + base.uniform(k[6], -0.15, 0.15),
                        km.COUNTER_Z + 0.042])
        obj_yaw = base.uniform(k[7], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        # Mug (distractor) at the back of the prep counter, away from the box's path.
        side = jp.where(jax.random.bernoulli(k[8]), 1.0, -1.0)
        mug = jp.array([base.uniform(k[9], 0.82, 0.88), cy + side * base.uniform(k[10], 0.2, 0.26),
                        km.COUNTER_Z + 0.05])
        qpos = base.set_free(qpos, ctx.ids.mug_q, mug, base.uniform(k[12], -jp.pi, jp.pi))
        place = jp.array([base.uniform(k[11], 0.72, 0.78), cy + base.uniform(k[13], -0.08, 0.08)])
        goal = pick_place.make_goal(k[14], obj.at[2].set(km.COUNTER_Z + km.OBJ_HALF[2]), obj_yaw,
                                    yaw, place)
        return qpos, goal, jp.int32(0)

    def in_target(self, ctx, d, info):
        return in_cabinet(ctx, d, info)
