"""Kitchen env API: shapes, rendering, jit'd reset/step, experts on a few seeds (all tasks).

The mixed-task env `env` (one world per task, 32 px; tests/conftest.py) is compiled once per test session and
shared with tests/test_envs_appliances.py.
"""
import sys
import threading

import numpy as np
import pytest

import envs
import jax
import jax.numpy as jp

def test_registry_and_categories(monkeypatch):
    names = [t for ts in envs.CATEGORIES.values() for t in ts]
    assert len(names) == 18 and len(set(names)) == 18
    assert len(envs.CATEGORIES) == 8
    assert set(envs.TASKS) == set(names)   # all 18 implemented
    for name, cls in envs.TASKS.items():
        assert name in envs.CATEGORIES[cls.category]
        assert envs.default_config(name)["horizon"] == cls.horizon
    # a listed task without a class (as the last two were until 2026-12-21) is named as such
    monkeypatch.delitem(envs.registry.TASKS, "PickPlaceToasterToCounter")
    with pytest.raises(ValueError, match="'PickPlaceToasterToCounter' is not implemented yet"):
        envs.make("PickPlaceToasterToCounter")
    monkeypatch.undo()
    with pytest.raises(ValueError, match="unknown"):
        envs.make("Nope")
    with pytest.raises(ValueError, match="overrides"):
        envs.make("OpenDrawer", bogus=1)


def test_reset_shapes(env, state0):
    n = env.num_worlds
    assert state0.obs["images"].shape == (n, 2, env.resolution, env.resolution, 3)
    assert state0.obs["images"].dtype == jp.uint8
    assert state0.obs["state"].shape == (n, 16) and state0.obs["state"].dtype == jp.float32
    assert state0.metrics["success"].shape == (n,)
    assert not bool(state0.metrics["success"].any())
    assert state0.info["task_id"].dtype == jp.int32
    instr = env.instruction(state0)
    assert len(instr) == n and all(isinstance(s, str) and len(s) > 5 for s in instr)
    q = state0.obs["state"][:, 3:7]
    np.testing.assert_allclose(np.linalg.norm(np.asarray(q), axis=1), 1.0, atol=1e-4)


def test_images_nontrivial(state0):
    img = np.asarray(state0.obs["images"]).astype(np.float32)
    std = img.reshape(img.shape[0], 2, -1).std(-1)
    assert (std > 5.0).all(), std


def test_step_and_wrist_view_changes(env, state0):
    a = jp.zeros((env.num_worlds, 12)).at[:, 7].set(-1.0).at[:, 5].set(0.6)  # ee down + forward
    s = state0
    for _ in range(4):
        s = env.step(s, a)
    assert s.obs["images"].shape == state0.obs["images"].shape
    assert int(s.info["step"][0]) == 4
    ee0, ee1 = np.asarray(state0.obs["state"][:, 7:10]), np.asarray(s.obs["state"][:, 7:10])
    assert (ee1[:, 2] < ee0[:, 2] - 0.05).all()
    w0 = np.asarray(state0.obs["images"][:, 1]).astype(np.float32)
    w1 = np.asarray(s.obs["images"][:, 1]).astype(np.float32)
    assert (np.abs(w1 - w0).mean(axis=(1, 2, 3)) > 2.0).all()
    assert not bool(jp.isnan(s.obs["state"]).any())
    with pytest.raises(ValueError, match="action"):
        env.step(s, jp.zeros((env.num_worlds, 11)))


def test_base_mode_moves_base(env, state0):
    a = jp.zeros((env.num_worlds, 12)).at[:, 4].set(1.0).at[:, 0].set(0.5)
    s = state0
    for _ in range(4):
        s = env.step_physics(s, a)
    moved = np.asarray(s.obs["state"][:, :2] - state0.obs["state"][:, :2])
    yaw = np.asarray(s.data.qpos[:, env.ids.base_q[2]])
    fwd = moved[:, 0] * np.cos(yaw) + moved[:, 1] * np.sin(yaw)
    assert (fwd > 0.03).all(), fwd


