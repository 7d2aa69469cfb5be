"""DEM: the paper's recipe (DINOv3 ConvNeXt-B fine-tuned, NeoBERT frozen, new100m MeanFlow head, chunk 16).

Run:
  python train.py --config dem.py --workdir runs/dem                      # the paper's DEM
  python train.py --config dem.py:tiny                                    # CPU-sized, generates its own demos
  python train.py --config dem.py:test                                    # seconds-long synthetic smoke run
  python train.py --config dem.py --config.batch_size=128 --config.optim.head_lr=2e-4   # overrides
Variants (``:arg``): ``tiny`` (small ConvNeXt + small head + embedded MiniLM, 64^2 images, 2 tasks, minutes on
CPU), ``test`` (synthetic data, microscopic model; tests), ``synthetic`` (the full model on synthetic batches,
for benchmarking without a dataset), ``mid`` (ConvNeXt-T + small head at 128^2 on all 18 tasks, generates 50 demos
per task with 8 collectors, stops after 10 minutes: the end-to-end GPU run). Ablation rows live in
``configs/ablations/``.
"""
import ml_collections

TINY_TASKS = ("OpenDrawer", "TurnOnSinkFaucet")  # two registered envs.TASKS with reliable experts
# every implemented task (envs.TASKS; a test keeps them equal)
MID_TASKS = ("OpenDrawer", "TurnOnSinkFaucet", "TurnOnMicrowave", "NavigateKitchen", "PickPlaceCounterToCabinet",
             "CoffeeSetupMug", "OpenCabinet", "TurnOffStove", "PickPlaceDrawerToCounter", "PickPlaceCounterToStove",
             "CloseFridge", "TurnOnElectricKettle", "SlideDishwasherRack", "OpenStandMixerHead", "CloseBlenderLid",
             "CloseToasterOvenDoor", "PickPlaceSinkToCounter", "PickPlaceToasterToCounter")


def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.seed = 0                      # PRNG seed: init, per-step noise (fold_in(step)), data order
    c.total_steps = 300_000         # optimizer steps; the cosine schedule reaches 0 here
    c.batch_size = 64               # global batch (split over all devices; must divide evenly)
    c.max_minutes = 0.0             # stop with a checkpoint after this much training wall time [min] (0 = off;
                                    # the lr schedule still spans total_steps; a re-run resumes)

    c.data = ml_collections.ConfigDict()
    c.data.source = "lerobot"       # "lerobot" (kitchen demos on disk) | "synthetic" (generated batches)
    c.data.dataset_dir = "data/kitchen"   # LeRobot dataset root (meta/info.json, data/, videos/)
    c.data.tasks = ()               # task names to train on (empty = every task of the dataset)
    c.data.image_size = 256         # model input resolution [px] (frames are resized, antialiased)
    c.data.num_cameras = 2          # cameras per frame (0: scene, 1: wrist), concatenated along tokens
    c.data.num_tasks = 2            # synthetic source only: number of tasks
    c.data.chunk = 16               # action chunk length H
    c.data.state_dim = 16           # proprio dimension
    c.data.action_dim = 12          # action dimension
    c.data.num_workers = 2          # lerobot loader: video decode threads
    c.data.generate_if_missing = False    # collect demos with the scripted experts if dataset_dir is absent
    c.data.collect = ml_collections.ConfigDict()
    c.data.collect.episodes_per_task = 50  # demonstrations per task when generating
    c.data.collect.resolution = 256  # render resolution of generated demos [px]
    c.data.collect.num_worlds = 8    # parallel MJX worlds per task while collecting
    c.data.collect.seed = 0          # collection seed (scene layouts)
    c.data.collect.workers = 1       # tasks collected at once (threads; their compiles overlap)
    c.data.collect.mixed = False     # all tasks in ONE env and its programs (one compile; num_worlds x tasks
    #                                  worlds per batch; envs.collect --mixed; workers then unused)
    c.data.collect.refill = False    # with mixed: a finished world starts its next episode at once (envs.collect
    #                                  --refill: a batch runs until every quota is met, not its slowest world)
    c.data.collect.encode_procs = 0  # video encoders in this many processes (envs.collect --encode-procs; 0: in
    #                                  threads of the collector's process; the same files either way)
    c.data.collect.preset = "veryfast"  # libx264 speed preset of the demo videos (ultrafast: less host time per
    #                                     frame, ~1.9x the bytes)

    c.model = ml_collections.ConfigDict()
    c.model.vision = "dinov3_convnext_base"   # dem_jax.vision.NAMES entry
    c.model.vision_checkpoint = ""  # local HF-format DINOv3 checkpoint dir ("" = random init)
    c.model.vision_out_stage = 3    # ConvNeXt stage whose tokens are used (the paper: stage 3, 512-d, stride 16)
    c.model.freeze_vision = False   # True: no gradient, no optimizer state for the vision tower
    c.model.vision_dtype = "bfloat16"  # vision compute dtype ("bfloat16" | "float32"); params stay fp32
    c.model.language = "neobert"    # "neobert" | "minilm" | "bert" | "one_hot" | "none"
    c.model.language_checkpoint = ""  # local/HF-cache checkpoint ("" = the kind's default; "random": random weights)
    c.model.freeze_language = True  # True: tokens precomputed once per instruction; False: fine-tuned in-step
    c.model.head = "meanflow"       # "meanflow" | "flow_matching" | "diffusion" | "act"
    c.model.head_size = "new100m"   # "small" | "new100m" | "large" | "custom" (then head_dim/depth/heads)
    c.model.head_dim = 64           # custom head width d
    c.model.head_depth = 2          # custom head depth (cross blocks)
    c.model.head_heads = 4          # custom head attention heads
    c.model.head_dtype = "float32"  # head + JVP compute dtype
    c.model.ratio_r_eq_t = 0.5      # MeanFlow: fraction of samples with r = t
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
    c.eval.num_worlds = 16          # parallel MJX worlds during evaluation (per task with one_program)
    c.eval.one_program = False      # all tasks in one mixed batch: one compile instead of one per task
    c.eval.compute_dtype = ""       # "" = model.vision_dtype / head_dtype; "bfloat16": both, weights cast once

    if arg in (None, ""):
        return c
    if arg == "tiny":
        return _tiny(c)
    if arg == "test":
        return _test(c)
    if arg == "synthetic":
        c.data.source = "synthetic"
        return c
    if arg == "mid":
        return _mid(c)
    raise ValueError(f"unknown dem.py variant {arg!r}; expected one of: tiny, test, synthetic, mid")


