"""The one config tree of a DEM run: the paper's recipe with every field commented (big_vision style).

``base_config()`` is the tree that ``configs/dem.py`` (and every ablation) starts from, that train.py saves in each
checkpoint and that evaluate.py, :class:`dem_jax.policy.Policy` and the dem-v1 importer read back. Its ``model``
and ``data`` sections describe the network (:class:`dem_jax.model.DEMModel`); ``data.image_size`` is the one
camera resolution: demonstrations are rendered at it, the model reads it, evaluate.py renders at it.
``complete(config)`` fills a saved tree's missing keys (a checkpoint from before a key existed) from these
defaults, so old checkpoints keep loading and nothing else needs a default of its own.
"""
from __future__ import annotations

import copy
from typing import Any

import ml_collections


def base_config() -> ml_collections.ConfigDict:
    """The paper's DEM: DINOv3 ConvNeXt-B fine-tuned, NeoBERT frozen, new100m MeanFlow head, chunk 16."""
    c = ml_collections.ConfigDict()
    c.seed = 0                      # PRNG seed: init, per-step noise (fold_in(step)), data order
    c.total_steps = 300_000         # optimizer steps; the cosine schedule reaches 0 here
    c.batch_size = 64               # global batch (split over all devices; must divide evenly)
    c.max_minutes = 0.0             # stop with a checkpoint after this much training wall time [min] (0 = off;
    #                                 the lr schedule still spans total_steps; a re-run resumes)

    c.data = ml_collections.ConfigDict()
    c.data.source = "lerobot"       # "lerobot" (kitchen demos on disk) | "synthetic" (generated batches)
    c.data.dataset_dir = "data/kitchen"   # LeRobot dataset root (meta/info.json, data/, videos/)
    c.data.tasks = ()               # task names to train on (empty = every task of the dataset)
    c.data.image_size = 256         # THE camera resolution [px]: demos are rendered at it, the model reads it
    #                                 (stored frames of another size are resized, antialiased), evaluate.py
    #                                 renders at it
    c.data.num_cameras = 2          # cameras per frame (0: scene, 1: wrist), concatenated along tokens
    c.data.num_tasks = 2            # synthetic source only: number of tasks
    c.data.chunk = 16               # action chunk length H
    c.data.augment_shift = 0        # training only: random shift of every camera image by up to this many px
    #                                 (DrQ-style pad + random crop; 0 = off, the reference)
    c.data.state_dim = 16           # proprio dimension
    c.data.action_dim = 12          # action dimension
    c.data.num_workers = 2          # lerobot loader: video decode threads
    c.data.keep_decoded_gb = 4.0    # lerobot loader: decoded frames kept across epochs [GB] (a dataset that fits
    #                                 is decoded once; 0 = decode every epoch)
    c.data.generate_if_missing = False    # collect demos with the scripted experts if dataset_dir is absent
    c.data.collect = ml_collections.ConfigDict()
    c.data.collect.episodes_per_task = 50  # demonstrations per task when generating
    c.data.collect.num_worlds = 8    # parallel MJX worlds per task while collecting
    c.data.collect.seed = 0          # collection seed (scene layouts)
    c.data.collect.mixed = True      # all tasks in ONE env and its programs (one compile; num_worlds x tasks
    #                                  worlds per batch); False: one env per task, one after another
    c.data.collect.preset = "veryfast"  # libx264 speed preset of the demo videos (ultrafast: less host time per
    #                                     frame, ~1.9x the bytes)
    c.data.collect.pix_fmt = "auto"  # demo videos' pixel format: "auto" = yuv420p (browser-safe) | "yuv444p" (full
    #                                  chroma: 41.0 vs 31.6 dB PSNR on 64^2 kitchen renders, docs/data.md)
    c.data.collect.perturb = 0.0     # std of the random base-velocity offset the env steps on top of the expert's
    #                                  action, held 10 steps, while the expert's action is recorded (DART-style
    #                                  recovery data, dem_jax.data.collect.perturbed); 0: none
    c.data.collect.perturb_arm = 0.0  # the same for the ee position delta (action units: 1.0 = 5 cm per step)

    c.model = ml_collections.ConfigDict()
    c.model.vision = "dinov3_convnext_base"   # dem_jax.vision.NAMES entry
    c.model.vision_checkpoint = ""  # local HF-format DINOv3 checkpoint dir ("" = random init)
    c.model.vision_out_stage = 3    # ConvNeXt stage whose tokens are used (the paper: stage 3, 512-d, stride 16)
    c.model.freeze_vision = False   # True: no gradient, no optimizer state for the vision tower
    c.model.vision_dtype = "bfloat16"  # vision compute dtype in training ("bfloat16" | "float32"); params fp32
    c.model.vision_depthwise = "conv"  # ConvNeXt 7x7 depthwise convs in training: "conv" (grouped lax.conv) |
    #                                   "taps" (49 shifted multiply-adds) | "mixed"; same params ("pallas": no grads)
    c.model.vision_pos_embed = False  # learned 2D position + camera embeddings on the vision tokens (the
    #                                   reference: none, the tokens carry no position)
    c.model.language = "neobert"    # "neobert" | "minilm" | "bert" | "one_hot" | "none" | "cached" (no encoder:
    #                                 the caller passes tokens of width model.language_dim)
    c.model.language_checkpoint = ""  # local/HF-cache checkpoint ("" = the kind's default; "random": random weights)
    c.model.language_dim = 0        # "cached" only: the width of the tokens passed in
    c.model.max_language_tokens = 32  # instruction tokens incl. [CLS]/[SEP] (the reference: 32)
    c.model.freeze_language = True  # True: tokens precomputed once per instruction; False: fine-tuned in-step
    c.model.head = "meanflow"       # dem_jax.heads.OBJECTIVES: "meanflow" | "flow_matching" | "diffusion" | "act"
    c.model.head_size = "new100m"   # "small" | "new100m" | "large" | "custom" (then head_dim/depth/heads)
    c.model.head_dim = 64           # custom head width d
    c.model.head_depth = 2          # custom head depth (cross blocks)
    c.model.head_heads = 4          # custom head attention heads
    c.model.head_dtype = "float32"  # head + JVP compute dtype in training
    c.model.gate_init = 0.0         # initial value of the head's cross-attention gates (the reference: 0)
    c.model.ratio_r_eq_t = 0.5      # MeanFlow: fraction of samples with r = t
    c.model.mf_mu = -0.4            # MeanFlow: logit-normal mean of the (r, t) draws (the reference: -0.4)
    c.model.mf_sigma = 1.0          # MeanFlow: logit-normal std of the (r, t) draws (the reference: 1.0)
    c.model.prediction = "u"        # MeanFlow network output: "u" (the reference) | "x" (the clean chunk)
    c.model.ratio_sampler = 0.0     # MeanFlow: fraction of samples at the sampler's own (r, t) points ((0, 1)
    #                                 for one step; the reference: 0)
    c.model.loss_space = "u"        # MeanFlow: squared error of the velocity ("u", the reference) or of the clean
    #                                 chunk ("x": t * (u - u_tgt), no 1 / t^2 weight of small t)
    c.model.tangent = "v"           # MeanFlow: JVP tangent of z, "v" = eps - x (the reference) or "model": the
    #                                 network's own instantaneous velocity u(z, t, t) (one more forward pass)
    c.model.onestep_weight = 0.0    # MeanFlow: weight of a direct regression of the one-step sample onto the
    #                                 data (one more forward pass; the reference: 0)
    c.model.dispersive_weight = 0.25  # MeanFlow: dispersive regulariser weight
    c.model.dispersive_tau = 0.5    # MeanFlow: dispersive temperature
    c.model.num_sample_steps = 1    # sampler steps (MeanFlow 1, flow matching 10, diffusion 16, ACT 1)
    c.model.diffusion_train_timesteps = 100  # diffusion head: DDPM training timesteps K
    c.model.replan_every = 8        # closed loop: execute this many actions of each chunk (H/2; 1 for H=1)

    c.optim = ml_collections.ConfigDict()
    c.optim.head_lr = 1e-4          # AdamW lr of the head
    c.optim.vision_lr = 5e-5        # AdamW lr of a fine-tuned vision (and language) tower
    c.optim.weight_decay = 1e-4     # decoupled weight decay on every trained parameter
    c.optim.b1 = 0.9                # Adam beta1
    c.optim.b2 = 0.95               # Adam beta2
    c.optim.eps = 1e-8              # Adam epsilon
    c.optim.schedule = "cosine"     # "cosine" (to 0 at total_steps) | "constant"
    c.optim.warmup_steps = 0        # linear warmup steps (the reference: none)
    c.optim.grad_clip = 1.0         # global-norm gradient clipping (0 disables)
    # Params the reference never updates (no grad in torch => AdamW skips them, no decay): ConvNeXt stage 4
    # and the final LayerNorm when stage 3 is tapped. Regexes on "a/b/c" param paths.
    c.optim.no_update_patterns = (r"^vision/stages_3/", r"^vision/layer_norm/")

    c.sharding = ml_collections.ConfigDict()
    c.sharding.fsdp_devices = 1     # devices per FSDP group (1 = pure data parallel)
    c.sharding.fsdp_min_mb = 4.0    # FSDP shards only params at least this large [MiB]

    c.checkpoint = ml_collections.ConfigDict()
    c.checkpoint.every = 5000       # save every N steps (and at the last step)
    c.checkpoint.keep = 3           # keep the latest k checkpoints
    c.checkpoint.keep_best = 1      # also keep the best k by mean training loss since the previous save
    c.checkpoint.async_save = True  # write checkpoints in the background

    c.log = ml_collections.ConfigDict()
    c.log.every = 50                # log metrics every N steps (JSONL, TensorBoard, progress bar)
    c.log.progress = True           # tqdm progress bar
    c.log.tensorboard = True        # TensorBoard scalars under <workdir>/tb
    c.log.jsonl = True              # <workdir>/metrics.jsonl
    c.log.curves = True             # <workdir>/curves.png drawn from it after each checkpoint and at the end

    c.eval = ml_collections.ConfigDict()
    c.eval.evaluator = "dem_jax.evaluation.hook:make_training_evaluator"  # "module:factory" ("" = none)
    c.eval.every = 0                # evaluate every N steps (0 = never)
    c.eval.episodes_per_task = 10   # closed-loop episodes per task
    c.eval.num_worlds = 16          # parallel MJX worlds per batch (the tasks run one after another in one env)
    c.eval.compute_dtype = ""       # "" = model.vision_dtype / head_dtype; "bfloat16": both, weights cast once
    return c


def to_dict(config) -> dict:
    """A ConfigDict (or a plain nested dict) as a plain nested dict of JSON-able values (tuples -> lists)."""
    d = config.to_dict() if hasattr(config, "to_dict") else config

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v
    return plain(copy.deepcopy(dict(d)))


def complete(config) -> dict:
    """``config`` (a saved tree, possibly from before some keys existed) with every missing key of
    :func:`base_config` filled in; a plain dict. Keys it has are kept as they are."""
    def merge(base: dict, over: dict) -> dict:
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
        return out
    return merge(to_dict(base_config()), to_dict(config))


def section(config, name: str) -> dict[str, Any]:
    """``complete(config)[name]`` (e.g. ``"model"``, ``"data"``)."""
    return complete(config)[name]
