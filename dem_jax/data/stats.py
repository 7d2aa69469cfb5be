"""Normalisation statistics of low-dimensional features over all frames of a dataset.

Per dimension (computed in float64): mean, std (ddof=1), min, max, q01, q99 (numpy linear
quantiles), count, and ``constant`` (max - min <= ``CONSTANT_ATOL``: a normaliser must not divide by
its ~zero spread). Stored as meta/stats.json (LeRobot layout: {feature: {stat: list}}).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dem_jax.data.lerobot import ACTION_KEY, STATE_KEY, atomic_write_text

CONSTANT_ATOL = 1e-8
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99", "count", "constant")


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of ``x`` [N, D] over its N frames (see module doc); N >= 1."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"feature_stats: need [N>=1, D] values, got shape {x.shape}")
    lo, hi = x.min(0), x.max(0)
    std = x.std(0, ddof=1) if x.shape[0] > 1 else np.zeros(x.shape[1])
    return {"mean": x.mean(0), "std": std, "min": lo, "max": hi,
            "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0),
            "count": np.array([x.shape[0]]), "constant": (hi - lo) <= CONSTANT_ATOL}


def episode_stats(x: np.ndarray) -> dict[str, list]:
    """The LeRobot episodes_stats.jsonl entry of one feature of one episode (min/max/mean/std/count)."""
    s = feature_stats(x)
    return {k: s[k].tolist() for k in ("min", "max", "mean", "std", "count")}


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel stats of uint8 frames [T,H,W,3] scaled to [0,1], LeRobot shape [3,1,1]."""
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    return {**{k: v.reshape(3, 1, 1).tolist() for k, v in out.items()},
            "count": [int(frames.shape[0])]}


def dataset_stats(dataset, keys: tuple[str, ...] = (STATE_KEY, ACTION_KEY)) -> dict:
    """Stats of ``keys`` over all frames of a LeRobotDataset (reads and validates every episode)."""
    columns: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for i in range(dataset.num_episodes):
        data = dataset.read_lowdim(i, keys)
        for k in keys:
            columns[k].append(data[k])
    return {k: feature_stats(np.concatenate(v)) for k, v in columns.items()}


def stats_to_json(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def write_stats(root: str | Path, stats: dict) -> None:
    """Write ``stats`` atomically to <root>/meta/stats.json."""
    atomic_write_text(Path(root) / "meta" / "stats.json", json.dumps(stats_to_json(stats), indent=2))


def merge_stats(parts: list[dict]) -> dict:
    """Pool per-dataset stats of one feature ({stat: array} each, with count).

    mean / std / min / max / count are exact for the union of frames; q01 / q99 are the
    count-weighted means of the parts' quantiles (an approximation; exact for one part) and are
    left out if a part lacks them (e.g. a LeRobot stats.json without quantiles: recompute with
    ``dataset_stats``). ``constant`` is recomputed from min / max.
    """
    if not parts:
        raise ValueError("merge_stats: no stats to merge")
    for p in parts:
        missing = [k for k in ("mean", "std", "min", "max", "count") if k not in p]
        if missing:
            raise ValueError(f"merge_stats: stats lack {missing}")
    n = np.array([float(np.asarray(p["count"]).reshape(-1)[0]) for p in parts])
    mean = [np.asarray(p["mean"], np.float64) for p in parts]
    total = n.sum()
    mu = sum(w * m for w, m in zip(n, mean)) / total
    ss = sum((w - 1) * np.asarray(p["std"], np.float64) ** 2 + w * (m - mu) ** 2
             for w, m, p in zip(n, mean, parts))
    lo = np.min([np.asarray(p["min"], np.float64) for p in parts], axis=0)
    hi = np.max([np.asarray(p["max"], np.float64) for p in parts], axis=0)
    out = {"mean": mu, "std": np.sqrt(ss / max(total - 1, 1)) if len(parts) > 1
           else np.asarray(parts[0]["std"], np.float64), "min": lo, "max": hi,
           "count": np.array([int(total)]), "constant": (hi - lo) <= CONSTANT_ATOL}
    for q in ("q01", "q99"):
        if all(q in p for p in parts):
            out[q] = sum(w * np.asarray(p[q], np.float64) for w, p in zip(n, parts)) / total
    return out
