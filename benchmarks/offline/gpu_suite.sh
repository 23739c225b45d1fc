#!/bin/bash
# The GPU measurements of benchmarks/RESULTS.md in one batched command, each stage under its own time
# limit, writing what it measured to $OUT (default ./gpu_out) as soon as it is done:
#
#     STAGES="info topo ncu kernels env envstep parts physweep phases physkernels solverloop sweep trainbench determinism runs evals" bash benchmarks/offline/gpu_suite.sh
#
# BG_STAGES="determinism" runs those stages at the same time as STAGES (sharing the GPU: no timings
# from either then), for measurements whose numbers do not depend on speed.
#
# Needs the site tarball of pack_site.sh at $SITE_TAR (default .whl/site.tar.xz) unless the packages
# are installed. Stage settings are environment variables (defaults in the case arms below), e.g.
# T_ENV=150 ENV_S=complex ENV_STEPS=20 for a short `complex` physics stage, UPD=100 for the runs.
set -u
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
OUT=${OUT:-$PWD/gpu_out}; mkdir -p "$OUT"
LOG=$OUT/log.txt
T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
SITE_TAR=${SITE_TAR:-.whl/site.tar.xz}
if [ -f "$SITE_TAR" ]; then
  mkdir -p /tmp/site && tar xJf "$SITE_TAR" -C /tmp/site || { echo "untar failed" | tee "$LOG"; exit 3; }
  export PYTHONPATH=/tmp/site:$PWD
fi
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
stage() {  # stage NAME LIMIT_S CMD...
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s) start at $(el)s: $*" | tee -a "$LOG"
  # a pipeline, not a process substitution: bash waits for the filter, so a stage's last lines are
  # in the log before the stage (or the call) ends
  timeout -k 5 "$limit" "$@" 2>&1 | grep --line-buffered -v "Failed to import" | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  echo "=== $name rc=$rc end at $(el)s" | tee -a "$LOG"
}
B=benchmarks
run_stage() { local s=$1; case $s in
info) stage info 60 bash -c 'nvidia-smi -L; nproc; python3 -c "import sys, jax, mujoco, flax; print(sys.version); print(jax.__version__, mujoco.__version__, flax.__version__, jax.devices())"' ;;
env) stage env "${T_ENV:-200}" python3 $B/env.py --scenarios ${ENV_S:-simple complex} --batches ${ENV_B:-16384} \
       --contacts on --compile-workers 4 --c-threads "$(nproc)" --steps "${ENV_STEPS:-100}" \
       --repeats "${ENV_REP:-5}" --json "$OUT/env.json" ;;
envstep) stage envstep "${T_STEP:-260}" python3 $B/env_step.py --scenarios ${STEP_S:-simple complex} \
       --batches ${STEP_B:-16384} --variants ${STEP_V:-physics full topology} --compile-workers ${STEP_W:-1} ${STEP_ARGS:-} \
       --json "$OUT/env_step.json" ;;
parts) stage parts "${T_PARTS:-240}" bash -c "cd $B && python3 env_step_parts.py --scenario ${PARTS_S:-complex} \
       --batch ${PARTS_B:-16384} --steps 10 --warm 10 --repeats 2 --json $OUT/parts.json" ;;
topo) # SM clock, power and throttle reasons sampled every 250 ms while the kernels run (host-timed
      # milliseconds against ncu's at the boost clock)
      nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.max.sm,power.draw,power.limit,temperature.gpu,clocks_throttle_reasons.active \
        --format=csv -lms 250 > "$OUT/clocks_topo.csv" 2>&1 & SMI=$!
      stage topo "${T_TOPO:-150}" python3 $B/topology.py --arms ${TOPO_N:-4 6 10} --segments 12 --batches 16384 \
       --kernel --kernel-variants ${TOPO_V:-k_nofma k_u2 k_rcp k_rcp_u2} --kernel-parts --hard-cases --reps 30 \
       --json "$OUT/topology.json"
      kill $SMI 2>/dev/null ;;
ncu) stage ncu "${T_NCU:-180}" bash -c "ncu --clock-control none -k regex:topology_grid --launch-skip 2 \
       --launch-count 1 --set full -f -o $OUT/ncu_topology python3 $B/topology.py --arms 10 --segments 12 \
       --batches 16384 ${NCU_ARGS:---kernel} --reps 3 && ncu -i $OUT/ncu_topology.ncu-rep --page details \
       > $OUT/ncu_topology_details.txt && ncu -i $OUT/ncu_topology.ncu-rep --page source --csv \
       --print-source sass > $OUT/ncu_topology_sass.csv; tail -c 30000 $OUT/ncu_topology_details.txt" ;;
