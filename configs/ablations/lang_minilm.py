"""Ablation row: language BERT-family MiniLM-L6 (embedded weights, 384-d), frozen.

Run: python train.py --config ablations/lang_minilm.py --workdir runs/lang_minilm
CPU-sized: python train.py --config ablations/lang_minilm.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.language = 'minilm'       # embedded all-MiniLM-L6-v2
    c.model.freeze_language = True    # tokens precomputed once per instruction
    return c
