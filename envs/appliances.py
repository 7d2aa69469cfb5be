"""The small appliances beyond the counter slots (MJCF builders and their constants; `envs.kitchen_mjcf` puts them
in the kitchen): the side counter `SIDE_Y` (drawn only) with the `kettle` on it (switch lever `kettle_switch`, hinge
about y; its xy per episode) and the `dishwasher` under it (door drawn open flat; top rack `dw_rack` on a slide
toward the robot, only its handle bar collides); past it the counter run `MIXER_Y` (drawn only) with the
`stand_mixer` (head `mixer_head`, hinge about y at its back; only its handle post collides; its xy per episode);
then the counter run `BLENDER_Y`, whose top collides, with the `blender` (its jar's top collides; its xy per
episode) and the free `lid` (a square plate with a knob on top, where the fingers pinch it); last the counter run
`TOASTER_Y` (drawn only) with the `toaster_oven` (door `to_door`, hinge about y at its front bottom edge; only the
door's handle bar collides; its xy per episode); past it the counter run `POPUP_Y`, whose top collides, with the
pop-up `toaster` (two slots whose floors and walls collide with objects; its xy per episode).

Frames as in `envs.kitchen_mjcf`: x from the robot to the wall, z up, positions in m.
"""
from __future__ import annotations

import numpy as np

from envs import collision
from envs.mjcf_parts import COUNTER_X, COUNTER_Z, WALL_X, Builder, counter_run

SIDE_Y = (1.5, 2.1)       # the side counter beyond the slots (y range, m): small appliances
KETTLE_XY = ((0.66, 0.78), (1.68, 1.92))   # kettle centre ranges (x, y; m), drawn per episode
SWITCH = (-0.07, 0.21, 0.25)   # kettle switch hinge (x, z in the kettle frame; m), its rest tilt up (rad)
SWITCH_LEVER = 0.06       # switch lever length toward the robot (m)
SWITCH_THICK = 0.012      # switch lever thickness (m): its top face is this above the hinge
SWITCH_RANGE = 0.35       # switch travel (rad); "on" at >= 0.95 of it
DW_Y = 1.8                # dishwasher centre (y, m), under the side counter; it is SIDE_Y's width (0.6 m)
DW_RACK_RANGE = 0.30      # top rack travel toward the robot (m); RoboCasa's "out" >= 0.95 of it, "in" <= 0.05
DW_HANDLE = (0.433, 0.0, 0.65)   # rack handle bar centre in the rack body frame at travel 0 (m); the bar is 16 mm
                                 # deep and wide, 10 cm tall
MIXER_Y = (2.1, 2.6)      # the mixer counter beyond the side counter (y range, m)
MIXER_XY = ((-0.03, 0.03), (2.27, 2.43))   # stand mixer body position ranges (x offset, y; m), drawn per episode
MIXER_HINGE = (0.70, 0.27)   # head hinge (x, z above the counter top; mixer frame, m): the head points at the robot
MIXER_GRIP = (-0.20, 0.11)   # the head's handle post centre from the hinge (x, z; head frame, m); 16 mm square
MIXER_RANGE = 1.0         # head tilt (rad); RoboCasa's "open" is > 0.99 of it
BLENDER_Y = (2.6, 3.4)    # the blender counter beyond the mixer's (y range, m); its top collides
BLENDER_XY = ((0.64, 0.70), (2.95, 3.05))   # blender centre ranges (x, y; m), drawn per episode
JAR = (0.06, 0.24)        # the jar's half width (square) and its top above the counter top (m)
LID_PLATE = (0.066, 0.008)   # lid plate half width (square) and half thickness (m)
LID_KNOB = (0.02, 0.02)   # knob on the plate's centre: half width (square) and half height (m)
LID_GRIP = 0.028          # the lid body's origin (where the fingers pinch the knob) above the plate's top (m)
LID_CLOSED_Z = COUNTER_Z + JAR[1] + 2 * LID_PLATE[1] + LID_GRIP   # lid origin height when on the jar (m, world)
TOASTER_Y = (3.4, 4.0)    # the toaster oven's counter run beyond the blender's (y range, m; drawn only)
TOASTER_XY = ((0.68, 0.74), (3.60, 3.80))   # toaster oven centre ranges (x, y; m), drawn per episode
OVEN = (0.16, 0.21, 0.25)  # oven half depth (x), half width (y) and height above the counter (m)
TO_HINGE_Z = 0.05         # door hinge height above the counter, at the oven's front face (m)
TO_DOOR_Y = -0.02         # the door's centre from the oven's (y, m): the control panel takes its right side
TO_DOOR = (0.012, 0.19, 0.17)   # door thickness, half width, height (m)
TO_HANDLE = (0.025, 0.14, 0.145)   # handle bar (16 mm square, along y): its centre in front of the door's outer
                                   # face, half length, height along the door from the hinge (m)
