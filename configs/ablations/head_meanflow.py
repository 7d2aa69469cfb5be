"""Ablation row: head MeanFlow, one network evaluation (the DEM default).

Run: python train.py --config ablations/head_meanflow.py --workdir runs/head_meanflow
CPU-sized: python train.py --config ablations/head_meanflow.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.head = 'meanflow'         # average-velocity objective + dispersive regulariser
    c.model.num_sample_steps = 1      # one-step sampling
    return c
