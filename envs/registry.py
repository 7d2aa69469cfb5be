"""Task registry, paper Table I categories, `make`, `default_config` and `expert`."""
from __future__ import annotations

import os

import jax

from envs.env import KitchenEnv
from envs.tasks.close_blender_lid import CloseBlenderLid
from envs.tasks.close_fridge import CloseFridge
from envs.tasks.close_toaster_oven_door import CloseToasterOvenDoor
from envs.tasks.coffee_setup_mug import CoffeeSetupMug
from envs.tasks.navigate_kitchen import NavigateKitchen
from envs.tasks.open_cabinet import OpenCabinet
from envs.tasks.open_drawer import OpenDrawer
from envs.tasks.open_stand_mixer_head import OpenStandMixerHead
from envs.tasks.pick_place_counter_to_cabinet import PickPlaceCounterToCabinet
from envs.tasks.pick_place_counter_to_stove import PickPlaceCounterToStove
from envs.tasks.pick_place_drawer_to_counter import PickPlaceDrawerToCounter
from envs.tasks.pick_place_sink_to_counter import PickPlaceSinkToCounter
from envs.tasks.pick_place_toaster_to_counter import PickPlaceToasterToCounter
from envs.tasks.slide_dishwasher_rack import SlideDishwasherRack
from envs.tasks.turn_off_stove import TurnOffStove
from envs.tasks.turn_on_electric_kettle import TurnOnElectricKettle
from envs.tasks.turn_on_microwave import TurnOnMicrowave
from envs.tasks.turn_on_sink_faucet import TurnOnSinkFaucet

# All 18 RoboCasa target tasks by the paper's Table I skill categories (implemented or not).
CATEGORIES = {
    "pick-and-place": ("PickPlaceCounterToCabinet", "PickPlaceCounterToStove",
                       "PickPlaceDrawerToCounter", "PickPlaceSinkToCounter",
                       "PickPlaceToasterToCounter"),
    "doors": ("OpenCabinet", "CloseFridge", "CloseToasterOvenDoor", "CloseBlenderLid",
              "OpenStandMixerHead"),
    "drawers": ("OpenDrawer", "SlideDishwasherRack"),
    "knobs": ("TurnOffStove",),
    "levers": ("TurnOnSinkFaucet",),
    "buttons": ("TurnOnMicrowave", "TurnOnElectricKettle"),
    "insertion": ("CoffeeSetupMug",),
    "navigation": ("NavigateKitchen",),
}

TASKS = {cls.name: cls for cls in (OpenDrawer, TurnOnSinkFaucet, TurnOnMicrowave,
                                   NavigateKitchen)}
TASKS.update({cls.name: cls for cls in (PickPlaceCounterToCabinet, CoffeeSetupMug)})
TASKS.update({cls.name: cls for cls in (OpenCabinet, TurnOffStove)})
TASKS.update({cls.name: cls for cls in (PickPlaceDrawerToCounter, PickPlaceCounterToStove)})
TASKS.update({cls.name: cls for cls in (TurnOnElectricKettle, CloseFridge)})
TASKS.update({cls.name: cls for cls in (SlideDishwasherRack, OpenStandMixerHead)})
TASKS.update({cls.name: cls for cls in (CloseBlenderLid, CloseToasterOvenDoor)})
TASKS.update({cls.name: cls for cls in (PickPlaceSinkToCounter, PickPlaceToasterToCounter)})


def _task(name):
    if name not in TASKS:
        known = sorted(t for ts in CATEGORIES.values() for t in ts)
        status = "not implemented yet" if name in known else "unknown"
        raise ValueError(f"task {name!r} is {status}; implemented: {sorted(TASKS)}")
    return TASKS[name]()


def default_impl() -> str:
    """MJX physics implementation used when `make` is given none: ``$DEM_JAX_MJX_IMPL`` if set, else "jax".

    "warp" (MuJoCo Warp kernels; set the variable to opt in) runs every task's scripted expert 16/16 on the
    same seeds as the JAX impl since the env re-poses Warp's static geoms per world (CPU, 2026-12-17:
    ``DEM_JAX_MJX_IMPL=warp python -m envs.expert_eval --seeds 16 --batch 8``: the tasks of that day; the six added
    since, on the kitchen of 2026-12-20, 16/16 each too, and the two pick-and-place tasks of 2026-12-21 on theirs).
    On an NVIDIA H200 (2026-12-21, ``envs.bench``, OpenDrawer) it ran 1.29x the JAX impl's control steps/s at
    1024 worlds with both cameras and 3.4x physics-only at 4096 worlds (docs/performance.md, run H). It stays
    opt-in until an evaluation and a demonstration run have used it on a GPU.
    """
    impl = os.environ.get("DEM_JAX_MJX_IMPL", "") or "jax"
    if impl not in ("jax", "warp"):
        raise ValueError(f"DEM_JAX_MJX_IMPL must be 'jax' or 'warp', got {impl!r}")
    return impl


def default_config(task_name: str) -> dict:
    """Default `make` overrides for a task (all keys can be overridden)."""
    t = _task(task_name)
    return dict(num_worlds=16, resolution=64, render=True, seed_offset=0, impl=default_impl(),
                timestep=0.01, substeps=5, horizon=t.horizon, graph_mode=None)


def make(task_name, **overrides) -> KitchenEnv:
    """KitchenEnv for one task name, or a list/tuple of names (a mixed batch: world w gets task
    w mod T unless reset is given task_ids)."""
    names = [task_name] if isinstance(task_name, str) else list(task_name)
    cfg = default_config(names[0])
    if len(names) > 1:
        cfg["horizon"] = max(_task(n).horizon for n in names)
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise ValueError(f"unknown env overrides {sorted(unknown)}; known: {sorted(cfg)}")
    cfg.update(overrides)
    return KitchenEnv([_task(n) for n in names], **cfg)


class Expert:
    """Batched scripted expert: `act(state, rng) -> action f32 [N, 12]` (jit-compiled)."""

    def __init__(self, env: KitchenEnv):
        self.env = env
        self.act = jax.jit(self._act)

    def _act(self, state, rng):
        env = self.env
        keys = jax.random.split(rng, env.num_worlds)

        def one(d, info, k):
            return env._task_switch(info["task_id"], "expert", d, info, k)
        return jax.vmap(one)(state.data, state.info, keys)


def expert(task_name_or_env) -> Expert:
    """Expert for an env (preferred: shares its model) or a task name (builds a 1-world-free env
    with render off; pass the env you step instead when you have one)."""
    if isinstance(task_name_or_env, KitchenEnv):
        return Expert(task_name_or_env)
    return Expert(make(task_name_or_env, render=False))
