#!/usr/bin/env bash
# The rest of the paper-domain reproduction on one GPU machine, as calls of one and the same command: the
# refinement's generations up to 8 (device_es_paper.sh), then the four-case evaluation from the same field in
# two parts, each a run of its own that fits one call even on a fresh machine (field ~190 s + part, estimated
# EVAL_EST=300 s: es = noctrl, opposition, es; gru = noctrl, gru_marl and, once Appendix A's search is done,
# its candidate es_unreg over 500 t.u. too (EVAL_GRU_EST=330 s; UNREG500=0 leaves it out);
# benchmarks/merge_eval.py joins them; a kept part runs again if its stats predate the phase-averaged plane
# statistics or the per-interval actuation record, ACTUATION=0 accepts the latter),
# then (UNREG=0 skips it) Appendix A's search on the bare net saving (RUN=es_unreg, kept in
# results/paper/es_unreg) and, once its 8 generations are done, tab:unreg's evaluation of both searches'
# deployed candidates over the same 100 t.u. from one field (EVAL_UNREG_EST=150 s; kept in
# results/paper/eval/unreg), each call ending by DEADLINE:
#   DEADLINE=$(( $(date +%s) + 585 )) bash benchmarks/device_paper_finish.sh      # repeat until "done"
#   bash benchmarks/keep_paper_finish.sh FOLDER    # after each call: what came back, into results/paper/
#   EVAL_FIRST=1 DEADLINE=...   # the policy deployed so far evaluated first, then the generations left; part es
#        # runs again only if they deploy other weights (policy.weights_sha256; the file is saved again anyway)
# A stage starts only when its estimate fits the time left: a generation GEN_EST (240 s), a part EVAL_EST
# (300 s), each + FIELD_EST (200 s) while the machine has no field yet.
# What comes back ($OUT, 8 files at most): es.tgz (the refinement's files, when it ran in this call),
# eval_es.tgz / eval_gru.tgz / eval_unreg.tgz (a part's summary.json, tab_dr.md, stats_<case>.h5 and log),
# es_unreg.tgz and compile_cache.bin.gz (carry it to the next machine: carry=["runs/compile_cache.bin.gz"]).
# The refinement resumes on a fresh machine from results/paper/es/; a part's checkpoint (whole flows) does not
# come back, so a part cut by DEADLINE continues only on the same warm machine (a fresh one starts it again).
# A CPU check: PRESET=demo FIELD_ARGS="--preset demo --bank data/demo_field.h5 --tile 1 1 --time 1 --device cpu"
#   ES_EXTRA="--device cpu --pairs 1 --settle 1 --score 2 --steps-per-actuation 5" MAX_GENS=1 EVAL_EST=60
#   EVAL_EXTRA="--device cpu --window-learnt 1 --window-baseline 0.5 --block-min 0.1 --steps-per-actuation 5" ...
set -uo pipefail
: "${DEADLINE:?set DEADLINE, the epoch second by which this call must have ended}"
OUT=${OUT:-runs/out}; MAX_GENS=${MAX_GENS:-8}; KEEP=${KEEP:-results/paper/es}; RUN=${RUN:-es_paper}
EVKEEP=${EVKEEP:-results/paper/eval/parts}   # where keep_paper_finish.sh keeps each finished part
mkdir -p "$OUT"
# torch.compile's portable cache, unpacked from the carried runs/compile_cache.bin.gz by the stages, read by
# each process and written back: it returns as $OUT/compile_cache.bin.gz (keep_paper_finish.sh puts it in runs/)
pack_cache() {
  [ -f runs/compile_cache.bin ] && [ "$(ls "$OUT" | wc -l)" -lt 8 ] \
    && gzip -1 -c runs/compile_cache.bin > "$OUT/compile_cache.bin.gz"
  return 0
}
trap pack_cache EXIT
ran_weights() {   # the weights (policy.weights_sha256) case $2 of an evaluation summary $1 ran, '' if unrecorded
  python -c "import json, sys; print(json.load(open(sys.argv[1]))['cases'][sys.argv[2]].get('policy_weights_sha256') or '')" "$1" "$2"
}
weights() {   # policy.weights_sha256 of a policy file, whatever metadata it holds
  python -c "import sys, policy as P; print(P.weights_sha256(P.load_policy(sys.argv[1])[0]))" "$1"
}
gens_done() {   # generations in an ES state file (0 without one)
  [ -f "$1" ] || { echo 0; return; }
  python -c "import sys, torch; print(torch.load(sys.argv[1], weights_only=True)['generation'])" "$1"
}
unreg() {   # Appendix A: the same search on the bare net saving, in the time left (a generation needs ~200 s)
  [ "${UNREG:-1}" = 1 ] || exit 0
  local left=$(( DEADLINE - $(date +%s) )) rc
  local st=runs/es_unreg/es_state.pt; [ -f "$st" ] || st=results/paper/es_unreg/es_state.pt
  if [ "$(gens_done "$st")" -lt "$MAX_GENS" ]; then
    [ ! -f "$OUT/es.tgz" ] || { echo "Appendix A search: in the next call (a call returns 8 files)"; exit 0; }
    [ "$left" -ge "${UNREG_MIN:-240}" ] || { echo "Appendix A search: $left s left, it goes on in the next call"; exit 0; }
    rm -rf runs/unreg_out && mkdir -p runs/unreg_out
    RUN=es_unreg KEEP=results/paper/es_unreg GENS=$MAX_GENS MAX_GENS=$MAX_GENS OUT=runs/unreg_out \
      EXTRA="--objective net_saving ${ES_EXTRA:-}" bash benchmarks/device_es_paper.sh; rc=$?
    rm -f runs/unreg_out/paper_field.tgz; tar czf "$OUT/es_unreg.tgz" -C runs/unreg_out .
    [ $rc -eq 0 ] || exit $rc
    [ "$(gens_done runs/es_unreg/es_state.pt)" -ge "$MAX_GENS" ] || exit 0
  fi
  unreg_eval
}
unreg_eval() {   # tab:unreg: both searches' selected candidates over the same 100 t.u. from one field
  local PU=runs/es_unreg/policy_deployed.pt; [ -f "$PU" ] || PU=results/paper/es_unreg/policy_deployed.pt
  local PR=runs/$RUN/policy_deployed.pt; [ -f "$PR" ] || PR=$KEEP/policy_deployed.pt
  local K=${UNKEEP:-results/paper/eval/unreg} wu need LEFT F
  wu=$(weights "$PU")
  local s=runs/eval_unreg/summary.json
  { [ -f "$s" ] && [ ! -f runs/eval_unreg/checkpoint.pt ]; } || s=$K/summary.json
  if [ -f "$s" ] && [ "$(ran_weights "$s" es_unreg)" = "$wu" ]; then
    echo "done: the Appendix A search and its 100 t.u. evaluation are complete"; exit 0
  fi
  need=${EVAL_UNREG_EST:-150}; [ -f runs/fields/paper_field.h5 ] || need=$(( need + ${FIELD_EST:-200} ))
  [ -f runs/eval_unreg/checkpoint.pt ] && need=60   # resumes on this machine
  LEFT=$(( DEADLINE - $(date +%s) ))
  [ "$LEFT" -ge "$need" ] || { echo "tab:unreg evaluation needs ~$need s, $LEFT s left: the next call runs it"; exit 0; }
  F=""; [ -f runs/eval_unreg/checkpoint.pt ] || F=--overwrite
  echo "tab:unreg evaluation (noctrl, es, es_unreg over 100 t.u.; $LEFT s left)"
  rm -rf runs/part_out/unreg && mkdir -p runs/part_out/unreg
  ES_POLICY=$PR CASES=noctrl,es,es_unreg RUN=eval_unreg R=runs/part_out/unreg OUT=$OUT DEADLINE=$DEADLINE \
    EXTRA="$F --policy es_unreg=$PU --window-learnt 100 ${EVAL_EXTRA:-}" bash benchmarks/device_eval_full.sh
  tar czf "$OUT/eval_unreg.tgz" -C runs/part_out/unreg .
  grep -q "^wrote" runs/part_out/unreg/eval_full.log 2>/dev/null \
    && echo "done: the Appendix A search and its 100 t.u. evaluation are complete"
  exit 0
}
STATE=runs/$RUN/es_state.pt; [ -f "$STATE" ] || STATE=$KEEP/es_state.pt
DONE=$(gens_done "$STATE")
refine() {   # the generations left, each started only when its estimate (GEN_EST) fits the time left
  if [ "$DONE" -lt "$MAX_GENS" ]; then
    local need=${GEN_EST:-240} left rc; [ -f runs/fields/paper_field.h5 ] || need=$(( need + ${FIELD_EST:-200} ))
    left=$(( DEADLINE - $(date +%s) ))
    [ "$left" -ge "$need" ] || { echo "refinement: generation $(( DONE + 1 )) needs ~$need s, $left s left: the next call runs it"; exit 0; }
    rm -rf runs/es_out && mkdir -p runs/es_out
    GENS=$(( MAX_GENS - DONE )) MAX_GENS=$MAX_GENS OUT=runs/es_out EXTRA="${ES_EXTRA:-}" \
      bash benchmarks/device_es_paper.sh; rc=$?
    tar czf "$OUT/es.tgz" -C runs/es_out .
    [ $rc -eq 0 ] || { echo "refinement rc=$rc"; exit $rc; }
    DONE=$(gens_done "runs/$RUN/es_state.pt")
  fi
  [ "$DONE" -ge "$MAX_GENS" ] || { echo "refinement at generation $DONE of $MAX_GENS: the next call goes on"; exit 0; }
}
part_done() {   # finished on this machine (its files came back with that call), else kept from an earlier call;
  # part es only if it ran the weights deployed now (a later generation may deploy another candidate)
  local s=runs/eval_$1/summary.json ran
  { [ -f "$s" ] && [ ! -f "runs/eval_$1/checkpoint.pt" ]; } || s=$EVKEEP/$1/summary.json
  [ -f "$s" ] || return 1
  # a part whose plane statistics were taken at the sensing instants only (before evaluate.py averaged
  # them over the actuation hold: no pdf/quadrant_sensed) runs again; likewise (ACTUATION=1) one without
  # every interval's wall field (actuation/*: is the actuation a wave set by the box?). One process, one import
  local why
  why=$(python -c "import os, sys, evaluate as E
d = os.path.dirname(sys.argv[1])
if not E.phase_averaged(d): print('predates the phase-averaged plane statistics')
elif sys.argv[2] == '1' and not E.actuation_recorded(d): print('predates the per-interval actuation record')" \
    "$s" "${ACTUATION:-1}") || why="could not be read"
  [ -z "$why" ] || { echo "evaluation part $1 $why: it runs again"; return 1; }
  # part gru also runs the unregularised search's candidate over 500 t.u. when its policy is there
  if [ "$1" = gru ] && [ -n "$UNREG_POL" ]; then
    python -c "import json, sys; sys.exit(0 if 'es_unreg' in json.load(open(sys.argv[1]))['cases'] else 1)" "$s" \
      || { echo "evaluation part gru has no es_unreg case: it runs again"; return 1; }
  fi
  [ "$1" = es ] || return 0
  ran=$(ran_weights "$s" es)
  { [ -z "$ran" ] || [ "$ran" = "$W" ]; } && return 0
  echo "evaluation part es ran other weights than $POL deploys now: it runs again"; return 1
}
evaluate_parts() {   # part es, then part gru, each started only when its estimate (EVAL_EST) fits the time left
  POL=runs/$RUN/policy_deployed.pt; [ -f "$POL" ] || POL=$KEEP/policy_deployed.pt
  # the controller, whatever metadata its file holds: part_done compares it with what a kept part es ran
  W=$(weights "$POL")
  # Appendix A's candidate beside GRU-MARL over 500 t.u. (UNREG500=0 leaves it out)
  UNREG_POL=""; [ "${UNREG500:-1}" = 1 ] && [ -f results/paper/es_unreg/policy_deployed.pt ] \
    && [ "$(gens_done results/paper/es_unreg/es_state.pt)" -ge "$MAX_GENS" ] && UNREG_POL=results/paper/es_unreg/policy_deployed.pt
  local part need LEFT CASES F PX
  for part in es gru; do
    part_done $part && continue
    # evaluate.py resumes only with the very policy file it started with (its sha256)
    if [ -f runs/eval_es/checkpoint.pt ] && [ "$part" = es ] \
       && [ "$(cat runs/eval_es.policy_sha 2>/dev/null)" != "$(sha256sum < "$POL")" ]; then
      echo "the cut part es ran another file than $POL: it starts again"; rm -rf runs/eval_es
    fi
    need=${EVAL_EST:-300}; [ "$part" = gru ] && [ -n "$UNREG_POL" ] && need=${EVAL_GRU_EST:-330}
    [ -f runs/fields/paper_field.h5 ] || need=$(( need + ${FIELD_EST:-200} ))
    [ -f "runs/eval_$part/checkpoint.pt" ] && need=60   # resumes on this machine
    LEFT=$(( DEADLINE - $(date +%s) ))
    if [ "$LEFT" -lt "$need" ]; then echo "evaluation part $part needs ~$need s, $LEFT s left: the next call runs it"; exit 0; fi
    PX=""
    case $part in es) CASES=noctrl,opposition,es ;; gru) CASES=noctrl,gru_marl ;; esac
    [ "$part" = gru ] && [ -n "$UNREG_POL" ] && CASES=$CASES,es_unreg && PX="--policy es_unreg=$UNREG_POL"
    F=""; [ -f "runs/eval_$part/checkpoint.pt" ] || F=--overwrite   # a part that never checkpointed starts afresh
    [ -n "$F" ] && [ "$part" = es ] && sha256sum < "$POL" > runs/eval_es.policy_sha
    echo "evaluation part $part ($CASES; $LEFT s left)"
    rm -rf "runs/part_out/$part" && mkdir -p "runs/part_out/$part"
    ES_POLICY=$POL GRU_MARL=${GRU_MARL:-policies/gru_marl_mfu.pt} CASES=$CASES RUN=eval_$part R=runs/part_out/$part \
      OUT=$OUT DEADLINE=$DEADLINE EXTRA="$F $PX ${EVAL_EXTRA:-}" bash benchmarks/device_eval_full.sh
    tar czf "$OUT/eval_$part.tgz" -C "runs/part_out/$part" .
    grep -q "^wrote" "runs/part_out/$part/eval_full.log" 2>/dev/null || exit 0   # cut: it resumes in the next call
  done
  [ -n "${SAID:-}" ] || echo "done: both parts of the four-case evaluation are complete"; SAID=1
}
if [ "${EVAL_FIRST:-0}" = 1 ]; then   # the policy deployed so far evaluated first, the generations left after it
  evaluate_parts; refine; evaluate_parts
else
  refine; evaluate_parts
fi
unreg
