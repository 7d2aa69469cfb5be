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
from dem_jax.data.errors import DatasetError
from dem_jax.data.kitchen_demos import (DEFAULT_CAMERAS, KitchenDemosDataset, find_datasets,
                                        open_dataset)
from dem_jax.data.lerobot import LeRobotDataset
from dem_jax.data.writer import DatasetWriter, EpisodeRecorder, kitchen_features

__all__ = ["DatasetError", "DEFAULT_CAMERAS", "KitchenDemosDataset", "find_datasets", "open_dataset",
           "LeRobotDataset", "DatasetWriter", "EpisodeRecorder", "kitchen_features"]
