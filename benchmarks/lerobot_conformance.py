"""Conformance with the real lerobot package: our datasets through lerobot's reader, lerobot's through ours.

Run with an interpreter that has lerobot (0.4.x) installed and this repository on PYTHONPATH (our loader needs
numpy, pyarrow and av, which lerobot brings); nothing is downloaded (HF_HUB_OFFLINE):

    PYTHONPATH=. lerobot-venv/bin/python benchmarks/lerobot_conformance.py --dataset data/kitchen/OpenDrawer

(a) ours -> lerobot: each ``--dataset`` DIR (written by our DatasetWriter, e.g. by dem_jax.data.collect), and a
    synthetic dataset written here by DatasetWriter, are loaded by ``lerobot.datasets.lerobot_dataset.LeRobotDataset``
    (local root); every frame's state, action and task and every decoded camera frame are compared with our loader's.
(b) lerobot -> ours: a dataset written with lerobot's own API (``LeRobotDataset.create``, ``add_frame``,
    ``save_episode``, ``finalize``; one per ``--vcodec``) is read by our loader and compared the same way, and one
    DataLoader batch is drawn from it.
States / actions / tasks must be equal (max |diff| 0); frames are decoded by two decoders (ours: PyAV + libswscale;
lerobot's ``--backends``), so they may differ by the YUV -> RGB conversion: reported as max |diff| and PSNR between
the two, and against the frames written where those are known. torchcodec needs FFmpeg 4-7 shared libraries
(LD_LIBRARY_PATH); a backend that does not load is reported and skipped. ``--our-python PY`` reads with our loader
in another interpreter (the project's venv: lerobot 0.4 pins PyAV 15, the project runs a newer one). Prints one
JSON line per check; exit code 1 when a check fails (a state / action / task difference, frames below
``--min-psnr`` dB between the decoders, or a frame count that differs).
"""
from __future__ import annotations

import argparse
import atexit
import json
import os
import shutil
import sys
import tempfile
from importlib.metadata import version
from pathlib import Path

import numpy as np

from envs.argtypes import int_at_least

CAMERAS = ("observation.images.robot0_agentview_left", "observation.images.robot0_eye_in_hand")


