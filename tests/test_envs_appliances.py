"""The small appliances beyond the counter slots (`envs.appliances`): each task's initial state, colliders and
success predicate (kettle, dishwasher rack, stand mixer, blender lid, toaster oven door), on the session's mixed-task
env (conftest)."""
import numpy as np

import jax
import jax.numpy as jp
from envs import appliances as ap
from envs import kitchen_mjcf as km


def _world(env, state0, world_of, task):
    """(index, data, info) of the first world running `task`."""
    w = world_of(env, state0, task)
    return w, jax.tree.map(lambda x: x[w], state0.data), jax.tree.map(lambda x: x[w], state0.info)


def _placed(env, d, info, body, key, ranges, run):
    """Position [3] of appliance `body`, checked: at the layout's `key` xy, inside `ranges` ((x0, x1), (y0, y1)),
    which lie on the counter run `run` (y0, y1); over 32 layouts its place spreads over most of `ranges`."""
    from envs import layout
    pos = np.asarray(d.xpos[env.ids.body[body]])
    np.testing.assert_allclose(pos[:2], np.asarray(info["layout"][key]), atol=1e-6)
    (x0, x1), (y0, y1) = ranges
    assert x0 - 1e-6 <= pos[0] <= x1 + 1e-6 and y0 - 1e-6 <= pos[1] <= y1 + 1e-6, (pos, ranges)
    assert run[0] < y0 and y1 < run[1], (ranges, run)
    lays = jax.vmap(lambda k: layout.sample(k, env.mjm, env.kit.geom_palette, env.ids)[1])(
        jax.random.split(jax.random.PRNGKey(3), 32))
    xy = np.asarray(lays[key])
    assert (np.ptp(xy, 0) > 0.6 * np.array([x1 - x0, y1 - y0])).all(), xy
    return pos


def test_turn_on_electric_kettle_init_and_latch(env, state0, world_of):
    """The kettle stands at the layout's place on the side counter, its lever up; the latch sets only past 0.95 of
    the lever's travel and then holds; over a few layouts the kettle moves about its whole range."""
    from envs.tasks import turn_on_electric_kettle as tek
    _, d, info = _world(env, state0, world_of, "TurnOnElectricKettle")
    kettle = _placed(env, d, info, "kettle", "kettle_xy", ap.KETTLE_XY, ap.SIDE_Y)
    assert float(tek.switch_on(env.ctx, d)) < 0.95 and not bool(info["latch"])
    top = np.asarray(tek.press_point(env.ctx, d))
    assert top[0] < kettle[0] - 0.1 and abs(top[1] - kettle[1]) < 1e-5 and top[2] > km.COUNTER_Z + 0.2, top
    task, adr = env.tasks[int(info["task_id"])], env.ids.fix_q["kettle_switch"]
    for travel, want in ((0.90, False), (0.96, True)):
        pressed = d.replace(qpos=d.qpos.at[adr].set(travel * ap.SWITCH_RANGE))
        assert bool(task.latch(env.ctx, pressed, info)) is want, travel
    assert bool(task.latch(env.ctx, d, dict(info, latch=jp.bool_(True))))  # latched stays latched


def test_slide_dishwasher_rack_init_directions_and_predicate(env, state0, world_of):
    """The rack starts at the end opposite the drawn direction (both drawn over 32 seeds), the instruction names
    the direction, the handle bar is the rack's only collider and lies below the gripper, and success is
    travel >= 0.95 for "out", <= 0.05 for "in"."""
    from envs import collision, ik
    from envs.tasks import slide_dishwasher_rack as sdr
    w, d, info = _world(env, state0, world_of, "SlideDishwasherRack")
    task, adr = env.tasks[int(info["task_id"])], env.ids.fix_q["dw_rack"]
    qpos0 = jp.asarray(env.mjm.qpos0)
    inits = [task.init(env.ctx, jax.random.PRNGKey(i), info["layout"], qpos0) for i in range(32)]
    push = np.array([int(i[2]) for i in inits])
    travel = np.array([float(q[adr]) for q, _, _ in inits]) / ap.DW_RACK_RANGE
    assert 5 <= push.sum() <= 27, push  # both directions are drawn
    assert (travel[push == 1] >= 0.95).all() and (travel[push == 0] <= 0.05).all(), (push, travel)
    assert all(float(g[2]) == p for (_, g, _), p in zip(inits, push))
    assert [task.instruction(i) for i in (0, 1)] == ["Slide the dishwasher rack out.", "Slide the dishwasher rack in."]
    rack = env.ids.body["dw_rack"]
    hits = [g for g in range(env.mjm.ngeom) if env.mjm.geom_bodyid[g] == rack and env.mjm.geom_contype[g]]
    assert len(hits) == 1 and env.mjm.geom_contype[hits[0]] == int(collision.HANDLE.split('"')[1]), hits
    np.testing.assert_allclose(np.asarray(d.geom_xpos[hits[0]]), np.asarray(sdr.handle_pos(env.ctx, d)), atol=1e-5)
    ee = np.asarray(ik.ee_pose(d, env.ids)[0])
    assert ee[2] > float(sdr.handle_pos(env.ctx, d)[2]) + 0.3 and abs(ee[1] - ap.DW_Y) < 0.2, ee  # above the bar
    assert not bool(task.success(env.ctx, d, info))
    for push_in, t, want in ((0, 0.96, True), (0, 0.94, False), (1, 0.04, True), (1, 0.06, False), (1, 0.96, False)):
        i = dict(info, goal=info["goal"].at[2].set(push_in))
        q = d.qpos.at[adr].set(t * ap.DW_RACK_RANGE)
        assert bool(task.success(env.ctx, d.replace(qpos=q), i)) is want, (push_in, t)


