"""Shared pick-and-place pieces for the pick/place-style tasks (one world; the env vmaps).

The scripted expert `expert` is stateless (its phase is read from the state every step):
approach HOVER above the object's initial (latched) position with the gripper yaw aligned to the
object's faces -> descend once laterally aligned -> close -> held (fingers stopped on the object,
or the object lifted) -> lift straight up -> carry at `carry_z` to above the place point -> lower
-> release at the place point -> back out along the fingers, then retreat. Carry/place targets are
for the OBJECT centre and become ee targets through the measured ee-object offset (grasp offsets
do not bias the placement). The ee target is a carrot at most STEP ahead (bounded speed with a
load). During the lift the gripper pitches (about the finger axis) from down to `pitch` (rad).

`BoxTask` is the base of the tasks that move the box `obj` with this expert (success = the task's
`in_target` and the gripper far). `put_plate`, `plate_top` and `in_plate` are the plate's (the container's) pieces
for PickPlaceSinkToCounter and PickPlaceToasterToCounter.

goal layout used by the expert (f32 [8]): [0] gain, [1:4] initial object centre (m, world),
[4] gripper yaw for the grasp (rad, world), [5:7] place xy for the object centre (m, world),
[7] noise scale on the ee deltas.
"""
from __future__ import annotations

import abc

import jax
import jax.numpy as jp
import mujoco

from envs import appliances as ap
from envs import ik
from envs import kitchen_mjcf as km
from envs.tasks import base

NEAR = 0.012        # ee-grasp point distance that triggers closing (m)
HOLD_DIST = 0.05    # object centre within this of the ee counts as in hand (m)
HOVER = 0.10        # pre-grasp height above the grasp point (m)
# ee gain range: the ctrl-target IK loop lags the servos and oscillates above ~0.5.
GAIN = (0.3, 0.45)
STEP = 0.08         # the ee target is at most this far ahead of the ee (m)
CLEAR = 0.09        # ee distance out of the object along the fingers before retreating (m)
OPEN_GAP = 0.072    # finger gap above which the gripper counts as open (m)
TOUCH = 0.006       # a bottom within this of a surface counts as resting on it (m; only boxes collide)
IN_PLATE = 0.7 * km.PLATE_HALF[0]                  # box centre to plate centre, horizontal (m): RoboCasa's 0.7 x
                                                   # the receptacle's radius
PLATE_TOP = km.COUNTER_Z + 2 * km.PLATE_HALF[2]    # plate floor top when the plate lies on a counter (m, world)


def ry(a):
    """Rotation about the world y axis by a (rad) [3, 3]."""
    c, s = jp.cos(a), jp.sin(a)
    return jp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def obj_half(ctx, info, body: str):
    """Half sizes [3] (m) of the first geom of `body` in this episode (per-world geom_size)."""
    gid = int(ctx.mjm.body_geomadr[ctx.ids.body[body]])
    return info["fields"]["geom_size"][gid]


def corners(d, bid, half):
    """World positions [8, 3] of the bounding-box corners of body bid with half sizes half [3]."""
    signs = jp.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], jp.float32)
    return d.xpos[bid] + (signs * half) @ d.xmat[bid].reshape(3, 3).T


def bottom_z(ctx, d, info, body: str):
    """Height (m, world) of the lowest bounding-box corner of `body` (a box: first geom, this episode's size)."""
    return jp.min(corners(d, ctx.ids.body[body], obj_half(ctx, info, body))[:, 2])


def middle_side(rng, slot_y):
    """+1 or -1: the side (along y) of a counter slot at slot_y (m) that faces the middle of the counter (random for
    the middle slot), where a task puts the second thing it needs (the stove's box, the sink's plate)."""
    return jp.where(jp.abs(slot_y) > 0.9, -jp.sign(slot_y), jp.where(jax.random.bernoulli(rng), 1.0, -1.0))


def put_plate(ctx, qpos, xy, rng):
    """(qpos with the plate lying flat on a counter at xy [2] (m, world; 1 mm above it), the expert's place point
    [2] for the box's centre: within 1 cm of the plate's centre)."""
    z = km.COUNTER_Z + km.PLATE_HALF[2] + 0.001
    qpos = base.set_free(qpos, ctx.ids.plate_q, jp.concatenate([xy, jp.array([z])]))
    return qpos, xy + base.uniform(rng, -0.01, 0.01, (2,))


