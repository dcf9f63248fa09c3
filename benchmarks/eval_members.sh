#!/usr/bin/env bash
# One actor evaluated from several starts of the mfu bank (evaluate.py --init-member), beside the
# uncontrolled flow and opposition of each start, then pooled (benchmarks/pool_members.py):
#   POLICY=runs/policy_ep12.pt NAME=eval_ep12 bash benchmarks/eval_members.sh          # members 0-6, 100 t.u.
#   MEMBERS="1 2" WINDOW=100 EXTRA="--device cpu --dtype float32 --compile --threads 2" POLICY=P NAME=N bash ...
# A start whose runs/NAME_mM/summary.json exists is not run again (a stopped loop goes on where it was);
# the pooled table goes to runs/NAME_pooled.json and the console.
set -euo pipefail
POLICY=${POLICY:?POLICY=the actor to evaluate}; NAME=${NAME:?NAME=prefix of the run folders}
MEMBERS=${MEMBERS:-0 1 2 3 4 5 6}; WINDOW=${WINDOW:-100}; CASES=${CASES:-noctrl,opposition,gru_marl}
for m in $MEMBERS; do
  [ -f "runs/${NAME}_m$m/summary.json" ] && { echo "member $m: runs/${NAME}_m$m done"; continue; }
  python evaluate.py --preset mfu --init data/mfu_bank.h5 --init-member "$m" --gru-marl "$POLICY" --cases "$CASES" \
    --window-learnt "$WINDOW" --window-baseline "$WINDOW" --run-name "${NAME}_m$m" --overwrite --no-progress ${EXTRA:-} \
    | tail -6
done
python benchmarks/pool_members.py runs/"${NAME}"_m*/summary.json --out "runs/${NAME}_pooled.json"
