"""Ablation row: vision ConvNeXt-B fine-tuned (the DEM default).

Run: python train.py --config ablations/vision_convnext_b_finetuned.py --workdir runs/vision_convnext_b_finetuned
CPU-sized: python train.py --config ablations/vision_convnext_b_finetuned.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.freeze_vision = False     # fine-tuned at optim.vision_lr
    return c