def test_open_stand_mixer_head_init_post_and_predicate(env, state0, world_of):
    """The mixer stands on its counter where the layout put it, its head closed; the handle post is the head's only
    collider, `grip_point` finds it at any tilt (checked against MuJoCo's kinematics at 0.8 rad), the gripper starts
    in front of it, and success is tilt > 0.99 of the range; the expert's latch holds once set."""
    import mujoco

    from envs import collision, ik
    from envs.tasks import open_stand_mixer_head as osm
    _, d, info = _world(env, state0, world_of, "OpenStandMixerHead")
    task, adr = env.tasks[int(info["task_id"])], env.ids.fix_q["mixer_head"]
    _placed(env, d, info, "stand_mixer", "mixer_xy", ap.MIXER_XY, ap.MIXER_Y)
    assert 0.0 <= float(osm.head_open(env.ctx, d)) <= 0.05
    head = env.ids.body["mixer_head"]
    hits = [g for g in range(env.mjm.ngeom) if env.mjm.geom_bodyid[g] == head and env.mjm.geom_contype[g]]
    assert len(hits) == 1 and env.mjm.geom_contype[hits[0]] == int(collision.HANDLE.split('"')[1]), hits
    post = np.asarray(osm.grip_point(env.ctx, d))
    np.testing.assert_allclose(np.asarray(d.geom_xpos[hits[0]]), post, atol=1e-5)
    np.testing.assert_allclose(np.asarray(osm.grip_point(env.ctx, d, d.qpos[adr])), post, atol=1e-5)
    cpu = mujoco.MjData(env.mjm)
    cpu.qpos[adr] = 0.8
    mujoco.mj_kinematics(env.mjm, cpu)
    kin = type("D", (), dict(xpos=jp.asarray(cpu.xpos), xmat=jp.asarray(cpu.xmat.reshape(-1, 3, 3))))
    np.testing.assert_allclose(np.asarray(osm.grip_point(env.ctx, kin, jp.float32(0.8))), cpu.geom_xpos[hits[0]],
                               atol=1e-5)
    assert cpu.geom_xpos[hits[0]][2] > d.geom_xpos[hits[0]][2] + 0.08  # tilting lifts the post
    ee = np.asarray(ik.ee_pose(d, env.ids)[0])
    assert ee[0] < post[0] - 0.05 and abs(ee[1] - post[1]) < 0.15, (ee, post)  # in front of the post
    assert not bool(task.success(env.ctx, d, info))
    for t, want in ((0.995, True), (1.0, True), (0.985, False)):
        assert bool(task.success(env.ctx, d.replace(qpos=d.qpos.at[adr].set(t * ap.MIXER_RANGE)), info)) is want, t
    assert not bool(task.latch(env.ctx, d, info))
    assert bool(task.latch(env.ctx, d.replace(qpos=d.qpos.at[adr].set(ap.MIXER_RANGE)), info))
    assert bool(task.latch(env.ctx, d, dict(info, latch=jp.bool_(True))))  # latched stays latched


