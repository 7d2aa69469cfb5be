"""Ablation row: head Diffusion Policy, DDPM training, 16 DDIM denoising steps (same token transformer).

Run: python train.py --config ablations/head_diffusion.py --workdir runs/head_diffusion
CPU-sized: python train.py --config ablations/head_diffusion.py:tiny
"""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location("_ablation_base", Path(__file__).with_name("_base.py"))
_base = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_base)


def get_config(arg=None):
    c = _base.dem_config(arg)
    c.model.head = 'diffusion'        # epsilon prediction, squaredcos_cap_v2 schedule
    c.model.diffusion_train_timesteps = 100  # DDPM training timesteps K
    c.model.num_sample_steps = 16     # DDIM denoising steps at inference
    return c
