"""Crash-safe, resumable writer of LeRobot datasets: v3.0 (the default) or v2.1 (``dataset_format="v2.1"``).

Usage (independent of any simulator; every step is plain numpy)::

    w = DatasetWriter("data/kitchen/OpenDrawer", kitchen_features(64))
    rec = w.recorder()
    for t in ...: rec.add({"observation.images.robot0_agentview_left": img0, ...,
                           "observation.state": s, "action": a, "next.reward": r, "next.done": d})
    w.commit(rec, task="open the left drawer", extra={"task_name": "OpenDrawer"})  # or rec.discard()
    w.finalize()   # flush (v3.0), then meta/stats.json over all frames

Videos are encoded while recording (bounded memory) into ``<root>/.tmp``. ``commit`` then stores the episode:

* v2.1 (layout: dem_jax.data.lerobot): its parquet / mp4 files are renamed into place, then the episode is
  appended to meta/episodes.jsonl (the commit point, fsync'd).
* v3.0 (layout: dem_jax.data.lerobot_v3; dem_jax.data.writer_v3): its files are renamed into ``<root>/.staging``
  and its row appended to .staging/episodes.jsonl (the commit point). ``flush`` (run by ``finalize``, and by
  ``commit`` once the staged files reach a data or video file's size limit) joins the staged episodes into new
  data / video files (packets copied, not re-encoded) and rewrites meta/episodes (its commit point); readers,
  ours and lerobot's, see the flushed episodes.

Re-opening a directory resumes it, in its own format: a torn last jsonl line, files of episodes that never reached
their commit point, and files a crashed flush left are removed, so a crash never leaves a corrupt or duplicated
episode. Both formats keep our extras: meta/modality.json, meta/embodiment.json, the episodes' extra fields (e.g.
dem_jax.data.collect's batch / world, which its resume reads), per-episode stats, and stats.json's q01 / q99.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dem_jax.data import lerobot_v3 as v3
from dem_jax.data import stats as stats_lib
from dem_jax.data.errors import DatasetError
from dem_jax.data.files import append_line, atomic_write_text, read_json, repair_jsonl
from dem_jax.data.kitchen_demos import (ACTION_NAMES, DEFAULT_CAMERAS, EMBODIMENT, STATE_NAMES,
                                        default_modality, video_key)
from dem_jax.data.lerobot import (ACTION_KEY, CHUNKS_SIZE, CODEBASE_VERSION, DATA_PATH, FORMATS, STATE_KEY,
                                  VIDEO_PATH, episode_path)
from dem_jax.data.video import DEFAULT_CRF, DEFAULT_PIX_FMT, PIX_FMTS, VideoEncoder, video_info

_PA = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}
_AUTO = ("timestamp", "frame_index", "episode_index", "index", "task_index",
         "annotation.human.task_description", "annotation.human.task_name")


def kitchen_features(resolution: int, cameras=DEFAULT_CAMERAS, fps: float = 20.0,
                     dtype: str = "float32", pix_fmt: str = DEFAULT_PIX_FMT) -> dict:
    """info.json features of a kitchen dataset: cameras uint8 [S,S,3] video (S even), 16-D state, 12-D action."""
    if resolution % 2 or pix_fmt not in PIX_FMTS:
        raise ValueError(f"kitchen_features: need an even resolution and a pix_fmt of {PIX_FMTS}, got "
                         f"{resolution} px and {pix_fmt!r} (H.264 4:2:0 chroma needs even frame sizes)")
    def scalar(dt):
        return {"dtype": dt, "shape": [1], "names": None}
    feats = {video_key(c): {"dtype": "video", "shape": [resolution, resolution, 3],
                            "names": ["height", "width", "channel"],
                            "info": video_info(resolution, resolution, fps, pix_fmt)}
             for c in cameras}
    feats[STATE_KEY] = {"dtype": dtype, "shape": [16], "names": STATE_NAMES}
    feats[ACTION_KEY] = {"dtype": dtype, "shape": [12], "names": ACTION_NAMES}
    feats.update({"timestamp": scalar("float32"), "frame_index": scalar("int64"),
                  "episode_index": scalar("int64"), "index": scalar("int64"),
                  "task_index": scalar("int64"), "next.reward": scalar("float32"),
                  "next.done": scalar("bool"),
                  "annotation.human.task_description": scalar("int64"),
                  "annotation.human.task_name": scalar("int64")})
    return feats


def check_video_features(features: dict) -> None:
    """Raises ValueError for a video feature VideoEncoder cannot write: an odd height / width (4:2:0 chroma needs
    even sizes; VideoEncoder refuses odd ones for yuv444p as well) or an unknown pixel format."""
    for key, f in features.items():
        if f.get("dtype") != "video":
            continue
        h, w = int(f["shape"][0]), int(f["shape"][1])
        pix_fmt = f.get("info", {}).get("video.pix_fmt", DEFAULT_PIX_FMT)
        if h % 2 or w % 2:
            raise ValueError(f"{key}: frame size {h}x{w} is odd; H.264 {pix_fmt} videos need even sizes")
        if pix_fmt not in PIX_FMTS:
            raise ValueError(f"{key}: pix_fmt must be one of {PIX_FMTS}, got {pix_fmt!r}")


class EpisodeRecorder:
    """Accumulates one episode step by step; videos stream into temporary files."""

    def __init__(self, writer: "DatasetWriter"):
        self._w = writer
        self.tmp = writer.root / ".tmp" / uuid.uuid4().hex
        self.tmp.mkdir(parents=True)
        f = writer.features
        self._enc = {k: VideoEncoder(self.tmp / f"{i}.mp4", f[k]["shape"][0], f[k]["shape"][1],
                             writer.fps, writer.crf, writer.preset, pix_fmt=f[k]["info"]["video.pix_fmt"])
                     for i, k in enumerate(writer.video_keys)}
        self._cols: dict[str, list] = {k: [] for k in writer.lowdim_keys}
        self.image_stats: dict[str, list[np.ndarray]] = {k: [] for k in writer.video_keys}
        self.length = 0

    def __len__(self) -> int:
        return self.length

    def add(self, step: dict[str, np.ndarray]) -> None:
        """Record one control step: every video key (uint8 [H,W,3]), state, action (+ optional
        next.reward / next.done, default 0 / False). Raises ValueError on a missing key or shape."""
        for k, enc in self._enc.items():
            if k not in step:
                raise ValueError(f"EpisodeRecorder.add: missing video '{k}'")
            frame = np.asarray(step[k])
            enc.write(frame)
            if self.length % 10 == 0:
                self.image_stats[k].append(frame[::4, ::4])
        for k in self._cols:
            feat = self._w.features[k]
            if k in step:
                v = np.asarray(step[k], dtype=feat["dtype"]).reshape(-1)
            elif k in ("next.reward", "next.done"):
                v = np.zeros(1, dtype=feat["dtype"])
            else:
                raise ValueError(f"EpisodeRecorder.add: missing feature '{k}'")
            if v.shape != (int(np.prod(feat["shape"])),):
                raise ValueError(f"EpisodeRecorder.add: '{k}' has {v.size} values, features say "
                                 f"shape {feat['shape']}")
            self._cols[k].append(v)
        self.length += 1

    def close_videos(self) -> dict[str, Path]:
        for enc in self._enc.values():
            enc.close()
        return {k: self.tmp / f"{i}.mp4" for i, k in enumerate(self._enc)}

    def columns(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self._cols.items()}

    def discard(self) -> None:
        """Drop the episode and its temporary files."""
        self.close_videos()
        shutil.rmtree(self.tmp, ignore_errors=True)


class DatasetWriter:
    """Create or resume a LeRobot dataset at ``root`` (see module doc).

    Args:
        features: info.json features (e.g. ``kitchen_features(64)``); on resume must equal the
            stored ones (else DatasetError); may be None to resume with the stored ones.
        fps: frames per second (of a new dataset). robot_type: info.json's robot_type (of a new dataset).
        crf / preset: libx264's constant rate factor and speed preset (dem_jax.data.video.PRESETS) of the videos.
        kitchen: also write meta/modality.json + meta/embodiment.json (Kitchen-Demos layout).
        dataset_format: "v3.0" or "v2.1"; None: the existing dataset's, "v3.0" for a new one. A format other than
            an existing dataset's is refused (DatasetError).
        data_files_size_in_mb / video_files_size_in_mb: v3.0 file size limits of a new dataset (lerobot's 100 / 200).
    Raises ValueError for a video feature with an odd frame size or an unknown pix_fmt.
    """

    def __init__(self, root: str | os.PathLike, features: dict | None = None, fps: float = 20.0,
                 robot_type: str = "PandaOmron", crf: int = DEFAULT_CRF, kitchen: bool = True,
                 preset: str = "veryfast", dataset_format: str | None = None,
                 data_files_size_in_mb: int = v3.DATA_FILE_MB, video_files_size_in_mb: int = v3.VIDEO_FILE_MB):
        self.root, self.crf, self.preset = Path(root), crf, preset
        if dataset_format is not None and dataset_format not in FORMATS:
            raise ValueError(f"DatasetWriter: dataset_format must be one of {FORMATS}, got {dataset_format!r}")
        meta = self.root / "meta"
        if (meta / "info.json").is_file():
            self.info = read_json(meta / "info.json")
            if "features" not in self.info:
                raise DatasetError(meta / "info.json", "key missing", field="features")
            if features is not None and json.loads(json.dumps(features)) != self.info["features"]:
                raise DatasetError(meta / "info.json", "existing dataset has different features; "
                                   "use another output directory", field="features")
            have = v3.V30 if v3.is_v3(self.info) else CODEBASE_VERSION
            if dataset_format not in (None, have):
                raise DatasetError(meta / "info.json", f"existing dataset is {have}, not {dataset_format}; use "
                                   "another output directory or its format", field="codebase_version")
        else:
            if features is None:
                raise ValueError(f"DatasetWriter: {root} is not a dataset yet; pass features")
            check_video_features(features)
            if (dataset_format or v3.V30) == v3.V30:
                self.info = v3.new_info(features, fps, robot_type, data_files_size_in_mb, video_files_size_in_mb)
            else:
                self.info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type,
                             "total_episodes": 0, "total_frames": 0, "total_tasks": 0,
                             "total_videos": 0, "total_chunks": 0, "chunks_size": CHUNKS_SIZE,
                             "fps": fps, "splits": {}, "data_path": DATA_PATH,
                             "video_path": VIDEO_PATH, "features": features}
            meta.mkdir(parents=True, exist_ok=True)
            if kitchen:
                cams = [k.removeprefix("observation.images.") for k, f in features.items()
                        if f["dtype"] == "video"]
                atomic_write_text(meta / "modality.json", json.dumps(default_modality(cams), indent=2))
                atomic_write_text(meta / "embodiment.json", json.dumps(EMBODIMENT, indent=2))
        self.features, self.fps = self.info["features"], float(self.info["fps"])
        self.format = v3.V30 if v3.is_v3(self.info) else CODEBASE_VERSION
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.lowdim_keys = [k for k, f in self.features.items()
                            if f["dtype"] != "video" and k not in _AUTO]
        if self.format == v3.V30:
            from dem_jax.data.writer_v3 import V3Store
            self._store = V3Store(self)
        else:
            self._store = _V21Store(self)
        shutil.rmtree(self.root / ".tmp", ignore_errors=True)
        self.episodes, self.tasks = self._store.recover()
        n = len(self.episodes)
        if [int(r["episode_index"]) for r in self.episodes] != list(range(n)):
            raise DatasetError(self._store.episodes_file, "episode indices are not 0..N-1", field="episode_index")
        self.total_frames = sum(int(r["length"]) for r in self.episodes)
        self._write_info()

    @property
    def num_episodes(self) -> int:
        """Episodes committed (v3.0: flushed or still staged)."""
        return len(self.episodes)

    def recorder(self) -> EpisodeRecorder:
        return EpisodeRecorder(self)

    def _task_index(self, text: str) -> int:
        if text not in self.tasks:
            self.tasks[text] = len(self.tasks)
            self._store.add_task(text, self.tasks[text])
        return self.tasks[text]

    def commit(self, rec: EpisodeRecorder, task: str, extra: dict | None = None) -> int:
        """Write the recorded episode with instruction ``task``; returns its episode_index.

        ``extra`` (json-able) is stored in its episode row; ``extra["task_name"]`` also fills
        the annotation.human.task_name column. Raises ValueError for an empty episode or NaN/inf.
        """
        if rec.length == 0:
            rec.discard()
            raise ValueError("DatasetWriter.commit: empty episode")
        cols = rec.columns()
        for k, v in cols.items():
            if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
                rec.discard()
                raise ValueError(f"DatasetWriter.commit: '{k}' has NaN/inf values")
        e, t = self.num_episodes, rec.length
        row = {"episode_index": e, "tasks": [task], "length": t, **(extra or {})}
        try:
            json.dumps(row)
        except TypeError as err:
            rec.discard()
            raise ValueError(f"DatasetWriter.commit: extra is not JSON-serialisable: {err}") from err
        task_idx = self._task_index(task)
        name_idx = self._task_index(str(extra["task_name"])) if extra and "task_name" in extra \
            else task_idx
        arrays = {"timestamp": np.arange(t, dtype=np.float32) / np.float32(self.fps),
                  "frame_index": np.arange(t), "episode_index": np.full(t, e),
                  "index": self.total_frames + np.arange(t), "task_index": np.full(t, task_idx),
                  "annotation.human.task_description": np.full(t, task_idx),
                  "annotation.human.task_name": np.full(t, name_idx)}
        fields = {}
        for k, f in self.features.items():
            if f["dtype"] == "video":
                continue
            v = cols[k] if k in cols else arrays[k]
            v = np.asarray(v, dtype=f["dtype"])
            if list(f["shape"]) == [1]:
                fields[k] = pa.array(v.reshape(t), type=_PA[f["dtype"]])
            else:
                fields[k] = pa.FixedSizeListArray.from_arrays(
                    pa.array(v.reshape(-1), type=_PA[f["dtype"]]), int(f["shape"][0]))
        pq.write_table(pa.table(fields), rec.tmp / "data.parquet")
        videos = rec.close_videos()
        ep_stats = {k: stats_lib.episode_stats(cols[k]) for k in (STATE_KEY, ACTION_KEY) if k in cols}
        for k, frames in rec.image_stats.items():
            ep_stats[k] = stats_lib.image_stats(np.stack(frames))
        self._store.store(row, rec.tmp / "data.parquet", videos, ep_stats, rec.tmp)
        self.episodes.append(row)
        self.total_frames += t
        self._write_info()
        self._store.after_commit()
        return e

    def add_episode(self, frames: dict[str, np.ndarray], task: str, extra: dict | None = None) -> int:
        """Write a whole episode given as {key: [T, ...]} arrays (video keys uint8 [T,H,W,3])."""
        lengths = {len(np.asarray(v)) for v in frames.values()}
        if len(lengths) != 1:
            raise ValueError(f"DatasetWriter.add_episode: keys have different lengths {lengths}")
        rec = self.recorder()
        try:
            for i in range(lengths.pop()):
                rec.add({k: v[i] for k, v in frames.items()})
        except Exception:
            rec.discard()
            raise
        return self.commit(rec, task, extra)

    def _write_info(self) -> None:
        self.info.update(self._store.info_fields())
        atomic_write_text(self.root / "meta" / "info.json", json.dumps(self.info, indent=2))

    def flush(self) -> None:
        """v3.0: join the staged episodes into the dataset's files (readers see them from then on); v2.1: nothing."""
        self._store.flush()

    def finalize(self) -> dict:
        """Flush, then compute meta/stats.json over all frames of all episodes (validating them); returns it.

        States and actions get mean / std / min / max / q01 / q99 / count / constant over every frame; each camera
        gets lerobot's per-channel image stats (values in [0, 1], shape [3, 1, 1]) pooled from the episodes'
        (every 10th frame, 4x subsampled), which lerobot's policies normalise images with.
        """
        from dem_jax.data.kitchen_demos import open_dataset
        self.flush()
        tmp = self.root / ".tmp"
        if tmp.is_dir() and not any(tmp.iterdir()):
            tmp.rmdir()
        stats = stats_lib.dataset_stats(open_dataset(self.root))
        per_episode = self._store.episode_stats()
        for key in self.video_keys:
            parts = [{s: np.asarray(v, np.float64) for s, v in st[key].items()} for st in per_episode if key in st]
            if parts:
                stats[key] = {s: v for s, v in stats_lib.merge_stats(parts).items() if s != "constant"}
        stats_lib.write_stats(self.root, stats)
        return stats


class _V21Store:
    """The v2.1 side of a DatasetWriter: per-episode files in place, meta/episodes.jsonl the commit point."""

    def __init__(self, w: DatasetWriter):
        self.w, self.meta = w, w.root / "meta"
        self.episodes_file = self.meta / "episodes.jsonl"

    def recover(self) -> tuple[list[dict], dict[str, int]]:
        episodes = repair_jsonl(self.episodes_file)
        tasks = {r["task"]: int(r["task_index"]) for r in repair_jsonl(self.meta / "tasks.jsonl")}
        n = len(episodes)
        stats_rows = repair_jsonl(self.meta / "episodes_stats.jsonl")
        if len(stats_rows) != n:
            kept = [r for r in stats_rows if int(r["episode_index"]) < n]
            atomic_write_text(self.meta / "episodes_stats.jsonl", "".join(json.dumps(r) + "\n" for r in kept))
        root = self.w.root
        for path in list((root / "data").glob("chunk-*/episode_*.parquet")) + \
                list((root / "videos").glob("chunk-*/*/episode_*.mp4")):
            if int(path.stem.split("_")[1]) >= n:
                path.unlink()
        return episodes, tasks

    def add_task(self, text: str, index: int) -> None:
        append_line(self.meta / "tasks.jsonl", {"task_index": index, "task": text})

    def store(self, row: dict, parquet: Path, videos: dict[str, Path], ep_stats: dict, tmp: Path) -> None:
        e, w = int(row["episode_index"]), self.w
        for k, src in videos.items():
            dst = episode_path(w.root, w.info, e, k)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        dst = episode_path(w.root, w.info, e)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(parquet, dst)
        shutil.rmtree(tmp, ignore_errors=True)
        append_line(self.meta / "episodes_stats.jsonl", {"episode_index": e, "stats": ep_stats})
        append_line(self.episodes_file, row)

    def after_commit(self) -> None:
        pass

    def flush(self) -> None:
        pass

    def info_fields(self) -> dict:
        n = self.w.num_episodes
        return dict(total_episodes=n, total_frames=self.w.total_frames, total_tasks=len(self.w.tasks),
                    total_videos=n * len(self.w.video_keys), total_chunks=(n + CHUNKS_SIZE - 1) // CHUNKS_SIZE,
                    splits={"train": f"0:{n}"} if n else {})

    def episode_stats(self) -> list[dict]:
        return [r["stats"] for r in repair_jsonl(self.meta / "episodes_stats.jsonl")]
