"""Orbax checkpoints of a training run: split items so inference restores params only.

Layout: ``<workdir>/checkpoints/<step>/`` with items

* ``params``      - the full parameter pytree (StandardSave; frozen towers included),
* ``train_state`` - ``{"opt_state", "step" int32 [], "rng" uint32 key data}`` (StandardSave),
* ``loader``      - the data loader's ``state_dict()`` (JSON),
* ``config``      - the resolved config (JSON),
* ``norm_stats``  - normalisation statistics used by the policy (JSON, lists of floats).

Saves are asynchronous (``enable_async_checkpointing``); retention keeps the latest ``keep`` checkpoints plus
the ``keep_best`` best by the logged ``loss`` metric (lower is better).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm

ITEMS = ("params", "train_state", "loader", "config", "norm_stats")


class CheckpointError(RuntimeError):
    """A checkpoint directory is missing, empty or inconsistent with the requested structure."""


def _jsonable(tree: Any) -> Any:
    """numpy / jax leaves -> lists, so stats and loader states round-trip through JSON."""
    return json.loads(json.dumps(tree, default=lambda x: np.asarray(x).tolist()))


class Checkpointer:
    """Thin wrapper over ``ocp.CheckpointManager`` with the item names above.

    Args:
      directory: ``<workdir>/checkpoints`` (created).
      every: save every ``every`` steps (also on the final step; the caller decides via ``should_save``).
      keep: number of latest checkpoints kept.
      keep_best: number of best-by-loss checkpoints additionally kept (0 disables).
      async_save: write in a background thread.
    """

    def __init__(self, directory: str | Path, every: int, keep: int = 3, keep_best: int = 1,
                 async_save: bool = True):
        if every < 1 or keep < 1:
            raise ValueError(f"checkpoint every={every} and keep={keep} must be >= 1")
        self.directory = Path(directory).absolute()
        self.every = int(every)
        policies = [ocm.LatestN(n=keep)]
        if keep_best:
            policies.append(ocm.BestN(get_metric_fn=lambda m: m["loss"], reverse=True, n=keep_best,
                                      keep_checkpoints_without_metrics=False))
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocm.AnyPreservationPolicy(policies),
            enable_async_checkpointing=async_save, create=True)
        self.manager = ocp.CheckpointManager(self.directory, options=options, item_names=ITEMS)

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def should_save(self, step: int, final: bool = False) -> bool:
        return final or step % self.every == 0

    def save(self, step: int, params, opt_state, rng, loader_state: dict, config: dict,
             norm_stats: dict, metrics: dict | None = None) -> None:
        """Start an (async) save of every item at ``step`` (the number of completed train steps)."""
        train_state = {"opt_state": opt_state, "step": np.int32(step),
                       "rng": jax.random.key_data(rng) if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
                       else rng}
        args = ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            train_state=ocp.args.StandardSave(train_state),
            loader=ocp.args.JsonSave(_jsonable(loader_state)),
            config=ocp.args.JsonSave(_jsonable(config)),
            norm_stats=ocp.args.JsonSave(_jsonable(norm_stats)))
        metrics = None if metrics is None else {k: float(v) for k, v in metrics.items()}
        self.manager.save(step, args=args, metrics=metrics, force=True)

    def restore(self, step: int, params_target, opt_state_target, rng_target) -> dict:
        """Restore everything at ``step`` onto the structure/sharding of the given targets.

        Targets are pytrees of arrays or ``jax.ShapeDtypeStruct`` (with ``.sharding``). Returns a dict with
        ``params, opt_state, step, rng, loader, config, norm_stats``.
        """
        rng_data = jax.random.key_data(rng_target) if jax.dtypes.issubdtype(
            rng_target.dtype, jax.dtypes.prng_key) else rng_target
        ts_target = {"opt_state": opt_state_target, "step": np.int32(0), "rng": rng_data}
        out = self.manager.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(_abstract(params_target)),
            train_state=ocp.args.StandardRestore(_abstract(ts_target)),
            loader=ocp.args.JsonRestore(), config=ocp.args.JsonRestore(),
            norm_stats=ocp.args.JsonRestore()))
        ts = out["train_state"]
        rng = ts["rng"]
        if jax.dtypes.issubdtype(rng_target.dtype, jax.dtypes.prng_key):
            rng = jax.random.wrap_key_data(rng, impl=jax.random.key_impl(rng_target))
        return {"params": out["params"], "opt_state": ts["opt_state"], "step": int(ts["step"]), "rng": rng,
                "loader": out["loader"], "config": out["config"], "norm_stats": out["norm_stats"]}

    def wait(self) -> None:
        """Block until pending async saves are on disk."""
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _abstract(tree):
    def leaf(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            return x
        x = np.asarray(x) if not isinstance(x, jax.Array) else x
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None))
    return jax.tree.map(leaf, tree)


def clear(directory: str | Path) -> None:
    """Delete a checkpoint directory (``--overwrite``)."""
    directory = Path(directory)
    if directory.exists():
        shutil.rmtree(directory)


def restore_params(path: str | Path, step: int | None = None, target=None) -> tuple[Any, dict, dict]:
    """Inference restore: ``(params, norm_stats, config)`` from ``<workdir>`` or ``<workdir>/checkpoints``.

    The optimizer state is never read. ``step`` defaults to the latest; ``target`` (optional abstract or
    concrete params tree) fixes dtypes/shardings, else arrays are restored as saved on the default device.
    Raises :class:`CheckpointError` for a missing directory, one without checkpoints, or a ``step`` not saved.
    """
    path = Path(path).absolute()
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint directory at {path}")
    mngr = ocp.CheckpointManager(path, item_names=ITEMS,
                                 options=ocp.CheckpointManagerOptions(read_only=True))
    try:
        saved = sorted(mngr.all_steps())
        if not saved:
            raise CheckpointError(f"no checkpoints in {path}")
        if step is not None and step not in saved:
            raise CheckpointError(f"no checkpoint of step {step} in {path}; saved steps: {saved}")
        params_arg = ocp.args.StandardRestore(_abstract(target)) if target is not None else ocp.args.StandardRestore()
        out = mngr.restore(saved[-1] if step is None else step, args=ocp.args.Composite(
            params=params_arg, norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore()))
    finally:
        mngr.close()
    return out["params"], out["norm_stats"], out["config"]
