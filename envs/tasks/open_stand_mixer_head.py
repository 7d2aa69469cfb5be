"""OpenStandMixerHead (doors): tilt the stand mixer's head up.

Success (RoboCasa): the head joint > 0.99 of its range (`appliances.MIXER_RANGE`, 1.0 rad). The mixer stands on
the counter beyond the side counter at a random place (`appliances.MIXER_XY`), its head closed (0..0.05 of the
range) and pointing at the robot; only the vertical handle post on top of the head's front (16 mm square, 6 cm
tall) collides with the fingers. The robot starts in front of the mixer with its torso raised.

Expert (the vertical-bar grasp of OpenDrawer, `base.bar_grasp_action`): approach the post from the front with
open fingers straddling it, close once it is centred between the pads, carry it along the head's arc `lead` ahead
of the head's tilt (the pads pinch the post across y, the hinge axis, so the post turns between them as the head
tilts; the wrist stays pointing down), release at the stop, back off. The arc runs mostly along the post's own
axis, so the post slides between the pads; once they hold it more than SLIP from its centre, the expert lets go and
grasps it again (`pinch_local`).
goal: [0] expert gain, [1] lead (rad). info["latch"]: the head reached 0.995 of its range (the expert then lets go).
"""
from __future__ import annotations

import jax
import jax.numpy as jp

from envs import ik
from envs import appliances as ap
from envs.tasks import base
from envs.tasks.open_drawer import BAR_GAP, GAIN, NOISE

GRIP = jp.array([ap.MIXER_GRIP[0], 0.0, ap.MIXER_GRIP[1]])   # post centre in the head frame (m)
START = ((-0.54, -0.48), (-0.08, 0.08), (-0.06, 0.06), (0.26, 0.32))   # robot x (from the post), y (from the
                                                                       # mixer), yaw, torso ranges (m, rad)
LEAD = 0.10         # carry target ahead of the head's tilt (rad)
OVERSHOOT = 0.1     # the carry target's tilt goes this far past the stop (rad): it presses the head onto it
SLIP = 0.015        # how far along the post (m) from its centre the pads may hold it


def head_open(ctx, d):
    """The head's tilt, 0 (closed) .. 1 (open) of appliances.MIXER_RANGE."""
    return d.qpos[ctx.ids.fix_q["mixer_head"]] / ap.MIXER_RANGE


def grip_point(ctx, d, tilt=None, local=GRIP):
    """World position [3] (m) of a point of the head given in the head frame (`local` [3], m; default the handle
    post's centre): at the head's current tilt, or at `tilt` (rad)."""
    b = ctx.ids.body["mixer_head"]
    if tilt is None:
        return d.xpos[b] + d.xmat[b] @ local
    c, s = jp.cos(tilt), jp.sin(tilt)   # the hinge turns about +y; the mixer body itself is not rotated
    return d.xpos[b] + jp.array([local[0] * c + local[2] * s, local[1], -local[0] * s + local[2] * c])


def pinch_local(ctx, d):
    """Where the pads hold the post (head frame [3], m): the point of its axis level with the ee site while that is
    within SLIP of the post's centre, else the centre. Carrying the head moves the post mostly along its own axis, so
    it slides a little between the pads; the expert carries that point, and once the pads have slid further the ee
    is off the centre by more than the grasp's tolerance, so the expert lets go and grasps the post again."""
    b = ctx.ids.body["mixer_head"]
    pos, _ = ik.ee_pose(d, ctx.ids)
    z = (d.xmat[b].T @ (pos - d.xpos[b]))[2]
    return jp.array([GRIP[0], 0.0, jp.where(jp.abs(z - GRIP[2]) <= SLIP, z, GRIP[2])])


class OpenStandMixerHead(base.Task):
    name = "OpenStandMixerHead"
    category = "doors"
    horizon = 450
    templates = ("Open the stand mixer head.",)

    def init(self, ctx, rng, layout, qpos0):
        k = jax.random.split(rng, 7)
        (x0, x1), (y0, y1), (w0, w1), (t0, t1) = START
        post_x = layout["mixer_xy"][0] + ap.MIXER_HINGE[0] + ap.MIXER_GRIP[0]
        qpos = base.place_robot(ctx, qpos0, post_x + base.uniform(k[0], x0, x1),
                                layout["mixer_xy"][1] + base.uniform(k[1], y0, y1), base.uniform(k[2], w0, w1),
                                torso=base.uniform(k[3], t0, t1))
        qpos = qpos.at[ctx.ids.fix_q["mixer_head"]].set(base.uniform(k[4], 0.0, 0.05) * ap.MIXER_RANGE)
        qpos = base.park_objects(ctx, qpos, layout, k[5])
        goal = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[6], *GAIN)).at[1].set(LEAD)
        return qpos, goal, jp.int32(0)

    def latch(self, ctx, d, info):   # the expert's "done": it let go once, and does not grasp again
        return info["latch"] | (head_open(ctx, d) >= 0.995)

    def success(self, ctx, d, info):
        return head_open(ctx, d) > 0.99

    def expert(self, ctx, d, info, rng):
        done = info["latch"]
        tilt = d.qpos[ctx.ids.fix_q["mixer_head"]]
        at = pinch_local(ctx, d)
        carry = grip_point(ctx, d, jp.minimum(tilt + info["goal"][1], ap.MIXER_RANGE + OVERSHOOT), at)
        return base.bar_grasp_action(ctx, d, grip_point(ctx, d, local=at), carry, done, info["goal"][0], rng, NOISE,
                                     BAR_GAP)
