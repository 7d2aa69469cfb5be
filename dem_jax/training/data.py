"""Training data for the trainer: ``make_data(config, per_process_batch, workdir)``.

Returns ``(source, stats, instructions, task_names)``: ``source`` is an iterator of numpy batches with
``state_dict()/load_state_dict()``; ``stats`` LeRobot-style statistics (``observation.state``/``action`` mean,
std); ``instructions[i]`` the text of ``task_index`` i (every language token is computed from this list once).

``data.source``:

* ``"synthetic"`` - :class:`dem_jax.training.synthetic_data.SyntheticSource` (tests, benchmark);
* ``"lerobot"``   - the kitchen demonstrations under ``data.dataset_dir`` (the dem_jax.data loader). With
  ``data.generate_if_missing`` and no dataset yet, the scripted experts first collect them (dem_jax/data/collect.py).
  Datasets that dem_jax.data.collect recorded on another kitchen model than the current one get a warning
  (``kitchen_provenance``; their images show an older scene than the evaluation env renders), and the workdir gets
  ``data_kitchen.json`` with every dataset's kitchen, which ``evaluate.py --checkpoint`` compares with its own.
"""
from __future__ import annotations

import json
from pathlib import Path

import jax

from dem_jax.data.errors import DatasetError
from dem_jax.training.synthetic_data import SyntheticSource

DATA_KITCHEN = "data_kitchen.json"   # in the workdir: the training datasets' kitchen fingerprints


def make_data(config, per_process_batch: int, workdir=None):
    d = config.data
    if d.source == "synthetic":
        src = SyntheticSource(per_process_batch, d.chunk, d.image_size, d.num_cameras, d.num_tasks,
                              d.state_dim, d.action_dim, seed=config.seed, process_index=jax.process_index())
        return src, src.stats(), list(src.instructions), list(src.instructions)
    if d.source == "lerobot":
        return _lerobot(config, per_process_batch, workdir)
    raise ValueError(f"unknown data.source {d.source!r}; expected 'synthetic' or 'lerobot'")


def dataset_dirs(config) -> list[Path]:
    """Per-task dataset roots: ``<dataset_dir>/<task>`` for each of ``data.tasks``, else every dataset below
    ``data.dataset_dir`` (a single dataset root works too)."""
    root = Path(config.data.dataset_dir)
    if config.data.tasks:
        return [root / t for t in config.data.tasks]
    from dem_jax.data.kitchen_demos import find_datasets
    return find_datasets(root)


def _lerobot(config, per_process_batch: int, workdir=None):
    d = config.data
    root = Path(d.dataset_dir)
    if d.generate_if_missing and d.tasks:  # absent, or short of its quota (an interrupted collection): resume
        want = int(d.collect.episodes_per_task)
        short = [t for t in d.tasks if recorded_episodes(root / t) < want]
        if short:
            generate_demos(config, short)
    missing = ([t for t in d.tasks if not (root / t / "meta" / "info.json").is_file()] if d.tasks
               else ([] if any(root.glob("**/meta/info.json")) else ["<any>"]))
    if missing:
        raise DatasetError(root, f"no dataset for {missing}; collect demonstrations first "
                                "(python -m dem_jax.data.collect) or set --config.data.generate_if_missing=True "
                                "with data.tasks")
    prov = kitchen_provenance(dataset_dirs(config))
    if workdir is not None and jax.process_index() == 0:   # evaluate.py --checkpoint compares it with its kitchen
        from dem_jax.data.lerobot import atomic_write_text
        Path(workdir).mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(workdir) / DATA_KITCHEN, json.dumps(prov, indent=1) + "\n")
    from dem_jax.data.loader import DataLoader
    # Multi-host: each process draws its own permutation (seed offset by the process index).
    source = DataLoader([str(p) for p in dataset_dirs(config)], batch_size=per_process_batch, horizon=d.chunk,
                        image_size=d.image_size, seed=config.seed + 7919 * jax.process_index(),
                        num_workers=d.num_workers, keep_gb=float(d.keep_decoded_gb))
    if len(source.cameras) != d.num_cameras:
        raise ValueError(f"data.num_cameras={d.num_cameras} but the loader yields {len(source.cameras)} cameras")
    instructions = list(source.instructions)
    return source, source.stats(), instructions, instructions


