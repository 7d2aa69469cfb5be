"""Ablation row: vision DINOv3 ViT-B/16 (256 patch tokens, 768-d), fine-tuned.

Run: python train.py --config ablations/vision_vit_b16.py --workdir runs/vision_vit_b16
CPU-sized: python train.py --config ablations/vision_vit_b16.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    if arg != 'tiny' and arg != 'test':
        c.model.vision = 'dinov3_vit_base'   # ViT-B/16 patch tokens
    else:
        c.model.vision = 'vit_test'          # tiny random ViT for CPU runs
    c.optim.no_update_patterns = ()     # every ViT param receives a gradient
    return c