def offline(tmp: str) -> None:
    """Before lerobot (and Hugging Face ``datasets``) is imported: no hub access, caches under ``tmp``."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_CACHE", os.path.join(tmp, "hf_datasets"))   # lerobot's parquet -> arrow
    os.environ.setdefault("HF_LEROBOT_HOME", os.path.join(tmp, "lerobot_home"))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of uint8 images ``a`` against ``b`` (inf when equal)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def available_backends(wanted: list[str]) -> tuple[list[str], dict]:
    """(the lerobot video backends of ``wanted`` that load here, {backend: why not} for the others)."""
    ok, skipped = [], {}
    for b in wanted:
        try:
            if b == "torchcodec":
                import torchcodec.decoders  # noqa: F401 - raises without FFmpeg's shared libraries
            else:
                import av  # noqa: F401
            ok.append(b)
        except Exception as e:  # noqa: BLE001 - any load failure means: not available here
            skipped[b] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
    return ok, skipped


def lerobot_frames(root: Path, backend: str) -> tuple[dict, int]:
    """Every frame of a dataset through lerobot: ({episode_index: {key: [T, ...] numpy}}, number of frames);
    images as uint8 [T, H, W, 3] (lerobot's float [3, H, W] in [0, 1] times 255, rounded: exact for 8-bit video)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset(f"local/{root.name}", root=root, video_backend=backend)
    out: dict = {}
    for idx in range(len(ds)):
        item = ds[idx]
        ep = out.setdefault(int(item["episode_index"]), {})
        for key, val in item.items():
            if key in ds.meta.video_keys:
                val = (val.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
            elif key == "task":
                pass
            elif hasattr(val, "numpy"):
                val = val.numpy()
            else:
                continue
            ep.setdefault(key, []).append(val)
    return {e: {k: (v if k == "task" else np.stack(v)) for k, v in d.items()} for e, d in out.items()}, len(ds)


def our_frames(root: Path) -> dict:
    """Every episode through our loader: {episode_index: {"observation.state", "action", "task", <camera>: ...}}."""
    from dem_jax.data import open_dataset
    from dem_jax.data.lerobot import LeRobotDataset
    ds, raw = open_dataset(root), LeRobotDataset(root)   # raw: the stored columns, no modality.json remapping
    out = {}
    for i in range(raw.num_episodes):
        low = raw.read_lowdim(i)
        ep = {k: low[k] for k in ("observation.state", "action")}
        ep["task"] = [raw.tasks[int(t)] for t in low["task_index"]]
        for key in raw.video_keys:
            ep[key] = ds.read_video(i, key)
        out[raw.episode_index(i)] = ep
    return out


def our_frames_in(python: str | None, root: Path) -> dict:
    """:func:`our_frames` read by the interpreter ``python`` (e.g. the project's own venv, whose PyAV differs from
    the 15.x lerobot 0.4 pins; None: this one)."""
    if python is None:
        return our_frames(root)
    import subprocess
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "ours.npz"
        subprocess.run([python, __file__, "--dump", str(root), str(out)], check=True)
        z = np.load(out)
        tasks = json.loads(str(z["__tasks__"]))
        res: dict = {}
        for name in z.files:
            if name != "__tasks__":
                e, key = name.split("/", 1)
                res.setdefault(int(e), {})[key] = z[name]
        for e, t in tasks.items():
            res[int(e)]["task"] = t
        return res


def _dump(root: str, out: str) -> None:
    """Write :func:`our_frames` of ``root`` to the npz ``out`` (for :func:`our_frames_in`)."""
    data = our_frames(Path(root))
    arrays = {f"{e}/{k}": v for e, ep in data.items() for k, v in ep.items() if k != "task"}
    np.savez(out, __tasks__=json.dumps({str(e): ep["task"] for e, ep in data.items()}), **arrays)


def compare(ours: dict, theirs: dict, source: dict | None = None) -> dict:
    """Max |diff| of states / actions, task equality, and per-camera image max |diff| / PSNR between two readings
    ({episode_index: {key: array}}); with ``source`` (the frames written) also each reading's PSNR against it."""
    res: dict = {"episodes": len(ours), "frames": int(sum(len(e["action"]) for e in ours.values()))}
    if sorted(ours) != sorted(theirs):
        return {**res, "error": f"episodes differ: {sorted(ours)} vs {sorted(theirs)}"}
    for key in ("observation.state", "action"):
        a = np.concatenate([ours[e][key] for e in sorted(ours)])
        b = np.concatenate([theirs[e][key] for e in sorted(ours)])
        res[f"{key}_max_diff"] = float(np.abs(a.astype(np.float64) - b).max()) if a.shape == b.shape else None
        res[f"{key}_dtypes"] = [str(a.dtype), str(b.dtype)]
    res["tasks_equal"] = all(list(ours[e]["task"]) == list(theirs[e]["task"]) for e in ours)
    for cam in [k for k in next(iter(ours.values())) if k.startswith("observation.images.")]:
        a = np.concatenate([ours[e][cam] for e in sorted(ours)])
        b = np.concatenate([theirs[e][cam] for e in sorted(ours)])
        if a.shape != b.shape:
            res[cam] = {"error": f"frame shapes differ: {a.shape} vs {b.shape}"}
            continue
        d = np.abs(a.astype(np.int16) - b)
        row = {"max_abs_diff": int(d.max()), "mean_abs_diff": round(float(d.mean()), 4),
               "psnr_db": round(psnr(a, b), 2)}
        if source is not None:
            s = np.concatenate([source[e][cam] for e in sorted(ours)])
            row.update(psnr_ours_vs_written_db=round(psnr(a, s), 2), psnr_lerobot_vs_written_db=round(psnr(b, s), 2))
        res[cam] = row
    return res


def verdict(res: dict, min_psnr: float) -> bool:
    """Whether a :func:`compare` result passes (see module doc)."""
    if "error" in res or not res.get("tasks_equal"):
        return False
    if any(res.get(f"{k}_max_diff") != 0.0 for k in ("observation.state", "action")):
        return False
    cams = [v for k, v in res.items() if k.startswith("observation.images.")]
    return all("error" not in c and c["psnr_db"] >= min_psnr for c in cams)


def write_ours(root: Path, episodes: int, length: int, size: int, seed: int = 0) -> dict:
    """A synthetic dataset written by our DatasetWriter (v3.0, yuv420p); returns the frames written."""
    from dem_jax.data.synthetic import synthetic_episode
    from dem_jax.data.writer import DatasetWriter, kitchen_features
    rng = np.random.default_rng(seed)
    w = DatasetWriter(root, kitchen_features(size))
    source = {}
    for e in range(episodes):
        ep = synthetic_episode(rng, length + e, size)
        w.add_episode(ep, f"task {e % 2}", {"task_name": f"Task{e % 2}", "batch": e})
        source[e] = ep
    w.finalize()
    return source


def write_lerobot(root: Path, episodes: int, length: int, size: int, vcodec: str, seed: int = 1) -> dict:
    """A dataset written with lerobot's own API (no modality.json / embodiment.json / collect.json); returns the
    frames written: {episode_index: {key: array}} with the task of every frame."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from dem_jax.data.synthetic import synthetic_episode
    features = {"observation.state": {"dtype": "float32", "shape": (16,), "names": None},
                "action": {"dtype": "float32", "shape": (12,), "names": None},
                **{c: {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
                   for c in CAMERAS}}
    ds = LeRobotDataset.create(f"local/{root.name}", fps=20, features=features, root=root, use_videos=True,
                               vcodec=vcodec)
    rng = np.random.default_rng(seed)
    source = {}
    for e in range(episodes):
        ep = synthetic_episode(rng, length + e, size)
        for t in range(len(ep["action"])):
            ds.add_frame({**{k: ep[k][t] for k in ("observation.state", "action", *CAMERAS)}, "task": f"task {e % 2}"})
        ds.save_episode(parallel_encoding=False)
        source[e] = {k: ep[k] for k in ("observation.state", "action", *CAMERAS)}
        source[e]["task"] = [f"task {e % 2}"] * len(ep["action"])
    ds.finalize()
    return source


def loader_batch(root: Path) -> dict:
    """One batch of our DataLoader on ``root``: shapes of its images / state / actions."""
    from dem_jax.data.loader import DataLoader
    with DataLoader(root, batch_size=4, horizon=4, num_workers=1) as dl:
        b = next(dl)
    return {k: list(b[k].shape) for k in ("images", "state", "actions")}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", action="append", default=[], help="a dataset we wrote (repeatable)")
    p.add_argument("--episodes", type=int_at_least(1), default=3, help="episodes of the datasets written here")
    p.add_argument("--length", type=int_at_least(2), default=12,
                   help="frames of their first episode (the next: +1 each)")
    p.add_argument("--size", type=int_at_least(8), default=64, help="their frame size (px, even)")
    p.add_argument("--backends", default="pyav,torchcodec", help="lerobot video backends to read with")
    p.add_argument("--vcodec", default="h264,libsvtav1",
                   help="lerobot's encoders for part (b) (its default: libsvtav1)")
    p.add_argument("--min-psnr", type=float, default=35.0, help="least PSNR (dB) between the two decoders' frames")
    p.add_argument("--out", default=None, help="keep the datasets written here under this directory")
    p.add_argument("--our-python", default=None,
                   help="read with our loader in this interpreter instead (e.g. the project's venv)")
    p.add_argument("--dump", nargs=2, metavar=("DATASET", "NPZ"), help=argparse.SUPPRESS)
    return p.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.dump:
        _dump(*a.dump)
        return 0
    tmp = tempfile.mkdtemp(prefix="lerobot_conformance_")
    atexit.register(shutil.rmtree, tmp, True)
    offline(tmp)
    work = Path(a.out or tmp)
    work.mkdir(parents=True, exist_ok=True)
    backends, skipped = available_backends(a.backends.split(","))
    import subprocess

    import av
    ours_av = av.__version__ if a.our_python is None else subprocess.run(
        [a.our_python, "-c", "import av; print(av.__version__)"], capture_output=True, text=True).stdout.strip()
    print(json.dumps({"lerobot": version("lerobot"), "lerobot_av": av.__version__, "our_loader_av": ours_av,
                      "backends": backends, "skipped_backends": skipped, "work": str(work)}), flush=True)
    ok = bool(backends)
    ours = [(Path(d), None) for d in a.dataset]
    mine = work / "ours_synthetic"
    ours.append((mine, write_ours(mine, a.episodes, a.length, a.size)))
    for root, source in ours:   # (a)
        info = json.loads((root / "meta" / "info.json").read_text())
        if not str(info.get("codebase_version", "")).startswith("v3"):
            print(json.dumps({"check": "ours->lerobot", "dataset": str(root), "ok": False, "error":
                              f"{info.get('codebase_version')}: lerobot 0.4 reads v3.0 only (--format v3.0)"}))
            ok = False
            continue
        mine_read = our_frames_in(a.our_python, root)
        for b in backends:
            theirs, n = lerobot_frames(root, b)
            res = compare(mine_read, theirs, source)
            res.update(check="ours->lerobot", dataset=str(root), backend=b, lerobot_frames=n)
            res["ok"] = verdict(res, a.min_psnr) and n == res["frames"]
            ok &= res["ok"]
            print(json.dumps(res), flush=True)
    for vcodec in a.vcodec.split(","):   # (b)
        root = work / f"lerobot_{vcodec}"
        source = write_lerobot(root, a.episodes, a.length, a.size, vcodec)
        if a.out:   # what was written, beside the dataset (tests/fixtures keeps one such pair)
            np.savez_compressed(work / f"lerobot_{vcodec}.written.npz", **{
                f"{e}/{k}": np.asarray(v) for e, ep in source.items() for k, v in ep.items()})
        mine_read = our_frames_in(a.our_python, root)
        res = compare(mine_read, source)
        res.update(check="lerobot->ours (vs written)", dataset=str(root), vcodec=vcodec,
                   loader_batch=loader_batch(root))
        res["ok"] = verdict(res, 0.0)
        ok &= res["ok"]
        print(json.dumps(res), flush=True)
        for b in backends:
            theirs, n = lerobot_frames(root, b)
            res = compare(mine_read, theirs, {e: source[e] for e in source})
            res.update(check="lerobot->ours (vs lerobot's reader)", dataset=str(root), vcodec=vcodec, backend=b)
            res["ok"] = verdict(res, a.min_psnr) and n == res["frames"]
            ok &= res["ok"]
            print(json.dumps(res), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
