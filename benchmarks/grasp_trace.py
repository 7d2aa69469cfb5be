"""Where a policy's OpenDrawer episodes fail: approach, grasp or pull. Traces the end effector against the handle bar.

    python benchmarks/grasp_trace.py --checkpoint runs/dem_tiny --episodes 16 --json runs/grasp_trace.json
    python benchmarks/grasp_trace.py --expert --episodes 16      # the scripted expert on the same kitchens

The kitchens, layouts and held-out phrasings are those of ``evaluate.py``'s first batch (seed 0, the evaluation
seed range); the policy runs chunk by chunk in a host loop (``Policy.act``, ``--replan`` actions per call) so that
every control step can be read out. Per episode it reports the closest approach of the ee site to the bar centre
(3-D distance and the x / y / z error there, mm; x is the pull axis), the steps spent inside the expert's grasp
window (|x| < 6 mm, |y| < 10 mm, |z| < 25 mm: where ``envs.tasks.base.bar_grasp_action`` closes), whether the
gripper was commanded closed (action[11] >= 0.5) inside the looser window (15 / 20 / 40 mm), whether it held the
bar (fingers closed to 10-24 mm inside that window), the largest drawer opening (fraction of its 0.30 m range) and
success. The failure phase: ``approach`` (never inside the loose window), ``grasp`` (inside it, never held),
``pull`` (held, never opened to 95 %), ``success``. ``--plot``: distance to the bar over time per episode (PNG).
"""
from __future__ import annotations

import sys
import time

import numpy as np

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from dem_jax.evaluation.trace import phase_summary, plot_traces, rollout_args, save_trace, trace_parser

TIGHT = np.array([0.006, 0.010, 0.025])   # the expert's closing window |err| per axis (m)
LOOSE = np.array([0.015, 0.020, 0.040])   # its looser window while the fingers close (m)
BAR_GAP = (0.010, 0.024)                  # finger gap closed on the 16 mm bar (m)


def parse_args(argv=None):
    return trace_parser(__doc__.split("\n\n")[0], 300, "the distance to the bar").parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    from envs import ik
    from envs.tasks import base, open_drawer

    def probe(ctx, d, info):
        def one(d):
            pos, _ = ik.ee_pose(d, ctx.ids)
            return pos - open_drawer.handle_pos(ctx, d), base.finger_gap(ctx, d), open_drawer.drawer_open(ctx, d)
        return jax.vmap(one)(d)

    t0 = time.perf_counter()
    src, res, replan, instr, probes, acts, succ, end = rollout_args("OpenDrawer", probe, a)
    err = np.stack([p[0] for p in probes[:-1]], 1)    # [N, T, 3]: where the ee was when the action was chosen
    gap = np.stack([p[1] for p in probes[:-1]], 1)    # [N, T]
    opening = np.stack([p[2] for p in probes[1:]], 1)  # [N, T]: the drawer after the step
    close = acts[:, :, 11] >= 0.5
    rows = []
    for i in range(a.episodes):
        e, g, c, o = err[i, :end[i]], gap[i, :end[i]], close[i, :end[i]], opening[i, :end[i]]
        dist = np.linalg.norm(e, axis=1)
        j = int(dist.argmin())
        tight = (np.abs(e) < TIGHT).all(1)
        loose = (np.abs(e) < LOOSE).all(1)
        held = loose & (g > BAR_GAP[0]) & (g < BAR_GAP[1])
        phase = ("success" if succ[i].any() else "pull" if held.any() else "grasp" if loose.any() else "approach")
        rows.append({"episode": i, "instruction": instr[i], "phase": phase, "success": bool(succ[i].any()),
                     "steps": int(end[i]), "closest_mm": round(float(dist[j]) * 1e3, 1),
                     "closest_err_mm": [round(float(x) * 1e3, 1) for x in e[j]], "closest_step": j,
                     "steps_in_grasp_window": int(tight.sum()), "steps_in_loose_window": int(loose.sum()),
                     "closed_in_loose_window": bool((c & loose).any()), "held_steps": int(held.sum()),
                     "max_opening": round(float(o.max()), 3)})
    phases = phase_summary("OpenDrawer", a, src, res, replan, time.perf_counter() - t0, rows,
                           ("approach", "grasp", "pull", "success"))
    print(f"  {'ep':>3} {'phase':<9}{'closest':>8}  {'err x/y/z (mm)':<20}{'in grasp':>9}{'in loose':>9}"
          f"{'closed':>7}{'held':>6}{'opened':>7}")
    for r in rows:
        ex, ey, ez = r["closest_err_mm"]
        print(f"  {r['episode']:>3} {r['phase']:<9}{r['closest_mm']:>8.1f}  {ex:>6.1f} {ey:>6.1f} {ez:>6.1f}"
              f"{'':<1}{r['steps_in_grasp_window']:>9}{r['steps_in_loose_window']:>9}"
              f"{'yes' if r['closed_in_loose_window'] else 'no':>7}{r['held_steps']:>6}{r['max_opening']:>7.2f}")
    print(f"  failure phase: {phases}; median closest approach "
          f"{np.median([r['closest_mm'] for r in rows]):.1f} mm")
    save_trace(a, src, res, replan, phases, rows,
               {"err_mm": np.round(err * 1e3, 1).tolist(), "gap_mm": np.round(gap * 1e3, 1).tolist(),
                "opening": np.round(opening, 3).tolist(), "close": close.astype(int).tolist()})
    if a.plot:
        plot_traces(a.plot, [np.linalg.norm(err[i, :end[i]], axis=1) * 1e3 for i in range(a.episodes)],
                    [r["success"] for r in rows], "|ee - handle bar| (mm)", f"OpenDrawer, {src}",
                    np.linalg.norm(TIGHT) * 1e3, "corner of the expert's grasp window (6 / 10 / 25 mm)", log=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
