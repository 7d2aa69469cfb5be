"""Ablation row: language one-hot task id (one token of dim num_tasks).

Run: python train.py --config ablations/lang_one_hot.py --workdir runs/lang_one_hot
CPU-sized: python train.py --config ablations/lang_one_hot.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.language = 'one_hot'      # task index -> one-hot token
    return c
