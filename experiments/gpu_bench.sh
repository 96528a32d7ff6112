#!/usr/bin/env bash
# The GPU measurements behind docs/performance.md, docs/results.md and docs/scaling.md.
#
#   bash experiments/gpu_bench.sh STAGE OUT_DIR [STEPS]
#   bash experiments/gpu_bench.sh list          # the stages, one line each
#
# Each stage fits a 10-minute limit. Every step has its own timeout (a step that
# fails or runs out of time does not stop the rest) and writes under
# $WORK/<step>/ (default: a new /tmp/foda_work.XXXXXX per invocation, so a second
# stage on the same machine starts clean). After every step, everything but
# checkpoints, policy parameters and TensorBoard events (the policies' JSON stays)
# is copied to $WORK/_out/<step>/ and packed into OUT_DIR/bundle.tgz (unpack with
# `tar xzf bundle.tgz`), so a stage stopped early still leaves what it measured;
# stages.log warns when the bundle passes BUNDLE_WARN_MB (15); start/end times and
# each step's last log lines go to OUT_DIR/stages.log.
#
# The XLA compilation cache is seeded from $XLA_SEED (default .xla_cache) and the
# newest entries, up to $XLA_PACK_MB (14) MB (which keeps the archive under 16 MiB),
# are packed back into OUT_DIR/xla_cache.tgz after every step: unpack it into
# .xla_cache/ and the next machine loads, rather than compiles, every unchanged program.
# PY picks the interpreter (default python3); STEP_LIMIT (seconds) caps every
# step's timeout.
set -u

STAGES="train    the CLI as users run it: versions, cheetah-run FoDA (1 env) and humanoid SAC (16 envs);
         CHEETAH_STEPS (30000), HUMANOID_STEPS (64000), RUN_LIMIT (150 s per run)
learner  the updates and seeds sections at their full-mode sizes (about 4 minutes)
seeds    the seeds section at SEED_COUNTS (32): foda and sac, foda bf16 and bf16 flat-adam
sim      the simulator alone at 1024 envs: humanoid and cheetah-run, zero and uniform actions, the adapter alone
e2e      humanoid, 16 envs, one update per env step, learning-only chunk: sac and foda (E2E_METHODS),
         each in float32 and with flat Adam (4 processes, about 7 minutes)
wide     e2e and sim at 1024 envs, one update per iteration (WIDE_LIMIT, 330 s)
peer     Brax's own SAC trainer, then our matching e2e row, in one process (PEER_LIMIT, 360 s)
cmdbuf   the humanoid n=16 e2e row as is, then with XLA command buffers for loops and conditionals (CB_FLAGS)
kernels  the compiled learn step's kernel counts (experiments.diagnostics.kernel_count, sac and foda)
profile  jax.profiler summaries of one humanoid chunk (16 envs) with and without the run vmap, and one
         cheetah-run chunk at 1024 envs and one update per iteration
prof20   jax.profiler summaries of the 20-run program's parts: the FoDA learner alone vmapped over 20 runs
         (metrics of every update, then of the last only), and the rate20 program's learning chunk (16
         iterations per call, --train-metrics last); kernels by kind
xla20    the FoDA learner vmapped over 20 runs (metrics of the last update), one process per XLA_SETS entry
         (';'-separated; each entry is env assignments, e.g. XLA_FLAGS=--xla_gpu_triton_gemm_any=true, or
         'default': the programs' own options), steps xla20_<k> (k = the entry's position), XLA_LIMIT (60 s) each
sched    XLA's command-buffer modes, serial against concurrent, on that learner in one process
         (experiments.diagnostics.schedule_check: updates/s, temporary memory, bit-for-bit repeats), SCHED_LIMIT (240 s)
groups   the paper's comparison's learner (sac, lfiw, remert, foda x 5 runs, metrics of the last update) as one
         union program and grouped by auxiliary networks (bench --sections groups), GROUPS_LIMIT (150 s)
resume   straight run against half + resume, pendulum FoDA (bit-identical final state expected)
rho      cheetah-run, sac/lfiw/remert/remern/foda x 1 seed in one program, paper preset, 1 env,
         RHO_STEPS (20000): the timing.csv behind docs/scaling.md's rho_shared(5)