def test_close_blender_lid_init_and_predicate(env, state0, world_of):
    """The blender stands where the layout put it, on its counter; its lid lies on the counter beside it, flat, with
    the knob the only part over the fingers' reach; the robot stands between them; success needs the lid within
    4 cm of its closed pose, tilted less than 7 degrees, and the gripper more than 15 cm away. In every other task's
    world the lid rests on the jar."""
    from envs import ik
    from envs.tasks import close_blender_lid as cbl
    w, d, info = _world(env, state0, world_of, "CloseBlenderLid")
    task, lid_b = env.tasks[int(info["task_id"])], env.ids.body["lid"]
    blender = _placed(env, d, info, "blender", "blender_xy", ap.BLENDER_XY, ap.BLENDER_Y)
    lid = np.asarray(d.xpos[lid_b])
    assert abs(lid[2] - cbl.LID_REST_Z) < 0.004 and 0.19 - 1e-4 <= abs(lid[1] - blender[1]) <= 0.24 + 1e-4, lid
    assert np.asarray(d.xmat[lid_b]).reshape(3, 3)[2, 2] > 0.999   # flat on the counter
    corners = lid[1] + np.array([-1, 1]) * np.sqrt(2) * ap.LID_PLATE[0]
    assert ap.BLENDER_Y[0] < corners.min() and corners.max() < ap.BLENDER_Y[1]   # on the counter that collides
    ee = np.asarray(ik.ee_pose(d, env.ids)[0])
    assert min(lid[1], blender[1]) < ee[1] < max(lid[1], blender[1]) and ee[0] < lid[0], (ee, lid, blender)
    assert not bool(task.success(env.ctx, d, info))
    np.testing.assert_allclose(np.asarray(info["goal"][5:7]), blender[:2], atol=1e-6)   # the expert's place point
    closed = np.asarray(cbl.closed_pose(info))
    far = d.replace(site_xpos=d.site_xpos.at[env.ids.site["ee"]].set(jp.asarray(closed + [-0.1, 0.0, 0.14])))
    flat = far.replace(xmat=far.xmat.at[lid_b].set(jp.eye(3)))
    for off, want in (((0.02, -0.02, 0.004), True), ((0.0, 0.0, 0.045), False), ((0.03, 0.03, 0.0), False)):
        moved = flat.replace(xpos=flat.xpos.at[lid_b].set(jp.asarray(closed + np.array(off))))
        assert bool(task.success(env.ctx, moved, info)) is want, off
    on = flat.replace(xpos=flat.xpos.at[lid_b].set(jp.asarray(closed)))
    for deg, want in ((6.0, True), (8.0, False)):
        c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
        tilted = on.replace(xmat=on.xmat.at[lid_b].set(jp.asarray([[1, 0, 0], [0, c, -s], [0, s, c]], jp.float32)))
        assert bool(task.success(env.ctx, tilted, info)) is want, deg
    near = on.replace(site_xpos=on.site_xpos.at[env.ids.site["ee"]].set(jp.asarray(closed + [0.0, 0.0, 0.12])))
    assert not bool(task.success(env.ctx, near, info))   # the gripper still at the lid
    for o in range(env.num_worlds):   # every other world: the lid on the jar
        if o != w:
            xy = np.asarray(state0.info["layout"]["blender_xy"][o])
            np.testing.assert_allclose(np.asarray(state0.data.xpos[o, lid_b]), [*xy, ap.LID_CLOSED_Z], atol=0.004)
    geoms = [g for g in range(env.mjm.ngeom) if env.mjm.geom_bodyid[g] == lid_b]
    assert len(geoms) == 2 and all(env.mjm.geom_contype[g] for g in geoms)
    assert km.COUNTER_Z + ap.JAR[1] < lid[2] + (ap.LID_CLOSED_Z - cbl.LID_REST_Z)   # the closed lid above the jar


