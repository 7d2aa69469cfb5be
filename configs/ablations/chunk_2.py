"""Ablation row: chunk length H=2, replanning every 1 step(s).

Run: python train.py --config ablations/chunk_2.py --workdir runs/chunk_2
CPU-sized: python train.py --config ablations/chunk_2.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    _base.set_chunk(c, 2)             # data.chunk=2, model.replan_every=1
    return c
