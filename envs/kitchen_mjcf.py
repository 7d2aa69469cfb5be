"""Procedural kitchen MJCF: ONE model structure for every task, layout and episode.

World frame: x points from the robot to the back wall (wall face at x = 1.0 m), z up, the counter
front edge at x = 0.40 m, counter top at z = 0.90 m. Counter-top fixtures sit in five 0.6 m slots
along y (`SLOTS_Y`); per episode `envs.layout` permutes which fixture is in which slot by writing
per-world `body_pos` (and colours, lights, camera jitter) — the structure never changes, so one jit
compilation serves all tasks and layouts.

Fixtures (body name: parts): `stove` (4 knobs `knob0..3` on hinges about z, a `pan` on one of the 4 `BURNERS`),
`sink` (a basin on the counter; faucet lever `faucet_handle`, hinge about z), `microwave` (door `mw_door` hinge,
push button `mw_button` slide), `coffee` (tray + receptacle site `coffee_site`), `prep` (bare counter), `cabinet`
(wall cabinet over the prep slot; door `cab_door` hinge), `drawer` (under the counter, slide). Free objects: `obj`
(box, pick-place), `mug`, `plate` (the container of PickPlaceSinkToCounter and PickPlaceToasterToCounter). Beyond
the slots (+y) stand the small appliances of `envs.appliances`: the kettle, the dishwasher, the stand mixer, the
blender and its free `lid`, the toaster oven (door `to_door`), the pop-up `toaster`. At the other end stands the
`fridge` (door `fridge_door`, hinge about z on its counter side; only its handle bar `FRIDGE_BAR` collides).
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import os

import mujoco
import numpy as np

from envs import appliances, collision, robot
from envs.mjcf_parts import COUNTER_X, COUNTER_Z, PALETTE, WALL_X  # noqa: F401 (km.COUNTER_X etc. for the tasks)
from envs.mjcf_parts import Builder, counter_run, look_at

SLOTS_Y = (-1.2, -0.6, 0.0, 0.6, 1.2)
COUNTER_FIXTURES = ("stove", "sink", "microwave", "coffee", "prep")
KNOB_Y = (0.21, 0.07, -0.07, -0.21)   # knob offsets in the stove slot, robot's left to right
KNOB_NAMES = ("rear left", "front left", "front right", "rear right")
BURNERS = ((0.66, -0.15), (0.66, 0.15), (0.86, -0.15), (0.86, 0.15))   # burner centres, stove frame (m)
PAN_Z = 0.026             # pan bottom above the counter top (m; on the burner rings)
PAN_FLOOR_HALF = (0.09, 0.09, 0.006)   # pan floor half sizes (m); its top is the place surface
PAN_RIM_H = 0.04          # rim height (m)
DRAWER_RANGE = 0.30       # m
DOOR_RANGE = 2.0          # rad (cabinet door), RoboCasa normalises by pi/2
CAB_INTERIOR = ((0.64, 0.98), (-0.20, 0.20), (1.40, 1.83))  # x, y (slot-relative), z (m)
DRAWER_BIN = ((0.445, 0.90), (-0.24, 0.24), (0.635, 0.76))  # drawer inside at joint 0: x, y (slot-relative),
                                                            # z (floor top, wall top) (m); opening moves it by -x
OBJ_HALF = (0.025, 0.025, 0.035)   # nominal pick object half size (m)
MUG_HALF = (0.032, 0.032, 0.045)
COFFEE_SITE = (0.77, 0.0, 0.012)  # mug receptacle site in the coffee slot frame (m)
FRIDGE = ((0.32, 1.0), (-2.18, -1.52), 1.80)   # fridge cabinet x, y ranges and height (m); its door hinges at
                                               # (x0, y1) and swings its free edge (-y) toward the robot (-x)
FRIDGE_DOOR = (0.04, 0.04, 1.76)   # door thickness, bottom and top above the floor (m)
FRIDGE_RANGE = 1.6        # door travel (rad); RoboCasa normalises by pi/2
FRIDGE_BAR = (0.035, 0.0175, 0.95, 1.40)   # handle bar: its outer face's distance in front of the door's outer
                                           # face, half width, bottom, top (m)
FRIDGE_BAR_IN = 0.0475    # the bar's centre line, in from the door's free edge (m)
SINK_BASIN = ((0.58, 0.86), (-0.22, 0.02))   # basin inside, sink frame: x, y ranges (m)
SINK_FLOOR = 0.015        # basin floor top above the counter top (m): a plate in the basin is not "on the counter"
SINK_WALL = 0.10          # basin wall height above the counter top (m)
PLATE_HALF = (0.065, 0.065, 0.005)   # the plate's (container's) floor half sizes (m); its rim is drawn only
PLATE_RIM = 0.015         # rim height above the plate floor's top (m)
PLATE_PARK = (0.88, 3.30)  # where the plate waits when a task does not use it: the blender counter's back corner


def _room(b: Builder) -> str:
    b.palette["floor"] = "floor"
    g = ['<geom name="floor" type="plane" size="5 5 0.1" pos="0 0 0" ' + collision.STATIC + "/>",
         b.box((WALL_X, FRIDGE[1][0] - 0.1, 0), (WALL_X + 0.05, appliances.POPUP_Y[1] + 0.1, 2.4), "wall"),
         *counter_run(b, -1.5, 1.5, collision.STATIC)]
    return "\n".join(g)


def _stove(b: Builder) -> str:
    g = [b.box((0.42, -0.3, 0), (WALL_X, 0.3, 0.02), "dark")]
    for bx, by in BURNERS:
        g.append(b.geom("cylinder", (0.09, 0.004), (bx, by, 0.022), "steel", collision.VISUAL))
    for i, ky in enumerate(KNOB_Y):
        g.append(f'<body name="knob{i}" pos="0.5 {ky} 0.02">'
                 f'<joint name="knob{i}" type="hinge" axis="0 0 1" range="-3.1 3.1" damping="0.05" '
                 'frictionloss="0.02" armature="0.002"/>'
                 '<inertial pos="0 0 0.01" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
                 + b.geom("cylinder", (0.022, 0.006), (0, 0, 0.006), "steel", collision.VISUAL)
                 + b.box((-0.03, -0.006, 0.0), (0.03, 0.006, 0.026), "handle", collision.HANDLE,
                         'friction="1.5 0.05 0.001"')
                 + "</body>")
    # The pan (PickPlaceCounterToStove) sits on one burner, chosen per episode through its body_pos
    # (`envs.layout`); its floor collides with objects, its rim is drawn only.
    (fx, fy, fz), (rh, t) = PAN_FLOOR_HALF, (PAN_RIM_H, 0.006)
    g.append(f'<body name="pan" pos="{BURNERS[0][0]} {BURNERS[0][1]} {PAN_Z}">'
             + b.geom("box", (fx, fy, fz), (0, 0, fz), "steel", collision.STATIC)
             + b.box((-fx, -fy - t, 0), (fx, -fy, rh), "steel") + b.box((-fx, fy, 0), (fx, fy + t, rh), "steel")
             + b.box((-fx - t, -fy - t, 0), (-fx, fy + t, rh), "steel")
             + b.box((fx, -fy - t, 0), (fx + t, fy + t, rh), "steel")
             + "</body>")
    return '<body name="stove" pos="0 0 0.9">' + "\n".join(g) + "</body>"


def _sink(b: Builder) -> str:
    """The sink: a basin standing on the counter (floor and four walls `SINK_WALL` high; they collide with objects
    only, so the box of PickPlaceSinkToCounter must be lifted over them), the faucet behind it and the faucet lever
    `faucet_handle` right of it. The basin's right wall stays clear of the lever's sweep (it turns toward -y)."""
    (x0, x1), (y0, y1), (h, t) = SINK_BASIN[0], SINK_BASIN[1], (SINK_WALL, 0.015)
    g = [b.box((0.52, -0.24, 0), (0.92, 0.24, 0.004), "steel"),                       # deck (drawn only)
         b.box((x0, y0, 0), (x1, y1, SINK_FLOOR), "dark", collision.STATIC),           # basin floor
         b.box((x0 - t, y0 - t, 0), (x0, y1 + t, h), "steel", collision.STATIC),       # front wall
         b.box((x1, y0 - t, 0), (x1 + t, y1 + t, h), "steel", collision.STATIC),       # back wall
         b.box((x0, y0 - t, 0), (x1, y0, h), "steel", collision.STATIC),               # left wall
         b.box((x0, y1, 0), (x1, y1 + t, h), "steel", collision.STATIC),               # right wall
         b.box((0.93, -0.02, 0), (0.97, 0.02, 0.30), "steel"),
         b.box((0.78, -0.015, 0.27), (0.95, 0.015, 0.30), "steel"),
         '<body name="faucet_handle" pos="0.92 0.17 0.0">'
         '<joint name="faucet_handle" type="hinge" axis="0 0 1" range="0 1.57" damping="0.2" '
         'frictionloss="0.05"/>'
         '<inertial pos="-0.05 0 0.05" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>'
         + b.box((-0.02, -0.02, 0), (0.02, 0.02, 0.06), "steel")
         + b.box((-0.15, -0.011, 0.045), (0.0, 0.011, 0.065), "handle", collision.HANDLE)
         + "</body>"]
    return '<body name="sink" pos="0 0 0.9">' + "\n".join(g) + "</body>"


def _microwave(b: Builder) -> str:
    g = [b.box((0.62, -0.25, 0), (WALL_X - 0.02, 0.25, 0.30), "appliance"),
         b.box((0.612, 0.10, 0.02), (0.62, 0.24, 0.28), "dark"),
         '<body name="mw_door" pos="0.62 -0.25 0">'
         '<joint name="mw_door" type="hinge" axis="0 0 1" range="0 1.7" damping="1" frictionloss="0.2"/>'
         '<inertial pos="-0.01 0.17 0.15" mass="0.5" diaginertia="0.005 0.005 0.005"/>'
         + b.box((-0.02, 0.0, 0.02), (0.0, 0.34, 0.28), "dark")
         + b.box((-0.04, 0.30, 0.08), (-0.02, 0.32, 0.22), "handle")
         + "</body>",
         '<body name="mw_button" pos="0.612 0.17 0.10">'
         '<joint name="mw_button" type="slide" axis="1 0 0" range="0 0.012" stiffness="300" '
         'damping="3"/>'
         '<inertial pos="0 0 0" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>'
         + b.box((-0.014, -0.03, -0.025), (0.0, 0.03, 0.025), "accent", collision.HANDLE)
         + "</body>"]
    return '<body name="microwave" pos="0 0 0.9">' + "\n".join(g) + "</body>"


def _coffee(b: Builder) -> str:
    g = [b.box((0.88, -0.13, 0), (WALL_X - 0.01, 0.13, 0.42), "appliance"),
         b.box((0.68, -0.11, 0.31), (0.88, 0.11, 0.42), "appliance"),
         b.geom("cylinder", (0.02, 0.015), (0.77, 0, 0.295), "steel", collision.VISUAL),
         b.box((0.68, -0.11, 0), (0.88, 0.11, 0.012), "dark", collision.STATIC),
         f'<site name="coffee_site" pos="{" ".join(map(str, COFFEE_SITE))}" size="0.01" group="3"/>']
    return '<body name="coffee" pos="0 0 0.9">' + "\n".join(g) + "</body>"


def _prep(b: Builder) -> str:
    g = [b.box((0.7, -0.25, 0), (0.9, -0.05, 0.01), "accent")]  # a cutting board
    return '<body name="prep" pos="0 0 0.9">' + "\n".join(g) + "</body>"


def _cabinet(b: Builder) -> str:
    (x0, x1), (y0, y1), (z0, z1) = CAB_INTERIOR
    t = 0.02
    g = [b.box((x0 - t, y0 - t, z0 - t), (WALL_X, y1 + t, z0), "cabinet", collision.STATIC),
         b.box((x0 - t, y0 - t, z1), (WALL_X, y1 + t, z1 + t), "cabinet"),
         b.box((x0 - t, y0 - t, z0), (WALL_X, y0, z1), "cabinet", collision.STATIC),
         b.box((x0 - t, y1, z0), (WALL_X, y1 + t, z1), "cabinet", collision.STATIC),
         f'<body name="cab_door" pos="{x0 - t} {y1 + t} {z0 - t}">'
         f'<joint name="cab_door" type="hinge" axis="0 0 -1" range="0 {DOOR_RANGE}" damping="1" '
         'frictionloss="0.3"/>'
         '<inertial pos="-0.01 -0.22 0.23" mass="1" diaginertia="0.02 0.02 0.02"/>'
         + b.box((-0.02, -(y1 - y0) - 2 * t, 0), (0.0, 0.0, z1 - z0 + 2 * t), "cabinet")
         + b.box((-0.06, -0.40, 0.06), (-0.045, -0.385, 0.20), "handle", collision.HANDLE)
         + b.box((-0.045, -0.40, 0.06), (-0.02, -0.385, 0.075), "handle")
         + b.box((-0.045, -0.40, 0.185), (-0.02, -0.385, 0.20), "handle")
         + "</body>"]
    return '<body name="cabinet" pos="0 0 0">' + "\n".join(g) + "</body>"


def _drawer(b: Builder) -> str:
    (x0, x1), (y0, y1), (z0, z1) = DRAWER_BIN
    g = ['<body name="drawer" pos="0 0 0">'
         f'<joint name="drawer" type="slide" axis="-1 0 0" range="0 {DRAWER_RANGE}" damping="5" '
         'frictionloss="1"/>'
         '<inertial pos="0.65 0 0.7" mass="1" diaginertia="0.02 0.02 0.02"/>'
         + b.box((0.42, -0.26, 0.60), (0.445, 0.26, 0.84), "cabinet")
         + b.box((x0, y0, z0 - 0.015), (x1, y1, z0), "dark", collision.STATIC)
         + b.box((x0, y0 - 0.01, z0 - 0.015), (x1, y0, z1), "dark", collision.STATIC)
         + b.box((x0, y1, z0 - 0.015), (x1, y1 + 0.01, z1), "dark", collision.STATIC)
         + b.box((0.375, -0.008, 0.70), (0.39, 0.008, 0.80), "handle", collision.HANDLE)
         + b.box((0.39, -0.008, 0.70), (0.42, 0.008, 0.715), "handle")
         + b.box((0.39, -0.008, 0.785), (0.42, 0.008, 0.80), "handle")
         + "</body>"]
    return "\n".join(g)


def _fridge(b: Builder) -> str:
    """A fridge beyond the counter's -y end. Only the door's vertical handle bar collides with the fingers (the panel
    is drawn only, so flailing rarely shuts the door; CloseFridge pushes the bar)."""
    (x0, x1), (y0, y1), h = FRIDGE
    t, zb, zt = FRIDGE_DOOR
    bar, hw, zb0, zb1 = FRIDGE_BAR
    w = y1 - y0 - 0.01
    g = [b.box((x0, y0, 0), (x1, y1, h), "appliance"),
         b.box((x0 + 0.01, y1, 0), (x1, y1 + 0.02, COUNTER_Z), "dark"),      # gap strip to the counter
         f'<body name="fridge_door" pos="{x0} {y1} 0">'
         f'<joint name="fridge_door" type="hinge" axis="0 0 -1" range="0 {FRIDGE_RANGE}" damping="8" '
         'frictionloss="0.5"/>'
         f'<inertial pos="{-t / 2} {-w / 2} {(zb + zt) / 2}" mass="3" diaginertia="0.8 0.8 0.1"/>'
         + b.box((-t, -w, zb), (0, 0, zt), "appliance")
         + b.box((-t - bar, -w + FRIDGE_BAR_IN - hw, zb0), (-t - 0.02, -w + FRIDGE_BAR_IN + hw, zb1), "handle",
                 collision.HANDLE)
         + b.box((-t - 0.02, -w + 0.04, zb0), (-t, -w + 0.055, zb0 + 0.015), "handle")
         + b.box((-t - 0.02, -w + 0.04, zb1 - 0.015), (-t, -w + 0.055, zb1), "handle")
         + b.box((-t - 0.001, -w, 1.05), (-t, 0, 1.06), "dark")             # freezer line
         + "</body>"]
    return "\n".join(g)


def _objects(b: Builder) -> str:
    o = ('<body name="obj" pos="0.55 0 0.95"><freejoint name="obj"/>'
         + b.geom("box", OBJ_HALF, (0, 0, 0), "object", collision.OBJECT,
                  'mass="0.1" friction="1.5 0.01 0.001" condim="3"')
         + "</body>")
    m = ('<body name="mug" pos="0.55 0.3 0.95"><freejoint name="mug"/>'
         + b.geom("box", MUG_HALF, (0, 0, 0), "mug", collision.OBJECT,
                  'mass="0.15" friction="1.5 0.01 0.001" condim="3"')
         + b.box((-0.01, MUG_HALF[1], -0.025), (0.01, MUG_HALF[1] + 0.025, 0.025), "mug")
         + "</body>")
    (px, py, pz), r = PLATE_HALF, 0.006
    p = (f'<body name="plate" pos="{PLATE_PARK[0]} {PLATE_PARK[1]} {COUNTER_Z + pz}"><freejoint name="plate"/>'
         + b.geom("box", PLATE_HALF, (0, 0, 0), "accent", collision.OBJECT,
                  'mass="0.2" friction="1.0 0.01 0.001" condim="3"')
         + b.box((-px, -py, pz), (px, -py + r, pz + PLATE_RIM), "accent")
         + b.box((-px, py - r, pz), (px, py, pz + PLATE_RIM), "accent")
         + b.box((-px, -py + r, pz), (-px + r, py - r, pz + PLATE_RIM), "accent")
         + b.box((px - r, -py + r, pz), (px, py - r, pz + PLATE_RIM), "accent")
         + "</body>")
    return o + m + p


SCENE_CAM_POS = (-0.55, 0.30, 1.75)       # base frame (m)
SCENE_CAM_TARGET = (0.75, -0.05, 0.95)


@dataclasses.dataclass(frozen=True)
class Kitchen:
    """The compiled kitchen: MuJoCo model plus palette slot of every kitchen geom (-1 = robot), and `fingerprint`:
    12 hex digits of the SHA-256 of its MJCF (mesh paths relative to robosuite's assets, so the same on every
    machine). Any change to the scene's geometry, colours, joints or physics options changes it; collected datasets
    record it (dem_jax/data/collect.py) so that data from an older kitchen is not mixed with or mistaken for current data."""
    mj_model: mujoco.MjModel
    geom_palette: np.ndarray   # int32 [ngeom]
    fingerprint: str


@functools.lru_cache(maxsize=4)
def build(timestep: float = 0.01) -> Kitchen:
    """Compiles the kitchen + PandaOmron MJCF (cached)."""
    b = Builder()
    cam = (f'<camera name="scene" pos="{" ".join(map(str, SCENE_CAM_POS))}" '
           f'xyaxes="{look_at(SCENE_CAM_POS, SCENE_CAM_TARGET)}" fovy="60"/>')
    body, meshes = robot.robot_mjcf(cam)
    root = robot.robosuite_assets()
    assets = "".join(f'<mesh name="{n}" file="{os.path.join(root, p)}"/>' for n, p in meshes)
    fixtures = "\n".join([_room(b), _stove(b), _sink(b), _microwave(b), _coffee(b), _prep(b),
                          _cabinet(b), _drawer(b), appliances.side(b), appliances.dishwasher(b), appliances.mixer(b),
                          appliances.blender(b), appliances.toaster_oven(b), appliances.popup_toaster(b),
                          _fridge(b),
                          _objects(b)])
    xml = f"""<mujoco model="dem_kitchen">