@pytest.mark.parametrize("key", [1, 3])
def test_experts_succeed_few_seeds(env, key):
    """Every task's expert succeeds within 220 steps on the seeds of two resets (no NaN)."""
    ex = envs.expert(env)
    s = env.reset(jax.random.PRNGKey(key))
    rng = jax.random.PRNGKey(key + 1)
    for _ in range(220):
        rng, k = jax.random.split(rng)
        s = env.step_physics(s, ex.act(s, k))
        if bool(s.metrics["success_ever"].all()):
            break
    tasks = [env.tasks[t].name for t in np.asarray(s.info["task_id"])]
    ok = dict(zip(tasks, np.asarray(s.metrics["success_ever"]).tolist()))
    assert all(ok.values()), ok
    assert not bool(jp.isnan(s.data.qpos).any())


def test_renderer_draws_the_pick_object_at_its_worlds_size(env, state0, world_of):
    """Three copies of the pick-and-place world, the third with a 3x larger box: the images differ, and
    only there (the renderer used the model's nominal box size for every world before)."""
    from envs.render import Renderer
    w = world_of(env, state0, "PickPlaceCounterToCabinet")
    gid = int(env.mjm.body_geomadr[env.ids.body["obj"]])
    fields = jax.tree.map(lambda x: jp.stack([x[w], x[w], x[w]]), state0.info["fields"])
    fields["geom_size"] = fields["geom_size"].at[2, gid].multiply(3.0)
    d = state0.data
    poses = [jp.stack([x[w]] * 3) for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)]
    img = np.asarray(jax.jit(Renderer(env.mjm, 3, env.resolution))(fields, *poses)).astype(np.int32)
    np.testing.assert_array_equal(img[0], img[1])
    assert np.abs(img[2] - img[0]).sum(-1).astype(bool).sum() > 10  # pixels the larger box covers


def test_a_dropped_renderer_finishes_the_render_in_flight(env, state0):
    """A Renderer collected right after dispatching a render (a temporary env) must not free the context the
    asynchronous ray tracer looks up when it starts: the render here waits behind a few matmuls, and the
    Renderer is gone before it runs (Warp's FFI callback raised KeyError (key, -1) before the fix)."""
    import gc

    from envs.render import Renderer
    fields = jax.tree.map(lambda x: x[:2], state0.info["fields"])
    d = state0.data
    poses = [x[:2] for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)]
    big = jp.ones((1000, 1000), jp.float32)
    r = Renderer(env.mjm, 2, env.resolution)

    def late(big, fields, *poses):   # the render's inputs depend on the matmuls, so it starts after them
        delay = jp.sum(jax.lax.fori_loop(0, 6, lambda i, m: jp.tanh(m @ m / 1000.0), big)) * 0.0
        return r(fields, poses[0] + delay, *poses[1:])
    f = jax.jit(late)
    first = np.asarray(f(big, fields, *poses))   # compiles
    out = f(big, fields, *poses)
    del f, r, late
    gc.collect()
    np.testing.assert_array_equal(np.asarray(out), first)


def test_turn_off_stove_init_and_predicate(env, state0, world_of):
    from envs import kitchen_mjcf as km
    from envs.tasks import turn_off_stove as tos
    off = tos.is_off(jp.array([0.0, 0.3, -0.3, 2 * np.pi - 0.3, 0.4, -1.0, np.pi, 2 * np.pi + 0.2]))
    assert np.asarray(off).tolist() == [True, True, True, True, False, False, False, True]
    w = world_of(env, state0, "TurnOffStove")
    knob = int(state0.info["goal"][w, 1])
    angles = np.asarray(state0.data.qpos[w, [env.ids.fix_q[f"knob{i}"] for i in range(4)]])
    assert not bool(tos.is_off(angles[knob])), angles
    assert all(bool(tos.is_off(a)) for i, a in enumerate(angles) if i != knob), angles
    assert km.KNOB_NAMES[knob] in env.instruction(state0)[w]