kernels) stage kernels "${T_KER:-200}" bash -c "ncu --clock-control none --metrics gpu__time_duration.sum --csv python3 $B/topology.py \
       --arms 10 --segments 12 --batches 16384 ${NCU_ARGS:---kernel} --reps 2 > $OUT/ncu_kernels.csv; \
       grep -c . $OUT/ncu_kernels.csv" ;;  # every kernel of every pass, with its GPU time
physweep) stage physweep "${T_PHYS:-300}" python3 $B/env.py --scenarios ${PHYS_S:-simple} --batches ${ENV_B:-16384} \
       --contacts ${PHYS_C:-on} --engines ${PHYS_E:-mjx c-rollout} --repeats 3 --steps "${PHYS_STEPS:-100}" --compile-workers "${PHYS_W:-4}" \
       --c-threads "$(nproc)" --sweep ${PHYS_SETS:-default} --json "$OUT/physweep.json" ;;
phases) stage phases "${T_PHASES:-240}" bash -c "cd $B && python3 physics_phases.py --scenario ${PHASES_S:-simple} \
       --batch ${ENV_B:-16384} ${PHASES_ARGS:-} --json $OUT/phases_${PHASES_S:-simple}.json" ;;
physkernels) k=${PK_S:-simple}  # GPU time and kernel count per MJX routine of one physics step
       # (the program's stderr and ncu's return code kept apart from the CSV: session 29's two runs ended
       # with neither kernel rows nor a traceback in the log)
       # ncu: only the application (the default, all processes, also injects into the compiler's child
       # processes and segfaulted, session 31), no rules, kernels at the boost clock as in the timed run;
       # the wall time comes from the same run without ncu first
       stage physkernels "${T_PK:-240}" bash -c "python3 $B/physics_kernels.py run --scenario $k --batch ${ENV_B:-16384} \
       ${PK_ARGS:-} --json $OUT/pk_${k}_plain.json; \
       ncu --target-processes application-only --apply-rules no --clock-control none --profile-from-start off \
       --metrics gpu__time_duration.sum --csv \
       python3 $B/physics_kernels.py run --scenario $k --batch ${ENV_B:-16384} ${PK_ARGS:-} --hlo $OUT/hlo_$k.txt.gz \
       --json $OUT/pk_$k.json > $OUT/ncu_phys_$k.csv 2> $OUT/pk_${k}_stderr.txt; echo ncu rc=\$?; \
       tail -n 30 $OUT/pk_${k}_stderr.txt; tail -n 5 $OUT/ncu_phys_$k.csv; python3 $B/physics_kernels.py summarize \
       $OUT/hlo_$k.txt.gz $OUT/ncu_phys_$k.csv --meta $OUT/pk_$k.json --wall $OUT/pk_${k}_plain.json \
       --json $OUT/physkernels_$k.json" ;;
solverloop) stage solverloop "${T_SL:-200}" python3 $B/solver_loop_probe.py --scenario ${SL_S:-simple} \
       --batch ${ENV_B:-16384} --variants ${SL_V:-while unrolled unrolled_all perturbed} --json "$OUT/solver_loop_${SL_S:-simple}.json" ;;
sweep) for kv in ${SWEEP_SETS:-jacobian=dense eulerdamp=false iterations=1}; do  # one physics option at a time
        stage "sweep_$kv" "${T_SWEEP:-60}" python3 $B/env.py --engines mjx --scenarios ${SWEEP_S:-simple} \
          --batches ${ENV_B:-16384} --contacts on --repeats 3 --set "$kv" --json "$OUT/sweep_${kv//=/_}.json"
      done ;;
trainbench) stage trainbench "${T_TB:-200}" python3 $B/train.py --algos ${TB_A:-ta_mappo mappo} --scenarios simple ${TB_ARGS:-} \
       --batches ${TB_B:-1024} --rollout 64 --updates 2 --repeats 2 --json "$OUT/train.json" ;;
determinism) # DET_F: ";"-separated flag sets (each a space-separated list, flags without "--"), e.g.
       # DET_F="none;xla_gpu_autotune_level=0;xla_gpu_autotune_level=0 xla_gpu_deterministic_ops=true"
       IFS=';' read -ra fsets <<< "${DET_F:-none;xla_gpu_deterministic_ops=true}"
       stage determinism "${T_DET:-400}" python3 $B/determinism.py --algo ${DET_A:-ta_mappo} \
       --scenario ${DET_S:-simple_arc} --updates ${DET_UPD:-20} --updates-per-chunk 10 --repeats 2 \
       --flags "${fsets[@]}" --json "$OUT/determinism.json" ;;