compare  TASKS (cheetah-run) x METHOD (sac,lfiw,remert,foda) x NUM_SEEDS (3) in one program per task,
         STEPS env steps, NUM_ENVS (1) envs per run, SUITE (dmc), BUFFER (STEPS + 50000),
         CHUNK_STEPS (STEPS/20), MAX_MINUTES (8.6), LIMIT (560 s), NAME (compare), EXTRA (more flags)
dmc20    the paper's DMC comparison as far as one job goes: TASKS (cheetah-run) x METHOD
         (sac,lfiw,remert,foda,foda-lr) x 5 seeds in one program per task, 16 envs per run, one update per
         env step, small preset, buffer BUFFER (400000), warm-up = chunk = 10000 steps (two chunk programs
         compile), eval every 20000 steps, STEPS (400000) or until MAX_MINUTES (7.6), LIMIT (540 s),
         EXTRA (more flags, e.g. --train-metrics=last --precompile);
         several comma-separated TASKS run as processes side by side (their compiles overlap; each gets
         0.9/N of the GPU's memory), steps dmc20_TASK
rate20   the 20-run union program's rate: cheetah-run, sac,lfiw,remert,foda x 5 seeds, NUM_ENVS (16) envs per
         run, one update per env step, small preset, buffer 1M, STEPS (24000) per run, warm-up = chunk = 4000;
         one process per VARIANTS entry DTYPE:METRICS (float32:mean float32:last), RATE_LIMIT (250 s) each
         (its two chunk programs compile in about 95-110 s), EXTRA (more flags); timing.csv has each
         chunk's env-steps/s summed over the runs
maze     the Maze MDP checks (experiments.maze, CPU-sized; MAZE_QUICK=1 for its quick mode)
quick    the benchmark's CPU quick mode (python -m experiments.bench --quick)"

stage=${1:-}
if [ -z "$stage" ] || [ "$stage" = list ] || [ "$stage" = -h ] || [ "$stage" = --help ]; then
  echo "usage: bash experiments/gpu_bench.sh STAGE OUT_DIR [STEPS]"; echo "$STAGES"
  if [ -z "$stage" ]; then exit 2; else exit 0; fi
fi
known=$(echo "$STAGES" | grep -o '^[a-z0-9]*' | tr '\n' ' ')
case " $known " in
  *" $stage "*) ;;
  *) echo "gpu_bench.sh: unknown stage '$stage' (stages: ${known% })" >&2; exit 2 ;;
esac
out=${2:?gpu_bench.sh: OUT_DIR missing (bash experiments/gpu_bench.sh STAGE OUT_DIR [STEPS])}
steps=${3:-100000}
case $steps in ''|*[!0-9]*) echo "gpu_bench.sh: STEPS must be a positive integer, got '$steps'" >&2; exit 2 ;; esac

work=${WORK:-$(mktemp -d /tmp/foda_work.XXXXXX)}
pack=$work/_out
py=${PY:-python3}
mkdir -p "$out" "$work" "$pack"

log() { echo "$(date +%T) $*" | tee -a "$out/stages.log"; }

pack_cache() {  # the newest cache entries up to $XLA_PACK_MB MB into OUT/xla_cache.tgz
  local dir=$JAX_COMPILATION_CACHE_DIR cap=$((${XLA_PACK_MB:-14} * 1048576)) total=0 f s
  local tag=$BASHPID  # steps side by side pack under their own names, then rename
  local list=$work/_cache_list.$tag
  [ -d "$dir" ] || return 0
  (cd "$dir" && find . -type f -printf '%T@ %s %P\n' | sort -rn) | while read -r _ s f; do
    [ $((total + s)) -gt "$cap" ] && continue
    total=$((total + s)); echo "$f"
  done > "$list"
  [ -s "$list" ] || return 0
  tar czf "$out/.xla_cache.$tag.tgz" -C "$dir" -T "$list" && mv -f "$out/.xla_cache.$tag.tgz" "$out/xla_cache.tgz"
}

