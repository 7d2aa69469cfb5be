"""Per-episode kitchen randomisation as per-world MJX model fields (Playground-style vmapping).

`sample(rng, kit)` returns (fields, layout) for ONE world (vmap it):
- fields: model fields that differ per world — body_pos (fixture placement), geom_rgba (colours of
  every kitchen surface), geom_size / geom_rbound / geom_aabb (pick object size; the bounding box is what
  MuJoCo Warp's broadphase tests), light_pos / light_dir /
  light_diffuse, cam_pos / cam_quat (scene camera jitter);
- layout: what tasks need to know — `slot` int32 [5] (slot index of each counter fixture in
  kitchen_mjcf.COUNTER_FIXTURES order), `fixture_y` f32 [5] (m), `drawer_y`, `cabinet_y` (m), `pan_burner`
  int32 (index into kitchen_mjcf.BURNERS), `kettle_xy`, `mixer_xy`, `blender_xy`, `toaster_xy`, `popup_xy` (the
  pop-up toaster) f32 [2] (m).
The wall cabinet always hangs over the prep slot; the drawer sits under a random slot; the pan stands on a
random burner; the kettle stands anywhere in `appliances.KETTLE_XY` on the side counter, the stand mixer anywhere
in `appliances.MIXER_XY` on the counter beyond it, the blender anywhere in `appliances.BLENDER_XY` on the next one,
the toaster oven anywhere in `appliances.TOASTER_XY` on the next, the pop-up toaster anywhere in `appliances.POPUP_XY`
on the last.
"""
from __future__ import annotations

import jax
import jax.numpy as jp
import numpy as np
from jax.scipy.spatial.transform import Rotation

from envs import appliances as ap
from envs import ik
from envs import kitchen_mjcf as km

FIELDS = ("body_pos", "geom_rgba", "geom_size", "geom_rbound", "geom_aabb", "light_pos", "light_dir",
          "light_diffuse", "cam_pos", "cam_quat")

# Base colour (RGB) and per-channel jitter for every palette slot, in km.PALETTE order.
_PAL_BASE = np.array([
    [0.55, 0.45, 0.35], [0.85, 0.83, 0.78], [0.75, 0.72, 0.68], [0.55, 0.40, 0.28],
    [0.70, 0.70, 0.72], [0.72, 0.72, 0.75], [0.12, 0.12, 0.13], [0.85, 0.85, 0.85],
    [0.80, 0.25, 0.20], [0.25, 0.45, 0.80], [0.35, 0.55, 0.40]], np.float32)
_PAL_JITTER = np.array([0.25, 0.15, 0.25, 0.3, 0.15, 0.1, 0.05, 0.15, 0.5, 0.5, 0.4], np.float32)


