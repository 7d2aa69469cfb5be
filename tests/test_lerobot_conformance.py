"""The real lerobot reads our v3.0 datasets as our loader does, and our loader reads lerobot's
(benchmarks/lerobot_conformance.py). Slow, and skipped where lerobot is not installed; run it with lerobot's venv:

    PYTHONPATH=. /work/lerobot-venv/bin/python -m pytest -m slow tests/test_lerobot_conformance.py
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lerobot", reason="the real lerobot package is not installed here")
SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "lerobot_conformance.py"


@pytest.fixture(scope="module")
def conformance(tmp_path_factory):
    spec = importlib.util.spec_from_file_location("lerobot_conformance", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.offline(str(tmp_path_factory.mktemp("hf")))   # no hub access; lerobot's caches in the test's tmp
    return mod


def _backends(conformance):
    backends, _ = conformance.available_backends(["pyav", "torchcodec"])
    assert "pyav" in backends
    return backends


@pytest.mark.slow
def test_lerobot_reads_our_dataset_as_our_loader_does(tmp_path, conformance):
    source = conformance.write_ours(tmp_path / "ours", episodes=3, length=6, size=32)
    ours = conformance.our_frames(tmp_path / "ours")
    for backend in _backends(conformance):
        theirs, n = conformance.lerobot_frames(tmp_path / "ours", backend)
        res = conformance.compare(ours, theirs, source)
        assert n == res["frames"] == 6 + 7 + 8 and res["tasks_equal"], res
        assert res["observation.state_max_diff"] == 0.0 and res["action_max_diff"] == 0.0, res
        for cam in conformance.CAMERAS:
            assert res[cam]["psnr_db"] >= 35.0, (backend, res[cam])
            assert abs(res[cam]["psnr_ours_vs_written_db"] - res[cam]["psnr_lerobot_vs_written_db"]) < 0.5
        assert conformance.verdict(res, 35.0)
    bad = {e: {**ep, "action": ep["action"] + np.float32(1e-3) * (e == 1)} for e, ep in ours.items()}
    assert not conformance.verdict(conformance.compare(bad, theirs), 35.0)   # the check can fail


@pytest.mark.slow
@pytest.mark.parametrize("vcodec", ["libsvtav1", "h264"])
def test_our_loader_reads_a_dataset_lerobot_wrote(tmp_path, conformance, vcodec):
    source = conformance.write_lerobot(tmp_path / "lr", episodes=2, length=5, size=32, vcodec=vcodec)
    ours = conformance.our_frames(tmp_path / "lr")
    res = conformance.compare(ours, source)
    assert res["observation.state_max_diff"] == 0.0 and res["action_max_diff"] == 0.0 and res["tasks_equal"], res
    assert all(res[cam]["psnr_db"] > 20.0 for cam in conformance.CAMERAS), res   # lerobot encodes at crf 30
    assert conformance.loader_batch(tmp_path / "lr") == {"images": [4, 2, 32, 32, 3], "state": [4, 16],
                                                         "actions": [4, 4, 12]}
    for backend in _backends(conformance):
        theirs, n = conformance.lerobot_frames(tmp_path / "lr", backend)
        res = conformance.compare(ours, theirs)
        assert n == res["frames"] and conformance.verdict(res, 35.0), (backend, res)