def recorded_episodes(root: Path) -> int:
    """Episodes a dataset at ``root`` holds for a reader (v2.1: whole JSON lines of meta/episodes.jsonl, a line
    torn by a crash does not count; v3.0: the flushed episodes, not those still staged), so an interrupted
    collection is resumed (which flushes); 0 when absent or unreadable (dem_jax.data.lerobot.readable_episodes)."""
    from dem_jax.data.lerobot import readable_episodes
    return readable_episodes(root)


def kitchen_provenance(dirs) -> dict:
    """``{"kitchen": the current kitchen's fingerprint or None, "datasets": {dir: fingerprint}}`` for the datasets
    among ``dirs`` that dem_jax.data.collect recorded ("" for one from before fingerprints; datasets from elsewhere, without
    meta/collect.json, are left out), with a warning on stdout for each one recorded on another kitchen
    (``envs.kitchen_mjcf.Kitchen.fingerprint``): its images show an older scene than the evaluation env renders."""
    from dem_jax.data.collect_loop import dataset_kitchen
    recorded = {str(p): dataset_kitchen(p) for p in dirs}
    recorded = {p: k for p, k in recorded.items() if k is not None}
    prov = {"kitchen": None, "datasets": recorded}
    if not recorded:
        return prov
    try:
        from envs import kitchen_mjcf
        prov["kitchen"] = current = kitchen_mjcf.build().fingerprint
    except (ImportError, OSError) as e:  # no MuJoCo / robosuite assets here: nothing to compare with
        print(f"[data] kitchen model not checked ({type(e).__name__}: {e})", flush=True)
        return prov
    stale = stale_datasets(prov, current)
    if stale:
        names = named_datasets(prov, stale)
        print(f"[data] warning: {len(stale)} of {len(recorded)} datasets were recorded on another kitchen model "
              f"than the current one ({current}): {names}. Their images show an older kitchen than the one a "
              "policy is evaluated in; to collect them again, delete them (data.generate_if_missing then "
              "regenerates them) or run python -m dem_jax.data.collect", flush=True)
    return prov


def stale_datasets(prov: dict, kitchen: str) -> list[str]:
    """The datasets of a :func:`kitchen_provenance` record that were recorded on another kitchen than ``kitchen``."""
    return [p for p, k in prov.get("datasets", {}).items() if k != kitchen]


def named_datasets(prov: dict, paths) -> str:
    """"<dir> (<its kitchen>), ..." for ``paths`` of a :func:`kitchen_provenance` record (for warnings)."""
    return ", ".join(f"{p} ({prov['datasets'][p] or 'older, not recorded'})" for p in paths)


def generate_demos(config, tasks: list[str]) -> None:
    """Collect ``data.collect.episodes_per_task`` scripted-expert demos for ``tasks`` (dem_jax.data.collect)."""
    from dem_jax.data.collect import collect
    d, c = config.data, config.data.collect
    print(f"[data] no demonstrations for {tasks} under {d.dataset_dir}: collecting {c.episodes_per_task} "
          "per task with the scripted experts", flush=True)
    mixed = bool(c.get("mixed", True))   # one env for all tasks: num_worlds per task, all in one batch
    collect(list(tasks), d.dataset_dir, episodes=int(c.episodes_per_task), resolution=int(d.image_size),
            num_worlds=int(c.num_worlds) * (len(tasks) if mixed else 1), mixed=mixed, seed=int(c.seed),
            preset=str(c.get("preset", "veryfast")), pix_fmt=str(c.get("pix_fmt", "auto")),
            perturb=float(c.get("perturb", 0.0)), perturb_arm=float(c.get("perturb_arm", 0.0)))
