"""Where a policy call's device time goes: an XLA profile of ``Policy.act`` ranked by model part.

    python -m dem_jax.bench.profiling [--config small|full] [--batch 1] [--per-step] [--calls 20] --out DIR

Builds the benchmark policy of :mod:`dem_jax.bench.latency` (same config, dtype and weights), warms it up, traces
``--calls`` synced calls with ``jax.profiler`` (a Perfetto/Chrome trace is written under ``DIR``), then
attributes every device op event to the JAX source op that produced it: the event's HLO op name is looked
up in the compiled module's metadata (``op_name``), and layer indices are folded (``stages_2/layers_*``,
``blocks/*``) so the table reads per model part. Prints, per call: wall time, summed op time, the number
of device ops, and the parts ranked by time [us]; writes ``DIR/profile_summary.json`` and the optimised
HLO text ``DIR/hlo.txt``. On CPU the "device" ops are XLA:CPU thunks on host threads (same tables).
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import statistics
import sys
import time

import dem_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

from envs.argtypes import int_at_least

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*op_name=\"([^\"]*)\"")
_SUFFIX = re.compile(r"[.]\d+$")
_KSUFFIX = re.compile(r"_(\d+)$")
_FOLD = ((re.compile(r"layers_\d+"), "layers_*"), (re.compile(r"blocks/\d+"), "blocks/*"),
         (re.compile(r"/\d+/"), "/*/"), (re.compile(r"^jit\([^)]*\)/"), ""))


_CALLS = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?calls=%?([\w.\-]+)")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its ``op_name`` metadata (the JAX name stack), from optimised HLO text.

    An instruction without metadata (e.g. a fusion) takes the first ``op_name`` inside the computation
    it calls.
    """
    out, calls, comp_first, comp = {}, {}, {}, None
    for line in hlo_text.splitlines():
        c = _COMP.match(line)
        if c and "=" not in line.split("{")[0]:
            comp = c.group(1)
            continue
        m = _INSTR.match(line)
        if m:
            out[m.group(1)] = m.group(2)
            if comp is not None:
                comp_first.setdefault(comp, m.group(2))
        k = _CALLS.match(line)
        if k and k.group(1) not in out:
            calls[k.group(1)] = k.group(2)
    for name, callee in calls.items():
        if name not in out and callee in comp_first:
            out[name] = comp_first[callee]
    return out


def fold(op_name: str, depth: int = 6) -> str:
    """Fold layer indices and keep the first ``depth`` path parts (``a/b/c``)."""
    for pat, rep in _FOLD:
        op_name = pat.sub(rep, op_name)
    parts = [p for p in op_name.split("/") if p]
    return "/".join(parts[:depth]) or "?"


def load_trace(trace_dir: str) -> dict:
    """The newest ``*.trace.json.gz`` under ``trace_dir`` (written by ``jax.profiler.trace``)."""
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True), key=os.path.getmtime)
    if not files:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir} (profiler produced no Perfetto trace)")
    with gzip.open(files[-1], "rt") as fh:
        return json.load(fh)


def device_events(trace: dict) -> list[dict]:
    """Complete ('X') events on device processes (``/device:GPU:*``); on CPU, the XLA op events."""
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in trace.get("traceEvents", [])
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {pid for pid, n in names.items() if "/device:" in n and "CPU" not in n.upper()}
    evs = [e for e in trace.get("traceEvents", []) if e.get("ph") == "X" and "dur" in e]
    if dev:
        return [e for e in evs if e["pid"] in dev]
    return [e for e in evs if "hlo_op" in e.get("args", {})]  # CPU: thunk events carry hlo_op


def summarise(events: list[dict], names: dict[str, str], calls: int, depth: int = 6, kernels: bool = False) -> dict:
    """Per-call device time [us] by folded source op (and by kernel name if ``kernels``)."""
    by_part, by_kernel, n_ops = collections.Counter(), collections.Counter(), collections.Counter()
    unknown = 0
    for e in events:
        args = e.get("args", {})
        hlo = args.get("hlo_op") or args.get("long_name", "").split(" ")[0].lstrip("%") or e.get("name", "")
        src = names.get(hlo)
        if src is None or hlo.startswith("command_buffer"):
            # kernels replayed from a CUDA graph carry the graph's op: the kernel is named after its fusion
            kname = e.get("name", "")
            src = names.get(kname) or names.get(_KSUFFIX.sub(r".\1", kname))
            if src is None and hlo.startswith("command_buffer"):
                hlo = "library kernel (cuBLAS/cuDNN) in a CUDA graph" if "::" in kname or "(" in kname \
                    else kname
        if src is None:
            unknown += 1
            src = "[" + _SUFFIX.sub("", hlo) + "]"
        part = fold(src, depth)
        by_part[part] += e["dur"]
        n_ops[part] += 1
        if kernels:
            by_kernel[e.get("name", "?")[:90]] += e["dur"]
    total = sum(by_part.values())
    rows = [{"part": p, "us_per_call": t / calls, "ops_per_call": n_ops[p] / calls, "share": t / total if total else 0}
            for p, t in by_part.most_common()]
    out = {"device_us_per_call": total / calls, "ops_per_call": len(events) / calls, "parts": rows,
           "events_without_hlo_metadata": unknown}
    if kernels:
        out["kernels"] = [{"kernel": k, "us_per_call": t / calls} for k, t in by_kernel.most_common(40)]
    return out


