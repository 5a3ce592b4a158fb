#!/usr/bin/env bash
# One device call for the GPU figures of issues 3 and 4 (see benchmarks/report_notes.md): the real CROA QP
# rate at B = 4,096 (BATCH) (`bench_admm_qp.py --croa-rate`, several ADMM variants) and planner variants at
# B = 4,096 against the default on the same card. Since session 13 the planners' default off the CPU is
# row-compressed A without the refinement step, and since session 15 the iteration cap 250;
# "accelerator_overrides=()" is session 12's dense variant; since session 17 also the diagonal-tail
# elimination (tail_elimination=True, tail_coupling_nnz=3); since session 18 Âᵀy column-compressed
# (sparse_col_nnz=1: the planner raises it to the QP's structural bound, with the 4 fullest columns dense)
# and the row-ELL form built by rank (no top_k sort).
# Needs the wheels of benchmarks/fetch_device_wheels.sh (carry ".whl"). Run from the repository root:
#   ADMM_T=150 TOTAL=560 bash benchmarks/device_open_items.sh
#   BATCH   batch size of both modules (default 4096)
#   ADMM_T  seconds for the QP-rate module (default 150; 0 skips it)
#   ADMM_VARIANTS  ';'-separated ADMMSettings overrides of the QP-rate module ('planner' = the planner's own)
#   AT_T    seconds for profile_at_products.py (the batched Âᵀy product in four formulations, session 16's
#           lead; default 0: skipped)
#   ELL_T   seconds for profile_ell_build.py (the once-a-solve builds of the compressed forms: top_k, rank
#           scatter, count gather; session 18's open question; default 0: skipped)
#   TOTAL   seconds for everything; a planner variant is skipped when < 40 s are left (default 560)
#   VARIANTS  space-separated name:admm_overrides (default: base and both compressed forms built by
#             lax.top_k, session 19's open question; session 18 ran "scatter:sparse_col_nnz=0")
# Output ($OUT): log.txt, admm_rate.jsonl/.err, at_products.jsonl/.err, ell_build.jsonl/.err, planner.jsonl/.err (one JSON entry
# per line), all but log.txt packed into all.tar.gz (`bundle_out`).
set -u
source benchmarks/device_setup.sh
B=${BATCH:-4096}
QPV="planner;sparse_col_nnz=0"
if [ "${ADMM_T:-150}" -gt 0 ]; then
  timeout "${ADMM_T:-150}" python3 benchmarks/bench_admm_qp.py --croa-rate "$B" --croa-variants "${ADMM_VARIANTS:-$QPV}" \
    > "$OUT/admm_rate.jsonl" 2> "$OUT/admm_rate.err"; echo "admm rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
fi
if [ "${AT_T:-0}" -gt 0 ]; then
  timeout "$AT_T" python3 benchmarks/profile_at_products.py --batch "$B" > "$OUT/at_products.jsonl" 2> "$OUT/at_products.err"
  echo "at_products rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
fi
if [ "${ELL_T:-0}" -gt 0 ]; then
  timeout "$ELL_T" python3 benchmarks/profile_ell_build.py --batch "$B" > "$OUT/ell_build.jsonl" 2> "$OUT/ell_build.err"
  echo "ell_build rc=$? $(( $(date +%s) - t0 ))s" >> "$L"; tail -c 1000 "$OUT/ell_build.err" >> "$L"
fi
DEFAULT="base: topk:sparse_build=top_k"
for v in ${VARIANTS:-$DEFAULT}; do
  name=${v%%:*}; over=${v#*:}
  left=$(( ${TOTAL:-560} - ($(date +%s) - t0) ))
  [ "$left" -lt 40 ] && { echo "skip $name (time)" >> "$L"; continue; }
  timeout "$left" python3 benchmarks/bench_planner.py --batches "$B" --methods= --throughput-methods croa --warm-steps 0 \
    --admm "$over" >> "$OUT/planner.jsonl" 2>> "$OUT/planner.err"
  echo "planner $name rc=$? $(( $(date +%s) - t0 ))s" >> "$L"
done
[ -f "$OUT/admm_rate.err" ] && tail -c 3000 "$OUT/admm_rate.err" >> "$L"; tail -c 2000 "$OUT/planner.err" >> "$L"
bundle_out
