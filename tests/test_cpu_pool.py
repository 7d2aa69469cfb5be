"""envs.runtime sizes XLA:CPU's thread pool so that batched LAPACK kernels running at once cannot hang.

jaxlib 0.10's LAPACK kernels (batched Cholesky, as in MJX's solver; LU) split their batch over the pool and wait
for it from inside one of its threads. With a pool of one thread per core (2 here), four such kernels in one
program hang the process at 0 % CPU for good (the script below hung in 8 of 9 runs with ``PJRT_NPROC=2``; it
finishes in ~4 s with the pool dem_jax sets).
"""
import os
import subprocess
import sys

from envs import runtime

SCRIPT = """
import envs.runtime as runtime
runtime.configure()
import os, jax, jax.numpy as jnp

@jax.jit
def f(a):  # four independent batched Cholesky factorisations: XLA may run them at once
    return sum(jnp.linalg.cholesky(a + i * jnp.eye(a.shape[-1])).sum() for i in range(4))

a = jax.random.normal(jax.random.PRNGKey(0), (64, 36, 36))
a = a @ jnp.swapaxes(a, -1, -2) + 36 * jnp.eye(36)
for i in range(300):
    f(a + i * 1e-3).block_until_ready()
print("finished with a pool of", os.environ["PJRT_NPROC"])
"""


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "NPROC")}
    return dict(env, JAX_PLATFORMS="cpu", **extra)


def _pool_size(env) -> str:
    code = "import os, envs.runtime as r; r.configure(); print(os.environ['PJRT_NPROC'])"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True).stdout.strip()


def test_pool_size_is_set_unless_given():
    assert int(_pool_size(_env())) == max(runtime.MIN_CPU_THREADS, os.cpu_count() or 1)
    assert _pool_size(_env(PJRT_NPROC="3")) == "3"


def test_batched_lapack_kernels_at_once_do_not_hang():
    try:
        out = subprocess.run([sys.executable, "-c", SCRIPT], env=_env(), capture_output=True, text=True,
                             timeout=120)
    except subprocess.TimeoutExpired as e:
        raise AssertionError("batched Cholesky kernels hung the XLA:CPU thread pool") from e
    assert out.returncode == 0 and "finished" in out.stdout, out.stderr[-2000:]
    print(out.stdout.strip())
