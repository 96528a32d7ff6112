#!/usr/bin/env bash
# The GPU measurements behind docs/performance.md, docs/results.md and
# docs/scaling.md, in stages that each fit one ~10-minute device call.
#
#   bash experiments/device_session.sh STAGE OUT_DIR [STEPS]
#
# Stages (every step has its own timeout; a failed step does not stop the
# rest; each step writes under $WORK/<step>/ (default /tmp/foda_work), and
# everything but checkpoints is then copied to $WORK/_out/<step>/ and packed,
# after every step, into OUT_DIR/bundle.tgz (the device tool returns at most
# 8 files; unpack with `tar xzf bundle.tgz`); timings go to OUT_DIR/stages.log):
#   core     versions; cheetah-run FoDA and humanoid SAC CLI runs; the resume
#            check (the trainer's own GPU evidence, no benchmarks)
#   trainer  core without the resume check (CHEETAH_STEPS, HUMANOID_STEPS, RUN_LIMIT
#            override 30000, 64000 and 150 s)
#   smoke    versions + devices; cheetah-run FoDA and humanoid SAC, short runs
#            (progress printed per chunk); the learner benchmark sections
#   bench    the e2e and simulator sections; then the Brax SAC peer with our
#            matching e2e row in the same process
#   peer     the Brax SAC peer, then our matching e2e row, in one process ($PEER_LIMIT,
#            360 s: the step's timeout; the peer row alone took more than 160 s on an H200)
#   flags    the e2e humanoid n=16 row twice: as is, then with XLA_FLAGS=$CB_FLAGS (command
#            buffers for fusions, cuBLAS, conditionals and while loops); about 5 minutes;
#            FLAGS_BASE=0 skips the first (when a peer stage on the same machine gave it)
#   scale    the many-seeds and many-envs rows: FoDA and SAC learners x32 seeds, then e2e and
#            the simulator alone at 1024 envs (issue 9's 70%-of-the-simulator target); ~8 minutes
#   fast     the speed-only variants of the e2e humanoid n=16 row, one process per method:
#            sac (plain, unroll=16: Config.update_unroll, unbatched, ...), then foda (plain,
#            unroll=16: issue 9's FoDA-vs-peer row); about 8 minutes
#   fastlearn  the learner variants (foda plain / flat-adam / bf16 at both widths; foda and sac
#            x32 seeds, foda x32 bf16), then the simulator at 1024 envs (zero actions, uniform
#            random actions, the adapter alone); about 7 minutes
#   priority the three open questions of issue 9 in one call of at most ~7.5 minutes, for when device time is
#            scarce: humanoid n=16 sac plain vs unroll=16 vs unroll=16 steady (launch-bound?), foda/sac x32 seeds
#            plus foda x32 bf16, cheetah-run n=1024 simulator with zero vs uniform actions
#   priority2 after priority (session 8: unroll=16 was 2.9x slower): humanoid n=16 sac plain vs
#            steady (no warm-up test compiled), the same row with foda, foda x32 bf16 flat-adam,
#            cheetah-run n=1024 uniform actions (about 8 minutes of steps; P2_NO_SIM=1 skips the last)
#   priority3 after priority2 was not run (session 9): humanoid n=16 sac plain, steady,
#            ahead (Config.sample_ahead) and steady ahead (about 7 minutes)
#   priority3b foda humanoid n=16 plain and steady ahead, then foda x32 bf16 flat-adam with and
#            without ahead (about 6 minutes)
#   priority4 what session 9 left: cheetah-run n=1024 uniform vs zero actions (P4_NO_SIM=1
#            skips it), then the humanoid chunk's profile plain and with --unroll (about 8.5 minutes)
#   priority5 kernel counts of the learn step (experiments.kernel_count), humanoid n=16 steady e2e rows, sac and foda, float32 and flat Adam (4 processes),
#            then cheetah-run n=1024 uniform vs zero actions (about 8 minutes; P5_METHODS=foda: 5;
#            P5_NO_SIM=1 skips the sim row)
#   compare  $TASKS (cheetah-run), 4 methods x 3 seeds in one program per task,
#            STEPS env steps, $NUM_ENVS (1) envs per run; $MAX_MINUTES (8.6) is the
#            compare budget, $LIMIT (560 s) the step's timeout; also $SUITE (dmc),
#            $METHODS (sac,lfiw,remert,foda), $CHUNK_STEPS (STEPS/20: pick one whose
#            iterations divide STEPS/NUM_ENVS, or the last short chunk compiles anew)
#            $NAME (compare: the step's name and output folder), $EXTRA (more compare
#            flags, word-split, e.g. EXTRA=--matmul-dtype=bfloat16), $SEEDS (3) and $BUFFER
#            (STEPS + 50000). The 20-run rate of issue 9's 4x5 2M-step comparison:
#            SEEDS=5 NUM_ENVS=16 BUFFER=1000000 CHUNK_STEPS=10000 MAX_MINUTES=7.5 LIMIT=570 NAME=scale20
#            bash experiments/device_session.sh compare OUT 2000000
#   speed    jax.profiler summaries of one humanoid chunk (16 envs, 1 update per
#            env step), with and without the run vmap; then one cheetah-run chunk at
#            1024 envs and one update per iteration (where the low-ratio e2e time goes)
#   extra    resume check on the GPU (straight vs half + resume, pendulum: compiles in seconds)
#   rho      cheetah-run, sac/lfiw/remert/remern/foda x 1 seed in one program, paper preset, 1 env,
#            RHO_STEPS (20000) steps: its timing.csv gives docs/scaling.md's rho_shared(5)
#   next     extra then rho (about 6 minutes; session 5's rho spent 2 minutes compiling
#            the 1024x1024 five-method program and its first warm-up chunk)
set -u
stage=${1:?stage}; out=${2:?out dir}; steps=${3:-100000}
work=${WORK:-/tmp/foda_work}
pack=$work/_out
mkdir -p "$out" "$work" "$pack"
log() { echo "$(date +%T) $*" | tee -a "$out/stages.log"; }
step() {  # step NAME TIMEOUT_S CMD...
  local name=$1 limit=$2; shift 2
  mkdir -p "$pack/$name" "$work/$name"
  log "start $name (limit ${limit}s): $*"
  local t0=$SECONDS
  timeout --signal=INT --kill-after=15 "$limit" "$@" >"$pack/$name/log.txt" 2>&1
  local rc=$?
  log "end   $name rc=$rc in $((SECONDS - t0))s"
  (cd "$work/$name" && find . -path '*/checkpoints' -prune -o -path '*/tb' -prune -o -type f -size -8M -print |
     while read -r f; do f=${f#./}; mkdir -p "$pack/$name/$(dirname "$f")"; cp "$f" "$pack/$name/$f"; done)
  tr '\r' '\n' < "$pack/$name/log.txt" | grep -v '^ *$' | tail -n 4 | sed 's/^/    /' | tee -a "$out/stages.log"
  cp "$out/stages.log" "$pack/stages.log" && tar czf "$out/bundle.tgz" -C "$pack" .
  pack_cache
}
# The XLA cache: seeded from $XLA_SEED (default .xla_cache, carried from an earlier call's
# OUT/xla_cache.tgz) and packed back after every step, so the next call loads instead of compiling.
export JAX_COMPILATION_CACHE_DIR=${XLA_CACHE:-/tmp/foda_xla_cache}
seed=${XLA_SEED:-.xla_cache}
if [ -d "$seed" ]; then
  mkdir -p "$JAX_COMPILATION_CACHE_DIR" && cp -r "$seed"/. "$JAX_COMPILATION_CACHE_DIR"/
  log "xla cache: seeded $(find "$seed" -type f | wc -l) files from $seed"
fi
pack_cache() {  # the newest cache files up to $XLA_PACK_MB (20) MB into OUT/xla_cache.tgz (16 MiB come back)
  local dir=$JAX_COMPILATION_CACHE_DIR cap=$((${XLA_PACK_MB:-20} * 1048576)) total=0 f s
  [ -d "$dir" ] || return 0
  (cd "$dir" && find . -type f -printf '%T@ %s %P\n' | sort -rn) | while read -r _ s f; do
    [ $((total + s)) -gt "$cap" ] && continue
    total=$((total + s)); echo "$f"
  done > "$work/_cache_list"
  [ -s "$work/_cache_list" ] || return 0
  tar czf "$out/xla_cache.tgz" -C "$dir" -T "$work/_cache_list"
  if [ "$(stat -c %s "$out/xla_cache.tgz")" -gt 16000000 ]; then
    rm -f "$out/xla_cache.tgz"; log "xla cache: over 16 MB packed; not returned (lower XLA_PACK_MB)"
  fi
}
py=${PY:-python3}  # PY: another interpreter (the tests use a stub)
trainer_runs() {  # versions, then the two CLI training runs (sizes from the environment)
  step versions 60 $py -c "import jax, jaxlib, flax, optax, brax, mujoco, mujoco_playground as p; \
print(jax.__version__, jaxlib.__version__, flax.__version__, optax.__version__, brax.__version__, mujoco.__version__); \
print(jax.devices(), jax.devices()[0].device_kind)"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$pack/versions/nvidia-smi.csv" 2>&1
  local cs=${CHEETAH_STEPS:-30000} hs=${HUMANOID_STEPS:-64000} lim=${RUN_LIMIT:-150}
  step cheetah_foda "$lim" $py -m foda_jax.train --env=cheetah-run --method=foda --steps="$cs" --preset=small \
    --buffer-size=100000 --fast-size=10000 --checkpoint-every=100000000 --warmup=5000 --chunk-steps=5000 \
    --eval-every=$((cs / 2)) --eval-episodes=4 --run-dir "$work/cheetah_foda/run"
  step humanoid_sac "$lim" $py -m foda_jax.train --env=humanoid --method=sac --steps="$hs" --preset=small \
    --num-envs=16 --buffer-size=100000 --checkpoint-every=100000000 --warmup=8000 --chunk-steps=16000 \
    --eval-every=$((hs / 2)) --eval-episodes=4 --run-dir "$work/humanoid_sac/run"
}
rho_run() {  # docs/scaling.md's rho_shared(5): the five shared-program methods, one seed each, paper preset, one env
  local n=${RHO_STEPS:-20000}
  step rho 280 $py -m experiments.compare --suite=dmc --tasks=cheetah-run --methods=sac,lfiw,remert,remern,foda \
    --seeds=1 --steps="$n" --num-envs=1 --preset=paper --buffer-size=$((n + 10000)) --fast-size=10000 --warmup=5000 \
    --checkpoint-every=100000000 --chunk-steps=2500 --eval-every="$n" --eval-episodes=2 --max-minutes=4.3 \
    --no-progress --no-plots --out "$work/rho/res"
}
case $stage in
  core|trainer)
    trainer_runs
    [ "$stage" = core ] && step resume 200 $py -m experiments.resume_check --out "$work/resume/res" -- --env=cheetah-run --method=foda \
      --num-seeds=2 --preset=small --buffer-size=100000 --warmup=2000 --steps=8000 --chunk-steps=2000 \
      --eval-every=4000 --checkpoint-every=4000 --eval-episodes=2
    ;;
  smoke)
    trainer_runs
    step bench 215 $py -m experiments.bench --out "$work/bench/res" --sections updates seeds \
      --budget updates=115 --budget seeds=80 --max-seconds 195
    ;;
  bench)
    step bench_sim_e2e 290 $py -m experiments.bench --out "$work/bench_sim_e2e/res" --sections e2e sim \
      --budget e2e=170 --budget sim=100 --max-seconds 275
    step bench_peer 270 $py -m experiments.bench --out "$work/bench_peer/res" --sections e2e peer \
      --env-counts 16 --budget e2e=115 --budget peer=130 --max-seconds 255
    ;;
  peer)  # PEER_LIMIT (360 s): the step's timeout; the peer runs first (its row took >160 s on an H200)
    lim=${PEER_LIMIT:-360}
    step bench_peer "$lim" $py -m experiments.bench --out "$work/bench_peer/res" --sections peer e2e \
      --env-counts 16 --budget peer=$((lim - 120)) --budget e2e=100 --max-seconds $((lim - 15))
    ;;
  flags)  # XLA GPU command buffers (CUDA graphs) around the loops: the e2e humanoid row without, then with
    cb=${CB_FLAGS:---xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE}
    [ "${FLAGS_BASE:-1}" = 0 ] || step e2e_base 160 $py -m experiments.bench --out "$work/e2e_base/res" \
      --sections e2e --env-counts 16 --budget e2e=100 --max-seconds 150
    step e2e_cmdbuf 160 env XLA_FLAGS="$cb" $py -m experiments.bench --out "$work/e2e_cmdbuf/res" --sections e2e \
      --env-counts 16 --budget e2e=100 --max-seconds 150
    ;;
  scale)
    step scale_seeds 150 $py -m experiments.bench --out "$work/scale_seeds/res" --sections seeds \
      --seed-counts "${SEED_COUNTS:-32}" --budget seeds=120 --max-seconds 140
    step scale_envs "${SCALE_LIMIT:-330}" $py -m experiments.bench --out "$work/scale_envs/res" --sections e2e sim \
      --env-counts 1024 --budget e2e=$(( ${SCALE_LIMIT:-330} / 2 )) --budget sim=$(( ${SCALE_LIMIT:-330} / 2 - 30 )) \
      --max-seconds $(( ${SCALE_LIMIT:-330} - 15 ))
    ;;
  fast)  # per method the first e2e rows: plain, unroll=16 (sac also: unbatched)
    step fast_e2e 230 $py -m experiments.bench --out "$work/fast_e2e/res" --sections e2e --env-counts 16 \
      --budget e2e=200 --max-seconds 215
    step fast_foda 230 $py -m experiments.bench --out "$work/fast_foda/res" --sections e2e --env-counts 16 \
      --e2e-method foda --budget e2e=200 --max-seconds 215
    ;;
  fastlearn)
    step fast_learn 230 $py -m experiments.bench --out "$work/fast_learn/res" --sections updates seeds \
      --methods foda --seed-counts 32 --budget updates=110 --budget seeds=100 --max-seconds 215
    step fast_sim 200 $py -m experiments.bench --out "$work/fast_sim/res" --sections sim --env-counts 1024 \
      --budget sim=170 --max-seconds 185
    ;;
  priority)
    step prio_e2e 250 $py -m experiments.bench --out "$work/prio_e2e/res" --sections e2e --env-counts 16 \
      --envs humanoid --budget e2e=225 --max-seconds 240
    step prio_seeds 110 $py -m experiments.bench --out "$work/prio_seeds/res" --sections seeds --seed-counts 32 \
      --budget seeds=90 --max-seconds 100
    step prio_sim 90 $py -m experiments.bench --out "$work/prio_sim/res" --sections sim --env-counts 1024 \
      --envs cheetah-run --budget sim=75 --max-seconds 82
    ;;
  priority2)
    step p2_seeds 60 $py -m experiments.bench --out "$work/p2_seeds/res" --sections seeds --seed-counts 32 \
      --only "foda 256x256 x32 seeds bf16 flat-adam" --budget seeds=45 --max-seconds 50
    step p2_e2e 200 $py -m experiments.bench --out "$work/p2_e2e/res" --sections e2e --env-counts 16 --envs humanoid \
      --only "humanoid n=16 ups=1,humanoid n=16 ups=1 steady" --budget e2e=180 --max-seconds 190
    step p2_foda 140 $py -m experiments.bench --out "$work/p2_foda/res" --sections e2e --e2e-method foda \
      --env-counts 16 --envs humanoid --only "humanoid n=16 ups=1" --budget e2e=120 --max-seconds 130
    [ -n "${P2_NO_SIM:-}" ] || step p2_sim 100 $py -m experiments.bench --out "$work/p2_sim/res" --sections sim --env-counts 1024 \
      --envs cheetah-run --only "cheetah-run n=1024 uniform" --budget sim=85 --max-seconds 90
    ;;
  priority3)
    step p3_e2e 440 $py -m experiments.bench --out "$work/p3_e2e/res" --sections e2e --env-counts 16 --envs humanoid \
      --only "humanoid n=16 ups=1,humanoid n=16 ups=1 steady,humanoid n=16 ups=1 ahead,humanoid n=16 ups=1 steady ahead" \
      --budget e2e=420 --max-seconds 430
    ;;
  priority3b)
    step p3_foda 260 $py -m experiments.bench --out "$work/p3_foda/res" --sections e2e --e2e-method foda \
      --env-counts 16 --envs humanoid --only "humanoid n=16 ups=1,humanoid n=16 ups=1 steady ahead" \
      --budget e2e=240 --max-seconds 250
    step p3_seeds 110 $py -m experiments.bench --out "$work/p3_seeds/res" --sections seeds --seed-counts 32 \
      --only "foda 256x256 x32 seeds bf16 flat-adam,foda 256x256 x32 seeds bf16 flat-adam ahead" \
      --budget seeds=95 --max-seconds 100
    ;;
  priority4)
    [ -n "${P4_NO_SIM:-}" ] || step p4_sim 100 $py -m experiments.bench --out "$work/p4_sim/res" --sections sim \
      --env-counts 1024 --envs cheetah-run --only "cheetah-run n=1024 uniform,cheetah-run n=1024" --budget sim=85 --max-seconds 90
    step p4_prof 190 $py -m experiments.profile_chunk --env humanoid --num-envs 16 --top 60 --out "$work/p4_prof/res"
    step p4_prof_unroll 210 $py -m experiments.profile_chunk --env humanoid --num-envs 16 --unroll --top 60 \
      --out "$work/p4_prof_unroll/res"
    ;;
  priority5)
    step p5_kernels 90 $py -m experiments.kernel_count --methods sac,foda --out "$work/p5_kernels/res"
    # the same-machine baselines first, then flat Adam alone (session 9's 1.106x was bf16 + flat Adam)
    for m in ${P5_METHODS:-sac foda}; do
      for v in "" flat-adam; do
        step "p5_${m}${v:+_flat}" 110 $py -m experiments.bench --out "$work/p5_${m}${v:+_flat}/res" --sections e2e \
          --e2e-method $m ${v:+--e2e-variant $v} --env-counts 16 --envs humanoid \
          --only "humanoid n=16 ups=1 steady${v:+ $v}" --budget e2e=95 --max-seconds 100
      done
    done
    [ -n "${P5_NO_SIM:-}" ] || step p5_sim 100 $py -m experiments.bench --out "$work/p5_sim/res" --sections sim --env-counts 1024 \
      --envs cheetah-run --only "cheetah-run n=1024 uniform,cheetah-run n=1024" --budget sim=85 --max-seconds 90
    ;;
  compare)  # overrides from the environment: see the stage list above
    tasks=${TASKS:-cheetah-run}; envs=${NUM_ENVS:-1}; name=${NAME:-compare}
    step "$name" "${LIMIT:-560}" $py -m experiments.compare --suite="${SUITE:-dmc}" --tasks="$tasks" \
      --methods="${METHODS:-sac,lfiw,remert,foda}" \
      --seeds="${SEEDS:-3}" --steps="$steps" --num-envs="$envs" --preset=small --buffer-size="${BUFFER:-$((steps + 50000))}" \
      --fast-size=10000 --checkpoint-every=100000000 --chunk-steps="${CHUNK_STEPS:-$((steps / 20))}" \
      --eval-every=$((steps / 10)) --eval-episodes=5 --max-minutes="${MAX_MINUTES:-8.6}" --no-progress --out "$work/$name/res" \
      ${EXTRA:-}
    ;;
  speed)
    step profile 200 $py -m experiments.profile_chunk --env humanoid --num-envs 16 --out "$work/profile/res"
    step profile_unbatched 200 $py -m experiments.profile_chunk --env humanoid --num-envs 16 --unbatched \
      --out "$work/profile_unbatched/res"
    step profile_wide 180 $py -m experiments.profile_chunk --env cheetah-run --num-envs 1024 --ratio low \
      --out "$work/profile_wide/res"
    ;;
  extra|next)
    # pendulum: three short CLI processes that compile in seconds (an MJX task's compiles would take ~100 s each)
    step resume 90 $py -m experiments.resume_check --out "$work/resume/res" -- --env=pendulum --method=foda \
      --num-seeds=2 --preset=small --buffer-size=10000 --warmup=1000 --steps=4000 --chunk-steps=1000 \
      --eval-every=2000 --checkpoint-every=2000 --eval-episodes=2 --no-progress
    [ "$stage" = next ] && rho_run
    ;;
  rho)
    rho_run
    ;;
  *) echo "unknown stage $stage (core, trainer, smoke, bench, peer, flags, scale, fast, fastlearn, priority, priority2, priority3, priority3b, priority4, priority5, compare, speed, extra, rho, next)"; exit 2 ;;
esac
log "stage $stage done"
