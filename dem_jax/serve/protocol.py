"""The wire format of ``python -m dem_jax.serve``: openpi's msgpack + numpy encoding, the observation, the metadata.

Encoding (what ``openpi_client.msgpack_numpy`` reads and writes): msgpack maps with ``str`` keys; a numpy array is
the map ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <dtype.str, e.g. "<f4">, b"shape": [..]}`` and a
numpy scalar ``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``. Object, void and complex
dtypes are refused both ways (an object array decoded from raw bytes would be pointers).

:class:`ObservationSpec` turns one decoded observation (see :mod:`dem_jax.serve` for the keys) into a checked
:class:`Observation`, or raises :class:`ObservationError` with a one-line message the client receives.
"""
from __future__ import annotations

import dataclasses
import functools

import msgpack
import numpy as np

SEED_LIMIT = 2 ** 32  # seeds are uint32: jax.random.key(seed) for seed in [0, 2**32)
KEYS = ("images", "state", "prompt", "seed", "noise")
_REFUSED_KINDS = ("O", "V", "c")


class ObservationError(ValueError):
    """An observation the server cannot run (missing key, wrong shape / dtype, unknown camera, bad seed)."""


# ---------------------------------------------------------------------------------------------- msgpack + numpy
def _pack_default(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise ValueError(f"cannot send a numpy array of dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _unpack_hook(obj: dict):
    if b"__ndarray__" in obj or b"__npgeneric__" in obj:
        dt = np.dtype(obj[b"dtype"])
        if dt.kind in _REFUSED_KINDS:
            raise ValueError(f"numpy arrays of dtype {dt} are not accepted")
        if b"__npgeneric__" in obj:
            return dt.type(obj[b"data"])
        return np.ndarray(buffer=obj[b"data"], dtype=dt, shape=tuple(obj[b"shape"]))
    return obj


packb = functools.partial(msgpack.packb, default=_pack_default)


def unpackb(data: bytes):
    """msgpack bytes -> the object, numpy arrays restored (read-only views of ``data``); raises ValueError."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook)
    except Exception as e:  # noqa: BLE001 - msgpack's ExtraData / FormatError / TypeError of a short buffer
        raise ValueError(f"{type(e).__name__}: {e}") from None


# ---------------------------------------------------------------------------------------------- observations
@dataclasses.dataclass(frozen=True)
class Observation:
    """One checked request: images uint8 [K, S, S, 3] (the spec's camera order), state float32 [P] raw units,
    the prompt, and exactly one of ``seed`` (int in [0, 2**32)) or ``noise`` float32 [chunk, action_dim]."""
    images: np.ndarray
    state: np.ndarray
    prompt: str
    seed: int | None
    noise: np.ndarray | None


def _shape(x) -> str:
    return f"{x.dtype} {list(x.shape)}" if isinstance(x, np.ndarray) else type(x).__name__


@dataclasses.dataclass(frozen=True)
class ObservationSpec:
    """What a policy reads: camera names (model order), image side S [px], state dim P, chunk H, action dim A."""
    cameras: tuple[str, ...]
    image_size: int
    state_dim: int
    chunk: int
    action_dim: int

    @classmethod
    def of(cls, policy) -> "ObservationSpec":
        """The spec of a :class:`dem_jax.policy.Policy` (its config's ``data`` section)."""
        d = policy.config["data"]
        return cls(camera_names(int(d["num_cameras"])), int(d["image_size"]), int(d["state_dim"]),
                   int(policy.model.chunk), int(policy.model.action_dim))

    def describe(self) -> dict:
        """The observation keys as text (sent in the metadata)."""
        s = self.image_size
        return {"images": {c: f"uint8 [{s}, {s}, 3]" for c in self.cameras},
                "state": f"float32 [{self.state_dim}] raw units", "prompt": "str",
                "seed": "optional int in [0, 2**32) (default: this connection's request index)",
                "noise": f"optional float32 [{self.chunk}, {self.action_dim}] (instead of seed)"}

    def parse(self, obs, default_seed: int) -> Observation:
        """A decoded observation -> :class:`Observation`; :class:`ObservationError` names the first problem."""
        if not isinstance(obs, dict):
            raise ObservationError(f"the observation must be a dict with keys {list(KEYS[:3])}, got {_shape(obs)}")
        unknown = sorted(str(k) for k in obs if k not in KEYS)
        if unknown:
            raise ObservationError(f"unknown key(s) {unknown}; expected {list(KEYS)}")
        missing = [k for k in KEYS[:3] if k not in obs]
        if missing:
            raise ObservationError(f"missing key(s) {missing}; expected {list(KEYS[:3])} (+ optional seed, noise)")
        prompt = obs["prompt"]
        if not isinstance(prompt, str) or not prompt.strip():
            raise ObservationError(f"prompt must be a non-empty str, got {prompt!r:.60}")
        seed, noise = self._noise(obs, default_seed)
        return Observation(self._images(obs["images"]), self._state(obs["state"]), prompt, seed, noise)

    def _images(self, images) -> np.ndarray:
        if not isinstance(images, dict):
            raise ObservationError(f"images must be a dict {{camera: uint8 [H, W, 3]}} with cameras "
                                   f"{list(self.cameras)}, got {_shape(images)}")
        unknown = sorted(str(k) for k in images if k not in self.cameras)
        if unknown:
            raise ObservationError(f"unknown camera(s) {unknown}; this policy reads {list(self.cameras)}")
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ObservationError(f"missing camera(s) {missing}; this policy reads {list(self.cameras)}")
        s = self.image_size
        for c in self.cameras:
            x = images[c]
            if not isinstance(x, np.ndarray) or x.dtype != np.uint8 or x.shape != (s, s, 3):
                raise ObservationError(f"images[{c!r}] must be uint8 [{s}, {s}, 3] (the checkpoint's "
                                       f"data.image_size), got {_shape(x)}")
        return np.stack([images[c] for c in self.cameras])

    def _state(self, state) -> np.ndarray:
        p = self.state_dim
        if not isinstance(state, np.ndarray) or state.dtype.kind not in "fiu" or state.shape != (p,):
            raise ObservationError(f"state must be a float32 array [{p}], got {_shape(state)}")
        state = state.astype(np.float32)
        if not np.isfinite(state).all():
            raise ObservationError("state holds non-finite values (NaN / inf)")
        return state

    def _noise(self, obs: dict, default_seed: int) -> tuple[int | None, np.ndarray | None]:
        if "noise" in obs and "seed" in obs:
            raise ObservationError("pass seed or noise, not both")
        if "noise" in obs:
            z, shape = obs["noise"], (self.chunk, self.action_dim)
            if not isinstance(z, np.ndarray) or z.dtype.kind != "f" or z.shape != shape:
                raise ObservationError(f"noise must be a float32 array {list(shape)}, got {_shape(z)}")
            z = z.astype(np.float32)
            if not np.isfinite(z).all():
                raise ObservationError("noise holds non-finite values (NaN / inf)")
            return None, z
        seed = obs.get("seed", default_seed)
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
            raise ObservationError(f"seed must be an int in [0, 2**32), got {_shape(seed)}")
        if not 0 <= int(seed) < SEED_LIMIT:
            raise ObservationError(f"seed must be in [0, 2**32), got {int(seed)}")
        return int(seed), None


def camera_names(num_cameras: int) -> tuple[str, ...]:
    """Observation names of the model's cameras, in model order: the kitchen datasets' cameras (index 0 the scene
    camera ``robot0_agentview_left``, 1 the wrist camera ``robot0_eye_in_hand``), then ``camera_<i>``."""
    from dem_jax.data import DEFAULT_CAMERAS
    return tuple(DEFAULT_CAMERAS[i] if i < len(DEFAULT_CAMERAS) else f"camera_{i}" for i in range(num_cameras))
