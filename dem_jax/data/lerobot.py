"""LeRobot datasets: the v2.1 per-episode layout (constants, metadata I/O) and the reader of v2.1 and v3.0.

v2.1 layout under a dataset root (v3.0: dem_jax.data.lerobot_v3)::

    meta/info.json            features {dtype, shape, names}, fps, totals, path templates
    meta/episodes.jsonl       {"episode_index", "tasks": [str], "length", ...extra}
    meta/tasks.jsonl          {"task_index", "task"}
    meta/stats.json           per feature: mean, std (ddof=1), min, max, q01, q99, count, constant
    meta/episodes_stats.jsonl {"episode_index", "stats": {feature: {min, max, mean, std, count}}}
    data/chunk-XXX/episode_XXXXXX.parquet
    videos/chunk-XXX/<video_key>/episode_XXXXXX.mp4   (H.264)

Low-dimensional features are parquet columns: vectors as (fixed-size) lists, scalars as plain columns.
Dtypes are kept exactly as written (our collector writes float32 states/actions; the RoboCasa
converter writes float64), so a write/read round trip is bit-identical. :class:`LeRobotDataset` reads both
layouts (``info.json``'s codebase_version picks), whoever wrote them: our DatasetWriter, lerobot itself
(``LeRobotDataset.create`` ... ``save_episode``; no modality.json), or the RoboCasa converter.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dem_jax.data import lerobot_v3 as v3
from dem_jax.data.errors import DatasetError
from dem_jax.data.files import atomic_write_bytes, atomic_write_text, read_json, read_jsonl  # noqa: F401 - API
from dem_jax.data.video import decode_video

CODEBASE_VERSION = "v2.1"
FORMATS = (v3.V30, CODEBASE_VERSION)   # what DatasetWriter writes; the reader reads v2.x and v3.x
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
_INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_NUMPY_DTYPES = {"float32": np.float32, "float64": np.float64, "int64": np.int64,
                 "int32": np.int32, "bool": np.bool_, "uint8": np.uint8}


def episode_path(root: Path, info: dict, episode_index: int, video_key: str | None = None) -> Path:
    """Parquet file (video_key None) or mp4 file of an episode, from info.json's path templates."""
    chunk = episode_index // int(info.get("chunks_size", CHUNKS_SIZE))
    if video_key is None:
        return Path(root) / info["data_path"].format(episode_chunk=chunk, episode_index=episode_index)
    return Path(root) / info.get("video_path", VIDEO_PATH).format(
        episode_chunk=chunk, video_key=video_key, episode_index=episode_index)


def readable_episodes(root: str | os.PathLike) -> int:
    """Episodes a reader of the dataset at ``root`` sees: whole JSON lines of a v2.1 meta/episodes.jsonl (a line
    torn by a crash does not count), rows of a v3 meta/episodes (not the episodes a v3 writer still holds in
    .staging: a collector's re-run flushes them); 0 when absent or unreadable."""
    root = Path(root)
    info = root / "meta" / "info.json"
    try:
        if info.is_file() and v3.is_v3(read_json(info)):
            return len(v3.read_episodes(root))
        rows = 0
        for line in (root / "meta" / "episodes.jsonl").read_text().splitlines():
            try:
                rows += bool(line.strip()) and isinstance(json.loads(line), dict)
            except ValueError:
                pass
        return rows
    except (OSError, DatasetError):
        return 0


def column_to_numpy(table: pa.Table, name: str, path: Path) -> np.ndarray:
    """A parquet column as numpy: scalars -> [T], (fixed-size) lists of length D -> [T, D]."""
    if name not in table.column_names:
        raise DatasetError(path, "column missing", field=name)
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or \
            pa.types.is_large_list(col.type):
        if col.null_count:
            raise DatasetError(path, "null rows", field=name)
        lengths = np.asarray(col.value_lengths()) if not pa.types.is_fixed_size_list(col.type) \
            else np.full(len(col), col.type.list_size)
        if len(col) and (lengths != lengths[0]).any():
            raise DatasetError(path, f"rows have different lengths {sorted(set(lengths.tolist()))}",
                               field=name)
        width = int(lengths[0]) if len(col) else 0
        values = col.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(col), width)
    return col.to_numpy(zero_copy_only=False)


