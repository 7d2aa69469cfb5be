"""PickPlaceSinkToCounter (pick-and-place): take the box out of the sink and put it in the container on the counter.

Success (RoboCasa): the object is in the container, the container touches the counter, and the gripper is far
(ee > 0.25 m from the object). Only boxes collide, so "in the container" is: the box's lowest bounding-box corner
lies within `TOUCH` of the plate floor's top and its centre within `IN_PLATE` (RoboCasa's 0.7 x the receptacle's
radius) of the plate's centre in xy; "the container touches the counter": the plate's lowest corner within `TOUCH`
of the counter top, its centre over the slab. The container is the free `plate` (`kitchen_mjcf.PLATE_HALF`, a
drawn-only rim); it stands on the counter beside the sink (on the side toward the middle of the kitchen). The box
lies on the floor of the sink's basin (`kitchen_mjcf.SINK_BASIN`, walls `SINK_WALL` high), randomly placed and
turned; the robot stands between the two.
Expert (`envs.tasks.pick_place.expert`): grasp from above inside the basin, lift straight up over its walls,
carry, lower onto the plate, release, retreat.
goal: see `envs.tasks.pick_place` ([0] gain, [1:4] initial box centre, [4] grasp yaw, [5:7] place xy, [7] noise).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import kitchen_mjcf as km
from envs.tasks import base, pick_place

TOUCH = 0.006                                   # m: a bottom within this of a surface counts as contact
IN_PLATE = 0.7 * km.PLATE_HALF[0]               # m: box centre to plate centre, horizontal
FLOOR_Z = km.COUNTER_Z + km.SINK_FLOOR          # basin floor top (m, world)
PLATE_TOP = km.COUNTER_Z + 2 * km.PLATE_HALF[2]  # plate floor top when it lies on the counter (m, world)
CARRY_Z = km.COUNTER_Z + km.SINK_WALL + 0.08    # box centre while carrying: its bottom ~4 cm over the walls (m)
PLACE_Z = PLATE_TOP + 0.05                      # box centre at release (m): bottom ~1.5 cm above the plate
RETREAT = (-0.30, 0.0, 0.12)
BOX_X = (0.66, 0.78)                            # box centre ranges in the basin, sink frame (m) ...
BOX_Y = (-0.14, -0.06)                          # ... 6+ cm from every wall
PLATE_X = (0.47, 0.49)                          # plate centre x (m): clear of a neighbouring stove's pan
PLATE_DY = (0.32, 0.36)                         # plate centre's distance from the sink's centre along y (m)


def plate_top(ctx, d):
    """Centre of the plate floor's top surface [3] (m, world)."""
    b = ctx.ids.body["plate"]
    return d.xpos[b] + d.xmat[b].reshape(3, 3)[:, 2] * km.PLATE_HALF[2]


def in_plate(ctx, d, info):
    """The box rests in the plate (lowest corner within TOUCH of its floor's top, centre within IN_PLATE in xy) and
    the plate rests on the counter (lowest corner within TOUCH of the top, centre over the slab)."""
    top = plate_top(ctx, d)
    near = jp.linalg.norm((d.xpos[ctx.ids.body["obj"]] - top)[:2]) < IN_PLATE
    rests = jp.abs(pick_place.bottom_z(ctx, d, info, "obj") - top[2]) < TOUCH
    plate = d.xpos[ctx.ids.body["plate"]]
    over = (plate[0] > km.COUNTER_X) & (plate[0] < km.WALL_X) & (jp.abs(plate[1]) < 1.5)
    plate_bottom = jp.min(pick_place.corners(d, ctx.ids.body["plate"], jp.asarray(km.PLATE_HALF))[:, 2])
    return near & rests & over & (jp.abs(plate_bottom - km.COUNTER_Z) < TOUCH)


class PickPlaceSinkToCounter(pick_place.BoxTask):
    name = "PickPlaceSinkToCounter"
    horizon = 900
    place_z, carry_z, retreat = PLACE_Z, CARRY_Z, RETREAT
    templates = ("Pick the box from the sink and place it in the container on the counter.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 14)
        sy = layout["fixture_y"][km.COUNTER_FIXTURES.index("sink")]
        # The plate goes on the side of the sink toward the middle (a random side for a middle slot).
        side = jp.where(jp.abs(sy) > 0.9, -jp.sign(sy), jp.where(jax.random.bernoulli(k[0]), 1.0, -1.0))
        yaw = base.uniform(k[3], -0.06, 0.06)
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[1], 0.02, 0.06), sy + side * base.uniform(k[2], 0.10, 0.16),
                                yaw, torso=0.15)
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        obj = jp.array([base.uniform(k[5], *BOX_X), sy + base.uniform(k[6], *BOX_Y), FLOOR_Z + 0.042])
        obj_yaw = base.uniform(k[7], -jp.pi, jp.pi)
        qpos = base.set_free(qpos, ctx.ids.obj_q, obj, obj_yaw)
        plate = jp.array([base.uniform(k[8], *PLATE_X), sy + side * base.uniform(k[9], *PLATE_DY)])
        qpos = base.set_free(qpos, ctx.ids.plate_q, jp.concatenate([plate, jp.array([PLATE_TOP - km.PLATE_HALF[2]
                                                                                      + 0.001])]))
        place = plate + base.uniform(k[10], -0.01, 0.01, (2,))
        goal = pick_place.make_goal(k[11], obj.at[2].set(FLOOR_Z + km.OBJ_HALF[2]), obj_yaw, yaw, place)
        return qpos, goal, jp.int32(0)

    def in_target(self, ctx, d, info):
        return in_plate(ctx, d, info)
