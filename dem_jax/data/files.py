"""Dataset metadata files: atomic writes, JSON and JSON-lines reading, crash-safe JSON-lines appends."""
from __future__ import annotations

import json
import os
from pathlib import Path

from dem_jax.data.errors import DatasetError


def read_json(path: Path) -> dict:
    """Read a JSON file, raising DatasetError if missing or malformed."""
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(path, f"invalid JSON: {e}") from e


def read_jsonl(path: Path, required: tuple[str, ...] = ()) -> list[dict]:
    """Read a JSON-lines file; every line must be an object holding the ``required`` keys."""
    if not path.is_file():
        raise DatasetError(path, "file is missing")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise DatasetError(path, f"line {n}: invalid JSON: {e}") from e
        for key in required:
            if key not in row:
                raise DatasetError(path, f"line {n}: key missing", field=key)
        rows.append(row)
    return rows


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file + fsync + rename (never half-written)."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file + fsync + rename (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def append_line(path: Path, row: dict) -> None:
    """Append ``row`` as one JSON line and fsync (the line is the commit point of what it records)."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def repair_jsonl(path: Path) -> list[dict]:
    """Rows of a JSON-lines file (created empty if absent), truncating a torn (crash-interrupted) last line."""
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
        return []
    text = path.read_text()
    rows, good = [], 0
    lines = text.split("\n")
    for n, line in enumerate(lines):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
        good += len(line) + (n < len(lines) - 1)
    if good < len(text):
        with open(path, "r+") as f:
            f.truncate(good)
    elif text and not text.endswith("\n"):   # a whole last line without its newline: end it before appending
        with open(path, "a") as f:
            f.write("\n")
    return rows
