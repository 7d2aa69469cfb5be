"""KitchenEnv: batched MJX kitchen worlds with the RoboCasa PandaOmron action/state layout.

Action float32 [N, 12] (docs/kitchen.md has units): 0:3 base velocity (vx, vy in the base frame,
yaw rate; x1.0 m/s, x1.0 m/s, x1.5 rad/s), 3 torso velocity (x0.2 m/s), 4 control mode (>= 0.5:
base mode — base/torso commands applied; < 0.5: base holds), 5:8 ee position delta in the base
frame (x0.05 m per step), 8:11 ee rotation delta, axis-angle in the base frame (x0.5 rad per step),
11 gripper (>= 0.5 close). Continuous entries are clipped to [-1, 1]. Arm deltas apply in both
modes. State float32 [N, 16]: base pos (3, m), base quat (4, wxyz), ee pos in base frame (3, m),
ee quat in base frame (4; sign: the hemisphere of ``EE_QUAT_REF``), finger qpos (2, m).
"""
from __future__ import annotations

from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jp
import numpy as np
from jax.scipy.spatial.transform import Rotation
from mujoco import mjx

from envs import ik, kitchen_mjcf, layout, robot
from envs import ids as ids_mod
from envs.render import WARP_DEVICE_LOCK, Renderer, warp_graph_mode

POS_SCALE, ROT_SCALE = 0.05, 0.5
BASE_SCALE = np.array([1.0, 1.0, 1.5, 0.2], np.float32)
#: Reference of the state's ee quaternion sign (w, x, y, z): the gripper pointing down in the base frame (columns
#: x_ee = y_base, y_ee = x_base, z_ee = -z_base; a half turn about (1, 1, 0) / sqrt 2). q and -q are one rotation;
#: the state keeps the one in this quaternion's hemisphere, continuous around every pose the tasks use.
EE_QUAT_REF = np.array([0.0, 0.5 ** 0.5, 0.5 ** 0.5, 0.0], np.float32)
#: Warp impl buffer sizes = this factor x the JAX impl's contact / constraint-row counts (see KitchenEnv).
WARP_CONTACT_FACTOR = 2


@flax.struct.dataclass
class State:
    """Batched env state (leading axis N on every leaf)."""
    data: Any       # mjx.Data
    obs: dict       # images uint8 [N,2,H,W,3] (0 scene, 1 wrist), state float32 [N,16]
    reward: jax.Array
    done: jax.Array
    metrics: dict   # success bool [N], success_ever bool [N]
    info: dict      # task_id, step, seed int32 [N]; instr int32; goal f32 [N,G]; latch; fields; layout


class Ctx:
    """What tasks and experts see: index tables and model constants (static, not traced)."""

    def __init__(self, kit, ids):
        self.kit, self.ids, self.mjm = kit, ids, kit.mj_model


