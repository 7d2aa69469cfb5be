"""Benchmarks and profiling, apart from the model: each module is a CLI that prints numbers.

* ``python -m dem_jax.bench latency`` (:mod:`~dem_jax.bench.latency`): the policy-call latency of Table II.
* ``python -m dem_jax.bench.profiling``: a device trace of the policy call, per part.
* ``python -m dem_jax.bench.training``: the train step of any config.
* ``python -m dem_jax.bench.data``: the dataset loader's throughput.
* ``python -m dem_jax.bench.evaluation``: closed-loop evaluation throughput.
The simulator's own benchmark is ``python -m envs.bench``; one-off studies live in ``benchmarks/``.
"""
