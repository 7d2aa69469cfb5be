"""Demonstration datasets: LeRobot v2.1 writer / reader, Kitchen-Demos layout, loader, statistics.

* :mod:`~dem_jax.data.writer` — ``DatasetWriter`` / ``EpisodeRecorder`` (crash-safe, resumable).
* :mod:`~dem_jax.data.lerobot` — ``LeRobotDataset`` reader of the per-episode parquet + mp4 layout.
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
