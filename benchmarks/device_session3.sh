#!/usr/bin/env bash
# Session 3's last device call: noctrl and opposition (re-sensed every step, the new default)
# over the paper's 100 t.u. window on the paper domain (CASES=all: the full four-case
# evaluation), then the unrolled-Thomas solver variants in whatever time is left (TOTAL s).
# Needs runs/fields/mfu_field.h5 (carry runs/fields).
set -uo pipefail
export PYTHONUNBUFFERED=1
T=$(date +%s); mkdir -p $OUT/r
timeout 60 python solver.py --preset paper --init runs/fields/mfu_field.h5 --tile 4 4 --time 0.085 \
  --out runs/paper_tile > $OUT/r/tile.log 2>&1; echo "tile rc=$? $(( $(date +%s) - T )) s"
cp runs/paper_tile/field.h5 runs/fields/paper_field.h5
if [ "${CASES:-opp}" = all ]; then STOP=${STOP:-450} bash benchmarks/device_eval_full.sh; else
  timeout ${STOP:-200} python evaluate.py --domain paper --init runs/fields/paper_field.h5 --spinup 0 \
    --cases noctrl,opposition --no-progress --out runs/eval_opp > $OUT/r/eval_opp.log 2>&1
  echo "eval rc=$? $(( $(date +%s) - T )) s"; tail -4 $OUT/r/eval_opp.log; cp runs/eval_opp/summary.json $OUT/r/opp_summary.json
fi
L=$(( ${TOTAL:-570} - ($(date +%s) - T) )); echo "bench gets $L s"
[ $L -gt 30 ] && PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float32:1:allsweep,paper:float32:1:allsweep+cd,paper:float64:1:allsweep,paper:float32:1:sweep} \
  BENCH_S=$L PROFILE=0 ES=0 CHECK=0 bash benchmarks/device_measure.sh
echo "total $(( $(date +%s) - T )) s"