TO_RANGE = 1.0            # door travel (rad): it opens down toward the robot and rests on its stop at 57 degrees
POPUP_Y = (4.0, 4.6)      # the pop-up toaster's counter run beyond the toaster oven's (y range, m); its top collides
POPUP_XY = ((0.70, 0.76), (4.38, 4.46))   # pop-up toaster centre ranges (x, y; m), drawn per episode
POPUP_SLOTS = (-0.045, 0.045)   # the two slots' centres along x (toaster frame, m); each 7 x 16 cm inside
POPUP_SLOT = (0.035, 0.08)      # slot inside half sizes (x, y; m)
POPUP_FLOOR = 0.11        # slot floor top above the counter top (m)
POPUP_TOP = 0.15          # the toaster's top (and the slot walls' top) above the counter top (m)


def side(b: Builder) -> str:
    """The side counter (drawn only) and the kettle on it."""
    (y0, y1), (sx, sz, tilt) = SIDE_Y, SWITCH
    g = [*counter_run(b, y0, y1, front=False),
         f'<body name="kettle" pos="{np.mean(KETTLE_XY[0])} {np.mean(KETTLE_XY[1])} {COUNTER_Z}">',
         b.geom("cylinder", (0.085, 0.01), (0, 0, 0.01), "dark", collision.VISUAL),
         b.geom("cylinder", (0.07, 0.095), (0, 0, 0.115), "steel", collision.VISUAL),
         b.geom("cylinder", (0.045, 0.008), (0, 0, 0.218), "dark", collision.VISUAL),
         b.box((0.06, -0.012, 0.15), (0.115, 0.012, 0.175), "steel"),        # spout, toward the wall
         b.box((-0.125, -0.012, 0.06), (-0.105, 0.012, 0.20), "dark"),       # handle, toward the robot
         b.box((-0.125, -0.012, 0.19), (-0.06, 0.012, 0.205), "dark"),
         b.box((-0.125, -0.012, 0.05), (-0.06, 0.012, 0.07), "dark"),
         f'<body name="kettle_switch" pos="{sx} 0 {sz}" euler="0 {tilt} 0">'
         f'<joint name="kettle_switch" type="hinge" axis="0 -1 0" range="0 {SWITCH_RANGE}" stiffness="0.5" '
         'damping="0.01" armature="0.0005"/>'
         f'<inertial pos="{-SWITCH_LEVER / 2} 0 0.006" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>'
         + b.box((-SWITCH_LEVER, -0.012, 0), (0, 0.012, SWITCH_THICK), "accent", collision.HANDLE)
         + "</body></body>"]
    return "\n".join(g)


def dishwasher(b: Builder) -> str:
    """A dishwasher under the side counter, its door drawn open flat toward the robot. The top rack slides out by
    -x (`DW_RACK_RANGE`); only its front handle bar collides with the fingers (SlideDishwasherRack)."""
    hx, hy, hz = DW_HANDLE
    x0, x1, w, zr = 0.475, 0.93, 0.26, 0.60   # rack front / back face (x), half width (y), floor top (z) (m)
    g = [f'<body name="dishwasher" pos="0 {DW_Y} 0">',
         b.box((COUNTER_X + 0.09, -0.30, 0), (WALL_X, 0.30, 0.10), "dark"),                 # toe kick
         b.box((COUNTER_X + 0.05, -0.30, 0.10), (0.97, 0.30, 0.12), "steel"),              # tub floor
         b.box((0.95, -0.30, 0.12), (0.97, 0.30, 0.86), "steel"),                          # tub back
         b.box((COUNTER_X + 0.05, -0.30, 0.12), (0.97, -0.28, 0.86), "steel"),             # tub sides
         b.box((COUNTER_X + 0.05, 0.28, 0.12), (0.97, 0.30, 0.86), "steel"),
         b.box((COUNTER_X + 0.05, -0.30, 0.74), (COUNTER_X + 0.07, 0.30, 0.86), "appliance"),  # control panel
         b.box((-0.10, -0.29, 0.08), (COUNTER_X + 0.05, 0.29, 0.11), "appliance"),          # door, open flat
         b.box((-0.08, -0.27, 0.11), (COUNTER_X + 0.03, 0.27, 0.115), "steel"),            # its inner liner
         b.box((0.50, -0.26, 0.25), (0.93, 0.26, 0.26), "steel"),                          # bottom rack
         f'<body name="dw_rack" pos="0 0 0">'
         f'<joint name="dw_rack" type="slide" axis="-1 0 0" range="0 {DW_RACK_RANGE}" damping="5" frictionloss="1"/>'
         f'<inertial pos="{(x0 + x1) / 2} 0 {zr + 0.04}" mass="1" diaginertia="0.02 0.02 0.02"/>'
         + b.box((x0, -w, zr - 0.005), (x1, w, zr), "steel")                               # rack floor and rails
         + b.box((x0, -w, zr), (x1, -w + 0.01, zr + 0.08), "steel")
         + b.box((x0, w - 0.01, zr), (x1, w, zr + 0.08), "steel")
         + b.box((x0, -w, zr), (x0 + 0.01, w, zr + 0.08), "steel")
         + b.box((x1 - 0.01, -w, zr), (x1, w, zr + 0.08), "steel")
         + b.geom("cylinder", (0.04, 0.05), (0.62, -0.12, zr + 0.05), "mug", collision.VISUAL)   # two cups
         + b.geom("cylinder", (0.04, 0.05), (0.75, 0.10, zr + 0.05), "accent", collision.VISUAL)
         + b.box((hx - 0.008, hy - 0.008, hz - 0.05), (hx + 0.008, hy + 0.008, hz + 0.05), "handle", collision.HANDLE)
         + b.box((hx + 0.008, hy - 0.008, hz - 0.05), (x0, hy + 0.008, hz - 0.035), "handle")
         + b.box((hx + 0.008, hy - 0.008, hz + 0.035), (x0, hy + 0.008, hz + 0.05), "handle")
         + "</body></body>"]
    return "\n".join(g)