def test_close_toaster_oven_door_init_bar_and_predicate(env, state0, world_of):
    """The toaster oven stands on its counter where the layout put it, its door 0.90-1.00 open; the handle bar is
    the door's only collider and `bar_point` finds it at any angle (checked against MuJoCo's kinematics at 0.5 rad);
    shutting the door lifts the bar and moves it toward the wall; the gripper starts in front of it and above;
    success is the door <= 0.005 of its range. In every other task's world the door is shut."""
    import mujoco

    from envs import collision, ik
    from envs.tasks import close_toaster_oven_door as ctd
    w, d, info = _world(env, state0, world_of, "CloseToasterOvenDoor")
    task, adr, door = env.tasks[int(info["task_id"])], env.ids.fix_q["to_door"], env.ids.body["to_door"]
    _placed(env, d, info, "toaster_oven", "toaster_xy", ap.TOASTER_XY, ap.TOASTER_Y)
    assert 0.90 - 1e-6 <= float(ctd.door_open(env.ctx, d)) <= 1.0 + 1e-6
    hits = [g for g in range(env.mjm.ngeom) if env.mjm.geom_bodyid[g] == door and env.mjm.geom_contype[g]]
    assert len(hits) == 1 and env.mjm.geom_contype[hits[0]] == int(collision.HANDLE.split('"')[1]), hits
    bar = np.asarray(ctd.bar_point(env.ctx, d, d.qpos[adr]))
    np.testing.assert_allclose(np.asarray(d.geom_xpos[hits[0]]), bar, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ctd.bar_point(env.ctx, d, d.qpos[adr], 0.1)), bar - [0.1, 0, 0], atol=1e-6)
    cpu = mujoco.MjData(env.mjm)
    cpu.qpos[adr] = 0.5
    mujoco.mj_kinematics(env.mjm, cpu)
    kin = type("D", (), dict(xpos=jp.asarray(cpu.xpos)))
    np.testing.assert_allclose(np.asarray(ctd.bar_point(env.ctx, kin, jp.float32(0.5))), cpu.geom_xpos[hits[0]],
                               atol=1e-5)
    shut = np.asarray(ctd.bar_point(env.ctx, d, jp.float32(0.0)))
    assert shut[2] > bar[2] + 0.08 and shut[0] > bar[0] + 0.05, (shut, bar)   # shutting lifts the bar, inward
    ee = np.asarray(ik.ee_pose(d, env.ids)[0])
    assert ee[0] < bar[0] - 0.01 and ee[2] > bar[2] + 0.05 and abs(ee[1] - bar[1]) < 0.1, (ee, bar)  # in front, above
    assert not bool(task.success(env.ctx, d, info))
    for t, want in ((0.004, True), (0.0, True), (0.006, False)):
        assert bool(task.success(env.ctx, d.replace(qpos=d.qpos.at[adr].set(t * ap.TO_RANGE)), info)) is want, t
    others = np.delete(np.asarray(state0.data.qpos[:, adr]), w)
    np.testing.assert_allclose(others, 0.0, atol=1e-6)


def test_pick_place_toaster_to_counter_init_and_predicate(env, state0, world_of):
    """The pop-up toaster stands on its counter run where the layout put it; the box stands in one of its slots, its
    top out of the slot, its faces along the slot's walls; the plate lies on the same run toward the toaster oven.
    Success needs the box on the plate near its centre and the gripper far (not the box lifted 3 cm)."""
    from envs.tasks import pick_place as pp
    from envs.tasks import pick_place_toaster_to_counter as ptc
    w, d, info = _world(env, state0, world_of, "PickPlaceToasterToCounter")
    toaster = _placed(env, d, info, "toaster", "popup_xy", ap.POPUP_XY, ap.POPUP_Y)
    bid, pid = env.ids.body["obj"], env.ids.body["plate"]
    box, plate = np.asarray(d.xpos[bid]), np.asarray(d.xpos[pid])
    half = np.asarray(info["fields"]["geom_size"][int(env.mjm.body_geomadr[bid])])
    rel = box - toaster
    slot = min(ap.POPUP_SLOTS, key=lambda x: abs(rel[0] - x))
    assert abs(rel[0] - slot) < 1e-3 and abs(rel[1]) + half[:2].max() < ap.POPUP_SLOT[1], (rel, half)
    assert ptc.FLOOR_Z < box[2] - half[2] < ptc.FLOOR_Z + 0.015, box          # dropped from 2-14 mm at the first steps
    assert ptc.FLOOR_Z + 2 * half[2] > km.COUNTER_Z + ap.POPUP_TOP + 0.015, half   # ... then sticks out of the slot
    yaw = np.arctan2(np.asarray(d.xmat[bid]).reshape(3, 3)[1, 0], np.asarray(d.xmat[bid]).reshape(3, 3)[0, 0])
    assert abs((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4) < 0.06, yaw        # faces along the slot's walls
    assert ap.POPUP_Y[0] + km.PLATE_HALF[0] < plate[1] < toaster[1] - ptc.PLATE_DY[0] + 1e-6, (plate, toaster)
    task = env.tasks[int(info["task_id"])]
    assert not bool(task.success(env.ctx, d, info))
    top = np.asarray(pp.plate_top(env.ctx, d))
    flat = d.replace(xmat=d.xmat.at[bid].set(jp.eye(3).reshape(d.xmat[bid].shape)))
    for lift, want in ((0.0, True), (0.03, False)):
        moved = flat.replace(xpos=flat.xpos.at[bid].set(jp.asarray(top + [0.01, 0.0, half[2] + 0.001 + lift])))
        assert bool(pp.in_plate(env.ctx, moved, info)) is want, lift