def test_open_cabinet_and_drawer_start_closed(env, state0, world_of):
    for name, joint, limit in (("OpenCabinet", "cab_door", 0.05), ("OpenDrawer", "drawer", 0.05)):
        w = world_of(env, state0, name)
        assert 0.0 <= float(state0.data.qpos[w, env.ids.fix_q[joint]]) <= limit + 1e-6


def test_pick_place_drawer_to_counter_init_and_predicate(env, state0, world_of):
    """The drawer starts open with the box in its bin, in front of the counter edge; `on_counter` holds only for a
    box resting on the counter top (not lifted 3 cm, not with its centre off the slab)."""
    from envs import kitchen_mjcf as km
    from envs.tasks import pick_place_drawer_to_counter as pdc
    w = world_of(env, state0, "PickPlaceDrawerToCounter")
    d = jax.tree.map(lambda x: x[w], state0.data)
    info = jax.tree.map(lambda x: x[w], state0.info)
    opening = float(d.qpos[env.ids.fix_q["drawer"]])
    assert pdc.OPEN[0] * km.DRAWER_RANGE - 1e-6 <= opening <= km.DRAWER_RANGE + 1e-6
    bid = env.ids.body["obj"]
    box, drawer = np.asarray(d.xpos[bid]), np.asarray(d.xpos[env.ids.body["drawer"]])
    (x0, _), (_, y1), (z0, _) = km.DRAWER_BIN
    assert x0 - opening < box[0] - drawer[0] < km.COUNTER_X - drawer[0], (box, drawer, opening)
    assert abs(box[1] - drawer[1]) < y1 and z0 < box[2] < km.COUNTER_Z - 0.1, box
    ctx = env.ctx
    assert not bool(pdc.on_counter(ctx, d, info))
    half_z = float(info["fields"]["geom_size"][int(env.mjm.body_geomadr[bid]), 2])
    flat = d.replace(xmat=d.xmat.at[bid].set(jp.eye(3).reshape(d.xmat[bid].shape)))
    for pos, want in (((0.6, box[1], km.COUNTER_Z + half_z + 0.001), True),
                      ((0.6, box[1], km.COUNTER_Z + half_z + 0.03), False),
                      ((km.COUNTER_X - 0.03, box[1], km.COUNTER_Z + half_z + 0.001), False)):
        moved = flat.replace(xpos=flat.xpos.at[bid].set(jp.array(pos)))
        assert bool(pdc.on_counter(ctx, moved, info)) is want, pos


def test_pick_place_counter_to_stove_init_and_predicate(env, state0, world_of):
    """The pan stands on the layout's burner, the box on the counter beside the stove; `in_pan` holds only for a box
    resting on the pan floor within 7 cm of its centre (not lifted 3 cm, not 8 cm off)."""
    from envs import kitchen_mjcf as km
    from envs import layout
    from envs.tasks import pick_place_counter_to_stove as pcs
    w = world_of(env, state0, "PickPlaceCounterToStove")
    d = jax.tree.map(lambda x: x[w], state0.data)
    info = jax.tree.map(lambda x: x[w], state0.info)
    pan, stove = np.asarray(d.xpos[env.ids.body["pan"]]), np.asarray(d.xpos[env.ids.body["stove"]])
    assert min(np.abs(pan[:2] - stove[:2] - np.asarray(b)).max() for b in km.BURNERS) < 1e-5, (pan, stove)
    np.testing.assert_allclose(np.asarray(info["goal"][5:7]), pan[:2], atol=0.016)  # the expert's place point
    bid = env.ids.body["obj"]
    box = np.asarray(d.xpos[bid])
    assert km.COUNTER_X < box[0] < 0.55 and 0.3 < abs(box[1] - stove[1]) < 0.45, (box, stove)
    assert not bool(pcs.in_pan(env.ctx, d, info))
    half_z = float(info["fields"]["geom_size"][int(env.mjm.body_geomadr[bid]), 2])
    top = np.asarray(pcs.pan_top(env.ctx, d))
    flat = d.replace(xmat=d.xmat.at[bid].set(jp.eye(3).reshape(d.xmat[bid].shape)))
    for off, want in (((0.03, -0.02, 0.001), True), ((0.0, 0.0, 0.03), False), ((0.08, 0.0, 0.001), False)):
        moved = flat.replace(xpos=flat.xpos.at[bid].set(jp.asarray(top + np.array(off) + [0, 0, half_z])))
        assert bool(pcs.in_pan(env.ctx, moved, info)) is want, off
    # every burner comes up over a few layouts
    lays = jax.vmap(lambda k: layout.sample(k, env.mjm, env.kit.geom_palette, env.ids)[1])(
        jax.random.split(jax.random.PRNGKey(3), 32))
    assert set(np.asarray(lays["pan_burner"]).tolist()) == set(range(len(km.BURNERS)))


