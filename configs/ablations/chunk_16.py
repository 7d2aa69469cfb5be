"""Ablation row: chunk length H=16, replanning every 8 step(s).

Run: python train.py --config ablations/chunk_16.py --workdir runs/chunk_16
CPU-sized: python train.py --config ablations/chunk_16.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    _base.set_chunk(c, 16)             # data.chunk=16, model.replan_every=8
    return c
