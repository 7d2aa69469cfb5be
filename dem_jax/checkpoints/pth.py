"""Read ``torch.save`` files without PyTorch: ``read_state_dict(path) -> {key: np.ndarray}``, ``load(path)``.

For the weights PyPI packages ship as ``.pth`` (the EfficientNet-Lite0 tower) and for official ``dem-v1`` files
(:func:`dem_jax.checkpoints.torch_io.read_dem`), so that neither needs a PyTorch install. ``load`` returns the
saved object (dicts, lists, tuples, strings, numbers) with every tensor as a numpy array.

Both layouts of ``torch.save`` are read: the zip archive (``data.pkl`` + ``data/<key>`` storages; the default
since torch 1.6) and the legacy stream (magic number, protocol, system info, the pickle,
the storage keys, then each storage as an int64 element count and its bytes). The unpickler is restricted: it
builds only ``collections.OrderedDict`` and ``torch._utils._rebuild_tensor_v2`` of typed storages; anything else
in the file raises :class:`CheckpointError` (nothing in it is executed; ``torch.load(weights_only=True)`` allows
little more).
"""
from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import zipfile

import numpy as np

from dem_jax.checkpoints.hf import CheckpointError

MAGIC, PROTOCOL = 0x1950A86A20F9469CFC6C, 1001  # the legacy stream's header (torch/serialization.py)
STORAGES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
            "BFloat16Storage": None, "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
            "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_}


class _Tensor(collections.namedtuple("_Tensor", "key dtype offset size stride")):
    """A tensor whose storage bytes come later in the file."""


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return lambda storage, offset, size, stride, *_: _Tensor(*storage, offset, tuple(size), tuple(stride))
        if module == "torch" and name in STORAGES:
            if STORAGES[name] is None:
                raise CheckpointError(f"{name} tensors are not supported (convert the file to float32)")
            return np.dtype(STORAGES[name])
        raise CheckpointError(f"refusing {module}.{name}: a torch.save file read without torch holds containers, "
                              "numbers, strings and tensors only")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid[0] == "storage" and isinstance(pid[1], np.dtype)):
            raise CheckpointError(f"unsupported storage record {pid!r}")
        return str(pid[2]), pid[1]


def _materialise(t: _Tensor, storages: dict) -> np.ndarray:
    data = storages[t.key]
    item = data.dtype.itemsize
    return np.lib.stride_tricks.as_strided(data[t.offset:], t.size, [s * item for s in t.stride]).copy()


def _walk(obj, fn):
    """``obj`` with every :class:`_Tensor` in its dicts / lists / tuples replaced by ``fn(tensor)``."""
    if isinstance(obj, _Tensor):
        return fn(obj)
    if isinstance(obj, dict):
        return type(obj)((k, _walk(v, fn)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_walk(v, fn) for v in obj)
    return obj


def _storage_dtypes(obj) -> dict:
    """``{storage key: dtype}`` of the tensors in ``obj`` (views of one storage share its key)."""
    found = []
    _walk(obj, found.append)
    return {t.key: t.dtype for t in found}


def load(path: str | os.PathLike):
    """The object a ``torch.save`` file holds, every tensor a numpy array (see the module docstring)."""
    path = os.fspath(path)
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            pkl = next((n for n in z.namelist() if n.rsplit("/", 1)[-1] == "data.pkl"), None)
            if pkl is None:
                raise CheckpointError(f"{path} is a zip without data.pkl: not a torch.save file")
            obj = _Unpickler(io.BytesIO(z.read(pkl))).load()
            root = pkl[: -len("data.pkl")]
            storages = {k: np.frombuffer(z.read(f"{root}data/{k}"), dt) for k, dt in _storage_dtypes(obj).items()}
    else:
        with open(path, "rb") as f:
            try:
                magic, protocol, info = (_Unpickler(f).load() for _ in range(3))
            except Exception as e:  # noqa: BLE001 - any unreadable header
                raise CheckpointError(f"{path} is not a torch.save file ({type(e).__name__}: {e})") from e
            if magic != MAGIC or protocol != PROTOCOL or not info.get("little_endian", False):
                raise CheckpointError(f"{path} is not a little-endian torch.save file")
            obj = _Unpickler(f).load()
            dtypes = _storage_dtypes(obj)
            storages = {}
            for key in _Unpickler(f).load():
                (n,) = struct.unpack("<q", f.read(8))
                storages[key] = np.frombuffer(f.read(n * dtypes[key].itemsize), dtypes[key])
    return _walk(obj, lambda t: _materialise(t, storages))


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{key: array}`` of a ``torch.save``-d state dict (or of a dict with one under ``"state_dict"``)."""
    obj = load(path)
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
        raise CheckpointError(f"{path} is not a state dict ({{name: tensor}})")
    return {str(k): v for k, v in obj.items()}