def test_pick_place_sink_to_counter_init_and_predicate(env, state0, world_of):
    """The box lies in the sink's basin, the plate on the counter beside the sink (other tasks park it on the blender
    counter); `in_plate` holds only for a box resting on the plate near its centre, with the plate on the counter."""
    from envs import kitchen_mjcf as km
    from envs.tasks import pick_place as pp
    from envs.tasks import pick_place_sink_to_counter as psc
    w = world_of(env, state0, "PickPlaceSinkToCounter")
    d = jax.tree.map(lambda x: x[w], state0.data)
    info = jax.tree.map(lambda x: x[w], state0.info)
    box, sink = np.asarray(d.xpos[env.ids.body["obj"]]), np.asarray(d.xpos[env.ids.body["sink"]])
    plate = np.asarray(d.xpos[env.ids.body["plate"]])
    (x0, x1), (y0, y1) = km.SINK_BASIN
    rel = box - sink
    assert x0 + 0.05 < rel[0] < x1 - 0.05 and y0 + 0.05 < rel[1] < y1 - 0.05, rel
    assert psc.FLOOR_Z < box[2] < km.COUNTER_Z + km.SINK_WALL - 0.04, box   # below the walls' top
    assert psc.PLATE_DY[0] - 1e-6 < abs(plate[1] - sink[1]) < psc.PLATE_DY[1] + 1e-6, (plate, sink)
    assert abs(plate[2] - km.COUNTER_Z - km.PLATE_HALF[2]) < 0.003 and abs(plate[1]) < 1.5, plate
    np.testing.assert_allclose(np.asarray(info["goal"][5:7]), plate[:2], atol=0.011)   # the expert's place point
    other = world_of(env, state0, "OpenDrawer")
    np.testing.assert_allclose(np.asarray(state0.data.xpos[other, env.ids.body["plate"]])[:2], km.PLATE_PARK,
                               atol=0.003)
    ctx, bid, pid = env.ctx, env.ids.body["obj"], env.ids.body["plate"]
    assert not bool(pp.in_plate(ctx, d, info))
    half_z = float(info["fields"]["geom_size"][int(env.mjm.body_geomadr[bid]), 2])
    top = np.asarray(pp.plate_top(ctx, d))
    flat = d.replace(xmat=d.xmat.at[bid].set(jp.eye(3).reshape(d.xmat[bid].shape)))
    for off, lift, want in (((0.02, -0.02, 0.001), 0.0, True), ((0.0, 0.0, 0.03), 0.0, False),
                            ((0.05, 0.0, 0.001), 0.0, False), ((0.0, 0.0, 0.001), 0.03, False)):
        moved = flat.replace(xpos=flat.xpos.at[bid].set(jp.asarray(top + np.array(off) + [0, 0, half_z + lift]))
                             .at[pid].add(jp.array([0.0, 0.0, lift])))
        assert bool(pp.in_plate(ctx, moved, info)) is want, (off, lift)


