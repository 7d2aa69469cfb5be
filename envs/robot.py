"""PandaOmron MJCF: Franka Panda arm + Panda gripper on an Omron holonomic base with torso lift.

Kinematics, inertias, joint ranges and visual meshes are read at run time from the installed
`robosuite` package (located with importlib, never imported: it lacks its dependencies here).
Meshes are visual only (contype = conaffinity = 0); the only robot colliders are two finger boxes.

Joints (qpos order): base_x, base_y (slides, world axes, m), base_yaw (hinge, rad), torso (slide,
0..0.34 m), joint1..joint7 (rad), finger_joint1 (0..0.04 m), finger_joint2 (-0.04..0 m).
Actuators (ctrl order): the same 13 joints as position servos. Base and torso servos receive
targets integrated from velocity commands in `envs.env`.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import xml.etree.ElementTree as ET

from envs import collision

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
BASE_JOINTS = ("base_x", "base_y", "base_yaw", "torso")
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
# Arm home pose: gripper pointing down in front of the robot (rad).
ARM_HOME = (0.0, -0.35, 0.0, -2.3, 0.0, 1.95, 0.785)
TORSO_RANGE = (0.0, 0.34)
ARM_KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
ARM_DAMP = (80, 80, 60, 60, 30, 30, 20)


@functools.lru_cache(maxsize=1)
def robosuite_assets() -> str:
    """Path of robosuite's `models/assets` directory (raises FileNotFoundError if absent)."""
    spec = importlib.util.find_spec("robosuite")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("robosuite is not installed: its Panda/Omron assets are required")
    path = os.path.join(list(spec.submodule_search_locations)[0], "models", "assets")
    if not os.path.isdir(path):
        raise FileNotFoundError(f"robosuite assets not found at {path}")
    return path


def _attrs(el: ET.Element, keys) -> str:
    return " ".join(f'{k}="{el.get(k)}"' for k in keys if el.get(k) is not None)


def _arm_bodies(body: ET.Element, meshes: list, depth: int = 0) -> str:
    """Converts robosuite's panda body tree (link0..right_hand) to our MJCF (recursive)."""
    name = body.get("name")
    out = [f'<body name="{name}" {_attrs(body, ("pos", "quat"))} gravcomp="1">']
    inertial = body.find("inertial")
    if inertial is not None:
        out.append(f'<inertial {_attrs(inertial, ("pos", "quat", "mass", "diaginertia"))}/>')
    for j in body.findall("joint"):
        i = ARM_JOINTS.index(j.get("name"))
        out.append(f'<joint name="{j.get("name")}" axis="{j.get("axis")}" range="{j.get("range")}" '
                   f'damping="{ARM_DAMP[i]}" armature="0.1"/>')
    for g in body.findall("geom"):
        if g.get("type") == "mesh" and (g.get("name") or "").endswith("_collision"):
            mesh = g.get("mesh")
            meshes.append((f"panda_{mesh}", os.path.join("robots", "panda", "meshes", f"{mesh}.stl")))
            shade = "0.92 0.92 0.94 1" if depth % 2 == 0 else "0.25 0.25 0.27 1"
            out.append(f'<geom type="mesh" mesh="panda_{mesh}" rgba="{shade}" {collision.VISUAL}/>')
    if name == "right_hand":
        out.append(_gripper(meshes))
    for child in body.findall("body"):
        out.append(_arm_bodies(child, meshes, depth + 1))
    out.append("</body>")
    return "\n".join(out)


def _gripper(meshes: list) -> str:
    """Panda gripper (robosuite `panda_gripper.xml` frames), box finger colliders, ee site, wrist cam."""
    root = ET.parse(os.path.join(robosuite_assets(), "grippers", "panda_gripper.xml")).getroot()
    g = root.find("worldbody/body")
    eef = g.find("body[@name='eef']")
    fingers = [g.find("body[@name='leftfinger']"), g.find("body[@name='rightfinger']")]
    meshes.append(("panda_hand", os.path.join("grippers", "meshes", "panda_gripper", "hand.stl")))
    meshes.append(("panda_finger", os.path.join("grippers", "meshes", "panda_gripper", "finger.stl")))
    out = [f'<body name="gripper" {_attrs(g, ("pos", "quat"))} gravcomp="1">',
           '<inertial pos="0 0 0.05" mass="0.3" diaginertia="0.001 0.001 0.001"/>',
           f'<geom type="mesh" mesh="panda_hand" quat="0.707107 0 0 0.707107" rgba="0.95 0.95 0.95 1" '
           f'{collision.VISUAL}/>',
           f'<site name="ee" pos="{eef.get("pos")}" size="0.006" rgba="1 0 0 0" group="3"/>',
           # Wrist camera (robosuite's eye_in_hand): on the hand, looking along the fingers.
           '<camera name="wrist" pos="0.06 0 0.0" xyaxes="0 -1 0 -1 0 0" fovy="75"/>']
    for k, f in enumerate(fingers):
        sign = 1 if k == 0 else -1
        j = f.find("joint")
        quat = 'quat="0 0 0 1"' if k == 1 else ""
        out += [f'<body name="{f.get("name")}" {_attrs(f, ("pos", "quat"))} gravcomp="1">',
                '<inertial pos="0 0 0.03" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>',
                f'<joint name="{j.get("name")}" type="slide" axis="0 1 0" range="{j.get("range")}" '
                'damping="20" armature="0.1"/>',
                f'<geom type="mesh" mesh="panda_finger" {quat} rgba="0.5 0.5 0.5 1" {collision.VISUAL}/>',
                f'<geom name="finger{k + 1}" type="box" size="0.010 0.006 0.020" '
                f'pos="0 {sign * 0.004:.4f} 0.038" friction="2 0.05 0.001" condim="4" solref="0.01 1" '
                f'rgba="0.4 0.4 0.4 0" {collision.GRIPPER}/>',
                "</body>"]
    out.append("</body>")
    return "\n".join(out)


