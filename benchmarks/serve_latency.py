"""Round-trip latency of the policy server (``dem_jax.serve``) through openpi's ``WebsocketClientPolicy``, beside
the bare ``Policy.act`` of the same weights on the same machine (batch 1, after warm-up): the serving overhead.

    python benchmarks/serve_latency.py                     # dem.py:tiny with random weights (64 px, MiniLM)
    python benchmarks/serve_latency.py --checkpoint runs/dem_tiny --iters 200 --json runs/serve_latency.json
    python benchmarks/serve_latency.py --random-init dem.py --set model.language=one_hot   # the paper's sizes

The server runs in a subprocess on 127.0.0.1 (a free port), the client here; ``Policy.act`` runs in this
process (``np.asarray`` of its actions: host numpy, what the server replies). The two are timed alternately, call
by call, so both see the same load of the machine. Times in ms: median, p10, p90 over ``--iters`` calls each;
``server infer_ms`` is the server's own time of its batched call (``server_timing``), so round trip - infer_ms =
protocol + transport + queueing.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import select
import subprocess
import sys
import tempfile
import time

import numpy as np

import dem_jax  # noqa: F401  (XLA flags before jax starts)
from envs.argtypes import int_at_least


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="training workdir (or its checkpoints/ dir) to serve")
    src.add_argument("--random-init", metavar="CONFIG", default="dem.py:tiny",
                     help="a training config with random weights (default: dem.py:tiny)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override of the --random-init config, repeatable (passed to the server too)")
    p.add_argument("--iters", type=int_at_least(1), default=100, help="timed calls of each form")
    p.add_argument("--warmup", type=int_at_least(1), default=10, help="untimed calls first")
    p.add_argument("--max-batch", type=int_at_least(1), default=1, help="the server's --max-batch")
    p.add_argument("--prompt", default="open the drawer")
    p.add_argument("--json", metavar="OUT", help="also write the results here")
    p.add_argument("--timeout", type=int_at_least(1), default=900, help="server start-up limit [s]")
    return p.parse_args(argv)


def _stats(ms) -> dict:
    ms = np.asarray(ms, np.float64)
    return {"median": float(np.median(ms)), "p10": float(np.percentile(ms, 10)),
            "p90": float(np.percentile(ms, 90)), "n": int(ms.size)}


def _time(calls: dict, warmup: int, iters: int) -> dict[str, list[float]]:
    """{name: call(i)} -> {name: [ms] of ``iters`` calls}, the calls of all names alternating, after ``warmup``."""
    for i in range(warmup):
        for call in calls.values():
            call(i)
    ts = {name: [] for name in calls}
    for i in range(warmup, warmup + iters):
        for name, call in calls.items():
            t = time.perf_counter()
            call(i)
            ts[name].append((time.perf_counter() - t) * 1e3)
    return ts


def _start_server(argv: list[str], timeout: float, log) -> tuple[subprocess.Popen, int]:
    """``python -m dem_jax.serve <argv>`` -> (process, port) once it prints ``ready: ws://host:port``."""
    proc = subprocess.Popen([sys.executable, "-m", "dem_jax.serve", *argv], stdout=subprocess.PIPE, stderr=log,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if select.select([proc.stdout], [], [], 1.0)[0]:
            line = proc.stdout.readline()
            if line.startswith("ready: "):
                return proc, int(line.strip().rsplit(":", 1)[1])
            if not line and proc.poll() is not None:
                break
    proc.kill()
    raise RuntimeError(f"the server did not start (exit code {proc.poll()}); its log: {log.name}")


def main(argv=None) -> int:
    a = parse_args(argv)
    import jax

    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from dem_jax.serve import camera_names
    if a.checkpoint:
        from dem_jax.policy import Policy
        pol = Policy.from_checkpoint(a.checkpoint)
        source, serve_argv = a.checkpoint, ["--checkpoint", a.checkpoint]
    else:
        from dem_jax.evaluation.checkpoint import random_init_policy
        pol = random_init_policy(a.random_init, a.set)[1]  # seed 0: the weights the server builds too
        source = " ".join([a.random_init, *a.set, "(random init)"])
        serve_argv = ["--random-init", a.random_init] + [f"--set={kv}" for kv in a.set]
    d = pol.config["data"]
    s, k, p = int(d["image_size"]), int(d["num_cameras"]), int(d["state_dim"])
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (1, k, s, s, 3), dtype=np.uint8)
    state = rng.normal(size=(1, p)).astype(np.float32)
    prompt = pol.instructions[0] if pol.language.kind == "one_hot" else a.prompt
    obs = {"images": dict(zip(camera_names(k), images[0])), "state": state[0], "prompt": prompt}

    def bare(i):
        return np.asarray(pol.act(images, state, prompt, rng=jax.random.key(i)))

    with tempfile.NamedTemporaryFile("w+", prefix="serve_latency_", suffix=".log", delete=False) as log:
        proc, port = _start_server([*serve_argv, "--host", "127.0.0.1", "--port", "0",
                                    "--max-batch", str(a.max_batch)], a.timeout, log)
        try:
            client = WebsocketClientPolicy("127.0.0.1", port)
            infer_ms = []

            def served(i):
                out = client.infer({**obs, "seed": i})
                infer_ms.append(out["server_timing"]["infer_ms"])
            ts = _time({"act": bare, "served": served}, a.warmup, a.iters)
            first = client.infer({**obs, "seed": 7})["actions"]
            client._ws.close()
        finally:
            proc.terminate()
            proc.wait(60)
    os.unlink(log.name)
    bare_ms, rt_ms = ts["act"], ts["served"]
    err = float(np.abs(first - bare(7)[0]).max())

    res = {"source": source, "image_size": s, "cameras": k, "chunk": int(pol.model.chunk),
           "action_dim": int(pol.model.action_dim), "language": pol.language.kind, "batch": 1,
           "machine": f"{platform.machine()}, {os.cpu_count()} cores, {jax.devices()[0].device_kind}",
           "load_avg": list(os.getloadavg()), "jax": jax.__version__, "date": time.strftime("%Y-%m-%d"),
           "policy_act_ms": _stats(bare_ms), "round_trip_ms": _stats(rt_ms),
           "server_infer_ms": _stats(infer_ms[a.warmup:]), "served_vs_act_max_abs_diff": err}
    res["overhead_ms_median"] = res["round_trip_ms"]["median"] - res["policy_act_ms"]["median"]
    print(f"{source}: {s}x{s} px x {k} cameras, chunk {res['chunk']} x {res['action_dim']}, batch 1; "
          f"{res['machine']}, load average {res['load_avg'][0]:.2f}")
    print(f"  {'ms':<34}{'median':>8}{'p10':>8}{'p90':>8}")
    for name, key in (("Policy.act (in process)", "policy_act_ms"), ("WebsocketClientPolicy.infer", "round_trip_ms"),
                      ("  of it, server infer_ms", "server_infer_ms")):
        st = res[key]
        print(f"  {name:<34}{st['median']:>8.2f}{st['p10']:>8.2f}{st['p90']:>8.2f}   ({st['n']} calls)")
    print(f"  overhead (median round trip - median act): {res['overhead_ms_median']:.2f} ms; served actions "
          f"vs Policy.act, same seed: max |diff| {err:.1e}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
