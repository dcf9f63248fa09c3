#!/usr/bin/env bash
# The full evaluation at the paper's windows (settle 8 intervals, 100 t.u. noctrl and opposition,
# 500 t.u. for the learnt cases) on the paper domain, timed, its files (summary, tables, the
# stats_<case>.h5 analyze.py reads, the log) copied to $OUT/r:
#   DEADLINE=$(( $(date +%s) + 585 )) bash benchmarks/device_eval_full.sh
#        # the learnt cases whose policies exist: policies/gru_marl_mfu.pt (GRU_MARL=...) and
#        # policies/gru_marl_es_paper.pt (ES_POLICY=...); evaluate.py skips a default that is absent
#   TIMING=1 bash benchmarks/device_eval_full.sh   # random-init policies stand in for both (the cost
#        # does not depend on the weights)
#   CASES=noctrl,gru_marl RUN=eval_gru R=runs/part_out bash ...   # a part (benchmarks/merge_eval.py joins parts)
#   FIELD_SEED=1 INIT=runs/fields/paper_field_s1.h5 CASES=noctrl,gru_marl,es RUN=eval_s1 EXTRA=--overwrite \
#     DEADLINE=... bash ...   # a further independent start: a field made with other noise (~200 s + ~250 s)
# Resumable: a device command lasts at most 10 minutes, so each call runs until DEADLINE (or STOP
# seconds), checkpoints (SIGTERM from timeout), and the next call continues with the same command
# on the same warm machine (the checkpoint is too large to carry back).
# A machine without runs/fields/paper_field.h5 first makes it (benchmarks/make_paper_field.py,
# 300 t.u., ~145 s on one H100; the same flow statistically, not bit for bit).
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/out}; R=${R:-$OUT/r}; mkdir -p $R runs/fields
FIELD=${INIT:-runs/fields/paper_field.h5}
CACHE=${CACHE:-runs/compile_cache.bin}   # torch.compile's portable cache (carry runs/compile_cache.bin.gz)
if [ ! -f "$CACHE" ] && [ -f "$CACHE.gz" ]; then
  gzip -dc "$CACHE.gz" > "$CACHE.part" && mv "$CACHE.part" "$CACHE" && echo "compile cache unpacked from $CACHE.gz"
fi
. benchmarks/paper_field.sh
if [ ! -f "$FIELD" ]; then
  make_field "$FIELD" runs/fields/paper_field.log || exit 1
  cp "${FIELD%.h5}.json" $R/paper_field.json 2>/dev/null
fi
if [ -n "${TIMING:-}" ]; then
  # made once: a resumed evaluation refuses a policy file that changed
  [ -f runs/random_policy.pt ] || python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
  POL="--gru-marl runs/random_policy.pt --es runs/random_policy.pt"
else
  POL="${GRU_MARL:+--gru-marl $GRU_MARL} ${ES_POLICY:+--es $ES_POLICY}"   # else evaluate.py's defaults
fi
NAME=${RUN:-eval_full}; D=runs/$NAME
if [ -f $D/checkpoint.pt ]; then ARGS="--resume --run-name $NAME"; else
  ARGS="--preset ${PRESET:-paper} --init $FIELD --spinup-time 0 $POL ${CASES:+--cases $CASES} --run-name $NAME ${EXTRA:-}"; fi
[ -n "${DEADLINE:-}" ] && STOP=$(( DEADLINE - $(date +%s) ))
T0=$(date +%s)
timeout -s TERM ${STOP:-540} python evaluate.py $ARGS --save-every 50 --no-progress --compile-cache "$CACHE" \
  >> $R/eval_full.log 2>&1
echo "eval rc=$? after $(( $(date +%s) - T0 )) s"
tail -3 $R/eval_full.log; cp $D/summary.json $D/tab_dr*.md $D/stats_*.h5 $R/ 2>/dev/null
ls -la $R
