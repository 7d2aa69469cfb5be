"""Collect scripted-expert demonstrations into LeRobot datasets (one dataset per task; v3.0, or --format v2.1).

    python -m envs.collect --tasks all --episodes 500 --out data/kitchen --resolution 64 --num-worlds 16

For every task, batches of ``num_worlds`` worlds are rolled out with the task's scripted expert
until ``episodes`` successful episodes exist in ``<out>/<Task>``. Per control step the recorder
keeps both camera images (uint8), the 16-D state, the 12-D action, reward / done; the writer adds
timestamps and task / episode / frame indices. A world's episode ends at the step after which
``metrics["success"]`` first holds (kept) or at ``done`` / the horizon without success (dropped).
Each kept episode stores one sampled *training* paraphrase as its task description (tasks.jsonl,
episodes.jsonl) and the task name in ``annotation.human.task_name``.

``--mixed`` collects every task from ONE env (a mixed batch, one compile for all: envs/collect_mixed.py);
``--refill`` then starts a finished world's next episode at once instead of letting it idle until the batch's
slowest world ends (envs/refill.py).
``--workers N`` collects N tasks at once in threads (each task its own env, compiled programs and
dataset; the same episodes as one at a time): the per-task XLA compiles, which dominate short runs
on a GPU, then overlap each other and the other tasks' rollouts. The envs are built one at a time,
and on a GPU Warp captures no CUDA graphs there (``graph_mode="none"``, envs/render.py): with captures,
threads failed ("Warp CUDA error 901", H100, 2026-12-21). ``--encode-threads`` (default: one per
core) records the worlds' frames of each step in parallel, in one pool shared by the tasks: a task's
worlds each have their own encoders, so the files are the same as one world after another; ``--encode-procs N``
runs the encoders in N processes instead (dem_jax.data.encoder_procs; the same files). ``--preset`` is
libx264's speed preset (ultrafast: less host time per frame, more bytes); ``--device-planes`` (opt-in) converts the
frames to YUV with jax where the env's images are (docs/data.md).

Resumable: a re-run continues from the episodes already committed; batch numbers (hence seeds)
continue from meta/collect.json and the stored episodes, so no episode is repeated (``--max-minutes``
ends a run early on purpose: no batch starts after it, the summaries print). Finished tasks
get meta/stats.json. Everything the env must provide is the `envs` contract of docs/interfaces.md.
meta/collect.json also records the kitchen model's fingerprint (`kitchen_mjcf.Kitchen.fingerprint`): a re-run
refuses to add episodes to a dataset recorded on another kitchen (their images would not match), and
``dataset_kitchen`` lets the trainer warn about a dataset from an older kitchen.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from dem_jax.argtypes import float_at_least, int_at_least, parsed_tasks
from dem_jax.data.encoder_procs import EncoderProcesses
from dem_jax.data.errors import DatasetError
from dem_jax.data.lerobot import (ACTION_KEY, FORMATS, STATE_KEY, atomic_write_text,  # noqa: F401 - keys re-exported
                                  read_json)
from dem_jax.data.video import PRESETS, auto_pix_fmt  # noqa: F401 - auto_pix_fmt re-exported
from dem_jax.data.writer import DatasetWriter, kitchen_features
from envs.recording import rollout_batch


def _progress(total: int, initial: int, desc: str, position: int | None = None):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit="ep", dynamic_ncols=True,
                file=sys.stderr, position=position)


def _step_hook(bar, batch: int, horizon: int):
    if bar is None:
        return None

    def hook(t, active):
        if t % 25 == 0:
            bar.set_postfix_str(f"batch {batch} step {t}/{horizon} active {active}")
    return hook


def dataset_kitchen(root: str | Path) -> str | None:
    """The kitchen fingerprint a collected dataset was recorded on (meta/collect.json), "" when it was collected
    before fingerprints were recorded, None when it was not collected by envs.collect."""
    path = Path(root) / "meta" / "collect.json"
    return str(read_json(path).get("kitchen") or "") if path.is_file() else None


def _check_kitchen(state_path: Path, recorded: str | None, kitchen: str | None, have: int, want: int) -> None:
    """Refuses to append episodes to a dataset recorded on another kitchen model; notes a finished stale one."""
    if kitchen is None or have == 0 or recorded == kitchen:
        return
    what = (f"its {have} episodes were recorded on kitchen model {recorded or '(older, not recorded)'}, the "
            f"current kitchen is {kitchen} (envs/kitchen_mjcf.py changed since)")
    if have < want:
        raise DatasetError(state_path, f"{what}: new episodes would not match them; collect into another --out "
                           "directory or delete this dataset", field="kitchen")
    print(f"[collect] note: {state_path.parent.parent}: {what}; it is complete, so nothing is added",
          file=sys.stderr)


def open_dataset(root: Path, env, features: dict, fps: float, crf: int, preset: str, encoders,
                 episodes: int, dataset_format: str | None = None) -> tuple[DatasetWriter, Path, int, int, str | None]:
    """A task's dataset at ``root``, opened (resumed) for collecting ``episodes``: (writer, its meta/collect.json,
    the next batch number, the worlds rolled out so far, the env's kitchen fingerprint or None). Refuses a dataset
    recorded on another kitchen (``_check_kitchen``); an empty one gets the fingerprint at once."""
    writer = DatasetWriter(root, features, fps=fps, crf=crf, preset=preset, encoders=encoders,
                           dataset_format=dataset_format)
    state_path = root / "meta" / "collect.json"
    saved = read_json(state_path) if state_path.is_file() else {}
    next_batch = max([int(saved.get("next_batch", 0))] +
                     [int(r.get("batch", -1)) + 1 for r in writer.episodes])
    kitchen = getattr(getattr(env, "kit", None), "fingerprint", None)   # None: an env without a kitchen model
    _check_kitchen(state_path, str(saved.get("kitchen") or ""), kitchen, writer.num_episodes, episodes)
    if kitchen is not None and not writer.num_episodes:   # recorded before the first episode (a crash may follow)
        atomic_write_text(state_path, json.dumps({**saved, "kitchen": kitchen}))
    return writer, state_path, next_batch, int(saved.get("worlds", 0)), kitchen


def save_progress(state_path: Path, next_batch: int, worlds: int, writer: DatasetWriter, kitchen: str | None) -> None:
    """After a batch: the writer's staged episodes flushed (v3.0: readers see the finished batches), then
    meta/collect.json: the next batch number, worlds rolled out, episodes, kitchen."""
    writer.flush()
    atomic_write_text(state_path, json.dumps({"next_batch": next_batch, "worlds": worlds,
                                              "episodes": writer.num_episodes, "kitchen": kitchen}))


GIVE_UP = 200   # --give-up's default: a task's episodes in a row without one kept (the experts solve >= 99 %)


class GaveUp(RuntimeError):
    """A task rolled out ``--give-up`` episodes in a row and kept none (its expert does not solve it here)."""


def check_give_up(task: str, failed: int, give_up: int, worlds: int) -> None:
    """Raise :class:`GaveUp` once ``task``'s last ``failed`` episodes (of ``worlds`` in all) kept none and
    ``failed >= give_up`` (give_up 0: never); the episodes kept before are saved and a re-run resumes."""
    if give_up and failed >= give_up:
        raise GaveUp(f"{task}: none of its last {failed} episodes ({worlds} rolled out in all) succeeded, so its "
                     f"expert does not solve it here; the episodes kept so far are saved (--give-up N sets the "
                     f"limit, 0 never gives up)")


def collect_task(task: str, env, act, out: str | Path, episodes: int, resolution: int,
                 seed: int = 0, task_id: int = 0, crf: int = 10, pix_fmt: str = "auto", preset: str = "veryfast",
                 max_batches: int | None = None, progress: bool = True,
                 patience: float = 2.0, stop: threading.Event | None = None,
                 position: int | None = None, encode_pool=None, device_planes: bool = False,
                 encoders=None, give_up: int = GIVE_UP, dataset_format: str | None = None) -> dict:
    """Collect ``task`` into ``<out>/<task>`` until it holds ``episodes`` episodes (resumable).

    ``stop`` (set by another thread) ends the task after the batch in flight; ``position`` is the
    progress bar's line when several tasks run at once; ``encode_pool`` records a step's worlds in parallel
    (:func:`rollout_batch`; the same files as without); ``device_planes`` converts the frames to YUV where the env's
    images are (:func:`rollout_batch`); ``encoders`` (a :class:`dem_jax.data.encoder_procs.EncoderProcesses`) runs
    the videos' encoders in its processes (the same files); ``give_up``: :func:`check_give_up`'s limit.

    Returns a summary {"task", "episodes", "new_episodes", "worlds", "seconds", "episodes_per_min", "sim_s",
    "record_s"}: ``sim_s`` the seconds in the expert / env calls (compiles included) and their results' transfer,
    ``record_s`` in recording the episodes (video encoding, commits); the rest is set-up and finalising.
    """
    import jax

    if pix_fmt == "auto":
        pix_fmt = auto_pix_fmt(resolution)
    fps = 1.0 / float(getattr(env, "control_dt", 0.05))
    writer, state_path, next_batch, worlds, kitchen = open_dataset(
        Path(out) / task, env, kitchen_features(resolution, fps=fps, pix_fmt=pix_fmt), fps, crf, preset, encoders,
        episodes, dataset_format)
    start_eps, t0 = writer.num_episodes, time.time()
    bar = _progress(episodes, min(start_eps, episodes), task, position) if progress else None
    base = jax.random.fold_in(jax.random.PRNGKey(seed), task_id)
    batches, timing, failed = 0, {"sim_s": 0.0, "record_s": 0.0}, 0
    try:
        while (writer.num_episodes < episodes and (max_batches is None or batches < max_batches)
               and not (stop is not None and stop.is_set())):
            n, kept = rollout_batch(env, act, jax.random.fold_in(base, next_batch), writer, task,
                                    next_batch, seed, episodes - writer.num_episodes,
                                    on_commit=bar.update if bar else None,
                                    on_step=_step_hook(bar, next_batch, env.horizon),
                                    patience=patience, timing=timing, encode_pool=encode_pool,
                                    device_planes=device_planes)
            worlds += n
            next_batch += 1
            batches += 1
            save_progress(state_path, next_batch, worlds, writer, kitchen)
            if bar:
                bar.write(f"{task}: batch {next_batch - 1}: kept {kept}/{n}; "
                          f"{writer.num_episodes} episodes from {worlds} worlds", file=sys.stderr)
            failed = 0 if kept else failed + n
            check_give_up(task, failed, give_up, worlds)
    finally:
        if bar:
            bar.close()
    if writer.num_episodes:
        writer.finalize()
    seconds = time.time() - t0
    new = writer.num_episodes - start_eps
    return {"task": task, "episodes": writer.num_episodes, "new_episodes": new, "worlds": worlds,
            "seconds": round(seconds, 2), "episodes_per_min": round(60.0 * new / max(seconds, 1e-9), 2),
            "sim_s": round(timing["sim_s"], 2), "record_s": round(timing["record_s"], 2)}


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or task name is a usage error, exit 2); ``tasks``: a list."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
    p.add_argument("--episodes", type=int_at_least(1), default=500, help="successful episodes per task")
    p.add_argument("--out", default="data/kitchen", help="output root (one dataset per task)")
    p.add_argument("--resolution", type=int_at_least(8), default=64, help="camera resolution S (S x S)")
    p.add_argument("--num-worlds", type=int_at_least(1), default=16, help="worlds per batch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crf", type=int_at_least(0, 51), default=10,
                   help="H.264 constant rate factor, 0-51 (lower = better)")
    p.add_argument("--preset", default="veryfast", choices=PRESETS,
                   help="libx264 speed preset: ultrafast records a 256^2 render in 35-50%% less host time and "
                        "decodes faster, in ~1.9x the bytes (docs/data.md)")
    p.add_argument("--device-planes", action="store_true",
                   help="convert frames to the encoders' YUV planes on the device (half the bytes to the host, no "
                        "libswscale per frame); slower on a CPU, not yet timed on a GPU host")
    p.add_argument("--pix-fmt", default="auto", choices=("auto", "yuv420p", "yuv444p"),
                   help="auto: yuv420p (H.264 High: browsers and every LeRobot decoder play it); yuv444p keeps more "
                        "chroma at small sizes but browsers often cannot play it (docs/data.md)")
    p.add_argument("--format", default=None, choices=FORMATS,
                   help="LeRobot dataset format of new datasets (default v3.0, what lerobot>=0.4 reads; an existing "
                        "dataset is resumed in its own format)")
    p.add_argument("--max-batches", type=int_at_least(1), default=None, help="stop each task after N batches")
    p.add_argument("--max-minutes", type=float_at_least(0.0, strict=True), default=None,
                   help="start no new batch after this many minutes (the batches in flight finish and the "
                        "summaries print; a re-run resumes)")
    p.add_argument("--patience", type=float_at_least(0.0), default=2.0,
                   help="drop the last quarter of a batch's worlds once they run longer than this "
                        "factor x the batch's longest kept episode (0: run all to the horizon)")
    p.add_argument("--give-up", type=int_at_least(0), default=GIVE_UP,
                   help="fail once a task's last N episodes (whole batches) kept none: its expert does not solve "
                        "it here (the episodes kept before stay; 0: never)")
    p.add_argument("--workers", type=int_at_least(1), default=1,
                   help="tasks collected at once in threads (their compiles overlap; same episodes)")
    p.add_argument("--encode-threads", type=int_at_least(0), default=0,
                   help="threads recording the worlds' frames of a step in parallel, shared by all tasks "
                        "(0: one per CPU core, or 1 with --encode-procs; 1: one world after another; the same "
                        "files either way)")
    p.add_argument("--encode-procs", type=int_at_least(0), default=0,
                   help="processes running the video encoders, shared by all tasks (0: none, the encoders run in "
                        "the recording threads; the same files either way; docs/data.md)")
    p.add_argument("--mixed", action="store_true",
                   help="all tasks in ONE env and its compiled programs (one compile instead of one per task); "
                        "--num-worlds is then the batch of all tasks together (envs/collect_mixed.py)")
    p.add_argument("--refill", action="store_true",
                   help="with --mixed: a finished world starts its next episode at once, for the task then furthest "
                        "from its quota, so a batch runs until every quota is met instead of waiting for its "
                        "slowest world (envs/refill.py); --max-minutes then stops new episodes")
    args = p.parse_args(argv)
    if args.mixed and args.workers > 1:
        p.error("--mixed collects every task in one env: --workers must be 1")
    if args.refill and not args.mixed:
        p.error("--refill refills a mixed batch: add --mixed")
    import envs
    args.tasks = parsed_tasks(p, args.tasks, envs.TASKS)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    import envs

    names = args.tasks
    t0 = time.time()
    stop = threading.Event()
    # Several threads on one GPU: Warp must not capture CUDA graphs (a capture fails when another thread
    # launches work meanwhile: "Warp CUDA error 901", H100, 2026-12-21), so its kernels launch one by one.
    graph_mode = "none" if args.workers > 1 and jax.default_backend() == "gpu" else None
    # Envs are built one at a time. What keeps the threads' Warp device scopes apart is envs.render's
    # WARP_DEVICE_LOCK, held by builds and by the traces of a first step alike: with this lock alone, around the
    # builds, a build failed after 14 of 18 tasks (H200, 2026-12-22: "Mesh points and indices must live on the
    # same device", likely another thread's trace flipping Warp's default device mid-build).
    build_lock = threading.Lock()
    # One pool records every task's worlds: a task thread alone encoded its 2 x num_worlds frames per step
    # one after another (PyAV releases the GIL while encoding, so they can run on all cores).
    # --encode-procs: the encoders run in processes (in threads PyAV holds the GIL for part of each frame); a
    # recording thread then only copies the frames, so one is enough.
    n_encode = args.encode_threads or (1 if args.encode_procs else os.cpu_count() or 1)
    encode_pool = ThreadPoolExecutor(max_workers=n_encode, thread_name_prefix="encode") if n_encode > 1 else None
    encoders = (EncoderProcesses(args.encode_procs, args.resolution * args.resolution * 3)
                if args.encode_procs else None)
    timed_out = threading.Event()   # --max-minutes passed: no task starts a new batch (nor a task its first)
    timer = (threading.Timer(60 * args.max_minutes, lambda: (timed_out.set(), stop.set()))
             if args.max_minutes else None)
    if timer is not None:
        timer.daemon = True
        timer.start()

    def one(i_task):
        i, task = i_task
        if timed_out.is_set():
            return None
        with build_lock:
            env = envs.make(task, num_worlds=args.num_worlds, resolution=args.resolution, render=True,
                            graph_mode=graph_mode)
        try:  # envs.expert(env) shares the env's model and world count; the contract takes a name
            expert = envs.expert(env)
        except (TypeError, ValueError, KeyError):
            expert = envs.expert(task)
        summary = collect_task(task, env, jax.jit(expert.act), args.out, args.episodes, args.resolution,
                               seed=args.seed, task_id=list(envs.TASKS).index(task), crf=args.crf,
                               pix_fmt=args.pix_fmt, preset=args.preset, max_batches=args.max_batches,
                               patience=args.patience, stop=stop,
                               position=i if args.workers > 1 else None, encode_pool=encode_pool,
                               device_planes=args.device_planes, encoders=encoders, give_up=args.give_up,
                               dataset_format=args.format)
        print(json.dumps(summary), flush=True)
        return summary

    def mixed():
        from envs.collect_mixed import collect_mixed
        env = envs.make(list(names), num_worlds=args.num_worlds, resolution=args.resolution, render=True)
        summaries, timing = collect_mixed(
            list(names), env, jax.jit(envs.expert(env).act), args.out, args.episodes, args.resolution,
            seed=args.seed, crf=args.crf, pix_fmt=args.pix_fmt, preset=args.preset, max_batches=args.max_batches,
            patience=args.patience, stop=stop, encode_pool=encode_pool, device_planes=args.device_planes,
            encoders=encoders, refill=args.refill, give_up=args.give_up, dataset_format=args.format)
        for s in summaries:
            print(json.dumps(s), flush=True)
        return summaries, timing

    timing = None   # the batches' sim_s / record_s: each task's summary has its own, except with --mixed
    try:
        if args.mixed:
            summaries, timing = mixed()
        elif args.workers == 1:
            summaries = [one(x) for x in enumerate(names)]
        else:
            pool = ThreadPoolExecutor(max_workers=min(args.workers, len(names)))
            futures = [pool.submit(one, x) for x in enumerate(names)]
            try:
                summaries = [f.result() for f in futures]
            finally:  # an error or Ctrl-C: the other tasks stop after their batch in flight (resumable)
                stop.set()
                pool.shutdown(wait=True, cancel_futures=True)
    except GaveUp as e:
        print(f"envs.collect: {e}", file=sys.stderr)
        return 1
    finally:
        if timer is not None:
            timer.cancel()
        if encode_pool is not None:
            encode_pool.shutdown(wait=True)
        if encoders is not None:
            encoders.close()
    summaries = [s for s in summaries if s is not None]   # tasks that --max-minutes left unstarted: none
    total = sum(s["new_episodes"] for s in summaries)
    wall = time.time() - t0
    print(json.dumps({"new_episodes": total, "seconds": round(wall, 1), "workers": args.workers,
                      "encode_threads": n_encode, "encode_procs": args.encode_procs,
                      "stopped_by_time": timed_out.is_set(),
                      "episodes_per_min": round(60 * total / max(wall, 1e-9), 2),
                      **{k: round(timing[k] if timing else sum(s[k] for s in summaries), 1)
                         for k in ("sim_s", "record_s")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
