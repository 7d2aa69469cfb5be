"""OpenCabinet (doors): open the wall cabinet's hinged door.

Success (RoboCasa): every door joint >= 0.90 open, normalised as |q| / (pi/2) (here one door,
so q >= 1.414 rad). The door hinges on its left (+y) edge about -z; its vertical handle bar (16 mm
deep, 15 mm wide, 14 cm tall) is near the free edge at z ~1.51 m. The robot starts in front of
the cabinet with the torso raised (0.31-0.34 m), so the bar is reachable with the gripper
pointing down (checked with damped-least-squares IK over the whole arc).
Expert: approach the bar along the door normal with open fingers straddling it (`base.funnel`),
close when it is centred between the pads, then pull the handle along the door's arc (target a
`lead` angle ahead, gripper yaw turning with the door) to ~1.47 rad, release and back off along
the door normal.
goal: [0] expert gain, [1] arc lead (rad).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs.tasks import base

HANDLE_LOCAL = jp.array([-0.0525, -0.3925, 0.13])   # bar centre in the door frame (m)
GAIN = (0.35, 0.55)        # expert gain range (see open_drawer.GAIN)
NOISE = 0.02               # action noise std (action units)
BAR_GAP = (0.010, 0.024)   # finger gap (m) when closed on the bar (0 = closed on nothing)
DONE_ANGLE = 1.47          # rad; success needs 0.9 * pi / 2 = 1.414


def door_open(ctx, d):
    return d.qpos[ctx.ids.fix_q["cab_door"]] / (jp.pi / 2)


def handle_pos(ctx, d, angle):
    """World position [3] of the handle bar centre with the door at `angle` (rad)."""
    return d.xpos[ctx.ids.body["cab_door"]] + base.rz(-angle) @ HANDLE_LOCAL


class OpenCabinet(base.Task):
    name = "OpenCabinet"
    category = "doors"
    horizon = 1050
    templates = ("Open the cabinet door.", "Open the wall cabinet.",
                 "Open the cabinet above the cutting board.")

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 8)
        cy = layout["cabinet_y"]
        qpos = base.place_robot(ctx, qpos0, base.uniform(k[0], -0.08, -0.02),
                                cy - 0.12 + base.uniform(k[1], -0.06, 0.06),
                                base.uniform(k[2], -0.06, 0.06),
                                torso=base.uniform(k[3], 0.31, 0.34))
        qpos = qpos.at[ctx.ids.fix_q["cab_door"]].set(base.uniform(k[4], 0.0, 0.05))
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], GAIN[0], GAIN[1]))
        goal = goal.at[1].set(base.uniform(k[7], 0.2, 0.3))
        instr = jax.random.randint(k[7], (), 0, len(self.templates)).astype(jp.int32)
        return qpos, goal, instr

    def success(self, ctx, d, info):
        return door_open(ctx, d) >= 0.90

    def expert(self, ctx, d, info, rng):
        gain, lead = info["goal"][0], info["goal"][1]
        phi = d.qpos[ctx.ids.fix_q["cab_door"]]
        pos, _ = ik.ee_pose(d, ctx.ids)
        h = handle_pos(ctx, d, phi)
        frame = base.rz(-phi)                     # door frame: x = into the door, y = along it
        normal = frame @ jp.array([-1.0, 0.0, 0.0])
        e = frame.T @ (pos - h)                   # ee error in the door frame
        gap = base.finger_gap(ctx, d)
        tight = (jp.abs(e[0]) < 0.006) & (jp.abs(e[1]) < 0.01) & (jp.abs(e[2]) < 0.025)
        loose = (jp.abs(e[0]) < 0.015) & (jp.abs(e[1]) < 0.02) & (jp.abs(e[2]) < 0.04)
        held = loose & (gap > BAR_GAP[0]) & (gap < BAR_GAP[1])
        done = phi >= DONE_ANGLE
        approach = base.funnel(pos, h, normal, 0.09, 0.024, 0.04)
        ahead = jp.minimum(phi + lead, 1.6)
        pull = handle_pos(ctx, d, ahead)
        retreat = h + 0.15 * normal + jp.array([0.0, 0.0, 0.05])
        target = jp.where(done, retreat, jp.where(held, pull, approach))
        yaw = jp.where(held & ~done, phi + 0.5 * (ahead - phi), phi)
        mat = base.rz(-yaw) @ base.DOWN
        close = (~done) & (tight | (loose & (gap < 0.07) & (gap > BAR_GAP[0])))
        return base.ee_action(ctx, d, target, mat, close, gain, rng, NOISE)
