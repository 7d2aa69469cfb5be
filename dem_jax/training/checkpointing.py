"""Orbax checkpoints of a training run: split items so inference restores params only.

Layout: ``<workdir>/checkpoints/<step>/`` with items

* ``params``      - the full parameter pytree (StandardSave; frozen towers included),
* ``train_state`` - ``{"opt_state", "step" int32 [], "rng" uint32 key data}`` (StandardSave),
* ``loader``      - the data loader's ``state_dict()`` (JSON),
* ``config``      - the resolved config (JSON),
* ``norm_stats``  - normalisation statistics used by the policy (JSON, lists of floats).

Saves are asynchronous (``enable_async_checkpointing``); retention keeps the latest ``keep`` checkpoints plus
the ``keep_best`` best by the logged ``loss`` metric (lower is better; stored by orbax in ``<step>/metrics``, so the
ranking survives a resume).
"""
from __future__ import annotations

import json
import logging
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


def params_digest(params, norm_stats: dict | None = None) -> str:
    """sha256 (hex) of every param leaf (path, dtype, shape, bytes; host copies) and of the normalisation statistics
    (without a digest they may carry): saved with each checkpoint, verified when it is read."""
    import hashlib
    h = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(jax.device_get(params))[0],
                             key=lambda kv: jax.tree_util.keystr(kv[0])):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype}|{a.shape}|".encode())
        h.update(a.tobytes())
    if norm_stats is not None:
        stats = {k: v for k, v in norm_stats.items() if k not in (DIGEST, STATE_DIGEST)}
        h.update(json.dumps(stats, sort_keys=True, default=lambda x: np.asarray(x).tolist()).encode())
    return h.hexdigest()


DIGEST = "params_sha256"  # the key of the digest in the norm_stats item
STATE_DIGEST = "train_state_sha256"  # ... and of the train state's (optimizer state, step, rng): a resume reads it


def check_norm_stats(norm_stats: dict, where: str) -> None:
    """Refuse statistics with a non-finite mean or std (a checkpoint of them gives NaN actions)."""
    for name, st in norm_stats.items():
        if isinstance(st, dict) and {"mean", "std"} <= set(st):
            for k in ("mean", "std"):
                if not np.all(np.isfinite(np.asarray(st[k], np.float64))):
                    raise CheckpointError(f"{where}: normalisation statistics {name}.{k} are not finite")


def verify(params, norm_stats: dict, where: str) -> None:
    """Raise :class:`CheckpointError` when the params / stats read back differ from the digest saved with them
    (a checkpoint written before digests existed has none: nothing to verify)."""
    check_norm_stats(norm_stats, where)
    want = norm_stats.get(DIGEST)
    if want is not None and params_digest(params, norm_stats) != want:
        raise CheckpointError(f"{where}: params or normalisation statistics differ from the digest saved with "
                              "them (the files are damaged)")


BEST_MODE = "min"  # keep_best ranks checkpoints by the mean training loss since the previous save: lower is better


def _loss(metrics: dict) -> float:
    """The ranking metric of ``keep_best``: the mean training loss (unitless, as logged) saved with a step."""
    return float(metrics["loss"])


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
        best = {}
        if keep_best:
            # best_fn makes orbax write each step's metrics (``<step>/metrics``) and read them back when it is
            # reopened; without it a resumed run knows no metric and BestN deletes the best checkpoint
            best = {"best_fn": _loss, "best_mode": BEST_MODE}
            policies.append(ocm.BestN(get_metric_fn=_loss, reverse=BEST_MODE == "min", n=keep_best,
                                      keep_checkpoints_without_metrics=False))
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocm.AnyPreservationPolicy(policies), **best,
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
        """Start an (async) save of every item at ``step`` (the number of completed train steps); ``norm_stats``
        get the digest of the params and themselves (:func:`params_digest`); non-finite statistics are refused."""
        check_norm_stats(norm_stats, f"checkpoint {step}")
        train_state = {"opt_state": opt_state, "step": np.int32(step),
                       "rng": jax.random.key_data(rng) if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
                       else rng}
        norm_stats = _jsonable(norm_stats)
        norm_stats = {**norm_stats, DIGEST: params_digest(params, norm_stats), STATE_DIGEST: params_digest(train_state)}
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
        where = f"checkpoint {self.directory / str(step)}"
        verify(out["params"], out["norm_stats"], where)
        ts = out["train_state"]
        want = out["norm_stats"].get(STATE_DIGEST)
        if want is not None and params_digest(ts) != want:
            raise CheckpointError(f"{where}: the optimizer state differs from the digest saved with it (the files "
                                  "are damaged)")
        rng = ts["rng"]
        if jax.dtypes.issubdtype(rng_target.dtype, jax.dtypes.prng_key):
            rng = jax.random.wrap_key_data(rng, impl=jax.random.key_impl(rng_target))
        return {"params": out["params"], "opt_state": ts["opt_state"], "step": int(ts["step"]), "rng": rng,
                "loader": out["loader"], "config": out["config"], "norm_stats": out["norm_stats"]}

    def check_architecture(self, step: int, params_target) -> None:
        """One-line :class:`CheckpointError` when checkpoint ``step`` holds params of other names or shapes than
        ``params_target`` (a resume with another architecture), naming both shapes."""
        saved = saved_shapes(self.directory / str(step) / "params")
        if saved is None:
            return
        want = {tuple(str(getattr(k, "key", k)) for k in path): list(np.shape(leaf))
                for path, leaf in jax.tree_util.tree_flatten_with_path(params_target)[0]}
        diff = [f"{'/'.join(k)} saved {saved.get(k, 'absent')}, this config {want.get(k, 'absent')}"
                for k in sorted(set(saved) | set(want)) if saved.get(k) != want.get(k)]
        if diff:
            more = f" (and {len(diff) - 1} more)" if len(diff) > 1 else ""
            raise CheckpointError(f"checkpoint {self.directory / str(step)} was saved for another architecture: "
                                  f"{diff[0]}{more}; train in another workdir or pass --overwrite")

    def restore_latest_readable(self, params_target, opt_state_target, rng_target, warn=print) -> dict | None:
        """:meth:`restore` of the newest checkpoint that reads back whole (digest verified), trying older ones after
        a damaged one with a one-line ``warn`` naming it; None when there is none. Raises :class:`CheckpointError`
        when every one is damaged."""
        steps = sorted(self.all_steps(), reverse=True)
        errors = []
        for step in steps:
            self.check_architecture(step, params_target)
            try:
                return self.restore(step, params_target, opt_state_target, rng_target)
            except Exception as e:  # noqa: BLE001 - TensorStore / JSON / digest errors all mean "damaged"
                errors.append(step)
                aside = self.directory / f"{step}.damaged"
                shutil.rmtree(aside, ignore_errors=True)
                (self.directory / str(step)).rename(aside)  # out of orbax's way: a later save of this step works
                self.manager.reload()
                warn(f"[train] warning: checkpoint {step} is damaged ({_short(e)}); moved to {aside.name}, "
                     "resuming from an older one")
        if errors:
            raise CheckpointError(f"every checkpoint in {self.directory} is damaged (steps {errors}, moved to "
                                  "<step>.damaged); a re-run starts from scratch")
        return None

    def wait(self) -> None:
        """Block until pending async saves are on disk."""
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def saved_shapes(params_dir: Path) -> dict[tuple, list] | None:
    """``{key path: shape}`` of the params a checkpoint holds (orbax's ``_METADATA``), or None if unreadable."""
    try:
        meta = json.loads((Path(params_dir) / "_METADATA").read_text())["tree_metadata"]
        return {tuple(str(k["key"]) for k in v["key_metadata"]): list(v["value_metadata"]["write_shape"])
                for v in meta.values()}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _short(e: BaseException, limit: int = 160) -> str:
    """The first line of an exception, shortened (TensorStore errors run to many lines)."""
    text = f"{type(e).__name__}: {e}".strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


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


