"""Where a policy's NavigateKitchen episodes fail: the base's path against the named fixture's stand pose.

    python benchmarks/nav_trace.py --checkpoint runs/dem_tiny --episodes 16 --json runs/nav_trace.json
    python benchmarks/nav_trace.py --expert --episodes 16      # the scripted expert on the same kitchens

The kitchens, layouts and held-out phrasings are those of ``evaluate.py``'s first batch
(``dem_jax.evaluation.trace.rollout``); the task's horizon (450 steps) is ``--max-steps``' default.
Success (the task's rule): base within 0.20 m (xy) of the target stand pose and cos(yaw error) >= 0.98 (11.5 deg).
Per episode it reports the start and target fixtures, the closest xy approach to the target (m) and the yaw error
there (deg), the fixture whose stand pose the base ends nearest, the fraction of steps the policy asked for base
mode (action[4] >= 0.5: the base moves only then) and the mean commanded base speed (|action[0:3]|, [-1, 1] units)
over the last 50 steps. The failure phase: ``success``; ``aligning`` (inside 0.20 m at some step, yaw never within
11.5 deg there); ``wrong`` (ends nearest another fixture); ``short`` (ends nearest the target, never inside 0.20 m).
``--plot``: xy distance to the target over time per episode (PNG).
"""
from __future__ import annotations

import sys
import time

import numpy as np

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from dem_jax.evaluation.trace import phase_summary, plot_traces, rollout_args, save_trace, trace_parser

RADIUS, COS_YAW = 0.20, 0.98   # NavigateKitchen.success
TAIL = 50                      # steps at the end whose commanded speed is averaged
CENTRE = (0.70, 0.0, 0.15)     # a counter fixture's middle from its body origin (front edge x 0.40 m, wall 1.0 m;
#                                the origin sits at the counter top's height, x 0), world frame (m)


