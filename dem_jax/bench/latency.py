"""Policy-call latency benchmark (the paper's Table II protocol).

    python -m dem_jax.bench latency [--config small|full] [--batch 1|8,32,128] [--json PATH]

Protocol: batch 1, bf16 compute, 100 warm-up calls, then the median over >= 300 calls of
``Policy.act`` each synced with ``block_until_ready``; calls/s = 1000 / median ms; mean GPU power
sampled with NVML (``pynvml`` / nvidia-ml-py, if importable, else n/a) at 10 Hz in a thread during
the timed calls, times the median latency = J/call. Rows: "DEM, cached" (instruction tokens cached,
one jitted call) and "DEM, per-step" (tokenise on the host + language encoder inside the jitted call).
Inputs (uint8 frames, state) live on the device, as with MJX renders. With several batch sizes the
table also gives samples/s = batch * calls/s (throughput). Weights are random: latency only.

``--config full``: ConvNeXt-B stage 3 at 256 px x 2 cameras + new100m head + NeoBERT-sized random
language model (768-d, 28 layers). ``--config small``: a tiny ConvNeXt at 64 px, a 128-d head and
a 2-layer BERT (for CPU smoke runs).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time

import dem_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from envs.argtypes import int_at_least, int_list

from dem_jax.policy import Policy
from dem_jax.vision.convnext import DEPTHWISE_IMPLS, DOWNSAMPLE_IMPLS

INSTRUCTION = "open the left drawer"
#: ``packedsmall``: weights of at most this many elements are packed (biases, norms, depthwise kernels)
SMALL = 32768


def _configs(name: str) -> tuple[dict, str, dict]:
    """(config tree, language kind, language encoder kwargs) of a benchmark config."""
    from dem_jax import config as config_lib
    c = config_lib.to_dict(config_lib.base_config())
    if name == "full":
        c["model"]["language_checkpoint"] = "random"
        return c, "neobert", {}
    if name == "small":
        from dem_jax.language import BertConfig
        c["model"].update(vision="convnext_test", head_size="custom", head_dim=128, head_depth=2, head_heads=4,
                          language="bert", language_checkpoint="random")
        c["data"]["image_size"] = 64
        return c, "bert", {"config": BertConfig(hidden_size=64, num_hidden_layers=2, num_attention_heads=2,
                                                intermediate_size=128, add_pooler=False)}
    raise ValueError(f"unknown bench config {name!r}; expected small or full")


class PowerSampler:
    """Mean board power [W] of GPU 0 via NVML, sampled every ``period`` s in a thread (None if n/a)."""

    def __init__(self, period: float = 0.1):
        self.period, self.samples, self._stop = period, [], threading.Event()
        self.handle, self._thread = None, None
        try:
            import pynvml
            pynvml.nvmlInit()
            self.handle, self._nvml = pynvml.nvmlDeviceGetHandleByIndex(0), pynvml
        except Exception:  # no NVML library / no GPU / package missing
            self.handle = None

    def _run(self):
        while not self._stop.is_set():
            self.samples.append(self._nvml.nvmlDeviceGetPowerUsage(self.handle) / 1000.0)
            self._stop.wait(self.period)

    def __enter__(self):
        if self.handle is not None:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    @property
    def mean_w(self) -> float | None:
        return statistics.fmean(self.samples) if self.samples else None


def time_calls(fn, warmup: int, iters: int) -> tuple[list[float], float | None]:
    """Run ``fn(i)`` (returns a jax array) warmup + iters times; per-call ms and mean power [W]."""
    for i in range(warmup):
        fn(i).block_until_ready()
    times = []
    with PowerSampler() as power:
        for i in range(iters):
            t0 = time.perf_counter()
            fn(i).block_until_ready()
            times.append((time.perf_counter() - t0) * 1e3)
    return times, power.mean_w


def parse_variant(spec: str) -> dict:
    """``"taps"`` / ``"pallas+matmul+packed"`` / ``"taps+generic"`` -> bench_policy keyword arguments.

    ``+``-joined tokens: a depthwise impl (``vision.convnext.DEPTHWISE_IMPLS``; default taps), ``matmul``
    (stem / downsample as matmuls), ``packed`` (packed weights), ``packedsmall`` (only weights of <=
    :data:`SMALL` elements packed, the matmul weights passed separately), ``generic`` (no fast head),
    ``fold`` (ConvNeXt LN affine + gamma folded into the matmuls, :attr:`InferenceOptions.vision_fold`).
    """
    out = dict(depthwise="taps", downsample="conv", packed=False, fast_head=True, fold=False)
    for tok in filter(None, spec.split("+")):
        if tok in DEPTHWISE_IMPLS:
            out["depthwise"] = tok
        elif tok == "matmul":
            out["downsample"] = "matmul"
        elif tok == "packed":
            out["packed"] = True
        elif tok == "packedsmall":
            out["packed"] = SMALL
        elif tok == "generic":
            out["fast_head"] = False
        elif tok == "fold":
            out["fold"] = True
        else:
            raise ValueError(f"unknown variant token {tok!r} in {spec!r}: expected one of {DEPTHWISE_IMPLS}, "
                             "matmul, packed, packedsmall, generic, fold")
    return out


def bench_policy(config: str, per_step: bool, dtype: str = "bfloat16", seed: int = 0, vocab: str | None = None,
                 depthwise: str = "taps", base: Policy | None = None, fast_head: bool = True,
                 packed: bool | int = False, downsample: str = "conv", fold: bool = False) -> Policy:
    """The benchmark policy of ``config`` (random weights, head branches opened so every layer works).

    ``per_step``: the language encoder runs inside the call. ``base``: reuse its params/encoder.
    ``fast_head``: :attr:`InferenceOptions.fast_head` (precomputed modulations, one K|V matmul); ``packed``:
    :attr:`InferenceOptions.packed_weights` (True), or an int: pack only weights of <= that many elements;
    ``depthwise`` / ``downsample``: the ConvNeXt implementations (same weights); ``fold``:
    :attr:`InferenceOptions.vision_fold`.
    """
    from dem_jax.policy import InferenceOptions
    cfg, kind, lang_kw = _configs(config)
    options = InferenceOptions(dtype=dtype, language_per_step=per_step, fast_head=fast_head,
                               packed_weights=bool(packed), vision_depthwise=depthwise, vision_downsample=downsample,
                               vision_fold=fold, packed_max_elems=None if isinstance(packed, bool) else int(packed))
    if base is None:
        from dem_jax.language import make_language_encoder
        # the per-step row runs the language encoder inside the call: in the inference dtype too
        language = make_language_encoder(kind, random_init=True, vocab_path=vocab, dtype=jnp.dtype(dtype), **lang_kw)
        base = Policy.create(cfg, jax.random.key(seed), language=language, options=options)
        # open the zero-initialised branches so every layer does real work on non-trivial values
        base.params["head"] = jax.tree.map(lambda x: x + 0.01, base.params["head"])
    return Policy(cfg, base.params, base.normalizers, options, language=base.language)


def latency(config: str = "small", batches: tuple[int, ...] = (1,), warmup: int = 100, iters: int = 300,
            dtype: str = "bfloat16", seed: int = 0, vocab: str | None = None,
            depthwise: str = "taps", modes: tuple[bool, ...] = (False, True), fast_head: bool = True,
            on_row=None, packed: bool | int = False, downsample: str = "conv", base: Policy | None = None,
            variant: str = "", fold: bool = False) -> list[dict]:
    """Benchmark rows (one per mode and batch size); see the module docstring.

    ``modes``: which rows, False = cached, True = per-step. ``on_row(rows)`` is called after each row
    (so a run cut short keeps what it measured). ``base``: a policy whose weights are reused (several
    variants in one process); ``variant``: a label stored in each row.
    """
    rows = []
    for per_step in modes:
        pol = bench_policy(config, per_step, dtype, seed, vocab, depthwise, base, fast_head, packed, downsample, fold)
        base, d = pol, pol.config["data"]
        for b in batches:
            rng = np.random.default_rng(seed)
            size = int(d["image_size"])
            imgs = jax.device_put(rng.integers(0, 256, (b, int(d["num_cameras"]), size, size, 3), dtype=np.uint8))
            state = jax.device_put(rng.normal(size=(b, int(d["state_dim"]))).astype(np.float32))
            keys = list(jax.random.split(jax.random.key(seed + 1), warmup + iters))
            t0 = time.perf_counter()
            pol.act(imgs, state, INSTRUCTION, rng=keys[0]).block_until_ready()
            compile_s = time.perf_counter() - t0
            times, power = time_calls(lambda i: pol.act(imgs, state, INSTRUCTION, rng=keys[i]), warmup, iters)
            med = statistics.median(times)
            rows.append({"system": "DEM, per-step" if per_step else "DEM, cached", "variant": variant, "batch": b,
                         "median_ms": med, "p90_ms": float(np.percentile(times, 90)), "calls_per_s": 1000.0 / med,
                         "samples_per_s": b * 1000.0 / med, "power_w": power,
                         "j_per_call": None if power is None else power * med / 1e3, "first_call_s": compile_s,
                         "retraces": pol.trace_count, "iters": iters, "warmup": warmup})
            if on_row is not None:
                on_row(rows)
    return rows


def markdown(rows: list[dict], device: str) -> str:
    lines = [f"Policy latency on {device} (bf16, random weights)", "",
             "| system | variant | batch | median ms | p90 ms | calls/s | samples/s | power W | J/call |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("error"):
            lines.append(f"| error | {r['variant']} | - | {r['error'][:80]} | | | | | |")
            continue
        pw = "n/a" if r["power_w"] is None else f"{r['power_w']:.0f}"
        j = "n/a" if r["j_per_call"] is None else f"{r['j_per_call']:.2f}"
        lines.append(f"| {r['system']} | {r.get('variant') or 'default'} | {r['batch']} | {r['median_ms']:.2f} | "
                     f"{r['p90_ms']:.2f} | {r['calls_per_s']:.1f} | {r['samples_per_s']:.1f} | {pw} | {j} |")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked (a bad value or variant is a usage error, exit 2). ``variant_list``:
    ``[(label, parse_variant kwargs)]``, one entry labelled "" when ``--variants`` is not given."""
    ap = argparse.ArgumentParser(prog="python -m dem_jax.bench", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    lat = sub.add_parser("latency", help="Table II protocol: batch-1 policy-call latency")
    lat.add_argument("--config", choices=("auto", "small", "full"), default="auto",
                     help="auto: full on an accelerator, small on CPU")
    lat.add_argument("--batch", type=int_list(1), default="1", help="batch size or comma list (e.g. 8,32,128)")
    lat.add_argument("--warmup", type=int_at_least(0), default=100)
    lat.add_argument("--iters", type=int_at_least(1), default=300)
    lat.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    lat.add_argument("--vocab", default=None, help="WordPiece vocab.txt (default: MiniLM's)")
    lat.add_argument("--depthwise", choices=DEPTHWISE_IMPLS, default="taps",
                     help="ConvNeXt depthwise-conv implementation (same weights)")
    lat.add_argument("--downsample", choices=DOWNSAMPLE_IMPLS, default="conv",
                     help="ConvNeXt stem / downsample convs (same weights)")
    lat.add_argument("--variants", default=None,
                     help="comma list of variants timed one after another in this process, e.g. "
                          "'taps,taps+packed,pallas+packedsmall' (tokens: a depthwise impl, matmul, packed, "
                          "packedsmall, generic); overrides --depthwise/--downsample/--no-packed/--no-fast-head")
    lat.add_argument("--no-fast-head", action="store_true", help="generic head path (InferenceOptions.fast_head=False)")
    lat.add_argument("--no-packed", action="store_true",
                     help="one jit argument per weight array (InferenceOptions.packed_weights=False)")
    lat.add_argument("--rows", choices=("both", "cached", "per-step"), default="both", help="which rows to time")
    lat.add_argument("--json", default="latency.json", help="output JSON path")
    args = ap.parse_args(argv)
    if args.variants:
        try:
            args.variant_list = [(v, parse_variant(v)) for v in args.variants.split(",") if v]
        except ValueError as e:
            ap.error(str(e))
    else:
        args.variant_list = [("", dict(depthwise=args.depthwise, downsample=args.downsample,
                                       packed=not args.no_packed, fast_head=not args.no_fast_head))]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    batches, variants = args.batch, args.variant_list
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    config = args.config if args.config != "auto" else ("small" if dev.platform == "cpu" else "full")
    modes = {"both": (False, True), "cached": (False,), "per-step": (True,)}[args.rows]
    done: list[dict] = []
    current: list[dict] = []  # rows of the variant being timed (kept if it fails later)

    def save(rows):
        current[:] = rows
        if rows:
            r = rows[-1]
            print(f"[bench] {r['variant'] or 'default'} {r['system']} batch {r['batch']}: {r['median_ms']:.3f} ms "
                  "median", file=sys.stderr, flush=True)
        with open(args.json, "w") as fh:
            json.dump({"device": device, "jax": jax.__version__, "config": config, "dtype": args.dtype,
                       "depthwise": args.depthwise, "downsample": args.downsample,
                       "fast_head": not args.no_fast_head, "packed_weights": not args.no_packed,
                       "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": done + rows}, fh, indent=2)
    base = bench_policy(config, False, args.dtype, vocab=args.vocab)  # one set of weights for every variant
    for label, kw in variants:
        current.clear()
        try:
            done += latency(config, batches, args.warmup, args.iters, args.dtype, vocab=args.vocab, modes=modes,
                            on_row=save, base=base, variant=label, **kw)
        except Exception as e:  # noqa: BLE001  one variant failing (e.g. a kernel that does not compile) is a result
            if len(variants) == 1:
                raise
            msg = f"{type(e).__name__}: {str(e)[:2000]}"
            print(f"[bench] variant {label} failed: {msg}", file=sys.stderr, flush=True)
            done += current + [{"system": "error", "variant": label, "error": msg}]
            save([])
    print(markdown(done, device))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
