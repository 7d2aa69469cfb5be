"""Ablation row: vision ConvNeXt-B frozen (no gradient, no optimizer state).

Run: python train.py --config ablations/vision_convnext_b_frozen.py --workdir runs/vision_convnext_b_frozen
CPU-sized: python train.py --config ablations/vision_convnext_b_frozen.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.freeze_vision = True      # frozen tower: labels 'frozen' -> set_to_zero, stateless
    return c