def sample(rng: jax.Array, mjm, geom_palette: np.ndarray, ids) -> tuple[dict, dict]:
    """One world's randomised model fields and layout (see module doc). rng: PRNG key."""
    ks = jax.random.split(rng, 10)
    slot = jax.random.permutation(ks[0], len(km.SLOTS_Y)).astype(jp.int32)
    slots_y = jp.asarray(km.SLOTS_Y, jp.float32)
    fixture_y = slots_y[slot]
    prep_y = fixture_y[km.COUNTER_FIXTURES.index("prep")]
    drawer_y = slots_y[jax.random.randint(ks[1], (), 0, len(km.SLOTS_Y))]

    body_pos = jp.asarray(mjm.body_pos, jp.float32)
    for i, bid in enumerate(ids.fixture_bodies):
        body_pos = body_pos.at[bid, 1].set(fixture_y[i])
    body_pos = body_pos.at[ids.body["cabinet"], 1].set(prep_y)
    body_pos = body_pos.at[ids.body["drawer"], 1].set(drawer_y)
    # The pan's burner from a key of its own (fold_in), so the other draws are those of the kitchen without it.
    pan_burner = jax.random.randint(jax.random.fold_in(rng, len(ks)), (), 0, len(km.BURNERS)).astype(jp.int32)
    body_pos = body_pos.at[ids.body["pan"], :2].set(jp.asarray(km.BURNERS, jp.float32)[pan_burner])
    (kx0, kx1), (ky0, ky1) = ap.KETTLE_XY   # ... and the kettle's place from another
    kettle_xy = jax.random.uniform(jax.random.fold_in(rng, len(ks) + 1), (2,), minval=jp.array([kx0, ky0]),
                                   maxval=jp.array([kx1, ky1]))
    body_pos = body_pos.at[ids.body["kettle"], :2].set(kettle_xy)
    (mx0, mx1), (my0, my1) = ap.MIXER_XY   # ... and the stand mixer's from a third
    mixer_xy = jax.random.uniform(jax.random.fold_in(rng, len(ks) + 2), (2,), minval=jp.array([mx0, my0]),
                                  maxval=jp.array([mx1, my1]))
    body_pos = body_pos.at[ids.body["stand_mixer"], :2].set(mixer_xy)
    (bx0, bx1), (by0, by1) = ap.BLENDER_XY   # ... and the blender's from a fourth
    blender_xy = jax.random.uniform(jax.random.fold_in(rng, len(ks) + 3), (2,), minval=jp.array([bx0, by0]),
                                    maxval=jp.array([bx1, by1]))
    body_pos = body_pos.at[ids.body["blender"], :2].set(blender_xy)
    (tx0, tx1), (ty0, ty1) = ap.TOASTER_XY   # ... and the toaster oven's from a fifth
    toaster_xy = jax.random.uniform(jax.random.fold_in(rng, len(ks) + 4), (2,), minval=jp.array([tx0, ty0]),
                                    maxval=jp.array([tx1, ty1]))
    body_pos = body_pos.at[ids.body["toaster_oven"], :2].set(toaster_xy)
    (px0, px1), (py0, py1) = ap.POPUP_XY   # ... and the pop-up toaster's from a sixth
    popup_xy = jax.random.uniform(jax.random.fold_in(rng, len(ks) + 5), (2,), minval=jp.array([px0, py0]),
                                  maxval=jp.array([px1, py1]))
    body_pos = body_pos.at[ids.body["toaster"], :2].set(popup_xy)

    base = jp.asarray(_PAL_BASE)
    pal = jp.clip(base + jax.random.uniform(ks[2], base.shape, minval=-1, maxval=1)
                  * jp.asarray(_PAL_JITTER)[:, None], 0.03, 1.0)
    rgba0 = jp.asarray(mjm.geom_rgba, jp.float32)
    gp = jp.asarray(geom_palette)
    shade = 1.0 + 0.08 * jax.random.uniform(ks[3], (mjm.ngeom, 1), minval=-1, maxval=1)
    kitchen_rgb = jp.clip(pal[jp.maximum(gp, 0)] * shade, 0.0, 1.0)
    geom_rgba = jp.where((gp >= 0)[:, None], jp.concatenate([kitchen_rgb, rgba0[:, 3:]], 1), rgba0)

    gid = mjm.body_geomadr[ids.body["obj"]]
    half = jp.asarray(km.OBJ_HALF) * jax.random.uniform(ks[4], (3,), minval=0.8, maxval=1.15)
    half = half.at[:2].set(jp.minimum(half[:2], 0.03))  # stays graspable (gripper opens 8 cm)
    geom_size = jp.asarray(mjm.geom_size, jp.float32).at[gid].set(half)
    geom_rbound = jp.asarray(mjm.geom_rbound, jp.float32).at[gid].set(jp.linalg.norm(half))
    geom_aabb = jp.asarray(mjm.geom_aabb, jp.float32).at[gid, 3:].set(half)  # [center, half size], local

    light_pos = jp.asarray(mjm.light_pos, jp.float32) + jax.random.uniform(
        ks[5], mjm.light_pos.shape, minval=-0.4, maxval=0.4)
    light_dir = jp.asarray(mjm.light_dir, jp.float32) + jax.random.uniform(
        ks[6], mjm.light_dir.shape, minval=-0.25, maxval=0.25)
    light_dir = light_dir / jp.linalg.norm(light_dir, axis=-1, keepdims=True)
    light_diffuse = jp.asarray(mjm.light_diffuse, jp.float32) * jax.random.uniform(
        ks[7], (mjm.nlight, 1), minval=0.7, maxval=1.3)

    cam_pos = jp.asarray(mjm.cam_pos, jp.float32).at[0].add(
        jax.random.uniform(ks[8], (3,), minval=-0.02, maxval=0.02))
    axis_angle = jax.random.uniform(ks[9], (3,), minval=-0.03, maxval=0.03)  # ~1.7 deg
    cam_quat = jp.asarray(mjm.cam_quat, jp.float32)   # (w, x, y, z): the jitter applied in the world frame
    cam_quat = cam_quat.at[0].set((Rotation.from_rotvec(axis_angle) * ik.wxyz_rotation(cam_quat[0]))
                                  .as_quat(scalar_first=True))

    fields = dict(body_pos=body_pos, geom_rgba=geom_rgba, geom_size=geom_size,
                  geom_rbound=geom_rbound, geom_aabb=geom_aabb, light_pos=light_pos, light_dir=light_dir,
                  light_diffuse=light_diffuse, cam_pos=cam_pos, cam_quat=cam_quat)
    layout = dict(slot=slot, fixture_y=fixture_y, drawer_y=drawer_y, cabinet_y=prep_y, pan_burner=pan_burner,
                  kettle_xy=kettle_xy, mixer_xy=mixer_xy, blender_xy=blender_xy,
                  toaster_xy=toaster_xy, popup_xy=popup_xy)
    return fields, layout
