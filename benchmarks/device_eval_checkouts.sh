#!/usr/bin/env bash
# One device call: `croa-jax evaluate` run by several checkouts in turn, each importing its own croa_jax, on
# the same card, runs and seed: the fair way to compare two commits' closed loops (runs on the GPU are not
# repeatable to the frame, and hosts differ; session 25 ran "ctl . ctl ." to tell code from noise).
# A checkout is the root (".") or an untracked folder beside it holding an older commit, e.g.
#   mkdir ctl && git archive COMMIT | tar -x -C ctl      (untracked, so it travels with the working tree)
# Needs the wheels of benchmarks/fetch_device_wheels.sh (carry ".whl"). Run from the repository root:
#   CHECKOUTS="ctl . ctl ." RUNS=1000 bash benchmarks/device_eval_checkouts.sh
#   CHECKOUTS  space-separated folders (default "ctl ."); a folder may carry environment variables for its
#              runs and timing after "+", e.g. ".+JAX_DEFAULT_MATMUL_PRECISION=highest" (several: "+A=1+B=2")
#   RUNS       runs per evaluation, all in one batch (default 1000); METHODS (default croa,rda); SEED (default 0)
#   EXTRA      more `croa-jax evaluate` arguments for every run (e.g. "--qp-max-iter 1000")
#   EVAL_T     seconds per evaluation before it is stopped (default 240)
#   STEP_BATCH then time B batched CROA steps with each distinct checkout's own bench_planner.py (cold steps,
#              like the README's GPU figure; its mean QP iterations are the quickest sign of a numerical
#              change; default 0: skipped); STEP_T seconds each (default 120); TOTAL seconds for the whole
#              call, after which no timing starts (default 560)
# Output ($OUT): log.txt (with each run's Table 1 rows and each timing's rate and mean QP iterations) and
# all.tar.gz holding, for run i of checkout NAME, <i>_<NAME>.results.json, .per_run.csv (for
# benchmarks/paired_runs.py) and .stdout, and step_<NAME>.jsonl / .err for the timings (each run's files
# go into all.tar as it ends: a call stopped at its time limit brings that back instead).
set -u
source benchmarks/device_setup.sh
i=0
# "dir+A=1+B=2" -> folder, the env(1) assignments and a name suffix ("_a-1_b-2": the variable names without
# their JAX_ prefix, lower-cased, "=" as "-": ".+JAX_DEFAULT_MATMUL_PRECISION=highest" is root_default_matmul_precision-highest)
split_entry() {
  dir=${1%%+*}
  envs=$( [ "$dir" = "$1" ] || echo "${1#*+}" | tr '+' ' ' )
  suffix=$(for a in $envs; do printf '_%s' "${a#JAX_}"; done | tr '[:upper:]=' '[:lower:]-')
  base="$( [ "$dir" = "." ] && echo root || basename "$dir" )$suffix"
}
for entry in ${CHECKOUTS:-ctl .}; do
  i=$((i + 1))
  split_entry "$entry"
  [ -d "$dir/croa_jax" ] || { echo "skip $dir: no croa_jax there" >> "$L"; continue; }
  name="${i}_$base"
  # shellcheck disable=SC2086
  ( cd "$dir" && PYTHONPATH=/tmp/site:$PWD env $envs python3 -c "import croa_jax, jax; print('$name imports', croa_jax.__file__, 'matmul precision', jax.config.jax_default_matmul_precision)" ) >> "$L" 2>&1
  # shellcheck disable=SC2086
  ( cd "$dir" && PYTHONPATH=/tmp/site:$PWD env $envs timeout "${EVAL_T:-240}" python3 -m croa_jax.cli evaluate \
      --runs "${RUNS:-1000}" --max-batch "${RUNS:-1000}" --methods "${METHODS:-croa,rda}" --seed "${SEED:-0}" \
      --out "/tmp/ev_$name" --no-plots --no-progress ${EXTRA:-} > "$OUT/$name.stdout" 2>&1 )
  rc=$?
  echo "evaluate $name ($dir) rc=$rc $(( $(date +%s) - t0 ))s" >> "$L"
  if [ "$rc" -ne 0 ]; then tail -n 5 "$OUT/$name.stdout" >> "$L"; stash "$name.stdout"; continue; fi
  grep -E "^(CROA|RDA|PF|OMPC) " "$OUT/$name.stdout" >> "$L"
  cp "/tmp/ev_$name/results.json" "$OUT/$name.results.json"
  python3 benchmarks/per_run_summary.py "/tmp/ev_$name/frames.csv" "$OUT/$name.per_run.csv" >> "$L" 2>&1
  rm -rf "/tmp/ev_$name"
  stash "$name.stdout" "$name.results.json" "$name.per_run.csv"
done
if [ "${STEP_BATCH:-0}" -gt 0 ]; then
  for entry in $(printf '%s\n' ${CHECKOUTS:-ctl .} | awk '!seen[$0]++'); do
    split_entry "$entry"
    name=$base
    left=$(( ${TOTAL:-560} - ($(date +%s) - t0) ))
    [ "$left" -lt 60 ] && { echo "skip timing $name (time)" >> "$L"; continue; }
    [ -f "$dir/benchmarks/bench_planner.py" ] || { echo "skip timing $name: no benchmarks/bench_planner.py" >> "$L"; continue; }
    lim=$(( left < ${STEP_T:-120} ? left : ${STEP_T:-120} ))
    # shellcheck disable=SC2086
    ( cd "$dir" && PYTHONPATH=/tmp/site:$PWD env $envs timeout "$lim" python3 benchmarks/bench_planner.py --batches "$STEP_BATCH" \
        --methods= --throughput-methods croa --warm-steps 0 > "$OUT/step_$name.jsonl" 2> "$OUT/step_$name.err" )
    echo "timing $name rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
    python3 -c "import json, sys
for line in open(sys.argv[1]):
    e = json.loads(line)
    print(' ', sys.argv[2], e['name'], round(e['value']), e.get('unit'), 'qp_iterations_mean', e.get('qp_iterations_mean'))
" "$OUT/step_$name.jsonl" "$name" >> "$L" 2>&1
    stash "step_$name.jsonl" "step_$name.err"
  done
fi
bundle_out