<compiler angle="radian" autolimits="true"/>
<option timestep="{timestep}" integrator="implicitfast" iterations="6" ls_iterations="8">
  <flag eulerdamp="disable"/>
</option>
<custom><numeric name="max_contact_points" data="24"/><numeric name="max_geom_pairs" data="12"/></custom>
<visual><headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4"/></visual>
<asset>{assets}<material name="default" rgba="1 1 1 1"/></asset>
<worldbody>
<light name="light0" pos="0.3 0.5 2.4" dir="0.3 -0.1 -1" diffuse="0.6 0.6 0.6" directional="false"
  cutoff="80" castshadow="false"/>
<light name="light1" pos="-0.5 -0.8 2.2" dir="0.5 0.3 -1" diffuse="0.3 0.3 0.3" directional="true"
  castshadow="false"/>
{fixtures}
{body}
</worldbody>
<actuator>{robot.robot_actuators()}</actuator>
</mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    pal = np.full((m.ngeom,), -1, np.int32)
    for name, slot in b.palette.items():
        pal[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)] = PALETTE.index(slot)
    digest = hashlib.sha256(xml.replace(root, "<robosuite assets>").encode()).hexdigest()[:12]
    return Kitchen(mj_model=m, geom_palette=pal, fingerprint=digest)
