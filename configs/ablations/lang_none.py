"""Ablation row: language none (one zero token).

Run: python train.py --config ablations/lang_none.py --workdir runs/lang_none
CPU-sized: python train.py --config ablations/lang_none.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.language = 'none'         # no instruction information
    return c