def plate_top(ctx, d):
    """Centre of the plate floor's top surface [3] (m, world)."""
    b = ctx.ids.body["plate"]
    return d.xpos[b] + d.xmat[b].reshape(3, 3)[:, 2] * km.PLATE_HALF[2]


def in_plate(ctx, d, info):
    """RoboCasa's "object in the container, container on the counter" for the box `obj` and the `plate`: the box's
    lowest corner within TOUCH of the plate floor's top and its centre within IN_PLATE of the plate's in xy; the
    plate's lowest corner within TOUCH of the counter top, its centre over a counter whose top collides (the slots'
    slab, the blender's and the pop-up toaster's runs). In the sink's basin (floor 15 mm up) the plate is not."""
    top = plate_top(ctx, d)
    near = jp.linalg.norm((d.xpos[ctx.ids.body["obj"]] - top)[:2]) < IN_PLATE
    rests = jp.abs(bottom_z(ctx, d, info, "obj") - top[2]) < TOUCH
    p = d.xpos[ctx.ids.body["plate"]]
    runs = ((-1.5, 1.5), ap.BLENDER_Y, ap.POPUP_Y)
    over = (p[0] > km.COUNTER_X) & (p[0] < km.WALL_X) & jp.any(jp.array([(p[1] > a) & (p[1] < b) for a, b in runs]))
    plate_bottom = jp.min(corners(d, ctx.ids.body["plate"], jp.asarray(km.PLATE_HALF))[:, 2])
    return near & rests & over & (jp.abs(plate_bottom - km.COUNTER_Z) < TOUCH)


def grasp_yaw(obj_yaw, robot_yaw):
    """Gripper yaw (rad): the object's yaw modulo pi/2, brought within pi/4 of the robot's yaw."""
    rel = obj_yaw - robot_yaw
    rel = rel - (jp.pi / 2) * jp.round(rel / (jp.pi / 2))
    return robot_yaw + rel


def make_goal(rng, obj_pos, obj_yaw, robot_yaw, place_xy):
    """Expert goal vector f32 [8] (see module doc): random gain and noise, latched waypoints."""
    k = jax.random.split(rng, 2)
    g = jp.zeros(base.GOAL_DIM).at[0].set(base.uniform(k[0], GAIN[0], GAIN[1]))
    g = g.at[1:4].set(obj_pos).at[4].set(grasp_yaw(obj_yaw, robot_yaw)).at[5:7].set(place_xy)
    return g.at[7].set(base.uniform(k[1], 0.02, 0.05))


