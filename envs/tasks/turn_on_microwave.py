"""TurnOnMicrowave (buttons): press the start button with the door closed.

Success (RoboCasa): the gripper touched/pressed the start button while the door was closed
(latched in info["latch"]) and the gripper is now > 0.15 m from the button. The button is a
spring-loaded slide (12 mm travel, pressed at > 6 mm). Expert: closed gripper pointing down,
fingertips level with the button: approach, push +x through the travel, back off.
goal: [0] expert gain, [1] push depth beyond the face (m).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

FACE_OFFSET = jp.array([-0.014, 0.0, 0.0])   # button front face relative to its body (m)
PRESSED = 0.006                              # m of travel that counts as pressed
GAIN = (0.30, 0.45)                          # expert ee gain range (higher gains ring around the pre-press point)
NOISE = 0.02                                 # expert action noise scale
PUSH = 0.05                                  # press target beyond the button face (m): pushes past the 6 mm mark


def button_pos(ctx, d):
    return d.xpos[ctx.ids.body["mw_button"]]


class TurnOnMicrowave(base.Task):
    name = "TurnOnMicrowave"
    category = "buttons"
    horizon = 450
    templates = ("Press the start button on the microwave.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 6)
        my = layout["fixture_y"][km.COUNTER_FIXTURES.index("microwave")]
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], -0.20, -0.12),
                                my + 0.17 + base.uniform(k[1], -0.08, 0.08),
                                base.uniform(k[2], -0.06, 0.06), torso=base.uniform(k[3], 0.0, 0.05))
        qpos = base.park_objects(ctx, qpos, layout, k[4])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[5], *GAIN)).at[1].set(PUSH)
        return qpos, goal, jp.int32(0)

    def latch(self, ctx, d, info):
        pressed = d.qpos[ctx.ids.fix_q["mw_button"]] > PRESSED
        closed = d.qpos[ctx.ids.fix_q["mw_door"]] < 0.05
        return info["latch"] | (pressed & closed)

    def success(self, ctx, d, info):
        return info["latch"] & base.gripper_far(ctx, d, button_pos(ctx, d), 0.15)

    def expert(self, ctx, d, info, rng):
        gain, depth = info["goal"][0], info["goal"][1]
        face = button_pos(ctx, d) + FACE_OFFSET
        pos, _ = ik.ee_pose(d, ctx.ids)
        mat = base.rz(base.base_yaw(ctx, d)) @ base.DOWN
        pre = face + jp.array([-0.08, 0.0, 0.0])
        # Push once level with the button (1.5 cm); keep pushing while within 3 cm once past the pre point
        # (no flicker between the two targets).
        yz = jp.linalg.norm((pos - pre)[1:])
        aligned = (yz < 0.015) | ((pos[0] > pre[0] + 0.01) & (yz < 0.03))
        press = face + jp.array([depth, 0.0, 0.0])
        retreat = face + jp.array([-0.25, 0.0, 0.05])
        target = jp.where(info["latch"], retreat, jp.where(aligned, press, pre))
        return base.ee_action(ctx, d, target, mat, jp.bool_(True), gain, rng, NOISE)
