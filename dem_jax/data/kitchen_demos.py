"""The NVIDIA PhysicalAI-Robotics-Manipulation-Kitchen-Demos layout (RoboCasa365, robot PandaOmron).

A LeRobot v2 dataset plus ``meta/modality.json`` (GR00T style) that maps named sub-keys to slices
of the stored vectors and names the cameras::

    {"state":  {"base_position": {"original_key": "observation.state", "start": 0, "end": 3}, ...},
     "action": {"base_motion": {"original_key": "action", "start": 0, "end": 4}, ...},
     "video":  {"robot0_eye_in_hand": {"original_key": "observation.images.robot0_eye_in_hand"}, ...},
     "annotation": {"human.task_description": {}, ...}}

and ``meta/embodiment.json``. :class:`KitchenDemosDataset` assembles the 16-D state and 12-D action in
the canonical order below (whatever the order of the stored vectors) and resolves camera names
through the "video" block, so the loader reads these datasets exactly like ours (our collector
writes the same modality.json, with the identity mapping).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dem_jax.data import DEFAULT_CAMERAS  # policy cameras: 0 = scene (left agent view), 1 = wrist (eye in hand)
from dem_jax.data.errors import DatasetError
from dem_jax.data.lerobot import ACTION_KEY, STATE_KEY, LeRobotDataset, read_json

# Canonical 16-D state and 12-D action (RoboCasa / GR00T PandaOmron): (sub-key, size).
STATE_LAYOUT = (("base_position", 3), ("base_rotation", 4), ("end_effector_position_relative", 3),
                ("end_effector_rotation_relative", 4), ("gripper_qpos", 2))
ACTION_LAYOUT = (("base_motion", 4), ("control_mode", 1), ("end_effector_position", 3),
                 ("end_effector_rotation", 3), ("gripper_close", 1))
EMBODIMENT = {"robot_name": "PandaOmron", "robot_type": "PandaOmron", "record_frequency": 20.0,
              "body_controller_frequency": 20.0, "hand_controller_frequency": 20.0,
              "embodiment_tag": "robocasa_panda_omron"}


def _names(layout) -> list[str]:
    return [f"{name}_{j}" for name, size in layout for j in range(size)]


STATE_NAMES = _names(STATE_LAYOUT)
ACTION_NAMES = _names(ACTION_LAYOUT)


def video_key(camera: str) -> str:
    """LeRobot feature name of a camera: "robot0_eye_in_hand" -> "observation.images.robot0_eye_in_hand"."""
    return camera if camera.startswith("observation.images.") else f"observation.images.{camera}"


def default_modality(cameras=DEFAULT_CAMERAS) -> dict:
    """modality.json of a dataset whose vectors are already in the canonical order."""
    def block(layout, key):
        out, start = {}, 0
        for name, size in layout:
            out[name] = {"original_key": key, "start": start, "end": start + size}
            start += size
        return out
    return {"state": block(STATE_LAYOUT, STATE_KEY), "action": block(ACTION_LAYOUT, ACTION_KEY),
            "video": {c: {"original_key": video_key(c)} for c in cameras},
            "annotation": {"human.task_description": {}, "human.task_name": {}}}


class KitchenDemosDataset(LeRobotDataset):
    """A LeRobot dataset read through meta/modality.json (see module doc).

    ``read_lowdim`` returns "observation.state" [T,16] and "action" [T,12] in the canonical layout
    (stored dtype kept); ``camera_key(name)`` maps a camera name to its video feature.
    """

    def __init__(self, root: str | os.PathLike, state_layout=STATE_LAYOUT,
                 action_layout=ACTION_LAYOUT):
        super().__init__(root)
        self.modality_path = self.root / "meta" / "modality.json"
        self.modality = read_json(self.modality_path)
        self._select = {STATE_KEY: self._slices("state", state_layout, STATE_KEY),
                        ACTION_KEY: self._slices("action", action_layout, ACTION_KEY)}
        emb = self.root / "meta" / "embodiment.json"
        self.embodiment = read_json(emb) if emb.is_file() else None

    def _slices(self, block: str, layout, default_key: str) -> tuple[str, np.ndarray]:
        entries = self.modality.get(block)
        if not isinstance(entries, dict):
            raise DatasetError(self.modality_path, "block missing", field=block)
        source, index = None, []
        for name, size in layout:
            ent = entries.get(name)
            if ent is None:
                raise DatasetError(self.modality_path, f"sub-key missing (have {sorted(entries)})",
                                   field=f"{block}.{name}")
            key = ent.get("original_key", default_key)
            if source not in (None, key):
                raise DatasetError(self.modality_path, f"sub-keys come from two columns "
                                   f"({source}, {key})", field=f"{block}.{name}")
            source = key
            start, end = int(ent["start"]), int(ent["end"])
            if end - start != size:
                raise DatasetError(self.modality_path, f"slice {start}:{end} has {end - start} dims, "
                                   f"expected {size}", field=f"{block}.{name}")
            index.extend(range(start, end))
        if source not in self.features:
            raise DatasetError(self.root / "meta/info.json", "feature missing", field=source)
        width = int(self.features[source]["shape"][0])
        if max(index) >= width:
            raise DatasetError(self.modality_path, f"slice exceeds the {width} dims of {source}",
                               field=block)
        return source, np.asarray(index)

    def vector_dims(self) -> tuple[int, int]:
        """(16, 12): the canonical layouts ``read_lowdim`` assembles."""
        return tuple(len(idx) for _, idx in self._select.values())

    def camera_key(self, camera: str) -> str:
        """Video feature name of ``camera`` (a modality "video" name or a full feature key)."""
        ent = self.modality.get("video", {}).get(camera)
        if ent is not None:
            return super().camera_key(ent.get("original_key", video_key(camera)))
        if camera in self.video_keys:
            return camera
        raise DatasetError(self.modality_path, f"unknown camera (have "
                           f"{sorted(self.modality.get('video', {}))})", field=f"video.{camera}")

    def read_lowdim(self, i: int, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        sources = tuple(src for src, _ in self._select.values())
        extra = tuple(k for k in (keys or ()) if k not in (STATE_KEY, ACTION_KEY))
        raw = super().read_lowdim(i, tuple(dict.fromkeys(sources + extra)))
        out = {k: v for k, v in raw.items() if k in extra or k == "task_index"}
        for key, (src, idx) in self._select.items():
            out[key] = np.ascontiguousarray(raw[src][:, idx])
        return out

    def stats(self) -> dict | None:
        stats = super().stats()
        if stats is None:
            return None
        out = dict(stats)
        for key, (src, idx) in self._select.items():
            if src in stats:
                out[key] = {s: (v if s == "count" else np.asarray(v)[..., idx])
                            for s, v in stats[src].items()}
        return out


def open_dataset(root: str | os.PathLike) -> LeRobotDataset:
    """A KitchenDemosDataset if <root>/meta/modality.json exists, else a plain LeRobotDataset."""
    if (Path(root) / "meta" / "modality.json").is_file():
        return KitchenDemosDataset(root)
    return LeRobotDataset(root)


def dataset_task_name(root: str | os.PathLike) -> str:
    """Task name from a dataset path: the nearest directory name that is neither "lerobot" nor a
    date (``target/atomic/OpenDrawer/20250101/lerobot`` -> "OpenDrawer")."""
    for part in reversed(Path(root).resolve().parts):
        if part.lower() not in ("lerobot", "") and not part.replace("-", "").replace("_", "").isdigit():
            return part
    return Path(root).name


def find_datasets(root: str | os.PathLike) -> list[Path]:
    """Dataset directories (holding meta/info.json) at or below ``root``, sorted by path."""
    root = Path(root)
    if (root / "meta" / "info.json").is_file():
        return [root]
    found = sorted(p.parent.parent for p in root.glob("**/meta/info.json"))
    if not found:
        raise DatasetError(root, "no dataset (meta/info.json) found at or below this directory")
    return found
