"""notebooks/quickstart.ipynb executes top to bottom on CPU (nbclient) on its fast path (``QUICKSTART_FAST=1``): the
same calls as the full run (demonstrations recorded by the experts, ``trainer.train`` of ``dem.py:tiny``, the
checkpoint restored as a policy, closed-loop evaluation with videos) on a smoke budget. In the default suite; the
wall time is printed (not asserted)."""
import os
import re
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from dem_jax.data import LeRobotDataset

ROOT = Path(__file__).resolve().parents[1]


def _run(nb, tmp_path, env):
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    old = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        client.execute()
    finally:
        os.environ.clear()
        os.environ.update(old)


def test_quickstart_notebook_fast_path_executes(tmp_path, capsys):
    nb = nbformat.read(ROOT / "notebooks" / "quickstart.ipynb", as_version=4)
    params = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1 and "FAST = False" in params[0].source   # the committed default is the full run
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", QUICKSTART_FAST="1")
    env.pop("QUICKSTART_CHECKPOINT", None)
    env.pop("MPLBACKEND", None)  # the kernel's inline backend turns figures into image outputs
    t0 = time.perf_counter()
    _run(nb, tmp_path, env)
    wall = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n[quickstart notebook, fast path] {wall:.0f} s wall")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "\n".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "fast path: TurnOnSinkFaucet, 2 episodes" in text
    m = re.search(r"expert: (\d+)/(\d+) success", text)
    assert m and m.group(1) == m.group(2) == "2", text  # the scripted expert turns the faucet on in both kitchens
    assert "trained steps 0 -> 20" in text
    assert re.search(r"quickstart_fast: \d+/2 success on TurnOnSinkFaucet", text)
    assert "| Policy |" in text and "| expert |" in text and "| quickstart_fast |" in text
    run = tmp_path / "runs" / "quickstart_fast"
    assert sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == ["10", "20"]
    data = tmp_path / "data" / "quickstart_fast"   # 2 demonstrations of the one task
    assert [p.name for p in data.iterdir()] == ["TurnOnSinkFaucet"]
    assert LeRobotDataset(data / "TurnOnSinkFaucet").num_episodes == 2
    videos = tmp_path / "runs" / "quickstart" / "videos"
    assert [p.stat().st_size > 0 for p in sorted(videos.glob("TurnOnSinkFaucet_ep*.mp4"))] == [True, True]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 4  # camera frames, loss curve, rollout frames, success plot