runs) # ALGOS entries are ALGO or LABEL=ALGO; a label's own arguments come from ARGS_<LABEL>, e.g.
      # ALGOS="masac masac_nocdq=masac" ARGS_masac_nocdq="--learner.no-clipped-double-q".
      # PARALLEL=1 trains them at once (the log's lines carry the label; steps/s of runs that shared
      # the GPU are not solo throughputs). Measured on one H100 (session 21): three MAPPO-family runs
      # at the GPU preset together trained 78k steps/s against 71-76k for one alone (the GPU already
      # 99% busy); two off-policy runs 95k against 72-75k.
      # RESUME=1 continues a label's unfinished run under RUN_ROOT (kept while the machine stays warm).
      # Everything a run wrote but its checkpoints comes back as $OUT/runs_${RUNS_TAG:-runs}.tar.gz.
      root=${RUN_ROOT:-/tmp/runs}; labs=(); pids=()
      for spec in ${ALGOS:-ta_mappo mappo}; do
        a=${spec#*=}; lab=${spec%%=*}; extra="ARGS_$lab"; labs+=("$lab")
        d=$(ls -d "$root/$lab/$a"-* 2>/dev/null | tail -1)
        if [ "${RESUME:-0}" = 1 ] && [ -n "$d" ] && [ ! -f "$d/summary.json" ]; then
          cmd=(python3 -m tamarl_jax.train --resume "$d")  # its saved config, --no-progress too
        else
          cmd=(python3 -m tamarl_jax.train --algo "$a" --scenario "${SCEN:-simple}" --seeds 3
               --updates "${UPD:-60}" --updates-per-chunk "${UPC:-10}" --eval-episodes 64
               --run-root "$root/$lab" --no-progress ${RUN_ARGS:-} ${!extra:-})
        fi
        if [ "${PARALLEL:-0}" = 1 ]; then
          stage "run_$lab" "${T_RUN:-270}" "${cmd[@]}" > >(sed -u "s/^/[$lab] /") & pids+=($!)
        else
          stage "run_$lab" "${T_RUN:-270}" "${cmd[@]}"
        fi
      done
      [ ${#pids[@]} -eq 0 ] || wait "${pids[@]}"  # these runs only, not BG_STAGES
      (cd "$root" && tar czf "$OUT/runs_${RUNS_TAG:-runs}.tar.gz" --ignore-failed-read --exclude=checkpoints "${labs[@]}") ;;
evals) # More evaluations of finished runs under RUN_ROOT (kept while the machine stays warm): for each
       # label of EVAL_LABELS (default: every label there) and each ";"-separated argument set of
       # EVAL_SETS, `python -m tamarl_jax.train.eval RUN --episodes 64 ARGS`, the labels at once; the
       # eval-*.json files come back as $OUT/evals_${RUNS_TAG:-runs}.tar.gz.
       root=${RUN_ROOT:-/tmp/runs}; epids=()
       for lab in ${EVAL_LABELS:-$(ls "$root")}; do
         d=$(ls -d "$root/$lab"/*-* 2>/dev/null | tail -1); [ -n "$d" ] || continue
         IFS=';' read -ra sets <<< "${EVAL_SETS:---stochastic;--safety monitor}"
         ( for a in "${sets[@]}"; do stage "eval_${lab}_${a// /}" "${T_EVAL:-200}" python3 -m tamarl_jax.train.eval "$d" --episodes 64 $a; done ) \
           > >(sed -u "s/^/[$lab] /") & epids+=($!)
       done
       [ ${#epids[@]} -eq 0 ] || wait "${epids[@]}"
       (cd "$root" && find . -name "eval-*.json" | tar czf "$OUT/evals_${RUNS_TAG:-runs}.tar.gz" -T -) ;;
*) echo "unknown stage $s" | tee -a "$LOG" ;;
esac; }
# SNAP_S=N: every N seconds, a snapshot of RUN_ROOT without checkpoints to $OUT/runs_partial.tgz
# (written to a temporary name, then moved), so that a device call killed at its time limit still
# returns the metrics of the chunks its runs finished (the runs stage's own tarball is written only
# after its runs end; session 26 lost an evaluation stage's and a run's results so).
if [ -n "${SNAP_S:-}" ]; then
  ( root=${RUN_ROOT:-/tmp/runs}
    while sleep "$SNAP_S"; do
      [ -d "$root" ] && tar czf "$OUT/.runs_partial.tgz" -C "$root" --exclude=checkpoints . 2>/dev/null \
        && mv "$OUT/.runs_partial.tgz" "$OUT/runs_partial.tgz"
    done ) & SNAP=$!
fi
# BG_STAGES run in the background beside STAGES and are waited for before the script ends: a process
# left running when the device call returns is killed with it (session 25 lost a determinism stage so).
bg=()
for s in ${BG_STAGES:-}; do run_stage "$s" > >(sed -u "s/^/[bg $s] /") & bg+=($!); done
for s in ${STAGES:-info env envstep parts trainbench}; do run_stage "$s"; done
[ ${#bg[@]} -eq 0 ] || wait "${bg[@]}"
[ -z "${SNAP:-}" ] || { kill "$SNAP" 2>/dev/null; rm -f "$OUT/.runs_partial.tgz"; }
echo "done at $(el)s" | tee -a "$LOG"