def profile(config: str, batch: int, per_step: bool, calls: int, out: str, dtype: str = "bfloat16",
            depthwise: str = "taps", warmup: int = 20, depth: int = 6, fast_head: bool = True,
            packed: bool | int = False, downsample: str = "conv", fold: bool = False) -> dict:
    """Trace ``calls`` calls of the benchmark policy; returns the summary (see module docstring)."""
    from dem_jax.bench.latency import INSTRUCTION, bench_policy
    pol = bench_policy(config, per_step, dtype=dtype, depthwise=depthwise, fast_head=fast_head, packed=packed,
                       downsample=downsample, fold=fold)
    d = pol.config["data"]
    rng = np.random.default_rng(0)
    size = int(d["image_size"])
    imgs = jax.device_put(rng.integers(0, 256, (batch, int(d["num_cameras"]), size, size, 3), np.uint8))
    state = jax.device_put(rng.normal(size=(batch, int(d["state_dim"]))).astype(np.float32))
    keys = list(jax.random.split(jax.random.key(1), warmup + calls))
    for i in range(warmup):
        pol.act(imgs, state, INSTRUCTION, rng=keys[i]).block_until_ready()
    lowered = pol.act_function.lower(**pol.act_inputs(imgs, state, INSTRUCTION, rng=keys[0]))
    hlo = lowered.compile().as_text()
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "hlo.txt"), "w") as fh:
        fh.write(hlo)
    walls = []
    with jax.profiler.trace(out, create_perfetto_trace=True):
        for i in range(calls):
            t0 = time.perf_counter()
            pol.act(imgs, state, INSTRUCTION, rng=keys[warmup + i]).block_until_ready()
            walls.append((time.perf_counter() - t0) * 1e3)
    names = op_names(hlo)
    summary = summarise(device_events(load_trace(out)), names, calls, depth, kernels=True)
    dev = jax.devices()[0]
    summary.update(fast_head=fast_head, packed=packed, depthwise=depthwise, downsample=downsample,
                   device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}", config=config, batch=batch,
                   per_step=per_step, calls=calls, wall_ms_median_traced=statistics.median(walls),
                   hlo_instructions_with_op_name=len(names))
    with open(os.path.join(out, "profile_summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    return summary


def table(s: dict, top: int = 25) -> str:
    lines = [f"{s['device']} config={s['config']} batch={s['batch']} per_step={s['per_step']}: "
             f"wall {s['wall_ms_median_traced']:.3f} ms/call (traced), "
             f"device ops {s['device_us_per_call']:.1f} us/call "
             f"in {s['ops_per_call']:.0f} ops/call ({s['events_without_hlo_metadata']} events without metadata)",
             "| part | us/call | ops/call | share |", "|---|---|---|---|"]
    for r in s["parts"][:top]:
        lines.append(f"| {r['part']} | {r['us_per_call']:.1f} | {r['ops_per_call']:.1f} | {100 * r['share']:.1f}% |")
    if s.get("kernels"):
        lines += ["", "| kernel | us/call |", "|---|---|"]
        lines += [f"| {k['kernel']} | {k['us_per_call']:.1f} |" for k in s["kernels"][:15]]
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or variant is a usage error, exit 2); ``variant_kw``: the
    parsed ``--variant``."""
    ap = argparse.ArgumentParser(prog="python -m dem_jax.bench.profiling", description=__doc__.split("\n")[0])
    ap.add_argument("--config", choices=("auto", "small", "full"), default="auto")
    ap.add_argument("--batch", type=int_at_least(1), default=1)
    ap.add_argument("--per-step", action="store_true", help="language encoder inside the call")
    ap.add_argument("--calls", type=int_at_least(1), default=20, help="traced calls")
    ap.add_argument("--warmup", type=int_at_least(0), default=20)
    ap.add_argument("--depth", type=int_at_least(1), default=6, help="name-stack parts kept per row")
    ap.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    ap.add_argument("--variant", default="taps",
                    help="the bench variant, e.g. taps, taps+packed, pallas+packedsmall "
                         "(see dem_jax.bench.latency.parse_variant)")
    ap.add_argument("--out", required=True, help="trace + summary directory")
    a = ap.parse_args(argv)
    from dem_jax.bench.latency import parse_variant
    try:
        a.variant_kw = parse_variant(a.variant)
    except ValueError as e:
        ap.error(str(e))
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    v = a.variant_kw
    config = a.config if a.config != "auto" else ("small" if jax.devices()[0].platform == "cpu" else "full")
    s = profile(config, a.batch, a.per_step, a.calls, a.out, a.dtype, v["depthwise"], a.warmup, a.depth,
                v["fast_head"], v["packed"], v["downsample"], v["fold"])
    print(table(s))
    print(f"wrote {os.path.join(a.out, 'profile_summary.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
