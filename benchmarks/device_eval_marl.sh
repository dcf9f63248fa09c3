#!/usr/bin/env bash
# One device call: (1) the four-case evaluation on the paper domain over short windows, to time
# it (random-init policies stand in for the learnt ones: the cost does not depend on the weights);
# (2) a pretraining chunk on the mfu, resumable, to measure its throughput.
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R
python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
timeout ${EVAL_S:-200} python evaluate.py --domain paper --init runs/fields/mfu_field.h5 --spinup ${SPIN:-4.25} \
  --settle 0.425 --window-learnt ${WL:-8.5} --window-baseline ${WB:-4.25} --block-min 1 \
  --gru-marl runs/random_policy.pt --es runs/random_policy.pt --out runs/eval_timing > $R/eval_timing.log 2>&1
echo "eval rc=$?"
cp runs/eval_timing/summary.json $R/eval_summary.json 2>/dev/null
if [ "${MARL_S:-0}" -gt 0 ]; then
timeout ${MARL_S} python pretrain_marl.py --preset mfu --bank runs/fields/mfu_field.h5 --run-name marl_mfu \
  --episodes ${EPISODES:-4} --save-every 1 --eval-every 0 > $R/marl.log 2>&1; echo "marl rc=$?"
cp runs/marl_mfu/summary.json runs/marl_mfu/*.jsonl runs/marl_mfu/*.csv $R/ 2>/dev/null
fi
tar czf $OUT/results.tgz -C $R .
grep -v "^|" $R/eval_timing.log | tail -8; tail -12 $R/marl.log 2>/dev/null
