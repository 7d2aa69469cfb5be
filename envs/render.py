"""Batched camera images with `mjx.render` (the MuJoCo Warp ray tracer), for all worlds at once.

The render context fixes nworld and resolution at creation. Physics may run in the JAX impl:
before each render the world poses it computed (geom/camera poses, lights from the per-world
model fields) are copied into per-world Warp Data (`jax.vmap(mjx.make_data(impl="warp"))`, made
inside the traced call), then `refit_bvh` + `render` run under vmap with per-world Warp model
fields (geom_rgba, geom_size, lights). Camera 0 = scene (robot-mounted), camera 1 = wrist.
"""
from __future__ import annotations

import collections
import threading
import weakref

import jax
import jax.numpy as jp
import mujoco
from mujoco import mjx

#: Per-world model fields the ray tracer reads (geom_size: the pick object's size, for the BVH and the hits).
RENDER_FIELDS = ("geom_rgba", "geom_size", "light_diffuse")

#: Render contexts of the last Renderers that were garbage-collected. A render runs asynchronously and finds
#: its context by key when it starts, so a Renderer dropped right after dispatching one (`envs.make(...).reset(key)`
#: on a temporary env) would free the context under it (Warp's FFI callback fails with a KeyError); these stay
#: alive until RETIRED_KEPT newer ones have been dropped.
RETIRED_KEPT = 2
_retired: collections.deque = collections.deque(maxlen=RETIRED_KEPT)

#: Held around every MJX call that enters Warp's ``ScopedDevice``: ``put_model`` / ``make_data`` with
#: ``impl="warp"`` (the CPU), ``create_render_context`` (the named device). The scope sets ONE process-wide
#: default device, so threads that enter it at once (one thread building a render context while another traces
#: its first step; the collector's threads until 2026-12-24) place one array of a build on the CPU and the next on
#: the GPU ("Mesh points and indices must live on the same device", H200, 2026-12-22), and a scope that exits out of
#: order leaves the default on the wrong device for good. Re-entrant: an env build holds it around its Renderer's.
WARP_DEVICE_LOCK = threading.RLock()


def warp_graph_mode(name: str | None):
    """Warp's CUDA-graph capture mode for ``name`` (None: MJX's default, Warp captures on a GPU).

    ``"none"`` launches Warp's kernels without capturing a graph. Use it where several threads run
    programs on one GPU at once (threads): a capture in one thread fails when another launches work meanwhile
    ("Warp CUDA error 901 ... during capture", seen on an H100, 2026-12-21). Other names: ``"jax"`` (XLA captures), ``"warp"``, ``"warp_staged"``.
    """
    if name is None:
        return None
    from mujoco.mjx.warp import types as warp_types
    try:
        return getattr(warp_types.GraphMode, name.upper())
    except AttributeError:
        raise ValueError(f"graph_mode must be one of none, jax, warp, warp_staged or None; got {name!r}") from None


class Renderer:
    """Renders uint8 RGB [N, 2, H, W, 3] of cameras (scene, wrist) for N worlds.

    graph_mode: Warp's CUDA-graph capture (see :func:`warp_graph_mode`); None = MJX's default.
    """

    def __init__(self, mjm: mujoco.MjModel, num_worlds: int, resolution: int, graph_mode: str | None = None):
        if num_worlds < 1 or resolution < 8:
            raise ValueError(f"need num_worlds >= 1 and resolution >= 8, got {num_worlds}, "
                             f"{resolution}")
        self.mjm = mjm
        self.n = num_worlds
        self.res = resolution
        # The device is named: with devices=None Warp reads its process-wide default device, which another thread
        # may hold elsewhere meanwhile (the collector's 8 threads on an H200, 2026-12-21: a context built for the
        # CPU, "'NoneType' object has no attribute 'wp_compile_cpp'").
        dev = jax.devices()[0]
        devices = [f"cuda:{dev.local_hardware_id or 0}"] if dev.platform == "gpu" else None
        with WARP_DEVICE_LOCK:
            self.mw = mjx.put_model(mjm, impl="warp", graph_mode=warp_graph_mode(graph_mode))  # None: MJX default
            self.rc = mjx.create_render_context(
                devices=devices, mjm=mjm, nworld=num_worlds, cam_res=(resolution, resolution), use_textures=False,
                use_shadows=False, render_rgb=True, render_depth=False, enabled_geom_groups=[0, 1],
                background_color=(0.6, 0.7, 0.8, 1.0))
        weakref.finalize(self, _retired.append, self.rc)

    def _warp_data(self):
        mjm = self.mjm
        with WARP_DEVICE_LOCK:  # at trace time, maybe while another thread builds a render context
            return jax.vmap(lambda _: mjx.make_data(mjm, impl="warp", naconmax=1, njmax=1))(
                jp.arange(self.n))

    def __call__(self, fields: dict, geom_xpos, geom_xmat, cam_xpos, cam_xmat) -> jp.ndarray:
        """fields: per-world model fields (layout.FIELDS, leading axis N); poses [N, ...] from
        the physics Data. Returns uint8 [N, 2, H, W, 3]."""
        dw = self._warp_data()
        light_xdir = fields["light_dir"]
        dw = dw.tree_replace({
            "geom_xpos": geom_xpos, "geom_xmat": geom_xmat.reshape(dw.geom_xmat.shape),
            "cam_xpos": cam_xpos, "cam_xmat": cam_xmat.reshape(dw.cam_xmat.shape),
            "_impl.light_xpos": fields["light_pos"].reshape(dw._impl.light_xpos.shape),
            "_impl.light_xdir": light_xdir.reshape(dw._impl.light_xdir.shape)})
        mw, rc = self.mw, self.rc.pytree()

        def one(f, d):
            m = mw.tree_replace({k: f[k] for k in RENDER_FIELDS})
            d = mjx.refit_bvh(m, d, rc)
            rgb, _, _ = mjx.render(m, d, rc)
            return rgb

        packed = jax.vmap(one)({k: fields[k] for k in RENDER_FIELDS}, dw)
        cams = [mjx.get_rgb(rc, c, packed) for c in (0, 1)]
        img = jp.stack(cams, axis=1)  # [N, 2, H, W, 3] float in [0, 1]
        return jp.clip(jp.round(img * 255.0), 0, 255).astype(jp.uint8)
