"""Name -> index tables of the kitchen model (qpos / dof / body / geom / site addresses)."""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs import kitchen_mjcf, robot

FIXTURE_JOINTS = ("knob0", "knob1", "knob2", "knob3", "faucet_handle", "mw_door", "mw_button",
                  "cab_door", "drawer", "kettle_switch", "fridge_door", "dw_rack", "mixer_head",
                  "to_door")


@dataclasses.dataclass(frozen=True)
class Ids:
    """Static index tables (numpy ints) used by env, tasks and experts."""
    base_q: np.ndarray     # qpos adr of base_x, base_y, base_yaw, torso [4]
    arm_q: np.ndarray      # [7]
    arm_v: np.ndarray      # dof adr of arm joints [7]
    finger_q: np.ndarray   # [2]
    fix_q: dict            # fixture joint name -> qpos adr
    obj_q: int             # qpos adr of obj free joint (pos 3 + quat 4)
    mug_q: int
    lid_q: int             # the blender lid's free joint
    plate_q: int           # the plate's free joint (the container of the sink and toaster pick-place tasks)
    ctrl_base: np.ndarray  # actuator ids [4]
    ctrl_arm: np.ndarray   # [7]
    ctrl_finger: np.ndarray  # [2]
    body: dict             # body name -> id
    site: dict             # site name -> id
    geom: dict             # named collision geoms -> id (finger1, finger2)
    arm_range: np.ndarray  # [7, 2] joint limits (rad)
    fixture_bodies: tuple  # counter fixtures in kitchen_mjcf.COUNTER_FIXTURES order (body ids)


def _jq(m, name):
    return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])


def _jv(m, name):
    return int(m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])


def _act(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)


def make(m: mujoco.MjModel) -> Ids:
    """Builds the index tables of a compiled kitchen model."""
    bodies = {m.body(i).name: i for i in range(m.nbody)}
    sites = {m.site(i).name: i for i in range(m.nsite)}
    arm_j = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in robot.ARM_JOINTS]
    return Ids(
        base_q=np.array([_jq(m, j) for j in robot.BASE_JOINTS]),
        arm_q=np.array([_jq(m, j) for j in robot.ARM_JOINTS]),
        arm_v=np.array([_jv(m, j) for j in robot.ARM_JOINTS]),
        finger_q=np.array([_jq(m, j) for j in robot.FINGER_JOINTS]),
        fix_q={j: _jq(m, j) for j in FIXTURE_JOINTS},
        obj_q=_jq(m, "obj"), mug_q=_jq(m, "mug"), lid_q=_jq(m, "lid"), plate_q=_jq(m, "plate"),
        ctrl_base=np.array([_act(m, f"a_{j}") for j in robot.BASE_JOINTS]),
        ctrl_arm=np.array([_act(m, f"a_{j}") for j in robot.ARM_JOINTS]),
        ctrl_finger=np.array([_act(m, "a_finger1"), _act(m, "a_finger2")]),
        body=bodies, site=sites,
        geom={n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("finger1", "finger2")},
        arm_range=np.array(m.jnt_range[arm_j]),
        fixture_bodies=tuple(bodies[f] for f in kitchen_mjcf.COUNTER_FIXTURES),
    )