def restore_config(path: str | Path, step: int | None = None) -> dict:
    """The config tree a checkpoint was saved with (``<workdir>`` or ``<workdir>/checkpoints``; latest step unless
    ``step``), without reading any array."""
    path = _checkpoints_dir(path)
    saved = _saved_steps(path)
    s = saved[-1] if step is None else step
    if s not in saved:
        raise CheckpointError(f"no checkpoint of step {step} in {path}; saved steps: {saved}")
    f = path / str(s) / "config" / "metadata"
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path / str(s)}: config unreadable ({type(e).__name__}: {e})") from e


def _checkpoints_dir(path) -> Path:
    path = Path(path).absolute()
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if not path.is_dir():
        raise CheckpointError(f"no checkpoint directory at {path}")
    return path


def _saved_steps(path: Path) -> list[int]:
    steps = sorted(int(p.name) for p in path.iterdir() if p.is_dir() and p.name.isdigit())
    if not steps:
        raise CheckpointError(f"no checkpoints in {path}")
    return steps


def restore_params(path: str | Path, step: int | None = None, target=None) -> tuple[Any, dict, dict]:
    """Inference restore: ``(params, norm_stats, config)`` from ``<workdir>`` or ``<workdir>/checkpoints``.

    The optimizer state is never read. ``step`` defaults to the newest checkpoint that reads back whole (a damaged
    newest one gets a one-line warning on stderr and the next older one is read); ``target`` (optional abstract or
    concrete params tree) fixes dtypes/shardings, else arrays are restored as saved on the default device. The
    params and statistics are verified against the digest saved with them. Raises :class:`CheckpointError` for a
    missing directory, one without checkpoints, a ``step`` not saved, or a damaged checkpoint (all of them, when
    no ``step`` is given).
    """
    import sys
    path = _checkpoints_dir(path)
    saved = _saved_steps(path)
    if step is not None and step not in saved:
        raise CheckpointError(f"no checkpoint of step {step} in {path}; saved steps: {saved}")
    absl_log = logging.getLogger("absl")  # orbax warns "Given directory is read only" on every read-only open
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)
    try:
        mngr = ocp.CheckpointManager(path, item_names=ITEMS, options=ocp.CheckpointManagerOptions(
            read_only=True, save_interval_steps=0, create=False))
    finally:
        absl_log.setLevel(level)
    try:
        for s in ([step] if step is not None else sorted(saved, reverse=True)):
            try:
                params_arg = (ocp.args.StandardRestore(_abstract(target)) if target is not None
                              else ocp.args.StandardRestore())
                out = mngr.restore(s, args=ocp.args.Composite(
                    params=params_arg, norm_stats=ocp.args.JsonRestore(), config=ocp.args.JsonRestore()))
                verify(out["params"], out["norm_stats"], f"checkpoint {path / str(s)}")
                return out["params"], out["norm_stats"], out["config"]
            except Exception as e:  # noqa: BLE001 - TensorStore / JSON / digest errors all mean "damaged"
                if step is not None:
                    raise CheckpointError(f"checkpoint {path / str(s)} is damaged ({_short(e)})") from e
                print(f"[checkpoint] warning: {path / str(s)} is damaged ({_short(e)}); reading an older one",
                      file=sys.stderr)
        raise CheckpointError(f"every checkpoint in {path} is damaged (steps {sorted(saved)})")
    finally:
        mngr.close()
