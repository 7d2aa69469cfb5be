"""Ablation row: language NeoBERT fine-tuned (runs inside the step, lr optim.vision_lr).

Run: python train.py --config ablations/lang_neobert_finetuned.py --workdir runs/lang_neobert_finetuned
CPU-sized: python train.py --config ablations/lang_neobert_finetuned.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.language = 'neobert'      # chandar-lab/NeoBERT from the local HF cache
    c.model.freeze_language = False   # trained: ids [T, 32] precomputed, encoder applied in the step
    return c
