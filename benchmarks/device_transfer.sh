#!/usr/bin/env bash
# The pretrained actor transferred unchanged to the paper domain (256 x 256 x 100), beside the
# uncontrolled flow and opposition control in one batch, on one GPU (~5 min on a fresh machine):
#   bash benchmarks/device_transfer.sh                    # POLICY: policies/gru_marl_mfu.pt, else the run's
#   POLICY=results/pretrain/mfu_marl/policy.pt WINDOW=100 bash benchmarks/device_transfer.sh
#   PRESET=demo FIELD_ARGS="--preset demo --bank data/demo_field.h5 --tile 1 1 --time 2" WINDOW=1 \
#     EXTRA="--device cpu" bash benchmarks/device_transfer.sh      # a check of the commands on a CPU
# 1. the paper-domain field, made from the shipped mfu bank (benchmarks/make_paper_field.py, 300 t.u. of
#    uncontrolled spin-up, seed 0; a fresh machine makes it again, statistically the same, rather than carry 105 MB);
#    kept in runs/fields/ while the machine stays up;
# 2. evaluate.py --preset paper: noctrl, opposition and the actor, settle 8 intervals, WINDOW t.u. each.
# To $OUT: the evaluation's summary and DR table, its stats_<case>.h5 (about 6.5 MB each on the paper
# grid, from their layout: 4 snapshots of 3 float64 planes), the field's spin-up record, the logs
# (analyze.py makes the figures and the other tables from them).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/out}; mkdir -p "$OUT"
POLICY=${POLICY:-policies/gru_marl_mfu.pt}; [ -f "$POLICY" ] || POLICY=results/pretrain/mfu_marl/policy.pt
WINDOW=${WINDOW:-100}; NAME=${RUN:-eval_paper_transfer}; FIELD=${FIELD:-runs/fields/paper_field.h5}
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader 2>/dev/null
. benchmarks/paper_field.sh
make_field "$FIELD" "$OUT/field.log" || exit 2
cp "${FIELD%.h5}.json" "$OUT/paper_field.json" 2>/dev/null
T1=$(date +%s)
timeout "${EVAL_LIMIT:-300}" python evaluate.py --preset "${PRESET:-paper}" --init "$FIELD" --spinup-time 0 --gru-marl "$POLICY" \
  --cases noctrl,opposition,gru_marl --window-learnt "$WINDOW" --window-baseline "$WINDOW" --run-name "$NAME" \
  --overwrite --no-progress ${EXTRA:-} > "$OUT/eval.log" 2>&1
echo "eval rc=$? after $(( $(date +%s) - T1 )) s"; tail -12 "$OUT/eval.log"
cp "runs/$NAME/summary.json" "runs/$NAME/tab_dr.md" "runs/$NAME"/stats_*.h5 "$OUT/" 2>/dev/null   # 8 files
ls -la "$OUT"
