"""Where a policy's TurnOnSinkFaucet episodes fail: reaching the lever, getting down onto it, or pushing it round.

    python benchmarks/faucet_trace.py --checkpoint runs/dem_tiny --episodes 16 --json runs/faucet_trace.json
    python benchmarks/faucet_trace.py --expert --episodes 16      # the scripted expert on the same kitchens

The kitchens, layouts and held-out phrasings are those of ``evaluate.py``'s first batch
(``dem_jax.evaluation.trace.rollout``); the task's horizon (600 steps) is ``--max-steps``' default.
Success (the task's rule): lever angle in (0.40, pi) rad. The expert's contact point is the +y side of the lever
0.12 m from its pivot (``envs.tasks.turn_on_sink_faucet``); it descends once within 3 cm of it in xy and pushes
while its ee is below the point's height + 2 cm. Per episode: the closest xy approach of the ee to the contact
point (mm) and the ee's height above the point there (mm), the steps spent "on the lever" (within 3 cm xy and
below + 2 cm: where the expert pushes), the largest lever angle (rad), how far the base ended from where it
started (m; the expert never moves it) and the fraction of steps the policy asked for base mode (action[4] >= 0.5),
and success. The failure phase: ``reach``
(never within 3 cm xy), ``descend`` (within 3 cm, never low enough), ``push`` (on the lever, angle never past
0.40), ``overshoot`` (past 0.40 only at or beyond pi), ``success``. ``--plot``: xy distance over time (PNG).
"""
from __future__ import annotations

import sys
import time

import numpy as np

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from dem_jax.evaluation.trace import phase_summary, plot_traces, rollout_args, save_trace, trace_parser


def parse_args(argv=None):
    return trace_parser(__doc__.split("\n\n")[0], 600, "the xy distance to the lever's contact point").parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from envs import ik
    from envs.tasks import base
    from envs.tasks import turn_on_sink_faucet as faucet

    def probe(ctx, d, info):
        """ee minus the expert's contact point [N, 3] (m), the lever angle [N] (rad), base x, y [N, 2] (m)."""
        def one(d):
            pos, _ = ik.ee_pose(d, ctx.ids)
            th = faucet.lever_angle(ctx, d)
            pivot = d.xpos[ctx.ids.body["sink"]] + faucet.PIVOT_LOCAL
            contact = pivot + base.rz(th) @ jnp.array([-faucet.RADIUS, faucet.SIDE + 0.01, 0.0])
            return pos - contact, th, d.qpos[ctx.ids.base_q[:2]]
        return jax.vmap(one)(d)

    t0 = time.perf_counter()
    src, res, replan, instr, probes, acts, succ, end = rollout_args("TurnOnSinkFaucet", probe, a)
    err = np.stack([p[0] for p in probes[:-1]], 1)     # [N, T, 3]: where the ee was when the action was chosen
    angle = np.stack([p[1] for p in probes[1:]], 1)    # [N, T]: the lever after the step
    base_xy = np.stack([p[2] for p in probes], 1)      # [N, T + 1, 2]
    rows = []
    for i in range(a.episodes):
        e, th = err[i, :end[i]], angle[i, :end[i]]
        xy = np.linalg.norm(e[:, :2], axis=1)
        j = int(xy.argmin())
        near = xy < faucet.LATERAL
        on = near & (e[:, 2] < 0.02)
        top = float(th.max())
        phase = ("success" if succ[i].any() else "overshoot" if top >= np.pi else "push" if on.any()
                 else "descend" if near.any() else "reach")
        rows.append({"episode": i, "instruction": instr[i], "phase": phase, "success": bool(succ[i].any()),
                     "steps": int(end[i]), "closest_xy_mm": round(float(xy[j]) * 1e3, 1),
                     "height_there_mm": round(float(e[j, 2]) * 1e3, 1), "closest_step": j,
                     "start_xy_mm": round(float(xy[0]) * 1e3, 1), "steps_near": int(near.sum()),
                     "steps_on_lever": int(on.sum()), "max_angle": round(top, 3),
                     "final_angle": round(float(th[-1]), 3),
                     "base_moved_m": round(float(np.linalg.norm(base_xy[i, end[i]] - base_xy[i, 0])), 3),
                     "base_mode_frac": round(float((acts[i, :end[i], 4] >= 0.5).mean()), 3)})
    phases = phase_summary("TurnOnSinkFaucet", a, src, res, replan, time.perf_counter() - t0, rows,
                           ("reach", "descend", "push", "overshoot", "success"))
    print(f"  {'ep':>3} {'phase':<10}{'start':>7}{'closest':>8}{'height':>8}{'near':>6}{'on':>5}{'max th':>8}"
          f"{'steps':>7}{'base m':>8}{'b-mode':>7}")
    for r in rows:
        print(f"  {r['episode']:>3} {r['phase']:<10}{r['start_xy_mm']:>7.0f}{r['closest_xy_mm']:>8.1f}"
              f"{r['height_there_mm']:>8.1f}{r['steps_near']:>6}{r['steps_on_lever']:>5}{r['max_angle']:>8.2f}"
              f"{r['steps']:>7}{r['base_moved_m']:>8.2f}{r['base_mode_frac']:>7.2f}")
    print(f"  failure phase: {phases}; median closest xy approach "
          f"{np.median([r['closest_xy_mm'] for r in rows]):.1f} mm")
    save_trace(a, src, res, replan, phases, rows,
               {"err_mm": np.round(err * 1e3, 1).tolist(), "angle": np.round(angle, 3).tolist(),
                "base_xy": np.round(base_xy, 3).tolist(), "base_mode": (acts[:, :, 4] >= 0.5).astype(int).tolist()})
    if a.plot:
        plot_traces(a.plot, [np.linalg.norm(err[i, :end[i], :2], axis=1) * 1e3 for i in range(a.episodes)],
                    [r["success"] for r in rows], "|ee - contact point| xy (mm)", f"TurnOnSinkFaucet, {src}",
                    faucet.LATERAL * 1e3, "where the expert descends (30 mm)", log=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