def mixer(b: Builder) -> str:
    """A counter run beyond the side counter with a tilt-head stand mixer on it (drawn only); the head hinges about
    +y at its back (`MIXER_HINGE`) and only the handle post on top of its front collides (OpenStandMixerHead). The
    joint's friction holds the head at any tilt against its weight."""
    (hx, hz), (px, pz) = MIXER_HINGE, MIXER_GRIP
    g = [*counter_run(b, *MIXER_Y),
         f'<body name="stand_mixer" pos="0 {np.mean(MIXER_XY[1])} {COUNTER_Z}">',
         b.box((hx - 0.26, -0.09, 0), (hx + 0.07, 0.09, 0.03), "appliance"),                 # foot
         b.box((hx - 0.04, -0.055, 0.03), (hx + 0.07, 0.055, hz), "appliance"),              # column
         b.geom("cylinder", (0.075, 0.055), (hx - 0.16, 0, 0.085), "steel", collision.VISUAL),   # bowl
         f'<body name="mixer_head" pos="{hx} 0 {hz}">'
         f'<joint name="mixer_head" type="hinge" axis="0 1 0" range="0 {MIXER_RANGE}" damping="0.2" '
         'frictionloss="0.15"/>'
         '<inertial pos="-0.03 0 0.04" mass="0.3" diaginertia="0.003 0.003 0.003"/>'
         + b.box((-0.27, -0.06, 0), (0.07, 0.06, 0.08), "appliance")                        # head
         + b.box((-0.17, -0.008, -0.12), (-0.154, 0.008, 0), "steel")                      # beater shaft
         + b.box((px - 0.008, -0.008, 0.08), (px + 0.008, 0.008, 2 * pz - 0.08), "handle", collision.HANDLE,
                 'friction="2 0.05 0.001"')
         + "</body></body>"]
    return "\n".join(g)


def blender(b: Builder) -> str:
    """The counter run `BLENDER_Y` (its top collides), the blender on it (base drawn only; the jar a box whose top
    collides) and its lid, a free body (plate + knob, both colliding) that starts on the jar."""
    (y0, y1), (w, top), (pw, pt), (kw, kh) = BLENDER_Y, JAR, LID_PLATE, LID_KNOB
    x, y = (np.mean(r) for r in BLENDER_XY)
    g = [*counter_run(b, y0, y1, collision.STATIC),
         f'<body name="blender" pos="{x} {y} {COUNTER_Z}">',
         b.box((-0.085, -0.085, 0), (0.085, 0.085, 0.07), "appliance"),              # motor base
         b.box((-0.086, -0.03, 0.025), (-0.084, 0.03, 0.045), "dark"),               # its buttons
         b.box((-w, -w, 0.07), (w, w, top), "steel", collision.STATIC),              # jar
         b.box((-w - 0.004, -w - 0.004, top - 0.012), (w + 0.004, w + 0.004, top), "steel"),   # rim
         b.box((-0.016, w, 0.10), (0.016, w + 0.05, 0.21), "dark"),                  # handle
         "</body>",
         f'<body name="lid" pos="{x} {y} {LID_CLOSED_Z}"><freejoint name="lid"/>'
         + b.geom("box", (pw, pw, pt), (0, 0, -LID_GRIP - pt), "dark", collision.OBJECT,
                  'mass="0.06" friction="1.5 0.01 0.001" condim="3"')
         + b.geom("box", (kw, kw, kh), (0, 0, -LID_GRIP + kh), "accent", collision.OBJECT,
                  'mass="0.02" friction="1.5 0.01 0.001" condim="3"')
         + "</body>"]
    return "\n".join(g)


