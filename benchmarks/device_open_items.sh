#!/usr/bin/env bash
# One device call for the GPU figures still missing from issues 3 and 4 (see benchmarks/report_notes.md):
# the real CROA QP rate at B = 4,096 (BATCH) (`bench_admm_qp.py --croa-rate`, several ADMM variants) and the
# row-compressed / capped planner variants at B = 4,096 against the dense default on the same card.
# Needs the wheels of benchmarks/fetch_device_wheels.sh (carry ".whl"). Run from the repository root:
#   ADMM_T=150 TOTAL=560 bash benchmarks/device_open_items.sh
#   BATCH   batch size of both modules (default 4096)
#   ADMM_T  seconds for the QP-rate module (default 150; 0 skips it)
#   ADMM_VARIANTS  ';'-separated ADMMSettings overrides of the QP-rate module ('planner' = the planner's own)
#   TOTAL   seconds for everything; a planner variant is skipped when < 40 s are left (default 560)
#   VARIANTS  space-separated name:admm_overrides (default: base, sparse rows, iteration cap, both)
# Output ($OUT): log.txt, admm_rate.jsonl/.err, planner.jsonl/.err (one JSON entry per line).
set -u
source benchmarks/device_setup.sh
B=${BATCH:-4096}
QPV="planner;max_iter=100;sparse_row_nnz=6;sparse_row_nnz=6,max_iter=100;sparse_row_nnz=6,inverse_refinement=False"
if [ "${ADMM_T:-150}" -gt 0 ]; then
  timeout "${ADMM_T:-150}" python3 benchmarks/bench_admm_qp.py --croa-rate "$B" --croa-variants "${ADMM_VARIANTS:-$QPV}" \
    > "$OUT/admm_rate.jsonl" 2> "$OUT/admm_rate.err"; echo "admm rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
fi
DEFAULT="base: sp6_noref:sparse_row_nnz=6,inverse_refinement=False it100_noref:max_iter=100,inverse_refinement=False"
DEFAULT="$DEFAULT sp6_it100_noref:sparse_row_nnz=6,max_iter=100,inverse_refinement=False"
for v in ${VARIANTS:-$DEFAULT}; do
  name=${v%%:*}; over=${v#*:}
  left=$(( ${TOTAL:-560} - ($(date +%s) - t0) ))
  [ "$left" -lt 40 ] && { echo "skip $name (time)" >> "$L"; continue; }
  timeout "$left" python3 benchmarks/bench_planner.py --batches "$B" --methods= --throughput-methods croa \
    --admm "$over" >> "$OUT/planner.jsonl" 2>> "$OUT/planner.err"
  echo "planner $name rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
done
[ -f "$OUT/admm_rate.err" ] && tail -c 3000 "$OUT/admm_rate.err" >> "$L"; tail -c 2000 "$OUT/planner.err" >> "$L"
