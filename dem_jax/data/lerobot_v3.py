"""LeRobot v3.0 layout (what lerobot >= 0.4 reads and writes): constants and the metadata files' I/O.

Layout under a dataset root::

    meta/info.json          codebase_version "v3.0", fps, features, totals, chunks_size, data_files_size_in_mb,
                            video_files_size_in_mb, the data_path / video_path templates below
    meta/tasks.parquet      column task_index, pandas index = the task text (LeRobot reads it with pandas)
    meta/stats.json         per feature: mean, std, min, max, count (+ ours: q01, q99, constant)
    meta/episodes/chunk-000/file-000.parquet
                            one row per episode: episode_index, tasks [str], length, data/chunk_index,
                            data/file_index, dataset_from_index, dataset_to_index (global frame range),
                            videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp} (s),
                            meta/episodes/{chunk_index, file_index}, stats/<feature>/<stat>, and extra columns
                            (ours: task_name, batch, world, ...)
    data/chunk-000/file-000.parquet              the frames of many episodes, in order (one row group each)
    videos/<key>/chunk-000/file-000.mp4          many episodes back to back; an episode is its from/to span

Files are numbered file-000 ... file-999 within a chunk, then the next chunk (``chunks_size`` files per chunk).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dem_jax.data.errors import DatasetError
from dem_jax.data.files import atomic_write_bytes

V30 = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100    # lerobot's DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILE_MB = 200   # lerobot's DEFAULT_VIDEO_FILE_SIZE_IN_MB
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
# Episode-row columns of the layout itself (the rest are the writer's extras).
LAYOUT_PREFIXES = ("data/", "videos/", "meta/", "stats/")
LAYOUT_KEYS = ("dataset_from_index", "dataset_to_index")
_FILE_RE = re.compile(r"chunk-(\d+)/file-(\d+)\.\w+$")
_TASK_INDEX = "__index_level_0__"
# What pandas (2.x / 3.x) stores for DataFrame({"task_index": [...]}, index=[task texts]).
_PANDAS_META = {"index_columns": [_TASK_INDEX],
                "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                    "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                             "numpy_type": "int64", "metadata": None},
                            {"name": None, "field_name": _TASK_INDEX, "pandas_type": "unicode",
                             "numpy_type": "object", "metadata": None}],
                "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
                "pandas_version": "2.2.3"}


def is_v3(info: dict) -> bool:
    """Whether meta/info.json describes a v3.x dataset (else v2.x, the per-episode layout)."""
    return str(info.get("codebase_version", "")).startswith("v3")


def new_info(features: dict, fps: float, robot_type: str | None, data_mb: int = DATA_FILE_MB,
             video_mb: int = VIDEO_FILE_MB) -> dict:
    """meta/info.json of an empty v3.0 dataset (``fps`` written as an int when whole, as lerobot does)."""
    has_video = any(f.get("dtype") == "video" for f in features.values())
    return {"codebase_version": V30, "robot_type": robot_type, "total_episodes": 0, "total_frames": 0,
            "total_tasks": 0, "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": int(data_mb),
            "video_files_size_in_mb": int(video_mb), "fps": int(fps) if float(fps).is_integer() else float(fps),
            "splits": {}, "data_path": DATA_PATH, "video_path": VIDEO_PATH if has_video else None,
            "features": features}


def file_index(path: Path) -> tuple[int, int]:
    """(chunk_index, file_index) of a ``.../chunk-XXX/file-YYY.ext`` path; (-1, -1) for another name."""
    m = _FILE_RE.search(Path(path).as_posix())
    return (int(m.group(1)), int(m.group(2))) if m else (-1, -1)


def next_file(index: tuple[int, int] | None, chunks_size: int = CHUNKS_SIZE) -> tuple[int, int]:
    """The (chunk, file) after ``index`` (None: the first, (0, 0))."""
    if index is None:
        return 0, 0
    chunk, file = index
    return (chunk + 1, 0) if file + 1 >= chunks_size else (chunk, file + 1)


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """Atomically write meta/tasks.parquet from {task text: task_index} (rows in task_index order, as lerobot's
    ``tasks.iloc[task_index]`` needs)."""
    items = sorted(tasks.items(), key=lambda kv: kv[1])
    table = pa.table({"task_index": pa.array([i for _, i in items], pa.int64()),
                      _TASK_INDEX: pa.array([t for t, _ in items], pa.large_string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(_PANDAS_META).encode()})
    atomic_write_bytes(path, _parquet_bytes(table))


def read_tasks(path: Path) -> dict[int, str]:
    """{task_index: task text} of a meta/tasks.parquet (the text is its pandas index, or a "task" column)."""
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        table = pq.read_table(path)
    except pa.ArrowException as e:
        raise DatasetError(path, f"cannot read parquet: {e}") from e
    names = table.column_names
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index_cols = [c for c in meta.get("index_columns", []) if isinstance(c, str) and c in names]
    text = "task" if "task" in names else (index_cols[0] if index_cols else None)
    if "task_index" not in names or text is None:
        raise DatasetError(path, f"needs a task_index column and the task texts (columns: {names})",
                           field="task_index")
    return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(), table.column(text).to_pylist())}


def episode_files(root: Path) -> list[Path]:
    """meta/episodes/chunk-*/file-*.parquet of a dataset, in (chunk, file) order."""
    return sorted((Path(root) / "meta" / "episodes").glob("chunk-*/file-*.parquet"), key=file_index)


def read_episodes(root: Path, stats: bool = False) -> list[dict]:
    """The episode rows of meta/episodes (sorted by episode_index), null values left out; ``stats`` keeps the
    stats/<feature>/<stat> columns (the reader skips them)."""
    rows = []
    for path in episode_files(root):
        try:
            names = pq.read_schema(path).names
            cols = names if stats else [c for c in names if not c.startswith("stats/")]
            table = pq.read_table(path, columns=cols)
        except pa.ArrowException as e:
            raise DatasetError(path, f"cannot read parquet: {e}") from e
        if "episode_index" not in table.column_names:
            raise DatasetError(path, "column missing", field="episode_index")
        rows.extend({k: v for k, v in r.items() if v is not None} for r in table.to_pylist())
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def public_row(row: dict) -> dict:
    """An episode row without the layout's columns: {"episode_index", "tasks", "length", ...extras} (the
    v2.1 episodes.jsonl row)."""
    return {k: v for k, v in row.items() if not k.startswith(LAYOUT_PREFIXES) and k not in LAYOUT_KEYS}


def _column(values: list) -> pa.Array:
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError):  # mixed types: JSON text
        return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())


def write_episodes(path: Path, rows: list[dict]) -> None:
    """Atomically write episode rows (dicts; keys missing from some rows become nulls) to one parquet file."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    table = pa.table({k: _column([r.get(k) for r in rows]) for k in keys})
    atomic_write_bytes(path, _parquet_bytes(table))


def flatten_stats(ep_stats: dict) -> dict:
    """{feature: {stat: list}} -> {"stats/<feature>/<stat>": list} (lerobot's episode-row stats columns)."""
    return {f"stats/{k}/{s}": v for k, d in ep_stats.items() for s, v in d.items()}


def unflatten_stats(row: dict) -> dict:
    """The {feature: {stat: list}} stats of an episode row (inverse of :func:`flatten_stats`)."""
    out: dict = {}
    for k, v in row.items():
        if k.startswith("stats/"):
            feature, _, stat = k[len("stats/"):].rpartition("/")
            out.setdefault(feature, {})[stat] = v
    return out
