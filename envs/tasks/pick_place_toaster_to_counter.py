"""PickPlaceToasterToCounter (pick-and-place): take the toasted item out of the pop-up toaster and put it on the plate.

Success (RoboCasa): the item is on the plate and the gripper is far (ee > 0.25 m from the item); "on the plate" is
`envs.tasks.pick_place.in_plate` (the box rests on the plate's floor near its centre, the plate on the counter).
The item is the box `obj`, standing in one of the pop-up toaster's two slots (`appliances.POPUP_SLOTS`, drawn per
episode; the box sticks 1.6-4 cm out of the top, turned to the slot's walls within 3 degrees); the plate lies on the
toaster's counter run, 26-30 cm from the toaster toward the toaster oven; the robot stands between the two (8 cm
closer to the counter for the back slot).
Expert (`envs.tasks.pick_place.expert`): grasp from above (the fingers open along the slot), lift straight up out of
it, carry, lower onto the plate, release, retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw, [5:7] place xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import appliances as ap
from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

FLOOR_Z = km.COUNTER_Z + ap.POPUP_FLOOR       # slot floor top (m, world)
CARRY_Z = km.COUNTER_Z + ap.POPUP_TOP + 0.08  # box centre while carrying: its bottom ~4 cm over the toaster (m)
RETREAT = (-0.30, 0.0, 0.12)
PLATE_X = (0.48, 0.52)                        # plate centre x (m)
PLATE_DY = (0.26, 0.30)                       # plate centre's distance from the toaster's along -y (m)


class PickPlaceToasterToCounter(pick_place.PlateTask):
    name = "PickPlaceToasterToCounter"
    horizon = 600
    carry_z, retreat = CARRY_Z, RETREAT
    templates = ("Place the toasted item on a plate.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 14)
        txy = layout["popup_xy"]
        back = jax.random.bernoulli(k[0])
        slot_x = jp.where(back, ap.POPUP_SLOTS[1], ap.POPUP_SLOTS[0])
        yaw = base.uniform(k[3], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], 0.0, 0.04) + jp.where(back, 0.08, 0.0),
                                txy[1] - base.uniform(k[2], 0.12, 0.16), yaw, torso=0.18)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        obj = jp.array([txy[0] + slot_x, txy[1] + base.uniform(k[5], -0.025, 0.025), FLOOR_Z + 0.042])
        quarter = jax.random.randint(k[6], (), 0, 4).astype(jp.float32) * (jp.pi / 2)
        obj_yaw = quarter + base.uniform(k[7], -0.05, 0.05)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        plate = jp.array([base.uniform(k[8], *PLATE_X), txy[1] - base.uniform(k[9], *PLATE_DY)])
        qpos, place = pick_place.put_plate(ctx, qpos, plate, k[10])
        goal = pick_place.make_goal(k[11], obj.at[2].set(FLOOR_Z + km.OBJ_HALF[2]), obj_yaw, yaw, place)
        return qpos, goal, jp.int32(0)
