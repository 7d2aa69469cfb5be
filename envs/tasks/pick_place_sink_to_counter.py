"""PickPlaceSinkToCounter (pick-and-place): take the box out of the sink and put it in the container on the counter.

Success (RoboCasa): the object is in the container, the container touches the counter, and the gripper is far
(ee > 0.25 m from the object): `envs.tasks.pick_place.in_plate`. The container is the free `plate`
(`kitchen_mjcf.PLATE_HALF`, a drawn-only rim); it stands on the counter beside the sink (on the side toward the
middle of the kitchen). The box lies on the floor of the sink's basin (`kitchen_mjcf.SINK_BASIN`, walls
`SINK_WALL` high), randomly placed and turned; the robot stands between the two.
Expert (`envs.tasks.pick_place.expert`): grasp from above inside the basin, lift straight up over its walls,
carry, lower onto the plate, release, retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw, [5:7] place xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

FLOOR_Z = km.COUNTER_Z + km.SINK_FLOOR          # basin floor top (m, world)
CARRY_Z = km.COUNTER_Z + km.SINK_WALL + 0.08    # box centre while carrying: its bottom ~4 cm over the walls (m)
RETREAT = (-0.30, 0.0, 0.12)
BOX_X = (0.66, 0.78)                            # box centre ranges in the basin, sink frame (m) ...
BOX_Y = (-0.14, -0.06)                          # ... 6+ cm from every wall
PLATE_X = (0.47, 0.49)                          # plate centre x (m): clear of a neighbouring stove's pan
PLATE_DY = (0.32, 0.36)                         # plate centre's distance from the sink's centre along y (m)


class PickPlaceSinkToCounter(pick_place.PlateTask):
    name = "PickPlaceSinkToCounter"
    horizon = 900
    carry_z, retreat = CARRY_Z, RETREAT
    templates = ("Pick the box from the sink and place it in the container on the counter.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 14)
        sy = layout["fixture_y"][km.COUNTER_FIXTURES.index("sink")]
        # The plate goes on the side of the sink toward the middle (a random side for a middle slot).
        side = pick_place.middle_side(k[0], sy)
        yaw = base.uniform(k[3], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], 0.02, 0.06), sy + side * base.uniform(k[2], 0.10, 0.16),
                                yaw, torso=0.15)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        obj = jp.array([base.uniform(k[5], *BOX_X), sy + base.uniform(k[6], *BOX_Y), FLOOR_Z + 0.042])
        obj_yaw = base.uniform(k[7], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        plate = jp.array([base.uniform(k[8], *PLATE_X), sy + side * base.uniform(k[9], *PLATE_DY)])
        qpos, place = pick_place.put_plate(ctx, qpos, plate, k[10])
        goal = pick_place.make_goal(k[11], obj.at[2].set(FLOOR_Z + km.OBJ_HALF[2]), obj_yaw, yaw, place)
        return qpos, goal, jp.int32(0)
