"""Host-loop rollouts that read the world out at every control step: the failure traces of benchmarks/*_trace.py.

``evaluate.py`` rolls out inside one compiled loop and keeps only success and length; a trace needs where the
robot was at each step, so here the policy runs chunk by chunk from Python (``Policy.act``, ``replan`` actions per
call) on the same kitchens, layouts and held-out phrasings as ``evaluate.py``'s first batch (seed 0, the
evaluation seed range).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np


def rollout(task: str, probe: Callable[..., Any], *, checkpoint: str | None = None, expert: bool = False,
            episodes: int = 16, max_steps: int = 300, replan: int | None = None, resolution: int | None = None):
    """Run ``episodes`` worlds of ``task`` for ``max_steps`` control steps under the policy of the training
    workdir ``checkpoint`` or (``expert=True``) the scripted expert.

    probe(ctx, data, info) -> a pytree of per-world arrays (batched over the N worlds; jitted), read before every
    action and once after the last step. replan: actions per policy call (default: the checkpoint's
    ``model.replan_every``, at most its chunk); resolution: camera px (default: the checkpoint's, 64 for the expert).
    Returns (source, resolution, replan, instructions [N] str, probes: a list of max_steps + 1 host pytrees,
    actions f32 [N, T, 12], success_ever bool [N, T]: after each step).
    """
    import envs
    from dem_jax.evaluation.runner import eval_instructions
    from dem_jax.evaluation.seeds import EVAL_SEED_OFFSET

    if (checkpoint is None) == (not expert):
        raise ValueError("give exactly one of checkpoint= and expert=True")
    pol, res, n_act = None, resolution or 64, 1
    if checkpoint is not None:
        from dem_jax.policy import Policy
        pol = Policy.from_checkpoint(checkpoint)
        res = resolution or pol.model.image_size
        n_act = replan or min(max(int(pol.config["model"]["replan_every"]), 1), pol.model.chunk)
    env = envs.make(task, num_worlds=episodes, resolution=res, seed_offset=EVAL_SEED_OFFSET, render=pol is not None)
    read = jax.jit(lambda d, info: probe(env.ctx, d, info))
    state = env.reset(jax.random.PRNGKey(0))
    instr = eval_instructions(task, env.instruction(state), 0, 0)
    scripted = envs.expert(env) if expert else None
    key = jax.random.PRNGKey(1)
    probes, acts, succ, chunk = [], [], [], None
    for t in range(max_steps):
        probes.append(jax.device_get(read(state.data, state.info)))   # where the world was when acting
        key, k = jax.random.split(key)
        if scripted is not None:
            act = scripted.act(state, k)
        else:
            if t % n_act == 0:
                chunk = pol.act(np.asarray(state.obs["images"]), np.asarray(state.obs["state"]), instr, rng=k)
            act = chunk[:, t % n_act]
        acts.append(np.asarray(act))
        state = env.step(state, jnp.asarray(act, jnp.float32))
        succ.append(np.asarray(state.metrics["success_ever"]))
    probes.append(jax.device_get(read(state.data, state.info)))
    return ("expert" if expert else checkpoint), res, n_act, instr, probes, np.stack(acts, 1), np.stack(succ, 1)


def trace_parser(description: str, max_steps: int, plotted: str):
    """The command line the trace tools share: the source (``--checkpoint`` | ``--expert``), ``--episodes``,
    ``--max-steps`` (default ``max_steps``), ``--replan``, ``--resolution``, ``--json``, ``--plot`` (of ``plotted``)."""
    import argparse

    from envs.argtypes import int_at_least
    p = argparse.ArgumentParser(description=description)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="training workdir of the policy")
    src.add_argument("--expert", action="store_true", help="trace the scripted expert instead")
    p.add_argument("--episodes", type=int_at_least(1), default=16, help="worlds (one episode each)")
    p.add_argument("--max-steps", type=int_at_least(1), default=max_steps, help="control steps per episode")
    p.add_argument("--replan", type=int_at_least(1), default=None, help="actions per policy call "
                   "(default: the checkpoint's model.replan_every)")
    p.add_argument("--resolution", type=int_at_least(8), default=None, help="camera px (default: the checkpoint's)")
    p.add_argument("--json", metavar="OUT", help="write per-episode results and the per-step traces here")
    p.add_argument("--plot", metavar="PNG", help=f"plot {plotted} over time")
    return p


def rollout_args(task: str, probe, a):
    """:func:`rollout` of ``task`` with the options of a :func:`trace_parser` namespace ``a``; plus the control
    steps each episode ran (int [N]: to its first success, what evaluate.py counts, else ``a.max_steps``)."""
    out = rollout(task, probe, checkpoint=a.checkpoint, expert=a.expert, episodes=a.episodes,
                  max_steps=a.max_steps, replan=a.replan, resolution=a.resolution)
    succ = out[-1]
    return out + (np.where(succ.any(1), succ.argmax(1) + 1, a.max_steps),)


def plot_traces(path: str, curves, success, ylabel: str, title: str, line: float, line_label: str,
                log: bool = False) -> None:
    """One line per episode (``curves``: 1-D arrays over control steps; green where ``success``, else red) with a
    dashed reference at ``line``, saved as a PNG at ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4))
    for c, ok in zip(curves, success):
        ax.plot(c, color="tab:green" if ok else "tab:red", lw=1, alpha=0.7)
    ax.axhline(line, color="k", ls="--", lw=0.8, label=line_label)
    ax.set(yscale="log" if log else "linear", xlabel="control step", ylabel=ylabel,
           title=f"{title}: {sum(map(bool, success))}/{len(success)} (green: success)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def phase_summary(task: str, a, src: str, res: int, replan: int, seconds: float, rows: list[dict],
                  order: tuple[str, ...]) -> dict[str, int]:
    """Episodes per failure phase ({phase: count} in ``order``, from each row's "phase"), after printing the run's
    headline (task, source, episodes, resolution, replan, step cap, seconds)."""
    print(f"{task}, {src}: {a.episodes} episodes at {res}^2, replan {replan}, {a.max_steps} steps max "
          f"({seconds:.0f} s)")
    return {p: sum(r["phase"] == p for r in rows) for p in order}


def save_trace(a, src: str, res: int, replan: int, phases: dict, rows: list[dict], trace: dict) -> None:
    """Write the per-episode ``rows`` and per-step ``trace`` arrays to ``a.json`` (if given), with the run's
    settings."""
    if a.json:
        import json
        with open(a.json, "w") as f:
            json.dump({"source": src, "resolution": res, "replan": replan, "max_steps": a.max_steps,
                       "phases": phases, "episodes": rows, "trace": trace}, f)
