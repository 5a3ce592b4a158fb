#!/usr/bin/env bash
# One device call: `croa-jax evaluate` (detector in the loop) with the planners' default ADMM settings
# and with `--admm` variants on the same card, same scenarios and seed, to see whether a faster variant
# changes the closed-loop outcome. Needs the wheels of benchmarks/fetch_device_wheels.sh (carry ".whl").
#   RUNS=1000 METHODS=croa,rda bash benchmarks/device_eval_admm_variants.sh
#   VARIANTS  space-separated name:admm_overrides ("base:" = the defaults, the default); session 13 ran
#             "base: sp6_noref:sparse_row_nnz=6,inverse_refinement=False", session 15
#             "base: it250:max_iter=250", session 17 "tail3:tail_elimination=True,tail_coupling_nnz=3" and
#             session 18 "hyb:sparse_col_nnz=1" before those became the GPU defaults; the open one (session
#             19): "base: topk:sparse_build=top_k"
# Output ($OUT): log.txt, <name>.results.json (results.json of each run) and <name>.per_run.csv (per method
# and run: frames, detectable, occluded, collision_risk counts, for paired comparisons; frames.csv itself
# is dropped: too big to bring back); all but log.txt packed into all.tar.gz (`bundle_out`).
set -u
source benchmarks/device_setup.sh
for v in ${VARIANTS:-base:}; do
  name=${v%%:*}; over=${v#*:}
  args=(--runs "${RUNS:-1000}" --max-batch "${RUNS:-1000}" --methods "${METHODS:-croa,rda}" --seed 0
        --out "/tmp/ev_$name" --no-plots --no-progress)
  [ -n "$over" ] && args+=(--admm "$over")
  python3 -m croa_jax.cli evaluate "${args[@]}" > "$OUT/$name.stdout" 2>&1
  echo "evaluate $name rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
  cp "/tmp/ev_$name/results.json" "$OUT/$name.results.json" 2>> "$L"
  python3 benchmarks/per_run_summary.py "/tmp/ev_$name/frames.csv" "$OUT/$name.per_run.csv" 2>> "$L"
done
bundle_out