def test_close_fridge_init_bar_and_predicate(env, state0, world_of):
    """The fridge door starts 0.5-1.1 rad open with its free edge toward the robot, whose gripper starts in front of
    the handle bar; the bar is the door's only collider; success holds only at <= 0.005 of pi/2 open."""
    from envs import collision, ik
    from envs import kitchen_mjcf as km
    from envs.tasks import close_fridge as cf
    w = world_of(env, state0, "CloseFridge")
    d = jax.tree.map(lambda x: x[w], state0.data)
    info = jax.tree.map(lambda x: x[w], state0.info)
    adr = env.ids.fix_q["fridge_door"]
    q = float(d.qpos[adr])
    assert 0.5 <= q <= 1.1, q
    bar = np.asarray(cf.bar_point(env.ctx, d, q, 0.0))
    assert bar[0] < km.FRIDGE[0][0] - 0.2, bar  # opened toward the robot
    closed = np.asarray(cf.bar_point(env.ctx, d, 0.0, 0.0))
    np.testing.assert_allclose(closed[:2], [km.FRIDGE[0][0] - km.FRIDGE_DOOR[0] - km.FRIDGE_BAR[0],
                                            km.FRIDGE[1][1] - cf.RADIUS], atol=1e-5)
    normal = np.array([-np.cos(q), np.sin(q), 0.0])
    assert (np.asarray(ik.ee_pose(d, env.ids)[0]) - bar) @ normal > 0.03  # the gripper is outside the door
    # the door body's only colliding geom is the bar, and the bar's outer face is where bar_point puts it
    door = env.ids.body["fridge_door"]
    hits = [g for g in range(env.mjm.ngeom) if env.mjm.geom_bodyid[g] == door and env.mjm.geom_contype[g]]
    assert len(hits) == 1 and env.mjm.geom_contype[hits[0]] == int(collision.HANDLE.split('"')[1]), hits
    g = hits[0]
    assert abs(env.mjm.geom_pos[g][0] - env.mjm.geom_size[g][0] + km.FRIDGE_DOOR[0] + km.FRIDGE_BAR[0]) < 1e-9
    assert abs(env.mjm.geom_pos[g][1] + cf.RADIUS) < 1e-9 and env.mjm.geom_size[g][2] > 0.2
    task = env.tasks[int(info["task_id"])]
    assert not bool(task.success(env.ctx, d, info))
    for angle, want in ((0.007, True), (0.0, True), (0.012, False)):
        assert bool(task.success(env.ctx, d.replace(qpos=d.qpos.at[adr].set(angle)), info)) is want, angle


def test_default_impl_and_env_var(monkeypatch):
    from envs.registry import default_config, default_impl
    monkeypatch.delenv("DEM_JAX_MJX_IMPL", raising=False)
    assert default_impl() == "jax"  # the experts are tuned on the JAX impl
    monkeypatch.setenv("DEM_JAX_MJX_IMPL", "warp")
    assert default_config("OpenDrawer")["impl"] == "warp"
    monkeypatch.setenv("DEM_JAX_MJX_IMPL", "mjwarp")
    with pytest.raises(ValueError, match="DEM_JAX_MJX_IMPL"):
        default_impl()


def test_warp_impl_buffers_hold_every_contact():
    """MuJoCo Warp's contact buffer is shared by all worlds; the env sizes it (and the constraint rows) from
    the JAX impl's per-world buffers so nothing overflows (its defaults, 48 / 64, dropped contacts)."""
    from mujoco import mjx
    env = envs.make("OpenDrawer", num_worlds=3, render=False, impl="warp")
    d0 = mjx.make_data(env.mjm)
    ncon, nefc = d0._impl.contact.dist.shape[0], d0._impl.efc_J.shape[0]
    assert env.warp_sizes == {"naconmax": 2 * ncon * 3, "njmax": 2 * nefc}
    assert env.warp_sizes["naconmax"] > 48 and env.warp_sizes["njmax"] > 64  # MuJoCo Warp's defaults here


