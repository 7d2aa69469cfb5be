"""``python -m dem_jax.bench latency ...``: :mod:`dem_jax.bench.latency`'s command line."""
import sys

from dem_jax.bench.latency import main, parse_args  # noqa: F401  (parse_args: the docs-command test reads it)

if __name__ == "__main__":
    sys.exit(main())
