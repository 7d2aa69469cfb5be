"""The v3.0 side of a DatasetWriter (dem_jax.data.writer): staged episodes, flushed into shared files.

A committed episode waits in ``<root>/.staging``::

    .staging/episodes.jsonl            {"episode": row, "stats": per-episode stats}: one line per committed
                                       episode not yet flushed (the commit point, fsync'd)
    .staging/episode_000012/data.parquet, 0.mp4, 1.mp4, ...   its frames, one mp4 per video key (features order)

:meth:`V3Store.flush` writes every staged episode into NEW files (an existing data / video file is never rewritten,
as lerobot itself starts new files on resume): data/chunk-C/file-F.parquet (one row group per episode; a new file
once ``data_files_size_in_mb`` is reached), videos/<key>/chunk-C/file-F.mp4 (the episodes' packets back to back, no
re-encoding; a new file at ``video_files_size_in_mb`` or where the encoder settings differ), then rewrites
meta/episodes/chunk-000/file-000.parquet with every episode's row (atomically: the flush's commit point), updates
info.json's totals and empties the staging. Recovery on open drops a torn journal line, staged files without a
journal line, journal lines already flushed, and data / video files past the last ones meta/episodes references
(a flush that crashed before its commit point).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow.parquet as pq

from dem_jax.data import lerobot_v3 as v3
from dem_jax.data.errors import DatasetError
from dem_jax.data.files import append_line, atomic_write_text, repair_jsonl
from dem_jax.data.video import concat_videos, video_signature

_MB = 1024 ** 2


def _partial(path: Path) -> Path:
    """Where a flush writes ``path`` before renaming it into place (no reader's or recovery's pattern matches)."""
    return path.with_name(f".{path.name}.partial")


class V3Store:
    """Storage of a v3.0 DatasetWriter ``w`` (see module doc): ``recover``, ``add_task``, ``store`` (commit),
    ``flush``, ``info_fields``, ``episode_stats``."""

    def __init__(self, w):
        self.w, self.root = w, w.root
        self.staging = w.root / ".staging"
        self.journal = self.staging / "episodes.jsonl"
        self.episodes_file = w.root / v3.EPISODES_PATH.format(chunk_index=0, file_index=0)
        self.flushed: list[dict] = []    # full meta/episodes rows, stats columns included
        self.pending: list[dict] = []    # journal entries {"episode", "stats"}
        self._pending_bytes: dict[str, int] = {}

    # ---- opening -------------------------------------------------------------------------------
    def recover(self) -> tuple[list[dict], dict[str, int]]:
        files = v3.episode_files(self.root)
        if files and files != [self.episodes_file]:
            raise DatasetError(files[-1], f"{len(files)} episode metadata files; DatasetWriter appends only to "
                               "the v3.0 datasets it wrote (one meta/episodes file)")
        self.flushed = v3.read_episodes(self.root, stats=True)
        n = len(self.flushed)
        if [int(r["episode_index"]) for r in self.flushed] != list(range(n)):
            raise DatasetError(self.episodes_file, "episode indices are not 0..N-1", field="episode_index")
        self._remove_unreferenced()
        entries = repair_jsonl(self.journal) if self.journal.is_file() else []
        self.pending = [x for x in entries if int(x["episode"]["episode_index"]) >= n]
        if [int(x["episode"]["episode_index"]) for x in self.pending] != list(range(n, n + len(self.pending))):
            raise DatasetError(self.journal, f"staged episode indices do not continue the {n} flushed ones",
                               field="episode_index")
        keep = {self._staged(int(x["episode"]["episode_index"])) for x in self.pending}
        for d in self.staging.glob("episode_*"):   # not committed, or already flushed
            if d not in keep:
                shutil.rmtree(d, ignore_errors=True)
        if len(self.pending) != len(entries):   # a flush ended before emptying the journal
            self._write_journal()
        for d in keep:
            for name in ["data.parquet"] + [f"{i}.mp4" for i in range(len(self.w.video_keys))]:
                if not (d / name).is_file():
                    raise DatasetError(d / name, "staged file of a committed episode is missing")
        self._pending_bytes = {}
        for d in keep:
            self._count(d)
        tasks_path = self.root / v3.TASKS_PATH
        tasks = {text: i for i, text in v3.read_tasks(tasks_path).items()} if tasks_path.is_file() else {}
        episodes = [v3.public_row(r) for r in self.flushed] + [x["episode"] for x in self.pending]
        return episodes, tasks

    def _last(self, key: str | None) -> tuple[int, int] | None:
        """(chunk, file) of the last data file (key None) or ``key``'s last video file meta/episodes references."""
        col = "data" if key is None else f"videos/{key}"
        refs = [(int(r[f"{col}/chunk_index"]), int(r[f"{col}/file_index"])) for r in self.flushed
                if f"{col}/chunk_index" in r]
        return max(refs) if refs else None

    def _remove_unreferenced(self) -> None:
        for path in list(self.root.glob("data/*/.*.partial")) + list(self.root.glob("videos/*/*/.*.partial")):
            path.unlink()
        for key, pattern in [(None, "data/chunk-*/file-*.parquet")] + \
                [(k, f"videos/{k}/chunk-*/file-*.mp4") for k in self.w.video_keys]:
            last = self._last(key)
            for path in self.root.glob(pattern):
                if last is None or v3.file_index(path) > last:
                    path.unlink()

    def _staged(self, e: int) -> Path:
        return self.staging / f"episode_{e:06d}"

    def _count(self, d: Path) -> None:
        sizes = {"data": (d / "data.parquet").stat().st_size}
        sizes.update({k: (d / f"{i}.mp4").stat().st_size for i, k in enumerate(self.w.video_keys)
                      if (d / f"{i}.mp4").is_file()})
        for k, b in sizes.items():
            self._pending_bytes[k] = self._pending_bytes.get(k, 0) + b

    def _write_journal(self) -> None:
        if self.pending:
            atomic_write_text(self.journal, "".join(json.dumps(x) + "\n" for x in self.pending))
            return
        self.journal.unlink(missing_ok=True)
        if self.staging.is_dir() and not any(self.staging.iterdir()):
            self.staging.rmdir()

    # ---- committing ------------------------------------------------------------------------------
    def add_task(self, text: str, index: int) -> None:
        v3.write_tasks(self.root / v3.TASKS_PATH, self.w.tasks)

    def store(self, row: dict, parquet: Path, videos: dict[str, Path], ep_stats: dict, tmp: Path) -> None:
        """Stage the episode whose files are in ``tmp`` (``parquet``; ``videos`` {key: tmp/<i>.mp4}), then append
        its journal line: the commit point."""
        d = self._staged(int(row["episode_index"]))
        if d.exists():   # left by a crash before its journal line (recover removes these too)
            shutil.rmtree(d)
        self.staging.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, d)
        entry = {"episode": row, "stats": ep_stats}
        append_line(self.journal, entry)
        self.pending.append(entry)
        self._count(d)

    def after_commit(self) -> None:
        """Flush once the staged data or any camera's staged videos reach their file size limit."""
        info = self.w.info
        limits = {"data": info.get("data_files_size_in_mb", v3.DATA_FILE_MB)}
        limits.update({k: info.get("video_files_size_in_mb", v3.VIDEO_FILE_MB) for k in self.w.video_keys})
        if any(self._pending_bytes.get(k, 0) >= mb * _MB for k, mb in limits.items()):
            self.flush()

    # ---- flushing --------------------------------------------------------------------------------
    def _groups(self, key: str, limit_mb: float, path_of) -> list[list[int]]:
        """Consecutive positions in ``self.pending`` per new file: below ``limit_mb`` together (at least one
        episode each) and, for videos, with one video_signature."""
        groups, size, sig = [], 0, None
        for j, x in enumerate(self.pending):
            path = path_of(int(x["episode"]["episode_index"]))
            b = path.stat().st_size
            s = None if key == "data" else video_signature(path)
            if not groups or size + b >= limit_mb * _MB or s != sig:
                groups.append([])
                size, sig = 0, s
            groups[-1].append(j)
            size += b
        return groups

    def flush(self) -> None:
        """Write the staged episodes into new data / video files and meta/episodes (see module doc)."""
        if not self.pending:
            return
        w, info = self.w, self.w.info
        chunks = int(info.get("chunks_size", v3.CHUNKS_SIZE))
        rows = [dict(x["episode"]) for x in self.pending]
        start = int(self.flushed[-1]["dataset_to_index"]) if self.flushed else 0
        for r in rows:
            r.update({"dataset_from_index": start, "dataset_to_index": start + int(r["length"])})
            start += int(r["length"])
        index = self._last(None)
        for group in self._groups("data", info.get("data_files_size_in_mb", v3.DATA_FILE_MB),
                                  lambda e: self._staged(e) / "data.parquet"):
            index = v3.next_file(index, chunks)
            path = self.root / info["data_path"].format(chunk_index=index[0], file_index=index[1])
            tables = [pq.ParquetFile(self._staged(int(rows[j]["episode_index"])) / "data.parquet").read()
                      for j in group]
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = _partial(path)
            with pq.ParquetWriter(tmp, tables[0].schema) as out:
                for t in tables:
                    out.write_table(t)   # one row group per episode: the reader's filter skips the others
            os.replace(tmp, path)
            for j in group:
                rows[j].update({"data/chunk_index": index[0], "data/file_index": index[1]})
        for i, key in enumerate(w.video_keys):
            index = self._last(key)
            for group in self._groups(key, info.get("video_files_size_in_mb", v3.VIDEO_FILE_MB),
                                      lambda e, i=i: self._staged(e) / f"{i}.mp4"):
                index = v3.next_file(index, chunks)
                path = self.root / info["video_path"].format(video_key=key, chunk_index=index[0],
                                                             file_index=index[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = _partial(path)
                spans = concat_videos([self._staged(int(rows[j]["episode_index"])) / f"{i}.mp4" for j in group], tmp)
                os.replace(tmp, path)
                for j, (t0, t1) in zip(group, spans):
                    rows[j].update({f"videos/{key}/chunk_index": index[0], f"videos/{key}/file_index": index[1],
                                    f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t1})
        for r, x in zip(rows, self.pending):
            r.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **v3.flatten_stats(x["stats"])})
        v3.write_episodes(self.episodes_file, self.flushed + rows)   # the commit point of the flush
        self.flushed += rows
        staged = [self._staged(int(r["episode_index"])) for r in rows]
        self.pending, self._pending_bytes = [], {}
        w._write_info()
        for d in staged:
            shutil.rmtree(d, ignore_errors=True)
        self._write_journal()

    # ---- metadata --------------------------------------------------------------------------------
    def info_fields(self) -> dict:
        """info.json totals of the flushed episodes (what lerobot reads with meta/episodes)."""
        n = len(self.flushed)
        frames = int(self.flushed[-1]["dataset_to_index"]) if self.flushed else 0
        return dict(total_episodes=n, total_frames=frames, total_tasks=len(self.w.tasks),
                    splits={"train": f"0:{n}"} if n else {})

    def episode_stats(self) -> list[dict]:
        """Per-episode stats ({feature: {stat: list}}) of every committed episode."""
        return [v3.unflatten_stats(r) for r in self.flushed] + [x["stats"] for x in self.pending]
