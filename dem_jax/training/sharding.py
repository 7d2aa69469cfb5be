"""Device mesh and shardings for data-parallel (optionally FSDP) training.

The mesh has axes ``("data", "fsdp")`` of shape ``(n_devices // fsdp, fsdp)``; with ``fsdp_devices=1`` (default)
this is plain data parallelism over ``Mesh(("data",))`` semantics: the batch's leading axis is split over every
device, params and optimizer state are replicated. With ``fsdp_devices > 1`` parameters of at least
``fsdp_min_mb`` MiB are sharded along their largest dimension divisible by the fsdp axis size (openpi's rule).

Multi-host: call :func:`maybe_initialize_distributed` first; it runs ``jax.distributed.initialize()`` when the
process was launched by a cluster launcher (coordinator env vars set) and is a no-op otherwise.
"""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXES = ("data", "fsdp")

_LAUNCHER_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE",
                  "TPU_WORKER_HOSTNAMES")


def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` if a multi-process launch is detected; returns whether it ran."""
    launched = any(os.environ.get(v) for v in _LAUNCHER_VARS)
    if os.environ.get("SLURM_NTASKS") == "1" or os.environ.get("OMPI_COMM_WORLD_SIZE") == "1":
        launched = False
    if launched and jax.process_count() == 1:
        jax.distributed.initialize()
        return True
    return False


def make_mesh(fsdp_devices: int = 1, devices=None) -> Mesh:
    """A ``("data", "fsdp")`` mesh over all (or the given) devices. ``fsdp_devices`` must divide the count."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp_devices < 1 or n % fsdp_devices:
        raise ValueError(f"fsdp_devices={fsdp_devices} must be >= 1 and divide the device count {n}")
    return Mesh(np.asarray(devices).reshape(n // fsdp_devices, fsdp_devices), DATA_AXES)


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device of the mesh."""
    return NamedSharding(mesh, P(DATA_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def param_shardings(shapes, mesh: Mesh, fsdp_min_mb: float = 4.0):
    """Shardings for a pytree of ``jax.ShapeDtypeStruct`` (or arrays): replicated, or FSDP for big leaves."""
    fsdp = mesh.shape["fsdp"]

    def rule(x):
        shape = getattr(x, "shape", ())
        if fsdp == 1 or len(shape) < 2:
            return replicated(mesh)
        nbytes = int(np.prod(shape)) * np.dtype(x.dtype).itemsize
        if nbytes < fsdp_min_mb * 2 ** 20:
            return replicated(mesh)
        for axis in np.argsort(shape)[::-1]:
            if shape[axis] % fsdp == 0:
                spec = [None] * len(shape)
                spec[axis] = "fsdp"
                return NamedSharding(mesh, P(*spec))
        return replicated(mesh)

    return jax.tree.map(rule, shapes)


def check_batch_size(global_batch: int, mesh: Mesh) -> int:
    """Per-process batch size; raises ValueError unless the global batch divides evenly over devices."""
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(f"batch_size={global_batch} is not divisible by the {n} devices of the mesh")
    return global_batch // jax.process_count()


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Host-local numpy batch -> global jax arrays sharded on the data axes (multi-host aware).

    Non-array entries (e.g. instruction strings) are dropped: they never enter the jitted step.
    """
    sharding = data_sharding(mesh)
    out = {}
    for k, v in batch.items():
        if isinstance(v, (np.ndarray, jax.Array)) and np.asarray(v).dtype.kind in "biuf":
            out[k] = jax.make_array_from_process_local_data(sharding, np.asarray(v))
    return out
