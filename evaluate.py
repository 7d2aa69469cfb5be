"""Closed-loop evaluation on the MJX kitchen suite (the paper's Table I).

    python evaluate.py --checkpoint runs/x [--tasks all] [--episodes 100] [--num-envs 256]
                       [--resolution S] [--replan 8] [--out runs/x/eval] [--videos 2]
    python evaluate.py --policy expert|random|zero --tasks OpenDrawer --episodes 16 --resolution 64
    python evaluate.py --random-init dem.py:synthetic --set model.language_checkpoint=random   # timing only

Every task's episodes run as batched rollouts of compiled programs (physics, both cameras, the policy; with
several tasks, one after another through one env of all of them, compiled once: the one execution mode,
docs/evaluation.md "Execution mode"); instructions are held-out evaluation paraphrases; layouts come from the
evaluation seed range (disjoint from the demonstrations'). Writes ``results.json`` / ``results.md`` and MP4s of
the first ``--videos`` episodes per task into ``--out``, and each task's results as soon as it is done into
``<out>/tasks/<Task>.json``: a re-run into the same ``--out`` with the same policy (params hash) and settings
keeps those tasks and evaluates only the rest (``--overwrite`` re-runs all). See docs/evaluation.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from envs.argtypes import int_at_least


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked before anything is built: a bad value is a usage error (exit 2); a bad
    combination, task name or ``--random-init`` config (with its ``--set`` overrides) is one line (exit 1).
    ``tasks``: the task names, a list."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="training workdir (or its checkpoints/ dir) to evaluate")
    src.add_argument("--policy", choices=("expert", "random", "zero"), help="a reference policy instead")
    src.add_argument("--random-init", metavar="CONFIG",
                     help="a training config's network with random weights (e.g. dem.py:synthetic): times the "
                          "architecture in the closed loop; its actions are untrained")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for --random-init (repeatable), e.g. model.language_checkpoint=random")
    p.add_argument("--step", type=int_at_least(0), default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--tasks", default="all", help="'all' (implemented tasks) or comma-separated names")
    p.add_argument("--compute-dtype", choices=("bfloat16", "float32"), default=None,
                   help="vision + head (+ fine-tuned language) compute dtype of --checkpoint / --random-init, "
                        "their weights cast to it once (default: the config's model.vision_dtype / "
                        "model.head_dtype)")
    p.add_argument("--episodes", type=int_at_least(1), default=100, help="episodes per task")
    p.add_argument("--num-envs", type=int_at_least(1), default=256, help="parallel worlds per batch")
    p.add_argument("--resolution", type=int_at_least(8), default=None,
                   help="camera resolution S (S x S px); default: the checkpoint's / config's data.image_size "
                        "(256 for the reference policies)")
    p.add_argument("--replan", type=int_at_least(1), default=None,
                   help="actions executed per policy call (default: the checkpoint's model.replan_every, "
                        "8 for chunk 16; always 1 for single-action policies)")
    p.add_argument("--max-steps", type=int_at_least(1), default=None,
                   help="cap on control steps (default: task horizon)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (resets, instructions, policy noise)")
    p.add_argument("--seed-offset", type=int, default=None,
                   help="layout seed offset (default: the evaluation range, dem_jax.evaluation.seeds)")
    p.add_argument("--videos", type=int_at_least(0), default=2,
                   help="MP4s of the first k episodes per task (0: none)")
    p.add_argument("--no-time-policy", action="store_true", help="skip in-loop policy latency callbacks")
    p.add_argument("--out", default=None, help="output dir (default: <checkpoint>/eval or runs/eval_<policy>)")
    p.add_argument("--compile-only", action="store_true",
                   help="compile the programs of this evaluation (with several tasks: the first task's, which "
                        "all of them share) into the persistent compilation cache (DEM_JAX_CACHE) and exit "
                        "without rolling out: a later run with the same options loads them (e.g. started beside "
                        "the training run, from its first checkpoint)")
    p.add_argument("--overwrite", action="store_true",
                   help="re-run every task, also those whose results <out>/tasks/<Task>.json has from a run with "
                        "the same policy and settings (default: keep them)")
    a = p.parse_args(argv)
    if a.set and not a.random_init:
        sys.exit("evaluate.py: --set applies to --random-init only")
    if a.compute_dtype and a.policy:
        sys.exit("evaluate.py: --compute-dtype applies to --checkpoint / --random-init only")
    if a.random_init:
        from dem_jax.training.config_check import check_config
        from dem_jax.training.config_loader import load_config
        try:
            check_config(load_config(a.random_init, a.set))
        except (ValueError, KeyError, FileNotFoundError) as e:  # ConfigError, ConfigKeyError among them
            sys.exit(f"evaluate.py: --random-init {a.random_init}: {e}")
    import envs
    from envs.argtypes import task_names
    try:
        a.tasks = task_names(a.tasks, envs.TASKS)
    except ValueError as e:
        sys.exit(f"evaluate.py: --tasks {a.tasks}: {e}")
    return a


def main(argv=None) -> int:
    args = parse_args(argv)
    import envs
    from dem_jax.evaluation import EVAL_SEED_OFFSET, PolicyFn, evaluate, load_policy, to_markdown, write_reports
    from dem_jax.evaluation.resume import load_done, params_fingerprint, save_task, task_file
    from dem_jax.evaluation.runner import kitchen_fingerprint

    names = args.tasks
    if args.checkpoint:
        from dem_jax.training.checkpointing import CheckpointError
        try:
            policy = load_policy(args.checkpoint, args.step, compute_dtype=args.compute_dtype)
        except CheckpointError as e:
            sys.exit(f"evaluate.py: --checkpoint {args.checkpoint}: {e}")
        out = Path(args.out or Path(args.checkpoint) / "eval")
        from dem_jax.evaluation.checkpoint import kitchen_warning, training_data_kitchen
        train_data = training_data_kitchen(args.checkpoint)
        warning = kitchen_warning(train_data, kitchen_fingerprint())
        if warning:
            print(f"[eval] warning: {warning}")
    elif args.random_init:
        from dem_jax.evaluation.checkpoint import random_init_policy
        try:
            policy = random_init_policy(args.random_init, args.set, seed=args.seed,
                                        compute_dtype=args.compute_dtype)[0]
        except (ValueError, KeyError, FileNotFoundError) as e:
            sys.exit(f"evaluate.py: --random-init {args.random_init}: {e}")
        out = Path(args.out or "runs/eval_random_init")
    else:
        policy = args.policy
        out = Path(args.out or f"runs/eval_{args.policy}")
    seed_offset = EVAL_SEED_OFFSET if args.seed_offset is None else args.seed_offset
    fn = policy if isinstance(policy, PolicyFn) else None
    if args.resolution is None:  # the resolution the model was trained at (data.image_size)
        args.resolution = (fn.image_size if fn is not None else None) or 256
    settings = {"policy": fn.name if fn else policy, "params": params_fingerprint(fn.params if fn else None),
                "compute_dtype": args.compute_dtype, "episodes": args.episodes, "num_envs": args.num_envs,
                "resolution": args.resolution, "replan": args.replan, "max_steps": args.max_steps,
                "seed": args.seed, "seed_offset": seed_offset, "videos": args.videos,
                "time_policy": not args.no_time_policy, "kitchen": kitchen_fingerprint()}
    common = dict(tasks=names, episodes=args.episodes, num_envs=args.num_envs, resolution=args.resolution,
                  replan=args.replan, max_steps=args.max_steps, seed=args.seed, seed_offset=seed_offset,
                  video_dir=out / "videos" if args.videos else None, video_episodes=args.videos,
                  time_policy=not args.no_time_policy, progress=True)

    def run(**more) -> dict:
        try:
            return evaluate(policy, **common, **more)
        except ValueError as e:
            sys.exit(f"evaluate.py: {e}")
    if args.compile_only:
        result = run(compile_only=True)
        print(json.dumps({"compiled": result["compiled"], "totals": result["totals"]}))
        return 0
    done = {}
    if not args.overwrite:
        done, skipped = load_done(out, names, settings)
        for task, why in skipped.items():
            print(f"[eval] {task}: not reusing {task_file(out, task)}: {why}")
        for task in done:
            print(f"[eval] {task}: kept from {task_file(out, task)} (same policy and settings; --overwrite "
                  "re-runs it)")
    result = run(done=done, on_task=lambda task, entry: save_task(out, task, entry, settings))
    if args.checkpoint:
        result["training_data"] = train_data   # the training datasets' kitchens (None: not recorded)
        result["warnings"] = [warning] if warning else []
    paths = write_reports(result, out, envs.CATEGORIES, implemented=envs.TASKS)
    print(to_markdown(result, envs.CATEGORIES, implemented=envs.TASKS))
    print(json.dumps({"totals": result["totals"], "results": {k: str(v) for k, v in paths.items()},
                      "videos": result["videos"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
