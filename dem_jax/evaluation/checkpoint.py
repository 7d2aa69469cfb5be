"""A :class:`PolicyFn` from a training run, a config or a dem-v1 file: always a :class:`dem_jax.policy.Policy`.

``load_policy(workdir, step=None) -> PolicyFn`` is ``Policy.from_checkpoint`` wrapped for the rollout
(``policies.from_policy``): the same networks (:class:`dem_jax.model.DEMModel`), weights and jitted call as
``Policy.act``. ``random_init_policy("dem.py:synthetic", overrides)`` does the same for a config with fresh random
weights (``evaluate.py --random-init``: to time an architecture in the closed loop before any training).
"""
from __future__ import annotations

from pathlib import Path

from dem_jax.evaluation.policies import PolicyFn, from_policy


def load_policy(path: str | Path, step: int | None = None, name: str | None = None,
                compute_dtype: str | None = None) -> PolicyFn:
    """PolicyFn of ``<workdir>`` or ``<workdir>/checkpoints`` (latest step unless ``step``); params only.
    ``compute_dtype``: "bfloat16" | "float32" (default: the config's ``model.vision_dtype``)."""
    from dem_jax.policy import InferenceOptions, Policy
    policy = Policy.from_checkpoint(path, step, options=InferenceOptions.of_dtype(compute_dtype))
    return from_policy(policy, name=name or Path(path).name)


def random_init_policy(config_spec: str, overrides=(), seed: int = 0, name: str | None = None,
                       compute_dtype: str | None = None):
    """(PolicyFn, Policy) of training config ``config_spec`` (``"dem.py:synthetic"``) + ``key=value``
    ``overrides`` with random weights and unit normalisation (state 16-D std 1, action 12-D std 0.3). Its actions
    are those of an untrained network: use it for timing."""
    import jax
    from dem_jax.policy import InferenceOptions, Policy
    from dem_jax.training.config_loader import load_config
    config = load_config(config_spec, list(overrides))
    d = config.data
    stats = {"state": {"mean": [0.0] * int(d.state_dim), "std": [1.0] * int(d.state_dim)},
             "action": {"mean": [0.0] * int(d.action_dim), "std": [0.3] * int(d.action_dim)}}
    policy = Policy.create(config, jax.random.PRNGKey(seed), norm_stats=stats,
                           options=InferenceOptions.of_dtype(compute_dtype), instructions=["open the drawer"])
    return from_policy(policy, name=name or f"{config_spec} (random init)"), policy


def training_data_kitchen(path: str | Path) -> dict | None:
    """The kitchen provenance the trainer wrote next to a checkpoint (``<workdir>/data_kitchen.json``, see
    ``dem_jax.training.data.kitchen_provenance``; ``path`` is the workdir or its ``checkpoints``), or None (none
    written, or unreadable: a note on stderr; the evaluation goes on)."""
    import json
    import sys
    p = Path(path)
    for d in (p, p.parent) if p.name == "checkpoints" else (p,):
        f = d / "data_kitchen.json"
        if f.is_file():
            try:
                prov = json.loads(f.read_text())
                if isinstance(prov, dict) and isinstance(prov.get("datasets"), dict):
                    return prov
                why = "not a {'kitchen', 'datasets'} record"
            except (OSError, ValueError) as e:
                why = f"{type(e).__name__}: {e}"
            print(f"[eval] note: {f} is unreadable ({why}); the training data's kitchen is not checked",
                  file=sys.stderr)
            return None
    return None


def kitchen_warning(prov: dict | None, kitchen: str) -> str | None:
    """A warning when a checkpoint's training datasets were recorded on another kitchen model than ``kitchen``
    (the one the evaluation runs), else None."""
    from dem_jax.training.data import named_datasets, stale_datasets
    stale = stale_datasets(prov or {}, kitchen)
    if not stale:
        return None
    return (f"the policy was trained on {len(stale)} dataset(s) recorded on another kitchen model than this "
            f"evaluation's ({kitchen}): {named_datasets(prov, stale)}; its success here is measured on scenes it "
            "was not trained on")