def expert(ctx, d, info, rng, body: str, place_z, carry_z, pitch, retreat_offset, in_target,
           place_tol=(0.02, 0.02), settle_speed=None, near_dist=NEAR):
    """12-D arm-mode action of the pick-and-place expert for object `body`.

    place_z: object-centre height to release at (m); carry_z: object-centre height while
    carrying (m); pitch: gripper pitch while carrying (rad, 0 = pointing down);
    retreat_offset [3]: ee retreat point relative to the place point (m, world);
    in_target: bool, the object is where the task wants it (once released it is left there);
    place_tol: (xy, z) distance of the object centre from the place point that allows the release (m);
    settle_speed: if set, the release also waits until the object moves slower than this (m/s), so
    tall objects (the mug) are not let go while still swinging and tip over;
    near_dist: ee distance from the grasp point that triggers closing (m; smaller for a small knob).
    """
    goal = info["goal"]
    gain, obj0, yaw_g, noise = goal[0], goal[1:4], goal[4], goal[7]
    place = jp.concatenate([goal[5:7], jp.asarray(place_z)[None]])
    ids = ctx.ids
    pos, _ = ik.ee_pose(d, ids)
    obj = d.xpos[ids.body[body]]
    gap = base.finger_gap(ctx, d)
    fdof = int(ctx.mjm.jnt_dofadr[mujoco.mj_name2id(ctx.mjm, mujoco.mjtObj.mjOBJ_JOINT,
                                                     "finger_joint1")])
    fvel = jp.abs(d.qvel[fdof])

    # Phase predicates.
    in_hand = jp.linalg.norm(obj - pos) < HOLD_DIST
    gripping = in_hand & (gap > 0.01) & (gap < OPEN_GAP)
    held = gripping & ((fvel < 0.02) | (obj[2] > obj0[2] + 0.01))
    xy_err = jp.linalg.norm((obj - place)[:2])   # object centre to place point, horizontal (m)
    at_place = (xy_err < place_tol[0]) & (jp.abs(obj[2] - place[2]) < place_tol[1])
    if settle_speed is not None:
        bid = ctx.ids.body[body]
        vdof = int(ctx.mjm.jnt_dofadr[int(ctx.mjm.body_jntadr[bid])])
        at_place = at_place & (jp.linalg.norm(d.qvel[vdof:vdof + 3]) < settle_speed)
    is_open = gap > OPEN_GAP
    released = at_place | (is_open & (in_target | ((xy_err < 0.05) & (jp.abs(obj[2] - place[2]) < 0.06))))

    # Approach / descend / close at the latched grasp point (current height of the object).
    grasp = jp.concatenate([obj0[:2], obj[2:3]])
    lateral = jp.linalg.norm((pos - grasp)[:2])
    low = pos[2] < grasp[2] + HOVER - 0.02
    descend = (lateral < 0.012) | (low & (lateral < 0.03))
    t_approach = grasp + jp.array([0.0, 0.0, jp.where(descend, 0.0, HOVER)])
    near = jp.linalg.norm(pos - grasp) < near_dist

    # Carry (object-centre targets converted to ee targets by the measured offset).
    # Lifted: at carry height, or already carried away from where it lay (lowering onto the place point
    # must not send the target back to the start).
    lifted = (obj[2] > carry_z - 0.015) | (jp.linalg.norm((obj - obj0)[:2]) > 0.04)
    # Lower once over the place point; once lowering, keep lowering unless the object drifts > 4 cm off
    # (no up-and-down hunting around the 2 cm gate).
    over = (xy_err < 0.02) | ((xy_err < 0.04) & (obj[2] < carry_z - 0.01))
    t_obj = jp.where(lifted, jp.where(over, place, place.at[2].set(carry_z)),
                     jp.concatenate([obj0[:2], jp.asarray(carry_z)[None]]))
    t_carry = pos + (t_obj - obj)

    # Retreat: back out along the fingers (-ee z) until clear of the object, then away.
    lift_frac = jp.clip((obj[2] - obj0[2]) / jp.maximum(carry_z - obj0[2], 1e-3), 0.0, 1.0)
    tilt = jp.where(held | released, pitch * lift_frac, 0.0)
    mat = base.rz(yaw_g) @ ry(-tilt) @ base.DOWN
    out = -mat[:, 2]
    clear = jp.dot(pos - obj, out) > CLEAR
    t_retreat = jp.where(is_open, jp.where(clear, place + retreat_offset, pos + 0.05 * out), pos)
    target = jp.where(released, t_retreat,
                      jp.where(held, t_carry, jp.where(gripping, pos, t_approach)))
    step = target - pos   # carrot at most STEP ahead: bounded speed, no jerks with a load
    target = pos + step * jp.minimum(1.0, STEP / jp.maximum(jp.linalg.norm(step), 1e-6))
    close = (~released) & (near | (in_hand & (gap < OPEN_GAP)))

    return base.ee_action(ctx, d, target, mat, close, gain, rng, noise)


class BoxTask(base.Task):
    """A pick-and-place task on the box `obj` with the shared `expert`.

    Success: `in_target` (the task's predicate on privileged state) and the gripper far (ee > 0.25 m from
    the box, RoboCasa's "gripper far"). Subclasses set the expert's heights (m, box centre), carry pitch (rad)
    and retreat offset (m, world), and implement `init` and `in_target`.
    """

    category = "pick-and-place"
    place_z = 0.0            # box centre at release (m)
    carry_z = 0.0            # box centre while carrying (m)
    pitch = 0.0              # gripper pitch while carrying (rad)
    retreat = (-0.30, 0.0, 0.12)   # ee retreat point relative to the place point (m)

    @abc.abstractmethod
    def in_target(self, ctx, d, info):
        """bool: the box is where the task wants it."""

    def success(self, ctx, d, info):
        far = base.gripper_far(ctx, d, d.xpos[ctx.ids.body["obj"]], 0.25)
        return self.in_target(ctx, d, info) & far

    def expert(self, ctx, d, info, rng):
        return expert(ctx, d, info, rng, "obj", self.place_z, self.carry_z, self.pitch, jp.asarray(self.retreat),
                      self.in_target(ctx, d, info))


class PlateTask(BoxTask):
    """A `BoxTask` whose target is the plate (PickPlaceSinkToCounter, PickPlaceToasterToCounter): `in_target` is
    `in_plate`; the box is released with its centre 5 cm over the plate floor's top (its bottom ~1.5 cm above it)."""

    place_z = PLATE_TOP + 0.05

    def in_target(self, ctx, d, info):
        return in_plate(ctx, d, info)