def _base(meshes: list) -> str:
    """Omron base visuals (robosuite `omron_mobile_base.xml` offsets) and the torso lift."""
    root = ET.parse(os.path.join(robosuite_assets(), "bases", "omron_mobile_base.xml")).getroot()
    wheeled = root.find(".//body[@name='wheeled_base']")
    vis = []
    for i, g in enumerate(wheeled.findall("geom")):
        if g.get("type") != "mesh" or i > 4:  # the largest meshes (5-7, >1 MB) are left out
            continue
        name = f"omron_{i}"
        meshes.append((name, os.path.join("bases", "meshes", "omron_mobile_base", f"{name}.obj")))
        mat = root.find(f"asset/material[@name='{g.get('material')}']")
        rgba = mat.get("rgba") if mat is not None else "0.5 0.5 0.5 1"
        vis.append(f'<geom type="mesh" mesh="{name}" rgba="{rgba}" {collision.VISUAL}/>')
    return (f'<body name="wheeled_base" pos="{wheeled.get("pos")}">' + "\n".join(vis)
            + f'<geom type="box" size="0.33 0.23 0.12" pos="0 0 -0.05" rgba="0.2 0.2 0.22 1" '
            f'{collision.VISUAL}/></body>'
            '<geom type="cylinder" size="0.12 0.2" pos="-0.05 0 0.5" rgba="0.9 0.9 0.9 1" '
            f'{collision.VISUAL}/>')


def robot_mjcf(scene_camera: str) -> tuple[str, list]:
    """Returns (MJCF body text of the robot, [(mesh name, path relative to robosuite assets)]).

    `scene_camera` is a `<camera .../>` element mounted on the base (moves with the robot, like
    RoboCasa's robot0_agentview_left).
    """
    meshes: list = []
    root = ET.parse(os.path.join(robosuite_assets(), "robots", "panda", "robot.xml")).getroot()
    link0 = root.find(".//body[@name='link0']")
    arm = _arm_bodies(link0, meshes)
    body = f"""
<body name="base" pos="0 0 0">
  <inertial pos="-0.2 0 0.2" mass="40" diaginertia="2 2 2"/>
  <joint name="base_x" type="slide" axis="1 0 0" damping="50"/>
  <joint name="base_y" type="slide" axis="0 1 0" damping="50"/>
  <joint name="base_yaw" type="hinge" axis="0 0 1" damping="50"/>
  {_base(meshes)}
  {scene_camera}
  <body name="torso" pos="0 0 0.7">
    <inertial pos="0 0 -0.1" mass="5" diaginertia="0.1 0.1 0.1"/>
    <joint name="torso" type="slide" axis="0 0 1" range="{TORSO_RANGE[0]} {TORSO_RANGE[1]}" damping="100"/>
    <geom type="cylinder" size="0.1125 0.2" pos="-0.05 0 -0.2" rgba="0.85 0.85 0.85 1" {collision.VISUAL}/>
    {arm}
  </body>
</body>"""
    return body, meshes


def robot_actuators() -> str:
    """Position servos for base (x, y, yaw), torso, 7 arm joints and 2 fingers (13 actuators)."""
    acts = ['<position name="a_base_x" joint="base_x" kp="20000" kv="2000"/>',
            '<position name="a_base_y" joint="base_y" kp="20000" kv="2000"/>',
            '<position name="a_base_yaw" joint="base_yaw" kp="20000" kv="2000"/>',
            '<position name="a_torso" joint="torso" kp="20000" kv="1000"/>']
    acts += [f'<position name="a_{j}" joint="{j}" kp="{kp}"/>' for j, kp in zip(ARM_JOINTS, ARM_KP)]
    acts += ['<position name="a_finger1" joint="finger_joint1" kp="400" forcerange="-20 20" '
             'forcelimited="true" ctrlrange="0 0.04"/>',
             '<position name="a_finger2" joint="finger_joint2" kp="400" forcerange="-20 20" '
             'forcelimited="true" ctrlrange="-0.04 0"/>']
    return "\n".join(acts)
