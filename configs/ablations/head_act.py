"""Ablation row: head ACT, one pass L1 chunk regression (same token transformer).

Run: python train.py --config ablations/head_act.py --workdir runs/head_act
CPU-sized: python train.py --config ablations/head_act.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.head = 'act'              # deterministic chunk regression
    c.model.num_sample_steps = 1      # one forward pass
    return c