def _mid(c):
    """Mid-size DEM for a short one-GPU run end to end: demos of every task at 128^2 -> 10 min of training."""
    c.total_steps = 20_000
    c.max_minutes = 10.0
    c.data.dataset_dir = "data/kitchen_mid"
    c.data.tasks = MID_TASKS
    c.data.image_size = 128
    c.data.num_workers = 8
    c.data.generate_if_missing = True
    c.data.collect.episodes_per_task = 50
    c.data.collect.resolution = 128
    c.data.collect.num_worlds = 64
    c.data.collect.workers = 8
    c.model.vision = "dinov3_convnext_tiny"
    c.model.language = "minilm"
    c.model.head_size = "small"
    c.optim.head_lr = 3e-4
    c.optim.vision_lr = 1e-4
    c.checkpoint.every = 1000
    c.log.every = 50
    return c


def _tiny(c):
    c.total_steps = 600
    c.batch_size = 16
    c.data.dataset_dir = "data/kitchen_tiny"
    c.data.tasks = TINY_TASKS
    c.data.image_size = 64
    c.data.generate_if_missing = True
    c.data.collect.episodes_per_task = 10
    c.data.collect.resolution = 64
    c.data.collect.num_worlds = 10
    c.data.collect.mixed = True        # both tasks from one env: one compile (CPU: 100.5 s vs 139.9 s)
    c.model.vision = "convnext_test"
    c.model.vision_dtype = "float32"   # bf16 is emulated (slow) on CPU
    c.model.language = "minilm"
    c.model.head_size = "custom"
    c.model.head_dim = 128
    c.model.head_depth = 2
    c.model.head_heads = 4
    c.optim.head_lr = 3e-4
    c.optim.vision_lr = 3e-4
    c.checkpoint.every = 200
    c.log.every = 10
    return c


def _test(c):
    c.total_steps = 20
    c.batch_size = 4
    c.data.source = "synthetic"
    c.data.image_size = 32
    c.data.chunk = 4
    c.model.vision = "convnext_test"
    c.model.vision_dtype = "float32"
    c.model.language = "one_hot"
    c.model.head_size = "custom"
    c.model.head_dim = 32
    c.model.head_depth = 1
    c.model.head_heads = 2
    c.model.replan_every = 2
    c.optim.head_lr = 1e-3
    c.optim.vision_lr = 1e-3
    c.checkpoint.every = 10
    c.checkpoint.async_save = False
    c.log.every = 1
    c.log.progress = False
    c.log.tensorboard = False
    c.log.curves = False            # tests: no picture per run (tests/test_train_loop.py draws one)
    return c
