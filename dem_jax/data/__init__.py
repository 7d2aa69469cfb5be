"""Demonstration datasets: LeRobot v3.0 / v2.1 writer and reader, Kitchen-Demos layout, loader, statistics.

* :mod:`~dem_jax.data.writer` — ``DatasetWriter`` / ``EpisodeRecorder`` (crash-safe, resumable; v3.0 by default,
  its staging and flushes in :mod:`~dem_jax.data.writer_v3`).
* :mod:`~dem_jax.data.lerobot` — ``LeRobotDataset`` reader of both layouts (v2.1 per-episode files; v3.0, many
  episodes per file: :mod:`~dem_jax.data.lerobot_v3`), whoever wrote them (lerobot itself included).
* :mod:`~dem_jax.data.kitchen_demos` — modality.json layout (NVIDIA Kitchen-Demos), ``open_dataset``.
* :mod:`~dem_jax.data.loader` — ``DataLoader`` yielding numpy training batches.
* :mod:`~dem_jax.data.stats` — normalisation statistics (meta/stats.json).
* :mod:`~dem_jax.data.errors` — ``DatasetError`` naming the bad file and field.
* :mod:`~dem_jax.data.collect` — scripted-expert demonstrations from the `envs` simulator
  (``python -m dem_jax.data.collect``; the batch loop in ``collect_loop``, the recording in ``recording``).
"""
import importlib

#: the kitchen datasets' camera names in model order (0: the scene camera, 1: the wrist camera); here, not in
#: kitchen_demos, so that the server reads them without loading PyAV / pyarrow
DEFAULT_CAMERAS = ("robot0_agentview_left", "robot0_eye_in_hand")

#: the package's names -> the module that defines them (imported on first use: ``dem_jax.data.errors`` alone,
#: what the checkpoint and config code read, loads neither PyAV nor pyarrow)
_WHERE = {"DatasetError": "errors", "KitchenDemosDataset": "kitchen_demos",
          "find_datasets": "kitchen_demos", "open_dataset": "kitchen_demos", "LeRobotDataset": "lerobot",
          "DatasetWriter": "writer", "EpisodeRecorder": "writer", "kitchen_features": "writer"}
__all__ = ["DEFAULT_CAMERAS", *_WHERE]


def __getattr__(name: str):
    """A package-level name (or a submodule: ``from dem_jax.data import video``), imported on first use."""
    if name in _WHERE:
        return getattr(importlib.import_module(f"dem_jax.data.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'dem_jax.data' has no attribute {name!r}")
