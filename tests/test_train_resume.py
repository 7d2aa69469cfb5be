"""Subprocess acceptance tests: exact resume after kill -9, and 4 host devices == 1 device (slow)."""
import json
import os
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from dem_jax.training.checkpointing import restore_params
from dem_jax.training.config_loader import REPO_ROOT

SCRIPT = textwrap.dedent("""
    import json, os, signal, sys, time
    sys.path.insert(0, {root!r})
    import dem_jax
    import jax
    from dem_jax.training import load_config, synthetic_data, train
    mode, wd, overrides = sys.argv[1], sys.argv[2], sys.argv[3:]
    cfg = load_config("dem.py:test", overrides)
    if mode == "kill":  # SIGKILL itself mid-run, after the step-10 checkpoint is on disk, before step 14
        orig = synthetic_data.SyntheticSource.__next__
        def nxt(self):
            if self.position == 13:
                while not os.path.isdir(os.path.join(wd, "checkpoints", "10")):
                    time.sleep(0.05)
                os.kill(os.getpid(), signal.SIGKILL)
            return orig(self)
        synthetic_data.SyntheticSource.__next__ = nxt
    s = train(cfg, wd, overwrite=mode != "resume")
    print("RESULT", json.dumps({{"devices": jax.device_count(), "losses": s["losses"]}}))
""")


def _run(tmp_path, mode, wd, *overrides, env=None):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT.format(root=str(REPO_ROOT)))
    r = subprocess.run([sys.executable, str(script), mode, str(wd), *overrides], capture_output=True, text=True,
                       env={**os.environ, **(env or {})}, timeout=900)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    return r, (json.loads(line[7:]) if line else None)


@pytest.mark.slow
def test_kill9_then_resume_is_exact(tmp_path):
    ov = ("total_steps=20", "checkpoint.every=10", "checkpoint.async_save=True")
    r, straight = _run(tmp_path, "straight", tmp_path / "a", *ov)
    assert straight is not None, r.stderr[-3000:]
    r, _ = _run(tmp_path, "kill", tmp_path / "b", *ov)
    assert r.returncode == -signal.SIGKILL, r.stderr[-3000:]
    assert sorted(int(p.name) for p in (tmp_path / "b" / "checkpoints").iterdir() if p.name.isdigit()) == [10]
    r, resumed = _run(tmp_path, "resume", tmp_path / "b", *ov)
    assert resumed is not None, r.stderr[-3000:]
    assert sorted(map(int, resumed["losses"])) == list(range(11, 21))
    diffs = [abs(resumed["losses"][str(s)] - straight["losses"][str(s)]) for s in range(11, 21)]
    assert max(diffs) <= 1e-6, diffs
    pa, _, _ = restore_params(tmp_path / "a")
    pb, _, _ = restore_params(tmp_path / "b")
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
def test_four_devices_match_one_device(tmp_path):
    ov = ("total_steps=10", "batch_size=8", "checkpoint.every=10")
    flags = os.environ.get("XLA_FLAGS", "")
    r1, one = _run(tmp_path, "straight", tmp_path / "one", *ov,
                   env={"XLA_FLAGS": flags.replace("--xla_force_host_platform_device_count=4", "")})
    r4, four = _run(tmp_path, "straight", tmp_path / "four", *ov,
                    env={"XLA_FLAGS": flags + " --xla_force_host_platform_device_count=4"})
    assert one is not None and four is not None, (r1.stderr[-2000:], r4.stderr[-2000:])
    assert one["devices"] == 1 and four["devices"] == 4
    diffs = [abs(one["losses"][str(s)] - four["losses"][str(s)]) for s in range(1, 11)]
    assert max(diffs) <= 1e-5, diffs
