"""Process-level JAX settings that must be applied before `jax` is first imported.

* `--xla_cpu_use_fusion_emitters=false`: without it XLA:CPU makes MJX kinematics cost grow
  exponentially with kinematic-chain depth (see docs/performance.md). Set only when no GPU/TPU
  plugin is installed (or JAX_PLATFORMS=cpu): the CUDA plugin's XLA aborts on unknown CPU flags.
* A CPU thread pool of at least `MIN_CPU_THREADS` threads (``PJRT_NPROC``; a value you set is kept). jaxlib
  0.10's batched LAPACK kernels (Cholesky, which MJX's solver uses; LU) split their batch over XLA:CPU's
  pool and wait for it from inside a pool thread: once every pool thread waits so, the process hangs at
  0 % CPU for good. With one thread per core, 2 such kernels at once are enough on a 2-core machine
  (`envs.bench` hung there); with `MIN_CPU_THREADS` threads it takes that many at once.
* A persistent compilation cache (``$DEM_JAX_CACHE`` or ``~/.cache/dem_jax/xla``) so repeated
  test runs and CLIs do not recompile.
"""
from __future__ import annotations

import os
import sys

_FLAG = "--xla_cpu_use_fusion_emitters=false"
MIN_CPU_THREADS = 8


def _accelerator_plugin_installed() -> bool:
    """True if a GPU/TPU jax plugin is installed (its XLA rejects CPU-only flags at start-up)."""
    import importlib.metadata as md
    for dist in md.distributions():
        name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if name.startswith(("jax-cuda", "jax-rocm", "libtpu")):
            return True
    return False


def configure() -> None:
    """Set XLA_FLAGS / compilation-cache env vars (idempotent).

    Must run before jax initialises its backends; if jax was already imported the flag may not
    take effect and a warning is printed.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    cpu_only = os.environ.get("JAX_PLATFORMS", "").lower() == "cpu" or not _accelerator_plugin_installed()
    if cpu_only and "--xla_cpu_use_fusion_emitters" not in flags:
        if "jax" in sys.modules and not os.environ.get("DEM_JAX_QUIET"):
            print("dem_jax: jax was imported before dem_jax/envs; set XLA_FLAGS="
                  f"{_FLAG} yourself for fast MJX on CPU.", file=sys.stderr)
        os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()
    if cpu_only and not (os.environ.get("PJRT_NPROC") or os.environ.get("NPROC")):
        os.environ["PJRT_NPROC"] = str(max(MIN_CPU_THREADS, os.cpu_count() or 1))
    cache = os.environ.get("DEM_JAX_CACHE", os.path.expanduser("~/.cache/dem_jax/xla"))
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
