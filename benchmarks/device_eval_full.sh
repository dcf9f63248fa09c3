#!/usr/bin/env bash
# The full four-case evaluation at the paper's windows (settle 8 intervals, 100 t.u. noctrl and
# opposition, 500 t.u. for the learnt cases) on the paper domain, timed. Resumable:
# a device command lasts at most 10 minutes, so each call runs until STOP seconds, checkpoints
# (SIGTERM from timeout), and the next call continues with the same command (on the same warm
# machine: the checkpoint is too large to carry back). Without trained
# policies, random-init ones stand in (the cost does not depend on the weights).
# Needs runs/fields/paper_field.h5 (e.g. solver.py --preset paper --init runs/fields/mfu_field.h5
# --tile 4 4 --time 0.425 --run-name paper_tile; carry runs/fields).
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R
GM=${GRU_MARL:-policies/gru_marl_mfu.pt}; ES=${ES_POLICY:-policies/gru_marl_es_paper.pt}
if [ ! -f "$GM" ] || [ ! -f "$ES" ]; then
  # made once: a resumed evaluation refuses a policy file that changed
  [ -f runs/random_policy.pt ] || python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
  GM=runs/random_policy.pt; ES=runs/random_policy.pt
fi
NAME=${RUN:-eval_full}; D=runs/$NAME
if [ -f $D/checkpoint.pt ]; then ARGS="--resume --run-name $NAME"; else
  ARGS="--preset ${PRESET:-paper} --init ${INIT:-runs/fields/paper_field.h5} --spinup-time 0 --gru-marl $GM --es $ES --run-name $NAME ${EXTRA:-}"; fi
T0=$(date +%s)
timeout -s TERM ${STOP:-540} python evaluate.py $ARGS --save-every 50 --no-progress >> $R/eval_full.log 2>&1
echo "eval rc=$? after $(( $(date +%s) - T0 )) s"
tail -3 $R/eval_full.log; cp $D/summary.json $D/tab_dr.md $R/ 2>/dev/null
