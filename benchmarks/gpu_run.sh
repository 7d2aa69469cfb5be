#!/bin/bash
# One lent-GPU session of docs/performance.md, as consecutive device calls (a machine goes back after ~30 s idle).
# Prepare here first:
#   ../shared/tools/device-wheels.sh mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0 trimesh ml-collections av
#   python benchmarks/pack_wheels.py   # -> .whl/p1, .whl/p2: one xz tar of the installed packages without the
#                                      #    files the device never reads, in two <= 60 MB groups
#   python benchmarks/device_assets.py
# Device calls (carry [".whl/pN", ".gpu"]; N = the wheel group this call brings):   bash benchmarks/gpu_run.sh STEP N
#   infer 1   inference A/B of the ConvNeXt / packing variants (cached row), per-step row of the fastest,
#             its profile + compiled HLO (QUICK=1: the cached A/B only; PROFILE=0: no profile; DSF=1: also the
#             dynamic-slice-fusion row; NOTRITON=1: a row with cuBLAS instead of Triton GEMMs); no mujoco needed
#   train 2   (all groups copied) batch 8/32/128 throughput (conv depthwise, packed) + a 2-step full-size
#             train.py run -> /root/ck (the checkpoint the evaluation step loads)
#   wheels N  copy a wheel group only
#   demos 2   install the wheels, then demonstrations of every task at 256^2 from one mixed env (resumable: run it
#             again; DEMO_EPISODES per task, 100; DEMO_WORLDS per batch, 720; DEMO_PRESET, libx264's, veryfast;
#             DEMO_TIMEOUT s, 570; no new batch after DEMO_MINUTES, 7, so that the summaries, which split sim_s /
#             record_s, print)
#   record    (after the wheels) benchmarks/collect_record.py: 8 tasks x 128 worlds of recording on the host's
#             CPU alone: a pool of one thread per core (run J's best), with preset veryfast and ultrafast
#   eval      closed-loop evaluation of /root/ck (else of a random-init full-size DEM), x 100 episodes, 2 x 256^2
#             cameras: OpenDrawer alone (EVAL_ALONE=0: skipped), then all tasks with shared programs, the one
#             execution mode (run H: 9.1 min; DEM_JAX_MJX_IMPL=warp: Warp physics), EVAL_TIMEOUT s (in the
#             background 1500: the job outlives its call, polls fetch eval_tasks.tgz), then the 8-step cold / warm
#             pair
#   sim       envs.bench: 1024 worlds with cameras at 256^2 and 4096 worlds physics-only, JAX then Warp impl
#             (SIM_TIMEOUT: seconds per run, 250)
# Results land in $OUT (<= 8 files come back); log.txt holds everything printed.
# Background form (a job started with setsid outlives its call while the machine stays warm, so the
# wheel transfers overlap the inference A/B):
#   bg-infer 1   copy the repo to /root/repo, start QUICK=1 infer there in the background (QUICK= bg-infer: all of
#                infer; with a short budget: 'QUICK= bash benchmarks/gpu_run.sh bg-infer; bash benchmarks/gpu_run.sh poll infer')
#   bg-eval 2    install the wheels, wait for the infer job, start eval in the background, wait for it
#   bg-e2e       (after wheels 1 and wheels 2; carry .gpu: the real MiniLM) install the wheels, start the end-to-end
#                run (dem.py:mid: demos of one mixed env -> ~10 min training, the evaluation's programs compiled
#                beside it -> eval; E2E_ARGS: more train.py overrides; E2E_MIXED=0: the demos from one env per
#                task; E2E_PRECOMPILE=0: no compile beside the training)
#   serve        (after wheels 1, wheels 2 + .whl/s1's openpi-client; carry .gpu) serve_latency.py on the GPU
#   poll NAME    wait until ~570 s into the call for background job NAME (infer | eval | e2e), copy its outputs
# Budget: each refused start costs 90-180 s of the session's 30 min and a start ~1-6 min of held time; the
# wheels + eval plan needs ~12 min after the start, so with less left run only the wheel-less step (infer).
# With <= ~420 s left a start may be refused outright ("too little device-machine time"; seen at 269, 299, 329 and
# 419 s), and that answer still costs 90-180 s.
export PYTHONPATH=$PWD/.gpu/site:/tmp/site:$PYTHONPATH PYTHONUNBUFFERED=1 DEM_JAX_CACHE=/root/xla_cache
mkdir -p /root/work /root/whl
say() { echo "=== $(date -u +%H:%M:%S) $*" | tee -a "$OUT/log.txt"; }
run() {  # Warp's "Module ... (compiled)" lines stay: they show a kernel build (the first use on a machine).
  # Warp's repeated warnings (contact "overflow": dropped contacts, the run is not valid; "solver iterations
  # limit reached") print 3 times each, then a count at the end: before 2026-12-21 overflow lines were dropped.
  say "$*"; ( "$@" ) 2>&1 | awk '/\(cached\)$/ && /^Module / {next}
    /overflow|iterations limit/ {k = /overflow/ ? "overflow" : "solver iterations limit"; if (++n[k] > 3) next}
    {print; fflush()} END {for (k in n) print "=== " n[k] " line(s) of Warp warning: " k}' \
    | tee -a "$OUT/log.txt"; return "${PIPESTATUS[0]}"; }
step=$1; group=$2
bg() {  # bg NAME STEP: run "gpu_run.sh STEP" from /root/repo in a new session, outputs in /root/work/NAME
  mkdir -p /root/work/"$1"; rm -f /root/work/"$1".done; say "background $1: gpu_run.sh $2"  # no stale .done
  (cd /root/repo && OUT=/root/work/$1 setsid nohup bash -c "bash benchmarks/gpu_run.sh $2; echo exit \$? > /root/work/$1.done" \
    > /root/work/"$1".log 2>&1 < /dev/null &)
}
copy_repo() {  # this call's checkout (without the wheels) -> /root/repo, where background jobs run
  rm -rf /root/repo && mkdir -p /root/repo && cp -r $(ls -A | grep -v '^.whl$') /root/repo/
}
copy_out() {  # copy_out NAME: job NAME's log and output files (so far) -> $OUT
  for f in /root/work/"$1"/*; do [ -e "$f" ] && cp "$f" "$OUT/$([ "${f##*/}" = log.txt ] && echo "$1_log.txt" || echo "${f##*/}")"; done
  tail -c 20000 /root/work/"$1".log > "$OUT/$1.log"
  [ "$1" = e2e ] && cp /root/mid/metrics.jsonl "$OUT/mid_metrics.jsonl" 2>/dev/null  # the curve so far (run M lost it)
  [ -d /root/ev/tasks ] && tar czf "$OUT/eval_tasks.tgz" -C /root ev/tasks 2>/dev/null  # the tasks finished so far
  [ -d /root/mid/eval/tasks ] && tar czf "$OUT/e2e_eval_tasks.tgz" -C /root/mid eval/tasks 2>/dev/null  # e2e's too
}
poll() {  # poll NAME SECONDS: wait for job NAME, copying its outputs to $OUT every 30 s (a cut-off call keeps them)
  for ((i = 0; i < $2; i += 5)); do [ -e /root/work/"$1".done ] && break; sleep 5; ((i % 30 == 0)) && copy_out "$1"; done
  copy_out "$1"
  if [ -e /root/work/"$1".done ]; then say "$1 done: $(cat /root/work/"$1".done)"; else say "$1 still running"; fi
}
[[ "$group" =~ ^[0-9]+$ ]] && cp .whl/[gp]"$group"/* /root/whl/  # the group this call carried
case "$step" in
  infer)
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee -a "$OUT/log.txt"
    run timeout 420 python -m dem_jax.bench latency --config full --rows cached --json "$OUT/lat_cached.json" \
      --variants "${VARIANTS:-taps+packed,taps+packedsmall,taps+packedsmall+fold,mixed+packedsmall+fold,pallas+packedsmall+fold,taps+packed+fold}"
    best=$(python - "$OUT/lat_cached.json" <<'PY'
import json, sys
rows = [r for r in json.load(open(sys.argv[1]))["rows"] if "error" not in r]
print(min(rows, key=lambda r: r["median_ms"])["variant"] if rows else "taps+packed")
PY
)
    echo "$best" > /root/work/best.txt; say "fastest cached variant: $best"
    # packed weights cost ~100 device copies per call (run D's profile; run D guessed cuBLAS operands sliced out
    # of the buffer): XLA's dynamic-slice fusion lets a library call read its slice in place
    # (run E, 2026-12-19: no gain, so only with DSF=1)
    [ -n "$DSF" ] && XLA_FLAGS="$XLA_FLAGS --xla_gpu_enable_dynamic_slice_fusion=true" run timeout 150 python -m dem_jax.bench \
      latency --config full --rows cached --json "$OUT/lat_cached_dsf.json" --variants "$(echo taps+packed,$best | tr , "\n" | sort -u | paste -sd,)"
    # run I's compiled HLO: the copies feed Triton GEMM fusions (126 of 129), which dynamic-slice fusion does not
    # cover; NOTRITON=1: a process with cuBLAS GEMMs instead, which may read the packed slices in place
    notriton="--xla_gpu_enable_triton_gemm=false --xla_gpu_enable_dynamic_slice_fusion=true"
    [ -n "$NOTRITON" ] && XLA_FLAGS="$XLA_FLAGS $notriton" run timeout 150 python -m dem_jax.bench latency \
      --config full --rows cached --json "$OUT/lat_cached_notriton.json" \
      --variants "$(echo taps+packed,$best | tr , "\n" | sort -u | paste -sd,)"
    [ -n "$QUICK" ] && exit 0  # QUICK=1: the cached A/B only
    run timeout 110 python -m dem_jax.bench latency --config full --rows per-step --json "$OUT/lat_perstep.json" \
      --variants "$best"
    [ "${PROFILE:-1}" = 0 ] && exit 0  # PROFILE=0: no profile
    run timeout 110 python -m dem_jax.bench.profiling --config full --variant "$best" --calls 30 --out /root/work/prof
    cp /root/work/prof/profile_summary.json "$OUT/prof_best.json"; gzip -c /root/work/prof/hlo.txt > "$OUT/hlo_best.txt.gz" ;;
  train)
    bash benchmarks/gpu_run.sh install || exit 1
    run timeout 240 python -m dem_jax.bench latency --config full --rows cached --batch 8,32,128 --warmup 10 \
      --iters 50 --variants conv+packed --json "$OUT/lat_batch.json"
    run timeout 300 python train.py --config dem.py:synthetic --workdir /root/ck --config.model.language_checkpoint=random --config.log.tensorboard=False --config.log.progress=False --config.total_steps=2 --config.checkpoint.every=2 --config.checkpoint.async_save=False --config.log.every=10
    cp /root/ck/metrics.jsonl "$OUT/ck_metrics.jsonl" ;;
  wheels) ls /root/whl | tee -a "$OUT/log.txt" ;;
  bg-infer)
    copy_repo && QUICK=${QUICK-1} VARIANTS=$VARIANTS bg infer infer ;;  # QUICK= (empty): the full infer step
  bg-eval)
    bash benchmarks/gpu_run.sh install; [ -d /root/work/infer ] && poll infer 360
    copy_repo && EVAL_TIMEOUT=${EVAL_TIMEOUT:-1500} bg eval eval; poll eval $((${DEADLINE:-570} - SECONDS)) ;;
  e2e)  # dem.py:mid: demos of every task (8 collectors, 128^2) -> 10 min of training -> evaluation (shared programs)
    # Sized for one session's 30 min (run J: 14 tasks x 50 demos of 64 worlds took 10.7 min on a fresh machine, so
    # 18 x 50 + 11.5 min of training + a cold evaluation compile would not fit): E2E_DEMOS demos per task from
    # E2E_WORLDS worlds (30 / 40), E2E_EPISODES evaluation episodes per task (50).
    # The demos come from one mixed env of all tasks (one compile instead of 18: dem_jax.data.collect's default;
    # E2E_MIXED=0: one env per task). A failure before the first checkpoint (runs I and J: the collection) gets one
    # retry; the datasets resume.
    t="python train.py --config dem.py:mid --workdir /root/mid --config.data.dataset_dir=/root/data_mid --config.log.tensorboard=False --config.log.progress=False --config.checkpoint.async_save=False"
    # generate_if_missing: a dataset_dir given on the command line that does not exist is an error without it
    t="$t --config.data.generate_if_missing=True --config.data.collect.episodes_per_task=${E2E_DEMOS:-30}"
    t="$t --config.data.collect.num_worlds=${E2E_WORLDS:-40} $E2E_ARGS"  # E2E_ARGS: more train.py overrides
    t="$t --config.data.collect.preset=${E2E_PRESET:-veryfast}"  # E2E_PRESET: libx264's preset (veryfast)
    m=$([ "${E2E_MIXED:-1}" = 1 ] && echo True || echo False)
    n=${E2E_EPISODES:-50}
    e="python evaluate.py --checkpoint /root/mid --tasks all --episodes $n --num-envs $n --resolution 128 --videos 1 --out /root/mid/eval"
    # The evaluation's programs compile beside the training (E2E_PRECOMPILE=0: not), from its first finished
    # checkpoint, into the same persistent cache (evaluate.py --compile-only; GPU memory on demand from what the
    # training left), so the evaluation after it loads them instead of compiling (run H: 132 s cold, 17.5 s loaded)
    ck() { ls /root/mid/checkpoints 2>/dev/null | grep -qx '[0-9][0-9]*'; }  # a finished one (not a tmp dir)
    rm -f /root/work/e2e_trained
    [ "${E2E_PRECOMPILE:-1}" = 1 ] && (until ck || [ -e /root/work/e2e_trained ]; do sleep 10; done
      if ck; then say "compiling the evaluation beside the training"
        XLA_PYTHON_CLIENT_PREALLOCATE=false timeout 900 $e --compile-only > "$OUT/precompile.log" 2>&1
        say "precompile exit $?"; fi) &
    run $t --config.data.collect.mixed=$m || ck || run $t
    touch /root/work/e2e_trained; wait  # the precompile, if it still runs
    cp /root/mid/metrics.jsonl "$OUT/mid_metrics.jsonl"; cp /root/mid/curves.png "$OUT/mid_curves.png" 2>/dev/null
    run timeout 900 $e  # the tasks share one env and its programs (run H's form), loaded from the precompile
    cp /root/mid/eval/results.json /root/mid/eval/results.md "$OUT"/ ;;
  bg-e2e)
    bash benchmarks/gpu_run.sh install
    copy_repo && bg e2e e2e; poll e2e $((${DEADLINE:-570} - SECONDS)) ;;
  poll) poll "$group" $((${DEADLINE:-570} - SECONDS)) ;;
  serve)  # (after wheels 1 and wheels 2, the openpi-client wheel copied to /root/whl; carry .gpu: the real MiniLM)
    # benchmarks/serve_latency.py: openpi's WebsocketClientPolicy against python -m dem_jax.serve on this GPU, beside
    # the bare Policy.act, batch 1 (SERVE_CONFIG, dem.py:mid: ConvNeXt-T + small head at 128^2, random weights)
    bash benchmarks/gpu_run.sh install || exit 1
    python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /root/whl/openpi_client-*.whl
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee -a "$OUT/log.txt"
    # two processes (the client's Policy.act and the server) share the card: no preallocation of 75 % each
    XLA_PYTHON_CLIENT_PREALLOCATE=false run timeout 420 python benchmarks/serve_latency.py \
      --random-init "${SERVE_CONFIG:-dem.py:mid}" --iters "${SERVE_ITERS:-300}" --warmup 30 --json "$OUT/serve_latency.json" ;;
  install|demos)
    if [ -e /root/whl/site.tar.xz.part00 ]; then  # pack_wheels.py's layout: one xz tar of site-packages
      n=$(ls /root/whl/site.tar.xz.part* | wc -l); say "unpacking $n wheel part(s)"
      cat /root/whl/site.tar.xz.part* | python3 -c "import sys, tarfile
tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site', filter='fully_trusted')" || exit 1
    else  # device-wheels.sh's layout: wheels, split ones as .partNN
      (cd /root/whl && for f in *.part00; do [ -e "$f" ] || continue; w=${f%.part00}; cat "$w".part* > "$w" && rm "$w".part*; done)
      python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site /root/whl/*.whl
    fi
    python -c "import mujoco, warp, av, ml_collections, mujoco.mjx; print('wheels ok', mujoco.__version__)" 2>&1 | tail -1 | tee -a "$OUT/log.txt"
    [ "${PIPESTATUS[0]}" = 0 ] || exit 1
    [ "$step" = install ] && exit 0
    run timeout "${DEMO_TIMEOUT:-570}" python -m dem_jax.data.collect --tasks all --episodes "${DEMO_EPISODES:-100}" \
      --resolution 256 --num-worlds "${DEMO_WORLDS:-720}" --preset "${DEMO_PRESET:-veryfast}" \
      --max-minutes "${DEMO_MINUTES:-7}" --out /root/data ;;
  record)  # the host's recording cost alone (no simulator; needs the wheels installed): run J's best (a shared pool
    # of one thread per core, 67.5-68.0 s), with libx264's veryfast and ultrafast presets (docs/data.md)
    r="run timeout 150 python benchmarks/collect_record.py --worlds 128 --tasks 8" c=$(nproc)
    $r --encode-threads $c; $r --encode-threads $c --preset ultrafast ;;
  eval)
    src="--random-init dem.py:synthetic --set model.language_checkpoint=random"
    [ -d /root/ck/checkpoints ] && src="--checkpoint /root/ck"
    args="$src --tasks all --episodes 100 --num-envs 100 --resolution 256 --videos 0 --compute-dtype bfloat16"
    args="$args --out /root/ev"
    # OpenDrawer alone (a fresh machine's first-use builds), every task (saved per task in /root/ev/tasks,
    # OpenDrawer kept), then OpenDrawer's 8-step program twice in an empty XLA cache (cold compile vs cache load).
    # The history (runs E and G) is in docs/performance.md, "Closed-loop evaluation".
    if [ "${EVAL_ALONE:-1}" = 1 ]; then  # EVAL_ALONE=0: straight to all tasks (they pay the first-use builds too)
      run timeout 420 python evaluate.py ${args/--tasks all/--tasks OpenDrawer}
      cp /root/ev/results.json "$OUT/eval_one_results.json" 2>/dev/null
    fi
    # The tasks share one env and its programs (one compile for all: the one execution mode, docs/evaluation.md)
    run timeout ${EVAL_TIMEOUT:-$((580 - SECONDS))} python evaluate.py $args
    cp /root/ev/results.json "$OUT/eval_tasks_results.json" 2>/dev/null
    rm -rf /root/xla_split  # empty at the cold run (a re-run of this step would find it filled)
    for k in cold warm; do
      DEM_JAX_CACHE=/root/xla_split run timeout 300 python evaluate.py ${args/--tasks all/--tasks OpenDrawer} \
        --max-steps 8 --out /root/ev_$k
      cp /root/ev_$k/results.json "$OUT/eval_8steps_${k}_results.json" 2>/dev/null
    done ;;
  sim)
    t=${SIM_TIMEOUT:-250}  # seconds per run
    run timeout $t python -m envs.bench --worlds 1024 --resolution 256 --steps 16 --impl jax
    # the Warp impl with the env's contact buffers and per-world static geoms (valid since 2026-12-17)
    run timeout $t python -m envs.bench --worlds 1024 --resolution 256 --steps 16 --impl warp
    run timeout $t python -m envs.bench --worlds 4096 --resolution 64 --steps 16 --physics-only --impl jax
    run timeout $t python -m envs.bench --worlds 4096 --resolution 64 --steps 16 --physics-only --impl warp ;;
  *) echo "usage: bash benchmarks/gpu_run.sh infer|train|wheels|install|demos|eval|sim|bg-infer|bg-eval|poll [wheel group | job]"; exit 2 ;;
esac
