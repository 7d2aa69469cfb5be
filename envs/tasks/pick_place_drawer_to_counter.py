"""PickPlaceDrawerToCounter (pick-and-place): take the box out of the open drawer and put it on the counter.

Success (RoboCasa): the object touches a counter and the gripper is far (ee > 0.25 m from the object).
The kitchen has one counter slab (`kitchen_mjcf._room`: x from `COUNTER_X` to `WALL_X`, top at `COUNTER_Z`)
and only boxes collide, so "touches a counter" is: the box's lowest bounding-box corner lies within
`TOUCH` of the counter top and its centre is over the slab. As in RoboCasa the drawer starts open
(0.9..1.0 of its 0.30 m range); the box lies in the part of the drawer that sticks out from under the
counter, randomly placed and turned, and the robot stands in front of the drawer.
Expert (`envs.tasks.pick_place.expert`): grasp from above, lift straight up above the counter edge, carry
over the counter, lower, release, retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw, [5:7] place xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

TOUCH = 0.006                        # m: box bottom within this of the counter top counts as contact
DRAWER_FLOOR_Z = km.DRAWER_BIN[2][0]   # drawer bin floor top (m)
CARRY_Z = km.COUNTER_Z + 0.10        # box centre while carrying over the counter edge (m)
PLACE_Z = km.COUNTER_Z + 0.05        # box centre at release (m): bottom ~1.5 cm above the counter
RETREAT = (-0.30, 0.0, 0.12)
OPEN = (0.9, 1.0)                    # drawer start opening (fraction of km.DRAWER_RANGE)


def on_counter(ctx, d, info):
    """The box touches the counter top: lowest corner within TOUCH of it, centre over the slab."""
    c = d.xpos[ctx.ids.body["obj"]]
    over = (c[0] > km.COUNTER_X) & (c[0] < km.WALL_X) & (jp.abs(c[1]) < 1.5)
    return over & (jp.abs(pick_place.bottom_z(ctx, d, info, "obj") - km.COUNTER_Z) < TOUCH)


class PickPlaceDrawerToCounter(pick_place.BoxTask):
    name = "PickPlaceDrawerToCounter"
    horizon = 750
    place_z, carry_z, retreat = PLACE_Z, CARRY_Z, RETREAT
    templates = ("Pick the box from the drawer and place it on the counter.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 12)
        y = layout["drawer_y"]
        yaw = base.uniform(k[2], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], -0.30, -0.26),
                                y + base.uniform(k[1], -0.06, 0.06), yaw)
        opening = base.uniform(k[3], *OPEN) * km.DRAWER_RANGE
        qpos = qpos.at[ctx.ids.fix_q["drawer"]].set(opening)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        # Box on the drawer floor, in the part in front of the counter edge (it drops < 1 cm at the
        # first steps); the bin's inside (km.DRAWER_BIN) moves by -opening along x.
        front = km.DRAWER_BIN[0][0] - opening
        obj = jp.array([front + base.uniform(k[5], 0.07, 0.13), y + base.uniform(k[6], -0.10, 0.10),
                        DRAWER_FLOOR_Z + 0.042])
        obj_yaw = base.uniform(k[7], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        place = jp.array([base.uniform(k[8], 0.48, 0.53), y + base.uniform(k[9], -0.12, 0.12)])
        goal = pick_place.make_goal(k[10], obj.at[2].set(DRAWER_FLOOR_Z + km.OBJ_HALF[2]), obj_yaw,
                                    yaw, place)
        return qpos, goal, jp.int32(0)

    def in_target(self, ctx, d, info):
        return on_counter(ctx, d, info)
