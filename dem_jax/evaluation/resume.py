"""Per-task partial results of ``evaluate.py``: a long evaluation that stops loses no finished task.

After each task ``<out>/tasks/<Task>.json`` holds ``{"settings": ..., "entry": ...}``: the task's results
entry and the settings that produced it (the policy: its name and a hash of its params, every evaluation
option that changes results). A re-run into the same ``--out`` keeps the tasks whose file has the same
settings and evaluates only the others; ``evaluate.py --overwrite`` re-runs every task.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from dem_jax.data.lerobot import atomic_write_text
from dem_jax.evaluation.report import json_default


def params_fingerprint(params: Any) -> str | None:
    """blake2b hex digest of every leaf's path, dtype, shape and bytes (None for a policy without params)."""
    if params is None:
        return None
    import jax
    h = hashlib.blake2b(digest_size=16)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        a = np.asarray(jax.device_get(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype}|{a.shape}|".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def task_file(out_dir: str | Path, task: str) -> Path:
    return Path(out_dir) / "tasks" / f"{task}.json"


def load_done(out_dir: str | Path, tasks, settings: Mapping) -> tuple[dict[str, dict], dict[str, str]]:
    """``(done, skipped)``: the saved entries of ``tasks`` whose settings equal ``settings``, and for each
    other saved file of those tasks why it is not reused (different settings, unreadable)."""
    want = json.loads(json.dumps(settings))  # the form it is stored in (tuples -> lists)
    done, skipped = {}, {}
    for task in tasks:
        path = task_file(out_dir, task)
        if not path.exists():
            continue
        try:
            saved = json.loads(path.read_text())
            same, entry = saved["settings"] == want, saved["entry"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            skipped[task] = f"unreadable ({type(e).__name__}: {e})"
            continue
        if not same:
            diff = sorted(k for k in set(want) | set(saved["settings"]) if want.get(k) != saved["settings"].get(k))
            skipped[task] = f"other settings ({', '.join(diff)})"
            continue
        if not all(Path(v).exists() for v in entry.get("videos", [])):
            skipped[task] = "its videos are missing"
            continue
        done[task] = entry
    return done, skipped


def save_task(out_dir: str | Path, task: str, entry: Mapping, settings: Mapping) -> Path:
    """Write ``<out_dir>/tasks/<task>.json`` atomically (never half-written); returns its path."""
    path = task_file(out_dir, task)
    atomic_write_text(path, json.dumps({"settings": settings, "entry": entry}, default=json_default) + "\n")
    return path