class KitchenEnv:
    """N kitchen worlds with one or several tasks (task i of world w = tasks[task_id[w]])."""

    def __init__(self, tasks: Sequence, num_worlds: int = 16, resolution: int = 64,
                 render: bool = True, seed_offset: int = 0, impl: str = "jax",
                 timestep: float = 0.01, substeps: int = 5, horizon: int | None = None,
                 graph_mode: str | None = None):
        if impl not in ("jax", "warp"):
            raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
        gm = warp_graph_mode(graph_mode)
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if abs(timestep * substeps - 0.05) > 1e-9:
            raise ValueError(f"timestep*substeps must be 0.05 s (20 Hz), got {timestep}*{substeps}")
        self.tasks = tuple(tasks)
        self.num_worlds, self.resolution, self.render_enabled = num_worlds, resolution, render
        self.seed_offset, self.impl, self.substeps = seed_offset, impl, substeps
        self.control_dt = 0.05
        self.kit = kitchen_mjcf.build(timestep)
        self.mjm = self.kit.mj_model
        self.ids = ids_mod.make(self.mjm)
        self.ctx = Ctx(self.kit, self.ids)
        self.horizon = horizon or max(t.horizon for t in self.tasks)
        # Episode length limit per task [control steps]: a mixed batch ends each world at its own task's
        # horizon (capped by ``horizon``); one task honours an explicit ``horizon`` as given.
        self.task_horizons = np.asarray([self.horizon if len(self.tasks) == 1 else min(t.horizon, self.horizon)
                                         for t in self.tasks], np.int32)
        self.task_id = 0 if len(self.tasks) == 1 else None
        # graph_mode: Warp's CUDA-graph capture (envs.render.warp_graph_mode); None = MJX's default (JAX ignores it)
        with WARP_DEVICE_LOCK:  # impl="warp" enters Warp's process-wide ScopedDevice (envs.render)
            self.mx = mjx.put_model(self.mjm, impl=impl, graph_mode=gm)
        if impl == "warp":
            # MuJoCo Warp sizes its contact / constraint buffers from naconmax (contacts of all worlds
            # together) / njmax (constraint rows per world); past them it drops contacts with "overflow"
            # warnings (defaults here: 48 / 64). Sized from the JAX impl's fixed per-world buffers.
            d0 = mjx.make_data(self.mjm)
            self.warp_sizes = dict(naconmax=WARP_CONTACT_FACTOR * int(d0._impl.contact.dist.shape[0]) * num_worlds,
                                   njmax=WARP_CONTACT_FACTOR * int(d0._impl.efc_J.shape[0]))
            self._static_geoms = _static_geoms(self.mjm)
        self.renderer = Renderer(self.mjm, num_worlds, resolution, graph_mode) if render else None
        self.reset_worlds = jax.jit(self._reset_worlds)
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step)
        self.step_physics = jax.jit(lambda s, a: self._step(s, a, render=False))

    # ---------------------------------------------------------------- helpers
    def _model(self, fields):
        # geom_aabb is [ngeom, 6] in MuJoCo / the JAX impl and [ngeom, 2, 3] (center, half size) in Warp's
        return self.mx.tree_replace(dict(fields, geom_aabb=fields["geom_aabb"].reshape(self.mx.geom_aabb.shape)))

    def _obs_state(self, d) -> jp.ndarray:
        ids = self.ids
        bid = ids.body["base"]
        bpos, bmat = d.xpos[bid], d.xmat[bid]
        epos, emat = ik.ee_pose(d, ids)
        rel = bmat.T @ (epos - bpos)
        q = Rotation.from_matrix(bmat.T @ emat).as_quat(scalar_first=True)   # (w, x, y, z)
        # The sign of q is chosen by the hemisphere of EE_QUAT_REF (the gripper pointing down), not by w >= 0: with
        # the gripper down w is ~0 and a w >= 0 rule flips q between consecutive frames (46 % of steps).
        q = q * jp.where(q @ EE_QUAT_REF < 0, -1.0, 1.0)
        return jp.concatenate([bpos, d.xquat[bid], rel, q, d.qpos[ids.finger_q]]).astype(jp.float32)

    def _images(self, fields, d):
        if self.renderer is None:
            n, h = self.num_worlds, self.resolution
            return jp.zeros((n, 2, h, h, 3), jp.uint8)
        return self.renderer(fields, d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)

    def _task_switch(self, tid, fn_name, *args):
        branches = [getattr(t, fn_name) for t in self.tasks]
        if len(branches) == 1:
            return branches[0](self.ctx, *args)
        return jax.lax.switch(tid, [lambda *a, f=f: f(self.ctx, *a) for f in branches], *args)

    def _place_static_geoms(self, d):
        """One world's mjx.Data (Warp impl) with every static geom posed from its body's pose.

        MuJoCo Warp computes the world pose of geoms on bodies welded to the world (our counter-top
        fixtures, the wall cabinet) once, in ``make_data``, from the model's ``body_pos``, and never
        again: with per-world ``body_pos`` (the layout) they would collide and render at the default
        layout. Body poses (``xpos`` / ``xmat``) do follow the per-world model, so the geoms are placed here.
        """
        g, local_pos, local_mat = self._static_geoms
        b = self.mjm.geom_bodyid[g]
        xmat = d.xmat[b]                                          # [G, 3, 3]
        pos = d.xpos[b] + jp.einsum("gij,gj->gi", xmat, local_pos)
        return d.replace(geom_xpos=d.geom_xpos.at[g].set(pos), geom_xmat=d.geom_xmat.at[g].set(xmat @ local_mat))

    # ---------------------------------------------------------------- reset
    def _reset_one(self, rng, tid, seed):
        k_lay, k_task = jax.random.split(rng)
        fields, lay = layout.sample(k_lay, self.mjm, self.kit.geom_palette, self.ids)
        m = self._model(fields)
        if self.impl == "jax":
            d = mjx.make_data(m)
        else:
            with WARP_DEVICE_LOCK:  # traced, maybe while another thread builds an env
                d = mjx.make_data(self.mjm, impl="warp", **self.warp_sizes)
        qpos, goal, instr = self._task_switch(tid, "init", k_task, lay, jp.asarray(self.mjm.qpos0))
        ids = self.ids
        ctrl = jp.zeros(self.mjm.nu).at[ids.ctrl_base].set(qpos[ids.base_q])
        ctrl = ctrl.at[ids.ctrl_arm].set(qpos[ids.arm_q]).at[ids.ctrl_finger].set(jp.array([0.04, -0.04]))
        qpos = qpos.at[ids.finger_q].set(jp.array([0.04, -0.04]))
        d = d.replace(qpos=qpos, ctrl=ctrl)
        if self.impl == "warp":  # body poses, the static geoms placed from them, then contacts etc.
            d = self._place_static_geoms(mjx.kinematics(m, d))
        d = mjx.forward(m, d)
        info = dict(task_id=tid, step=jp.int32(0), seed=seed, instr=instr, goal=goal,
                    latch=jp.bool_(False), fields=fields, layout=lay)
        succ = self._task_switch(tid, "success", d, info)
        return d, info, succ

    @staticmethod
    def layout_seeds(rng: jax.Array, n: int) -> jax.Array:
        """The layout seeds ``reset(rng)`` gives n worlds, before ``seed_offset``: int32 [n] in [0, 2^30)."""
        return jax.random.randint(rng, (n,), 0, 2 ** 30)

    def _reset(self, rng: jax.Array, task_ids: jax.Array | None = None, seeds: jax.Array | None = None) -> State:
        """rng: PRNG key; task_ids int32 [N] (optional; default: world w gets task w mod T); seeds int32 [N]
        (optional; default ``layout_seeds(rng, N)``): each world's layout / task-init seed before
        ``seed_offset`` (a world's layout, object placement and templated instruction depend on it alone)."""
        n = self.num_worlds
        if seeds is not None and tuple(seeds.shape) != (n,):
            raise ValueError(f"seeds must have shape ({n},), got {tuple(seeds.shape)}")
        seeds = self.layout_seeds(rng, n) if seeds is None else seeds
        tids = (jp.arange(n) % len(self.tasks)).astype(jp.int32) if task_ids is None else task_ids
        d, info, succ = self.reset_worlds(seeds.astype(jp.int32), tids.astype(jp.int32))
        images = self._images(info["fields"], d)
        state = jax.vmap(self._obs_state)(d)
        metrics = dict(success=succ, success_ever=succ)
        return State(data=d, obs=dict(images=images, state=state), reward=succ.astype(jp.float32),
                     done=succ, metrics=metrics, info=info)

    def _reset_worlds(self, seeds, tids):
        """Every world's reset physics (no images): seeds int32 [N] before ``seed_offset``, tids int32 [N]."""
        seeds = seeds + self.seed_offset
        return jax.vmap(self._reset_one)(jax.vmap(jax.random.PRNGKey)(seeds), tids, seeds.astype(jp.int32))

    # ---------------------------------------------------------------- step
    def _step_one(self, d, info, action, ever):
        ids = self.ids
        m = self._model(info["fields"])
        a = jp.clip(action, -1.0, 1.0)
        base_mode = (action[4] >= 0.5).astype(jp.float32)
        yaw = d.qpos[ids.base_q[2]]
        c, s = jp.cos(yaw), jp.sin(yaw)
        v = a[:4] * jp.asarray(BASE_SCALE) * base_mode * self.control_dt
        dbase = jp.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2], v[3]])
        ctrl = d.ctrl
        base_t = ctrl[ids.ctrl_base] + dbase
        base_t = base_t.at[3].set(jp.clip(base_t[3], *robot.TORSO_RANGE))
        rot = jp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        dpos = rot @ (a[5:8] * POS_SCALE)
        drot = rot @ (a[8:11] * ROT_SCALE)
        dq = ik.arm_delta(m, d, ids, dpos, drot)
        arm_t = ik.apply(ctrl[ids.ctrl_arm], dq, d.qpos[ids.arm_q], jp.asarray(ids.arm_range))
        close = action[11] >= 0.5
        fing = jp.where(close, jp.array([0.0, 0.0]), jp.array([0.04, -0.04]))
        ctrl = ctrl.at[ids.ctrl_base].set(base_t).at[ids.ctrl_arm].set(arm_t)
        ctrl = ctrl.at[ids.ctrl_finger].set(fing)
        d = d.replace(ctrl=ctrl)
        d = jax.lax.fori_loop(0, self.substeps, lambda _, x: mjx.step(m, x), d)
        info = dict(info, step=info["step"] + 1)
        latch = self._task_switch(info["task_id"], "latch", d, info)
        info = dict(info, latch=latch)
        succ = self._task_switch(info["task_id"], "success", d, info)
        done = succ | (info["step"] >= jp.asarray(self.task_horizons)[info["task_id"]])
        return d, info, succ, ever | succ, done

    def _step(self, state: State, action: jax.Array, render: bool = True) -> State:
        """action float32 [N, 12] -> next State (renders both cameras if render and enabled)."""
        if action.shape != (self.num_worlds, 12):
            raise ValueError(f"action must be [{self.num_worlds}, 12], got {action.shape}")
        d, info, succ, ever, done = jax.vmap(self._step_one)(
            state.data, state.info, action.astype(jp.float32), state.metrics["success_ever"])
        images = self._images(info["fields"], d) if render else state.obs["images"]
        obs = dict(images=images, state=jax.vmap(self._obs_state)(d))
        return State(data=d, obs=obs, reward=succ.astype(jp.float32), done=done,
                     metrics=dict(success=succ, success_ever=ever), info=info)

    # ---------------------------------------------------------------- text
    def instruction(self, state: State) -> list[str]:
        """Templated instruction of every world (host-side strings)."""
        tids = np.asarray(state.info["task_id"])
        instr = np.asarray(state.info["instr"])
        return [self.tasks[t].instruction(int(i)) for t, i in zip(tids, instr)]


def _static_geoms(mjm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids int [G], local pos f32 [G, 3], local rotation f32 [G, 3, 3]) of the geoms MuJoCo Warp treats as
    static: on a body welded to the world whose root is not a mocap body."""
    body = mjm.geom_bodyid
    g = np.nonzero((mjm.body_weldid[body] == 0) & (mjm.body_mocapid[mjm.body_rootid[body]] == -1))[0]
    mats = ik.wxyz_rotation(jp.asarray(mjm.geom_quat[g], jp.float32)).as_matrix()
    return g, mjm.geom_pos[g].astype(np.float32), np.asarray(mats, np.float32)
