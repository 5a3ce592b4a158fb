#!/usr/bin/env bash
# One device call: `croa-jax evaluate` run by several checkouts in turn, each importing its own croa_jax, on
# the same card, runs and seed: the fair way to compare two commits' closed loops (runs on the GPU are not
# repeatable to the frame, and hosts differ; session 25 ran "ctl . ctl ." to tell code from noise).
# A checkout is the root (".") or an untracked folder beside it holding an older commit, e.g.
#   mkdir ctl && git archive COMMIT | tar -x -C ctl      (untracked, so it travels with the working tree)
# Needs the wheels of benchmarks/fetch_device_wheels.sh (carry ".whl"). Run from the repository root:
#   CHECKOUTS="ctl . ctl ." RUNS=1000 bash benchmarks/device_eval_checkouts.sh
#   CHECKOUTS  space-separated folders (default "ctl .")
#   RUNS       runs per evaluation, all in one batch (default 1000); METHODS (default croa,rda); SEED (default 0)
#   EXTRA      more `croa-jax evaluate` arguments for every run (e.g. "--qp-max-iter 1000")
#   EVAL_T     seconds per evaluation before it is stopped (default 240)
# Output ($OUT): log.txt (with each run's Table 1 rows) and all.tar.gz holding, for run i of checkout NAME,
# <i>_<NAME>.results.json, .per_run.csv (for benchmarks/paired_runs.py) and .stdout.
set -u
source benchmarks/device_setup.sh
i=0
for dir in ${CHECKOUTS:-ctl .}; do
  i=$((i + 1))
  [ -d "$dir/croa_jax" ] || { echo "skip $dir: no croa_jax there" >> "$L"; continue; }
  name="${i}_$( [ "$dir" = "." ] && echo root || basename "$dir" )"
  ( cd "$dir" && PYTHONPATH=/tmp/site:$PWD python3 -c "import croa_jax; print('$name imports', croa_jax.__file__)" ) >> "$L" 2>&1
  # shellcheck disable=SC2086
  ( cd "$dir" && PYTHONPATH=/tmp/site:$PWD timeout "${EVAL_T:-240}" python3 -m croa_jax.cli evaluate \
      --runs "${RUNS:-1000}" --max-batch "${RUNS:-1000}" --methods "${METHODS:-croa,rda}" --seed "${SEED:-0}" \
      --out "/tmp/ev_$name" --no-plots --no-progress ${EXTRA:-} > "$OUT/$name.stdout" 2>&1 )
  rc=$?
  echo "evaluate $name ($dir) rc=$rc $(( $(date +%s) - t0 ))s" >> "$L"
  if [ "$rc" -ne 0 ]; then tail -n 5 "$OUT/$name.stdout" >> "$L"; continue; fi
  grep -E "^(CROA|RDA|PF|OMPC) " "$OUT/$name.stdout" >> "$L"
  cp "/tmp/ev_$name/results.json" "$OUT/$name.results.json"
  python3 benchmarks/per_run_summary.py "/tmp/ev_$name/frames.csv" "$OUT/$name.per_run.csv" >> "$L" 2>&1
  rm -rf "/tmp/ev_$name"
done
bundle_out
