"""Ablation row: head flow matching, 10 Euler steps (same token transformer).

Run: python train.py --config ablations/head_flow_matching.py --workdir runs/head_flow_matching
CPU-sized: python train.py --config ablations/head_flow_matching.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.head = 'flow_matching'    # instantaneous velocity at r = t
    c.model.num_sample_steps = 10     # Euler steps at inference
    return c