step() {  # step NAME TIMEOUT_S CMD...: run CMD under a timeout, then pack its outputs
  local name=$1 limit=$2; shift 2
  if [ -n "${STEP_LIMIT:-}" ] && [ "$STEP_LIMIT" -lt "$limit" ]; then limit=$STEP_LIMIT; fi
  mkdir -p "$pack/$name" "$work/$name"
  log "start $name (limit ${limit}s): $*"
  local t0=$SECONDS
  timeout --signal=INT --kill-after=15 "$limit" "$@" >"$pack/$name/log.txt" 2>&1
  local rc=$?
  log "end   $name rc=$rc in $((SECONDS - t0))s"
  (cd "$work/$name" && find . -path '*/checkpoints' -prune -o -path '*/tb' -prune -o \
     \( -path '*/policies/*' -type f ! -name '*.json' \) -prune -o -type f -size -8M -print |
     while read -r f; do f=${f#./}; mkdir -p "$pack/$name/$(dirname "$f")"; cp "$f" "$pack/$name/$f"; done)
  tr '\r' '\n' < "$pack/$name/log.txt" | grep -v '^ *$' | tail -n 4 | sed 's/^/    /' | tee -a "$out/stages.log"
  # steps side by side each pack everything so far: write aside, then rename (atomic)
  cp "$out/stages.log" "$pack/stages.log" && tar czf "$out/.bundle.$BASHPID.tgz" -C "$pack" . &&
    mv -f "$out/.bundle.$BASHPID.tgz" "$out/bundle.tgz"
  local mb=$(( $(stat -c %s "$out/bundle.tgz" 2>/dev/null || echo 0) / 1048576 ))
  [ "$mb" -ge "${BUNDLE_WARN_MB:-15}" ] && log "warning: bundle.tgz is $mb MB"
  pack_cache
}

export JAX_COMPILATION_CACHE_DIR=${XLA_CACHE:-/tmp/foda_xla_cache}
seed=${XLA_SEED:-.xla_cache}
if [ -d "$seed" ]; then
  mkdir -p "$JAX_COMPILATION_CACHE_DIR" && cp -r "$seed"/. "$JAX_COMPILATION_CACHE_DIR"/
  log "xla cache: seeded $(find "$seed" -type f | wc -l) files from $seed"
fi

bench() {  # bench NAME TIMEOUT_S BENCH_ARGS...: one experiments.bench process
  local name=$1 limit=$2; shift 2
  step "$name" "$limit" $py -m experiments.bench --out "$work/$name/res" "$@"
}

case $stage in
  train)
    step versions 60 $py -c "import jax, jaxlib, flax, optax, brax, mujoco; \
print(jax.__version__, jaxlib.__version__, flax.__version__, optax.__version__, brax.__version__, mujoco.__version__); \
print(jax.devices(), jax.devices()[0].device_kind)"
    cs=${CHEETAH_STEPS:-30000}; hs=${HUMANOID_STEPS:-64000}; lim=${RUN_LIMIT:-150}
    step cheetah_foda "$lim" $py -m foda_jax.train --env=cheetah-run --method=foda --steps="$cs" --preset=small \
      --buffer-size=100000 --fast-size=10000 --checkpoint-every=100000000 --warmup=5000 --chunk-steps=5000 \
      --eval-every=$((cs / 2)) --eval-episodes=4 --no-progress --run-dir "$work/cheetah_foda/run"
    step humanoid_sac "$lim" $py -m foda_jax.train --env=humanoid --method=sac --steps="$hs" --preset=small \
      --num-envs=16 --buffer-size=100000 --checkpoint-every=100000000 --warmup=8000 --chunk-steps=16000 \
      --eval-every=$((hs / 2)) --eval-episodes=4 --no-progress --run-dir "$work/humanoid_sac/run"
    ;;
  learner)
    bench learner 230 --sections updates seeds --budget updates=115 --budget seeds=90 --max-seconds 215
    ;;
  seeds)
    bench seeds 160 --sections seeds --seed-counts "${SEED_COUNTS:-32}" --budget seeds=130 --max-seconds 145
    ;;
  sim)
    bench sim 200 --sections sim --env-counts 1024 --budget sim=170 --max-seconds 185
    ;;
  e2e)
    for m in ${E2E_METHODS:-sac foda}; do
      for v in "" flat-adam; do
        bench "e2e_${m}${v:+_flat_adam}" 120 --sections e2e --e2e-method "$m" ${v:+--e2e-variant $v} \
          --env-counts 16 --envs humanoid --only "humanoid n=16 ups=1 steady${v:+ $v}" --budget e2e=95 --max-seconds 105
      done
    done
    ;;
  wide)
    lim=${WIDE_LIMIT:-330}
    bench wide "$lim" --sections e2e sim --env-counts 1024 --budget e2e=$((lim / 2)) \
      --budget sim=$((lim / 2 - 30)) --max-seconds $((lim - 15))
    ;;
  peer)  # the peer first: its compile alone takes about 100 s
    lim=${PEER_LIMIT:-360}
    bench peer "$lim" --sections peer e2e --env-counts 16 --budget peer=$((lim - 120)) \
      --budget e2e=100 --max-seconds $((lim - 15))
    ;;
  cmdbuf)
    cb=${CB_FLAGS:---xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE}
    bench e2e_default 170 --sections e2e --env-counts 16 --envs humanoid --only "humanoid n=16 ups=1" \
      --budget e2e=110 --max-seconds 155
    step e2e_cmdbuf 170 env XLA_FLAGS="$cb" $py -m experiments.bench --out "$work/e2e_cmdbuf/res" --sections e2e \
      --env-counts 16 --envs humanoid --only "humanoid n=16 ups=1" --budget e2e=110 --max-seconds 155
    ;;
  sched)
    step sched "${SCHED_LIMIT:-240}" $py -m experiments.diagnostics.schedule_check --seeds 20 --repeats 5 --calls 2
    ;;
  groups)
    lim=${GROUPS_LIMIT:-150}
    bench groups "$lim" --sections groups --seed-counts 20 --budget groups=$((lim - 10)) --max-seconds $((lim - 5))
    ;;
  kernels)
    step kernels 120 $py -m experiments.diagnostics.kernel_count --methods sac,foda --out "$work/kernels/res"
    ;;
  profile)
    step profile 190 $py -m experiments.diagnostics.profile_chunk --env humanoid --num-envs 16 --top 60 \
      --out "$work/profile/res"
    step profile_run_vmap 190 $py -m experiments.diagnostics.profile_chunk --env humanoid --num-envs 16 --run-vmap \
      --top 60 --out "$work/profile_run_vmap/res"
    step profile_wide 170 $py -m experiments.diagnostics.profile_chunk --env cheetah-run --num-envs 1024 --ratio low \
      --out "$work/profile_wide/res"
    ;;
  prof20)
    for v in "" last; do
      step "prof20_learner${v:+_$v}" 120 $py -m experiments.diagnostics.profile_chunk --learner-runs 20 --method foda \
        ${v:+--variant $v} --calls 10 --top 40 --out "$work/prof20_learner${v:+_$v}/res"
    done
    step prof20_program 240 $py -m experiments.diagnostics.profile_chunk --calls 3 --iters 16 --top 40 \
      --compare="--suite=dmc --tasks=cheetah-run --method=sac,lfiw,remert,foda --num-seeds=5 --num-envs=16 \
--preset=small --buffer-size=1000000 --fast-size=10000 --warmup=4000 --train-metrics=last" \
      --out "$work/prof20_program/res"
    ;;
  xla20)
    IFS=';' read -r -a sets <<< "${XLA_SETS:-default}"
    k=0
    for s in "${sets[@]}"; do
      k=$((k + 1))
      echo "$k $s" >> "$pack/xla20_sets.txt"
      # the entry is word-split on purpose: several VAR=VALUE assignments
      # shellcheck disable=SC2086
      step "xla20_$k" "${XLA_LIMIT:-60}" env ${s/#default/} $py -m experiments.bench --out "$work/xla20_$k/res" \
        --sections seeds --seed-counts 20 --seed-variants last --only "foda 256x256 x20 seeds last" \
        --budget seeds=$(( ${XLA_LIMIT:-60} - 5 )) --max-seconds $(( ${XLA_LIMIT:-60} - 3 ))
    done
    ;;
  resume)  # pendulum: three short CLI processes that compile in seconds
    step resume 120 $py -m experiments.diagnostics.resume_check --out "$work/resume/res" -- --env=pendulum \
      --method=foda --num-seeds=2 --preset=small --buffer-size=10000 --warmup=1000 --steps=4000 --chunk-steps=1000 \
      --eval-every=2000 --checkpoint-every=2000 --eval-episodes=2 --no-progress
    ;;
  rho)
    n=${RHO_STEPS:-20000}
    step rho 290 $py -m foda_jax.compare --suite=dmc --tasks=cheetah-run --method=sac,lfiw,remert,remern,foda \
      --num-seeds=1 --steps="$n" --num-envs=1 --preset=paper --buffer-size=$((n + 10000)) --fast-size=10000 \
      --warmup=5000 --checkpoint-every=100000000 --chunk-steps=2500 --eval-every="$n" --eval-episodes=2 \
      --max-minutes=4.3 --no-progress --no-plots --run-dir "$work/rho/res"
    ;;
  compare)
    name=${NAME:-compare}
    # EXTRA is word-split on purpose: several flags in one variable
    # shellcheck disable=SC2086
    step "$name" "${LIMIT:-560}" $py -m foda_jax.compare --suite="${SUITE:-dmc}" --tasks="${TASKS:-cheetah-run}" \
      --method="${METHOD:-sac,lfiw,remert,foda}" --num-seeds="${NUM_SEEDS:-3}" --steps="$steps" \
      --num-envs="${NUM_ENVS:-1}" --preset=small --buffer-size="${BUFFER:-$((steps + 50000))}" --fast-size=10000 \
      --checkpoint-every=100000000 --chunk-steps="${CHUNK_STEPS:-$((steps / 20))}" --eval-every=$((steps / 10)) \
      --eval-episodes=5 --max-minutes="${MAX_MINUTES:-8.6}" --no-progress --run-dir "$work/$name/res" ${EXTRA:-}
    ;;
  dmc20)
    # EXTRA is word-split on purpose, as in compare
    # shellcheck disable=SC2086
    IFS=, read -r -a tasks <<< "${TASKS:-cheetah-run}"
    frac=$(awk -v n=${#tasks[@]} 'BEGIN { printf "%.2f", 0.9 / n }')
    for t in "${tasks[@]}"; do
      name=dmc20; [ ${#tasks[@]} -gt 1 ] && name=dmc20_$t
      step "$name" "${LIMIT:-540}" env XLA_PYTHON_CLIENT_MEM_FRACTION="$frac" $py -m foda_jax.compare \
        --suite=dmc --tasks="$t" --method="${METHOD:-sac,lfiw,remert,foda,foda-lr}" --num-seeds=5 \
        --steps="${3:-400000}" --num-envs=16 --preset=small --buffer-size="${BUFFER:-400000}" --fast-size=10000 \
        --warmup=10000 --chunk-steps=10000 --eval-every=20000 --eval-episodes=5 --checkpoint-every=100000000 \
        --max-minutes="${MAX_MINUTES:-7.6}" --no-progress --no-plots --run-dir "$work/$name/res" ${EXTRA:-} &
    done
    wait
    ;;
  rate20)
    for v in ${VARIANTS:-float32:mean float32:last}; do
      dt=${v%%:*}; tm=${v#*:}
      # EXTRA is word-split on purpose, as in compare
      # shellcheck disable=SC2086
      step "rate20_${dt}_$tm" "${RATE_LIMIT:-250}" $py -m foda_jax.compare --suite=dmc --tasks=cheetah-run \
        --method=sac,lfiw,remert,foda --num-seeds=5 --steps="${3:-24000}" --num-envs="${NUM_ENVS:-16}" \
        --preset=small --buffer-size=1000000 --fast-size=10000 --warmup=4000 --chunk-steps=4000 \
        --eval-every=100000000 --eval-episodes=1 --checkpoint-every=100000000 --matmul-dtype="$dt" \
        --train-metrics="$tm" --no-progress --no-plots --run-dir "$work/rate20_${dt}_$tm/res" ${EXTRA:-}
    done
    ;;
  maze)
    step maze 560 $py -m experiments.maze ${MAZE_QUICK:+--quick} --out "$work/maze/res"
    ;;
  quick)
    bench quick 300 --quick
    ;;
esac
log "stage $stage done"