def toaster_oven(b: Builder) -> str:
    """The counter run `TOASTER_Y` (drawn only) and a toaster oven on it (drawn only); its door hinges about -y at
    the front face's bottom (`TO_HINGE_Z`), so opening tips its top toward the robot; only the horizontal handle bar
    near the door's top collides (CloseToasterOvenDoor pushes it). The joint's friction holds the door at any angle
    against its weight."""
    (dx, dy, h), (t, w, dh), (hx, hw, hz) = OVEN, TO_DOOR, TO_HANDLE
    g = [*counter_run(b, *TOASTER_Y),
         f'<body name="toaster_oven" pos="{np.mean(TOASTER_XY[0])} {np.mean(TOASTER_XY[1])} {COUNTER_Z}">',
         b.box((-dx, -dy, 0.03), (dx, dy, h), "appliance"),                                 # case
         b.box((-dx + 0.01, -dy + 0.01, 0), (-dx + 0.03, -dy + 0.03, 0.03), "dark"),        # feet
         b.box((-dx + 0.01, dy - 0.03, 0), (-dx + 0.03, dy - 0.01, 0.03), "dark"),
         b.box((-dx - 0.001, 0.13, 0.08), (-dx, 0.20, 0.22), "dark"),                       # control panel
         f'<body name="to_door" pos="{-dx} {TO_DOOR_Y} {TO_HINGE_Z}">'
         f'<joint name="to_door" type="hinge" axis="0 -1 0" range="0 {TO_RANGE}" damping="0.5" frictionloss="0.3"/>'
         f'<inertial pos="{-t / 2} 0 {dh / 2}" mass="0.15" diaginertia="0.002 0.002 0.002"/>'
         + b.box((-t, -w + 0.02, 0), (0, w - 0.02, dh), "appliance")                        # frame
         + b.box((-t - 0.001, -w + 0.05, 0.03), (-t, w - 0.05, dh - 0.04), "dark")          # window
         + b.box((-t - hx - 0.008, -hw, hz - 0.008), (-t - hx + 0.008, hw, hz + 0.008), "handle", collision.HANDLE)
         + b.box((-t - hx + 0.008, -hw, hz - 0.006), (-t, -hw + 0.012, hz + 0.006), "handle")   # its posts
         + b.box((-t - hx + 0.008, hw - 0.012, hz - 0.006), (-t, hw, hz + 0.006), "handle")
         + "</body></body>"]
    return "\n".join(g)


def popup_toaster(b: Builder) -> str:
    """The counter run `POPUP_Y` (its top collides) and a pop-up toaster on it: two slots along y (`POPUP_SLOTS`,
    `POPUP_SLOT`) whose floors and walls collide with objects only (the item stands in one and sticks out of the
    top); the case below the slot floors and the lever are drawn only."""
    (sx, sy), f, top, t = POPUP_SLOT, POPUP_FLOOR, POPUP_TOP, 0.02
    hx, hy = POPUP_SLOTS[1] + sx + t, sy + t               # outer half sizes (m)
    x, y = (np.mean(r) for r in POPUP_XY)
    g = [*counter_run(b, *POPUP_Y, collision.STATIC),
         f'<body name="toaster" pos="{x} {y} {COUNTER_Z}">',
         b.box((-hx, -hy, 0), (hx, hy, f - 0.02), "appliance"),                          # case (drawn only)
         b.box((-hx, -hy, f - 0.02), (hx, hy, f), "dark", collision.STATIC),              # slot floors
         b.box((-hx, -hy, f), (hx, -sy, top), "appliance", collision.STATIC),             # side walls
         b.box((-hx, sy, f), (hx, hy, top), "appliance", collision.STATIC),
         b.box((-hx, -sy, f), (-hx + t, sy, top), "appliance", collision.STATIC),         # front, middle, back
         b.box((-t / 2, -sy, f), (t / 2, sy, top), "appliance", collision.STATIC),
         b.box((hx - t, -sy, f), (hx, sy, top), "appliance", collision.STATIC),
         b.box((-0.03, -hy - 0.02, 0.07), (0.0, -hy, 0.09), "dark"),                     # lever (drawn only)
         "</body>"]
    return "\n".join(g)
