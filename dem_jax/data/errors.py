"""Errors raised for bad or missing dataset files."""
from __future__ import annotations

import os


class DatasetError(ValueError):
    """A dataset file is missing or its content disagrees with the dataset metadata.

    The message always names the file and, where one is involved, the field (column / json key):
    ``"<path>: field 'observation.state': NaN at row 3"``.

    Attributes:
        path: the offending file or directory (str).
        field: the column / key involved, or None.
    """

    def __init__(self, path: str | os.PathLike, message: str, field: str | None = None):
        self.path = str(path)
        self.field = field
        where = f"{self.path}: field '{field}': " if field is not None else f"{self.path}: "
        super().__init__(where + message)