@pytest.mark.slow
def test_warp_impl_places_static_geoms_at_each_worlds_layout(monkeypatch):
    """MuJoCo Warp poses geoms of world-welded bodies once, from the model's body_pos; the env re-poses them
    from each world's layout. (Before: the fixtures collided and rendered at the default layout, so the
    pick-and-place expert released its object onto a cabinet shelf that was not there: 2/8 vs 8/8.)
    The geoms are placed from kinematics alone, so a reset runs one forward pass (it ran two before)."""
    from mujoco import mjx
    forwards = []
    real_forward = mjx.forward
    monkeypatch.setattr(mjx, "forward", lambda m, d: forwards.append(1) or real_forward(m, d))
    key, zero = jax.random.PRNGKey(0), jp.zeros((3, 12))
    warp = envs.make("PickPlaceCounterToCabinet", num_worlds=3, render=False, impl="warp")
    ref = envs.make("PickPlaceCounterToCabinet", num_worlds=3, render=False, impl="jax")
    s_warp = warp.reset(key)
    assert len(forwards) == 1  # traced once (vmap), one forward pass per world
    s_ref = ref.reset(key)
    assert np.ptp(np.asarray(s_ref.info["layout"]["cabinet_y"])) > 0.5  # the worlds' layouts differ
    for s_w, s_r in ((s_warp, s_ref), (warp.step_physics(s_warp, zero), ref.step_physics(s_ref, zero))):
        np.testing.assert_allclose(s_w.data.geom_xpos, s_r.data.geom_xpos, atol=1e-4)
        np.testing.assert_allclose(s_w.data.geom_xmat, s_r.data.geom_xmat, atol=1e-4)


def test_graph_mode_names_and_an_uncaptured_renderer_draws_the_same(env, state0):
    """`graph_mode="none"` (collection in several threads on a GPU: no Warp graph capture) renders the same
    pixels as MJX's default mode; names map onto Warp's enum, and an unknown one is refused."""
    from envs.render import Renderer, warp_graph_mode
    from mujoco.mjx.warp import types as warp_types
    assert warp_graph_mode(None) is None
    assert warp_graph_mode("none") == warp_types.GraphMode.NONE
    assert warp_graph_mode("WARP_staged") == warp_types.GraphMode.WARP_STAGED
    with pytest.raises(ValueError, match="graph_mode must be one of"):
        warp_graph_mode("cuda_graph")
    fields = jax.tree.map(lambda x: x[:2], state0.info["fields"])
    d = state0.data
    poses = [x[:2] for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)]
    img = np.asarray(jax.jit(Renderer(env.mjm, 2, env.resolution, graph_mode="none"))(fields, *poses))
    np.testing.assert_array_equal(img, np.asarray(state0.obs["images"][:2]))


def test_warp_device_scopes_are_entered_under_the_lock(env, state0, monkeypatch):
    """Each Warp ``ScopedDevice`` that MJX enters for us (render model + context, the per-step Warp Data traced in a
    render, a Warp-physics env's model and reset Data) holds envs.render.WARP_DEVICE_LOCK: the scope sets one
    process-wide default device, and collector threads entering it at once put one array of a render context on
    the CPU and the next on the GPU (H200, 2026-12-22)."""
    import warp
    from envs.render import WARP_DEVICE_LOCK, Renderer

    def held_elsewhere() -> bool:  # probed from another thread: the caller's own hold is re-entrant
        free = []

        def probe():
            free.append(WARP_DEVICE_LOCK.acquire(blocking=False))
            if free[0]:
                WARP_DEVICE_LOCK.release()
        t = threading.Thread(target=probe)
        t.start()
        t.join()
        return not free[0]

    entries = []

    class Recorded(warp.ScopedDevice):
        def __init__(self, device):
            # not Warp's FFI callback running an earlier render on the CPU: its CUDA path enters no scope
            if sys._getframe(1).f_code.co_name != "ffi_callback":
                entries.append((str(device), held_elsewhere()))
            super().__init__(device)

    monkeypatch.setattr(warp, "ScopedDevice", Recorded)
    fields = jax.tree.map(lambda x: x[:2], state0.info["fields"])
    d = state0.data
    poses = [x[:2] for x in (d.geom_xpos, d.geom_xmat, d.cam_xpos, d.cam_xmat)]
    jax.eval_shape(Renderer(env.mjm, 2, env.resolution), fields, *poses)   # built, then traced
    jax.eval_shape(envs.make("OpenDrawer", num_worlds=2, render=False, impl="warp").reset, jax.random.PRNGKey(0))
    assert len(entries) >= 5, entries
    assert all(held for _, held in entries), entries
