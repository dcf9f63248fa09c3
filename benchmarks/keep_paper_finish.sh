#!/usr/bin/env bash
# Keep what one call of benchmarks/device_paper_finish.sh brought back (its $OUT folder):
#   bash benchmarks/keep_paper_finish.sh FOLDER
# compile_cache.bin.gz -> runs/ (not committed; the next call carries it);
# es.tgz -> KEEP, results/paper/es/ by default (benchmarks/keep_es_chunk.sh: the state a fresh machine resumes from);
# es_unreg.tgz -> KEEP_UNREG, results/paper/es_unreg/ by default (Appendix A's search);
# eval_unreg.tgz -> results/paper/eval/unreg/ (summary, stats, log) and its tab_unreg.{md,csv,tex} (analyze.py on
#   runs/eval_unreg_an: the regularised candidate beside unreg/, the unregularised one, with both searches' logs);
# eval_es.tgz / eval_gru.tgz -> the part's log appended to PARTS/<part>/eval.log (PARTS: results/paper/eval/parts);
#   once the part is complete, its summary.json, tab_dr.md and stats_<case>.h5 (~3 MB each, analyze.py's input)
#   into PARTS/<part>/ (part es also gets window_vs_whole.json, benchmarks/window_dr.py). Once both parts are
#   kept, benchmarks/merge_eval.py joins them into RUNDIR
#   (runs/eval_paper), its summary.json and tab_dr.md go to results/paper/eval/, and analyze.py writes
#   results/paper/eval/{figures,tables} for the four flows (and, when part gru ran Appendix A's candidate,
#   its 500 t.u. tables beside the deployed ES one in results/paper/eval/unreg500/). A part from another
#   field than the merged record's first moves that record to results/paper/eval/field_<sha8>/. The parts
#   merge only when both average the plane over the hold and both keep the per-interval actuation record,
#   or neither.
set -euo pipefail
SRC=${1:?usage: keep_paper_finish.sh FOLDER}; EV=${EV:-results/paper/eval}; RUNDIR=${RUNDIR:-runs/eval_paper}
PARTS=${PARTS:-$EV/parts}
KEEP=${KEEP:-results/paper/es}; export KEEP
[ -d "$SRC" ] || { echo "keep_paper_finish.sh: error: no folder $SRC" >&2; exit 2; }
if [ -f "$SRC/es.tgz" ]; then
  T=$(mktemp -d); tar xzf "$SRC/es.tgz" -C "$T" && bash benchmarks/keep_es_chunk.sh "$T"; rm -rf "$T"
fi
if [ -f "$SRC/es_unreg.tgz" ]; then   # Appendix A's search
  T=$(mktemp -d); tar xzf "$SRC/es_unreg.tgz" -C "$T" && KEEP=${KEEP_UNREG:-results/paper/es_unreg} \
    bash benchmarks/keep_es_chunk.sh "$T"; rm -rf "$T"
fi
if [ -f "$SRC/eval_unreg.tgz" ]; then   # tab:unreg: both searches' deployed candidates over 100 t.u., one field
  T=$(mktemp -d); tar xzf "$SRC/eval_unreg.tgz" -C "$T"; U=$EV/unreg; mkdir -p "$U"
  [ -f "$T/eval_full.log" ] && tr '\r' '\n' < "$T/eval_full.log" | grep -v -E "it/s|s/it|act/s" | grep -v '^\s*$' >> "$U/eval.log"
  if [ -f "$T/summary.json" ]; then
    install -m 644 "$T/summary.json" "$T/tab_dr.md" "$T"/stats_*.h5 "$U/"
    [ -f "$T/paper_field.json" ] && install -m 644 "$T/paper_field.json" "$U/"
    # analyze.py's tab_unreg: the regularised run (stats_es.h5 + its search's log) beside unreg/ (the
    # unregularised candidate's stats + its search's log)
    A=${UNREG_RUNDIR:-runs/eval_unreg_an}; rm -rf "$A" && mkdir -p "$A/unreg"
    cp "$U/stats_noctrl.h5" "$U/stats_es.h5" "$A/" && cp "$U/stats_es_unreg.h5" "$A/unreg/"
    for f in es_log.jsonl es_summary.json; do
      [ -f "$KEEP/$f" ] && cp "$KEEP/$f" "$A/"
      [ -f "${KEEP_UNREG:-results/paper/es_unreg}/$f" ] && cp "${KEEP_UNREG:-results/paper/es_unreg}/$f" "$A/unreg/"
    done
    python analyze.py "$A" --cases noctrl,es --formats png > "$U/analyze.log" 2>&1 \
      && cp "$A"/tables/tab_unreg.* "$U/" && echo "kept: tab:unreg in $U" \
      || echo "analyze.py on $A failed: $U/analyze.log" >&2
  else
    echo "tab:unreg evaluation not complete yet: log appended to $U/eval.log"
  fi
  rm -rf "$T"
fi
if [ -f "$SRC/compile_cache.bin.gz" ] && gzip -t "$SRC/compile_cache.bin.gz"; then   # not committed: carried
  mkdir -p runs && install -m 644 "$SRC/compile_cache.bin.gz" runs/compile_cache.bin.gz && echo "compile cache: runs/compile_cache.bin.gz"
