"""Shared helper of the ablation configs: load ``configs/dem.py`` (with its variant arg) and apply one row."""
import importlib.util
from pathlib import Path


def dem_config(arg=None):
    """``configs/dem.py``'s ``get_config(arg)`` (e.g. ``arg="tiny"`` for a CPU-sized version of the row)."""
    path = Path(__file__).resolve().parents[1] / "dem.py"
    spec = importlib.util.spec_from_file_location("dem_config_base", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(arg)


def set_chunk(c, chunk: int):
    """Chunk length H with replanning every H/2 steps (every step for H = 1)."""
    c.data.chunk = chunk
    c.model.replan_every = max(1, chunk // 2)
    return c