def parse_args(argv=None):
    return trace_parser(__doc__.split("\n\n")[0], 450, "the distance to the target").parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax.numpy as jnp

    from envs.kitchen_mjcf import COUNTER_FIXTURES
    from envs.tasks.navigate_kitchen import NAMES, STAND_X

    def probe(ctx, d, info):
        """base joints [N, 4] (x, y m; yaw rad; torso m), goal [N, 3], the fixtures' y [N, 5] (m), and whether
        each fixture's middle (``CENTRE``) is inside the scene camera's view cone [N, 5] (bool; the square image's
        fovy both ways)."""
        cam = ctx.mjm.camera("scene").id
        bodies = jnp.asarray([ctx.mjm.body(f).id for f in COUNTER_FIXTURES])
        rel = d.xpos[:, bodies] + jnp.asarray(CENTRE) - d.cam_xpos[:, cam][:, None]   # [N, 5, 3] world
        loc = jnp.einsum("nji,nfj->nfi", d.cam_xmat[:, cam].reshape(-1, 3, 3), rel)   # camera frame: -z ahead
        half = np.tan(np.radians(ctx.mjm.cam_fovy[cam]) / 2)
        ahead = -loc[..., 2]
        seen = (ahead > 0) & (jnp.abs(loc[..., 0]) < half * ahead) & (jnp.abs(loc[..., 1]) < half * ahead)
        return d.qpos[:, ctx.ids.base_q], info["goal"][:, :3], info["layout"]["fixture_y"], seen

    t0 = time.perf_counter()
    src, res, replan, instr, probes, acts, succ, end = rollout_args("NavigateKitchen", probe, a)
    pose = np.stack([p[0] for p in probes], 1)            # [N, T + 1, 4]
    goal, fy = probes[0][1], probes[0][2]                  # [N, 3], [N, 5]
    seen = np.stack([p[3] for p in probes], 1)             # [N, T + 1, 5]
    dist = np.linalg.norm(pose[:, :, :2] - goal[:, None, :2], axis=-1)                # [N, T + 1]
    cos = np.cos(pose[:, :, 2] - goal[:, None, 2])
    stand = np.stack([np.full_like(fy, STAND_X), fy], -1)                             # [N, 5, 2]

    def nearest(xy, w=slice(None)):   # the fixture whose stand pose is nearest the base xy [n, 2] of worlds w
        return np.linalg.norm(xy[:, None] - stand[w], axis=-1).argmin(1)

    start_fix = nearest(pose[:, 0, :2])
    rows = []
    for i in range(a.episodes):
        e = end[i]
        d, c = dist[i, :e + 1], cos[i, :e + 1]
        inside = d < RADIUS
        target = int(np.argmin(np.abs(fy[i] - goal[i, 1])))
        final = int(nearest(pose[i:i + 1, e, :2], slice(i, i + 1))[0])
        j = int(d.argmin())
        in_view = seen[i, :e + 1, target]
        phase = ("success" if succ[i].any() else "aligning" if inside.any() else
                 "wrong" if final != target else "short")
        tail = acts[i, max(e - TAIL, 0):e]
        rows.append({"episode": i, "instruction": instr[i], "phase": phase, "success": bool(succ[i].any()),
                     "steps": int(e), "start": NAMES[int(start_fix[i])], "target": NAMES[target],
                     "ends_at": NAMES[final], "target_in_view_at_start": bool(in_view[0]),
                     "target_first_in_view": int(in_view.argmax()) if in_view.any() else None,
                     "start_dist_m": round(float(d[0]), 3),
                     "closest_m": round(float(d[j]), 3),
                     "yaw_err_at_closest_deg": round(float(np.degrees(np.arccos(np.clip(c[j], -1, 1)))), 1),
                     "best_cos_inside": round(float(c[inside].max()), 4) if inside.any() else None,
                     "final_m": round(float(d[-1]), 3),
                     "base_mode_frac": round(float((acts[i, :e, 4] >= 0.5).mean()), 3),
                     "tail_speed": round(float(np.abs(tail[:, 0:3]).mean()), 3)})
    phases = phase_summary("NavigateKitchen", a, src, res, replan, time.perf_counter() - t0, rows,
                           ("short", "wrong", "aligning", "success"))
    print(f"  {'ep':>3} {'phase':<9}{'start':>15}{'target':>15}{'ends at':>15}{'seen':>5}{'d0':>6}{'closest':>8}"
          f"{'yaw':>6}{'final':>7}{'base':>6}{'speed':>7}")
    for r in rows:
        print(f"  {r['episode']:>3} {r['phase']:<9}{r['start']:>15}{r['target']:>15}{r['ends_at']:>15}"
              f"{'yes' if r['target_in_view_at_start'] else 'no':>5}{r['start_dist_m']:>6.2f}{r['closest_m']:>8.2f}"
              f"{r['yaw_err_at_closest_deg']:>6.1f}{r['final_m']:>7.2f}{r['base_mode_frac']:>6.2f}"
              f"{r['tail_speed']:>7.3f}")
    print(f"  failure phase: {phases}; median closest approach {np.median([r['closest_m'] for r in rows]):.2f} m")
    for v in (True, False):
        sub = [r for r in rows if r["target_in_view_at_start"] == v]
        print(f"  target {'in' if v else 'out of'} the scene camera's view at the start: "
              f"{sum(r['success'] for r in sub)}/{len(sub)} successes")
    save_trace(a, src, res, replan, phases, rows,
               {"pose": np.round(pose, 3).tolist(), "goal": np.round(goal, 3).tolist(),
                "base_mode": (acts[:, :, 4] >= 0.5).astype(int).tolist(), "fixture_in_view": seen.astype(int).tolist()})
    if a.plot:
        plot_traces(a.plot, [dist[i, :end[i] + 1] for i in range(a.episodes)], [r["success"] for r in rows],
                    "|base - target stand pose| xy (m)", f"NavigateKitchen, {src}", RADIUS, "success radius (0.20 m)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