fi
field_of() {   # the initial field's sha256 an evaluation summary names ('' without one)
  [ -f "$1" ] || return 0
  python -c "import json, sys; print(json.load(open(sys.argv[1])).get('init_sha256') or '')" "$1"
}
archive_merged() {   # the merged record of the field $1 (sha256) into $EV/field_<8 hex>/, before new parts replace it
  local A=$EV/field_${1:0:8}
  [ -d "$A" ] && return 0
  mkdir -p "$A/tables"
  for f in summary.json tab_dr.md merge.log paper_field.json window_offsets_es.json window_offsets_gru.json; do
    [ -f "$EV/$f" ] && cp "$EV/$f" "$A/"
  done
  [ -f "$PARTS/es/window_vs_whole.json" ] && cp "$PARTS/es/window_vs_whole.json" "$A/"
  cp "$EV"/tables/*.md "$EV"/tables/*.csv "$A/tables/" 2>/dev/null || true
  printf '%s\n' "# The four-case evaluation from field \`${1:0:8}…\`" "" \
    "The merged record of the paper-domain evaluation from this field, kept when the evaluation ran again from" \
    "another one: \`summary.json\`, \`tab_dr.md\`, \`merge.log\` and \`tables/\` as \`../\` had them. The stats files" \
    "behind them are in the git history of \`../parts/\`." > "$A/README.md"
  rm -f "$EV"/window_offsets_*.json   # they read that field's runs
  echo "archived: the merged record of field ${1:0:8} in $A"
  return 0
}
for part in es gru; do   # a part of the evaluation: its log always, its files once it is complete
  [ -f "$SRC/eval_$part.tgz" ] || continue
  T=$(mktemp -d); tar xzf "$SRC/eval_$part.tgz" -C "$T"; P=$PARTS/$part; mkdir -p "$P"
  [ -f "$T/eval_full.log" ] && tr '\r' '\n' < "$T/eval_full.log" | grep -v -E "it/s|s/it|act/s" | grep -v '^\s*$' >> "$P/eval.log"
  if [ -f "$T/summary.json" ]; then
    old=$(field_of "$EV/summary.json"); new=$(field_of "$T/summary.json")
    if [ -n "$old" ] && [ "$old" != "$new" ]; then archive_merged "$old"; fi
    rm -f "$P"/stats_*.h5   # a part may hold other cases than before
    install -m 644 "$T/summary.json" "$T/tab_dr.md" "$T"/stats_*.h5 "$P/"
    [ -f "$T/paper_field.json" ] && install -m 644 "$T/paper_field.json" "$P/"
    echo "kept: evaluation part $part in $P"
    if [ "$part" = es ]; then   # the ES candidate's first-window DR (what it was ranked by) against its 500 t.u.
      python benchmarks/window_dr.py "$P" --case es --out "$P/window_vs_whole.json" > /dev/null \
        || echo "window_dr.py failed on $P (left out)" >&2
    fi
  else
    echo "evaluation part $part not complete yet: log appended to $P/eval.log"
  fi
  rm -rf "$T"
done
for part in es gru; do [ -f "$PARTS/$part/summary.json" ] || exit 0; done
# both parts must average their plane statistics over the actuation hold (pdf/quadrant_sensed), or neither:
# a part re-run since evaluate.py did so waits for the other before they are merged
python -c "import sys, evaluate as E; sys.exit(E.phase_averaged(sys.argv[1]) != E.phase_averaged(sys.argv[2]))" \
  "$PARTS/es" "$PARTS/gru" || { echo "merge waits: one part predates the phase-averaged plane statistics and runs again"; exit 0; }
# and both must have the per-interval actuation record, or neither (a part re-run for it waits for the other)
python -c "import sys, evaluate as E; sys.exit(E.actuation_recorded(sys.argv[1]) != E.actuation_recorded(sys.argv[2]))" \
  "$PARTS/es" "$PARTS/gru" || { echo "merge waits: one part predates the per-interval actuation record and runs again"; exit 0; }
# parts from two machines may start from fields made again (statistically the same): merged, and said so
python benchmarks/merge_eval.py "$PARTS/es" "$PARTS/gru" --out "$RUNDIR" --allow-other-fields > "$EV/merge.log" 2>&1 \
  || { echo "merge_eval.py failed: $EV/merge.log" >&2; exit 1; }
install -m 644 "$RUNDIR/summary.json" "$RUNDIR/tab_dr.md" "$EV/"
# the merged record's field: its record from the part whose call made the field
merged=$(field_of "$EV/summary.json")
for part in es gru; do
  f=$PARTS/$part/paper_field.json
  [ -f "$f" ] && [ "$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['sha256'])" "$f")" = "$merged" ] \
    && { install -m 644 "$f" "$EV/"; break; }
done
for f in es_log.jsonl es_summary.json; do   # analyze.py's refinement curve
  [ -f "$KEEP/$f" ] && install -m 644 "$KEEP/$f" "$RUNDIR/"
done
# the paper's four flows; Appendix A's candidate, when part gru ran it, in its own folder
python analyze.py "$RUNDIR" --cases noctrl,opposition,gru_marl,es --formats png > "$EV/analyze.log" 2>&1 \
  || { echo "analyze.py failed: $EV/analyze.log" >&2; exit 1; }
rm -rf "$EV/figures" "$EV/tables" && cp -r "$RUNDIR/figures" "$RUNDIR/tables" "$EV/"
if [ -f "$RUNDIR/stats_es_unreg.h5" ]; then
  U5=$EV/unreg500; rm -rf "$U5" && mkdir -p "$U5"
  python analyze.py "$RUNDIR" --cases noctrl,es,es_unreg --formats png --out "$RUNDIR/an_unreg500" > "$U5/analyze.log" 2>&1 \
    && cp "$RUNDIR"/an_unreg500/tables/tab_dr*.* "$RUNDIR"/an_unreg500/tables/tab_actuation.* "$U5/" \
    && cp "$RUNDIR"/an_unreg500/figures/actuation_xt.png "$U5/" 2>/dev/null
  echo "kept: Appendix A's candidate over 500 t.u. beside the deployed ES one in $U5"
fi
echo "kept: $EV (summary.json and tab_dr.md of the merged parts, merge.log, figures/, tables/); analyze.py's input in $RUNDIR"