class LeRobotDataset:
    """Reader of one LeRobot v2.1 or v3.0 dataset directory.

    Attributes:
        root: dataset directory. info: meta/info.json. fps: frames/s. v3: whether it is a v3.x dataset.
        tasks: {task_index: instruction}. episodes: episode rows sorted by index (episodes.jsonl rows; for v3 the
        meta/episodes rows without their stats/ columns). video_keys: feature names of dtype "video".
    Raises DatasetError (naming file and field) for missing / inconsistent metadata, a missing
    observation.state / action feature, or an empty dataset.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(self.root, "dataset directory is missing")
        info_path = self.root / "meta" / "info.json"
        self.info = read_json(info_path)
        for key in ("features", "fps", "data_path"):
            if key not in self.info:
                raise DatasetError(info_path, "key missing", field=key)
        self.features: dict = self.info["features"]
        if not isinstance(self.features, dict):
            raise DatasetError(info_path, "must be an object of features", field="features")
        fps = self.info["fps"]
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0 or fps != fps:
            raise DatasetError(info_path, f"must be a positive number of frames per second, got {fps!r}", field="fps")
        self.fps = float(fps)
        self.video_keys = [k for k, f in self.features.items() if isinstance(f, dict) and f.get("dtype") == "video"]
        for key in ("data_path", "video_path"):  # path templates must stay inside the dataset root
            tmpl = self.info.get(key)
            if tmpl is None:
                continue
            if not isinstance(tmpl, str) or Path(tmpl).is_absolute() or ".." in Path(tmpl).parts:
                raise DatasetError(info_path, f"path template {tmpl!r} must be relative and stay inside the "
                                   "dataset root", field=key)
        for key in self.video_keys:
            shape = self.features[key].get("shape")
            if not (isinstance(shape, list) and len(shape) == 3 and shape[2] == 3
                    and all(isinstance(x, int) and x > 0 for x in shape)):
                raise DatasetError(info_path, f"video shape must be [height, width, 3], got {shape!r}",
                                   field=f"features.{key}.shape")
        self.v3 = v3.is_v3(self.info)
        if self.v3 and self.video_keys and self.info.get("video_path") is None:   # v2.1 has a default template
            raise DatasetError(info_path, "key missing (the dataset has video features)", field="video_path")
        if self.v3:
            self.episodes_file = self.root / "meta" / "episodes"
            self.tasks = v3.read_tasks(self.root / v3.TASKS_PATH)
            self.episodes = v3.read_episodes(self.root)
        else:
            self.episodes_file = self.root / "meta" / "episodes.jsonl"
            self.tasks = {int(r["task_index"]): str(r["task"])
                          for r in read_jsonl(self.root / "meta" / "tasks.jsonl", ("task_index", "task"))}
            self.episodes = sorted(read_jsonl(self.episodes_file, ("episode_index", "length")),
                                   key=lambda r: int(r["episode_index"]))
        if not self.episodes:
            raise DatasetError(self.episodes_file, "empty dataset: no episodes")
        if self.v3:
            needed = ["length", "data/chunk_index", "data/file_index"] + [
                f"videos/{k}/{c}" for k in self.video_keys
                for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
            for row in self.episodes:
                for key in needed:
                    if key not in row:
                        raise DatasetError(self.episodes_file, f"episode {row['episode_index']}: column missing",
                                           field=key)
        if any(int(r["length"]) <= 0 for r in self.episodes):
            raise DatasetError(self.episodes_file, "episode with length <= 0", field="length")
        self._rows = {int(r["episode_index"]): r for r in self.episodes}
        self._episodes_name = "meta/episodes" if self.v3 else "episodes.jsonl"
        self._check_feature(STATE_KEY)
        self._check_feature(ACTION_KEY)

    def _check_feature(self, key: str) -> None:
        if key not in self.features:
            have = sorted(k for k in self.features if k not in _INDEX_COLUMNS)
            raise DatasetError(self.root / "meta/info.json", f"feature missing (features: {have})", field=key)

    def vector_dims(self) -> tuple[int, int]:
        """(state dims, action dims) that :meth:`read_lowdim` returns (info.json's shapes)."""
        return tuple(int(np.prod(self.features[k].get("shape", [1]))) for k in (STATE_KEY, ACTION_KEY))

    # ---- paths -----------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return sum(int(r["length"]) for r in self.episodes)

    def episode_index(self, i: int) -> int:
        """The episode_index of the i-th episode (0 <= i < num_episodes)."""
        return int(self.episodes[i]["episode_index"])

    def data_path(self, episode_index: int) -> Path:
        """The parquet file holding the episode's frames (v3: shared with other episodes)."""
        if not self.v3:
            return episode_path(self.root, self.info, episode_index)
        row = self._rows[episode_index]
        return self.root / self.info["data_path"].format(chunk_index=int(row["data/chunk_index"]),
                                                         file_index=int(row["data/file_index"]))

    def video_path(self, episode_index: int, video_key: str) -> Path:
        """The mp4 file holding the episode's ``video_key`` frames (v3: shared, see :meth:`video_span`)."""
        if not self.v3:
            return episode_path(self.root, self.info, episode_index, video_key)
        row = self._rows[episode_index]
        return self.root / self.info["video_path"].format(
            video_key=video_key, chunk_index=int(row[f"videos/{video_key}/chunk_index"]),
            file_index=int(row[f"videos/{video_key}/file_index"]))

    def video_span(self, episode_index: int, video_key: str) -> tuple[float, float] | None:
        """(from_s, to_s) of the episode in its v3 video file; None for v2.1 (the whole file)."""
        if not self.v3:
            return None
        row = self._rows[episode_index]
        return (float(row[f"videos/{video_key}/from_timestamp"]), float(row[f"videos/{video_key}/to_timestamp"]))

    def camera_key(self, camera: str) -> str:
        """Video feature of ``camera``: a feature name or "<name>" for "observation.images.<name>"."""
        for key in (camera, f"observation.images.{camera}"):
            if key in self.video_keys:
                return key
        raise DatasetError(self.root / "meta/info.json", f"unknown camera (video features: "
                           f"{self.video_keys})", field=camera)

    def check_files(self) -> None:
        """Raise DatasetError for the first missing parquet or video file of any episode."""
        for row in self.episodes:
            e = int(row["episode_index"])
            if not self.data_path(e).is_file():
                raise DatasetError(self.data_path(e), "episode parquet file is missing")
            for key in self.video_keys:
                if not self.video_path(e, key).is_file():
                    raise DatasetError(self.video_path(e, key), "episode video file is missing",
                                       field=key)

    # ---- reading -----------------------------------------------------------------------------
    def _expect(self, key: str, arr: np.ndarray, path: Path, length: int) -> np.ndarray:
        feat = self.features[key]
        shape = tuple(int(s) for s in feat.get("shape", [1]))
        want = _NUMPY_DTYPES.get(feat.get("dtype"))
        if want is None:
            raise DatasetError(self.root / "meta/info.json", f"unsupported dtype {feat.get('dtype')!r}",
                               field=key)
        if arr.ndim == 1 and shape == (1,):
            arr = arr[:, None]
        if arr.shape[1:] != shape:
            raise DatasetError(path, f"shape {list(arr.shape[1:])} disagrees with info.json "
                               f"shape {list(shape)}", field=key)
        if arr.dtype != want:
            raise DatasetError(path, f"dtype {arr.dtype} disagrees with info.json dtype "
                               f"{feat['dtype']}", field=key)
        if arr.shape[0] != length:
            raise DatasetError(path, f"{arr.shape[0]} rows but {self._episodes_name} length is {length}",
                               field=key)
        if np.issubdtype(arr.dtype, np.floating):
            bad = ~np.isfinite(arr)
            if bad.any():
                row, col = np.argwhere(bad)[0]
                kind = "NaN" if np.isnan(arr[row, col]) else "inf"
                raise DatasetError(path, f"{kind} at row {row}, dim {col}", field=key)
        return arr

    def read_lowdim(self, i: int, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Validated low-dimensional columns of the i-th episode.

        Returns {"observation.state": [T, Ds], "action": [T, Da], "task_index": int64 [T], ...}
        with the dtypes of info.json (vectors 2-D, scalars 1-D); ``keys`` adds other features.
        Raises DatasetError for a missing file / column, a shape or dtype that disagrees with
        info.json, NaN/inf, a row count that disagrees with episodes.jsonl, an unknown task index.
        """
        row = self.episodes[i]
        e, length = int(row["episode_index"]), int(row["length"])
        path = self.data_path(e)
        if not path.is_file():
            raise DatasetError(path, "episode parquet file is missing")
        wanted = [STATE_KEY, ACTION_KEY] + [k for k in (keys or ()) if k not in (STATE_KEY, ACTION_KEY)]
        for k in wanted:
            self._check_feature(k)
        columns = wanted + (["task_index"] if "task_index" not in wanted else [])
        try:
            names = set(pq.read_schema(path).names)
            if self.v3 and "episode_index" not in names:
                raise DatasetError(path, "column missing", field="episode_index")
            table = pq.read_table(path, columns=[c for c in columns if c in names],
                                  filters=[("episode_index", "=", e)] if self.v3 else None)
        except pa.ArrowException as e_:
            raise DatasetError(path, f"cannot read parquet: {e_}") from e_
        out = {k: self._expect(k, column_to_numpy(table, k, path), path, length) for k in wanted}
        task = column_to_numpy(table, "task_index", path).astype(np.int64)
        unknown = sorted(set(np.unique(task).tolist()) - set(self.tasks))
        if unknown:
            raise DatasetError(path, f"unknown task index {unknown[0]} ({'tasks.parquet' if self.v3 else 'tasks.jsonl'}"
                               f" has {len(self.tasks)} tasks)", field="task_index")
        out["task_index"] = task
        for k in wanted:
            if out[k].shape[1:] == (1,) and k not in (STATE_KEY, ACTION_KEY):
                out[k] = out[k][:, 0]
        return out

    def read_video(self, i: int, video_key: str, size: int | None = None,
                   threads: int = 1) -> np.ndarray:
        """Decoded frames uint8 [T, H, W, 3] of the i-th episode's ``video_key`` (resized to S x S by ``size``)."""
        if video_key not in self.video_keys:
            raise DatasetError(self.root / "meta/info.json", "no such video feature", field=video_key)
        row = self.episodes[i]
        e, length = int(row["episode_index"]), int(row["length"])
        path = self.video_path(e, video_key)
        span = self.video_span(e, video_key)
        frames = decode_video(path, size=size, threads=threads, span=None if span is None else (*span, self.fps))
        if frames.shape[0] != length:
            raise DatasetError(path, f"{frames.shape[0]} video frames but {self._episodes_name} length "
                               f"is {length}", field=video_key)
        if size is None:
            hwc = list(self.features[video_key]["shape"])   # [H, W, 3], checked at open
            if list(frames.shape[1:]) != hwc:
                raise DatasetError(path, f"frame shape {list(frames.shape[1:])} disagrees with "
                                   f"info.json shape {hwc}", field=video_key)
        return frames

    def validate(self, videos: bool = False) -> None:
        """Check every episode (files, columns, finiteness; decoded videos when ``videos``)."""
        self.check_files()
        for i in range(self.num_episodes):
            self.read_lowdim(i)
            if videos:
                for key in self.video_keys:
                    self.read_video(i, key)

    def stats(self) -> dict | None:
        """meta/stats.json as {feature: {stat: np.ndarray}} or None if absent."""
        path = self.root / "meta" / "stats.json"
        if not path.is_file():
            return None
        out = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in read_json(path).items()}
        for key in (STATE_KEY, ACTION_KEY):  # what the normalisers are made of
            for stat in ("mean", "std"):
                a = out.get(key, {}).get(stat)
                if a is not None and not (np.issubdtype(a.dtype, np.number) and np.isfinite(a).all()):
                    raise DatasetError(path, "not finite (NaN / inf): the policy's normaliser would be NaN", field=f"{key}.{stat}")
        return out
