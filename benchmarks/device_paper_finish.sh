#!/usr/bin/env bash
# The rest of the paper-domain reproduction on one GPU machine, as calls of one and the same command: the
# refinement's generations up to 8 (device_es_paper.sh), then the four-case evaluation of its deployed
# candidate (device_eval_full.sh) from the same field, then (UNREG=0 skips it) Appendix A's search on the bare
# net saving (RUN=es_unreg, kept in results/paper/es_unreg), each call ending by DEADLINE:
#   DEADLINE=$(( $(date +%s) + 585 )) bash benchmarks/device_paper_finish.sh      # repeat until "done"
#   bash benchmarks/keep_paper_finish.sh FOLDER    # after each call: what came back, into results/paper/
# What comes back ($OUT, 8 files at most): es.tgz (the refinement's files, when it ran in this call),
# r/ (device_eval_full.sh's summary.json, tab_dr.md, stats_<case>.h5 and log) and es_unreg.tgz.
# The refinement resumes on a fresh machine from results/paper/es/; the evaluation's checkpoint does not come
# back, so the evaluation continues only on the same warm machine (a fresh one starts it again).
# A CPU check: PRESET=demo FIELD_ARGS="--preset demo --bank data/demo_field.h5 --tile 1 1 --time 1 --device cpu"
#   ES_EXTRA="--device cpu --pairs 1 --settle 1 --score 2 --steps-per-actuation 5" MAX_GENS=1
#   EVAL_EXTRA="--device cpu --window-learnt 1 --window-baseline 0.5 --block-min 0.1 --steps-per-actuation 5" ...
set -uo pipefail
: "${DEADLINE:?set DEADLINE, the epoch second by which this call must have ended}"
OUT=${OUT:-runs/out}; MAX_GENS=${MAX_GENS:-8}; KEEP=${KEEP:-results/paper/es}; RUN=${RUN:-es_paper}
mkdir -p "$OUT"
gens_done() {   # generations in an ES state file (0 without one)
  [ -f "$1" ] || { echo 0; return; }
  python -c "import sys, torch; print(torch.load(sys.argv[1], weights_only=True)['generation'])" "$1"
}
unreg() {   # Appendix A: the same search on the bare net saving, in the time left (a generation needs ~200 s)
  [ "${UNREG:-1}" = 1 ] || exit 0
  local left=$(( DEADLINE - $(date +%s) )) rc
  local st=runs/es_unreg/es_state.pt; [ -f "$st" ] || st=results/paper/es_unreg/es_state.pt
  [ "$(gens_done "$st")" -lt "$MAX_GENS" ] || { echo "done: the Appendix A search is complete"; exit 0; }
  [ ! -f "$OUT/es.tgz" ] || { echo "Appendix A search: in the next call (a call returns 8 files)"; exit 0; }
  [ "$left" -ge "${UNREG_MIN:-240}" ] || { echo "Appendix A search: $left s left, it goes on in the next call"; exit 0; }
  rm -rf runs/unreg_out && mkdir -p runs/unreg_out
  RUN=es_unreg KEEP=results/paper/es_unreg GENS=$MAX_GENS MAX_GENS=$MAX_GENS OUT=runs/unreg_out \
    EXTRA="--objective net_saving ${ES_EXTRA:-}" bash benchmarks/device_es_paper.sh; rc=$?
  rm -f runs/unreg_out/paper_field.tgz; tar czf "$OUT/es_unreg.tgz" -C runs/unreg_out .
  exit $rc
}
STATE=runs/$RUN/es_state.pt; [ -f "$STATE" ] || STATE=$KEEP/es_state.pt
DONE=$(gens_done "$STATE")
if [ "$DONE" -lt "$MAX_GENS" ]; then
  rm -rf runs/es_out && mkdir -p runs/es_out
  GENS=$(( MAX_GENS - DONE )) MAX_GENS=$MAX_GENS OUT=runs/es_out EXTRA="${ES_EXTRA:-}" \
    bash benchmarks/device_es_paper.sh; rc=$?
  tar czf "$OUT/es.tgz" -C runs/es_out .
  [ $rc -eq 0 ] || { echo "refinement rc=$rc"; exit $rc; }
  DONE=$(gens_done "runs/$RUN/es_state.pt")
fi
if [ "$DONE" -lt "$MAX_GENS" ]; then echo "refinement at generation $DONE of $MAX_GENS: the next call goes on"; exit 0; fi
EV=runs/${EVAL_RUN:-eval_full}
if [ -f "$EV/summary.json" ] && [ ! -f "$EV/checkpoint.pt" ]; then   # its files came back with the call that ended it
  echo "done: the four-case evaluation was complete already"; unreg
fi
if [ -f results/paper/eval/summary.json ] && [ ! -d "$EV" ]; then   # kept from an earlier machine
  echo "done: the four-case evaluation is in results/paper/eval"; unreg
fi
POL=runs/$RUN/policy_deployed.pt; [ -f "$POL" ] || POL=$KEEP/policy_deployed.pt
LEFT=$(( DEADLINE - $(date +%s) ))
if [ "$LEFT" -lt 60 ]; then echo "refinement done; $LEFT s left: the evaluation starts in the next call"; exit 0; fi
echo "evaluation of $POL ($LEFT s left)"
ES_POLICY=$POL OUT=$OUT DEADLINE=$DEADLINE EXTRA="${EVAL_EXTRA:-}" RUN=${EVAL_RUN:-eval_full} \
  bash benchmarks/device_eval_full.sh
grep -q "^wrote" "$OUT/r/eval_full.log" 2>/dev/null || exit 0
echo "done: the four-case evaluation is complete"
unreg
