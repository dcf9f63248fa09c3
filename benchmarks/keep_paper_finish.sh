#!/usr/bin/env bash
# Keep what one call of benchmarks/device_paper_finish.sh brought back (its $OUT folder):
#   bash benchmarks/keep_paper_finish.sh FOLDER
# es.tgz -> KEEP, results/paper/es/ by default (benchmarks/keep_es_chunk.sh: the state a fresh machine resumes from);
# es_unreg.tgz -> KEEP_UNREG, results/paper/es_unreg/ by default (Appendix A's search);
# r/ -> the evaluation's log appended to results/paper/eval/eval.log; once complete, its summary.json and
#   tab_dr.md into results/paper/eval/ and its stats_<case>.h5 into runs/eval_paper/ (analyze.py's input,
#   a few MB each, not committed); then analyze.py writes results/paper/eval/{figures,tables}.
set -euo pipefail
SRC=${1:?usage: keep_paper_finish.sh FOLDER}; EV=${EV:-results/paper/eval}; RUNDIR=${RUNDIR:-runs/eval_paper}
KEEP=${KEEP:-results/paper/es}; export KEEP
[ -d "$SRC" ] || { echo "keep_paper_finish.sh: error: no folder $SRC" >&2; exit 2; }
if [ -f "$SRC/es.tgz" ]; then
  T=$(mktemp -d); tar xzf "$SRC/es.tgz" -C "$T" && bash benchmarks/keep_es_chunk.sh "$T"; rm -rf "$T"
fi
if [ -f "$SRC/es_unreg.tgz" ]; then   # Appendix A's search
  T=$(mktemp -d); tar xzf "$SRC/es_unreg.tgz" -C "$T" && KEEP=${KEEP_UNREG:-results/paper/es_unreg} \
    bash benchmarks/keep_es_chunk.sh "$T"; rm -rf "$T"
fi
[ -f "$SRC/r/eval_full.log" ] || exit 0
mkdir -p "$EV"
tr '\r' '\n' < "$SRC/r/eval_full.log" | grep -v -E "it/s|s/it|act/s" | grep -v '^\s*$' >> "$EV/eval.log"
if [ ! -f "$SRC/r/summary.json" ]; then echo "evaluation not complete yet: log appended to $EV/eval.log"; exit 0; fi
install -m 644 "$SRC/r/summary.json" "$SRC/r/tab_dr.md" "$EV/"
mkdir -p "$RUNDIR"; install -m 644 "$SRC"/r/stats_*.h5 "$RUNDIR/"
for f in es_log.jsonl es_summary.json; do   # analyze.py's refinement curve
  [ -f "$KEEP/$f" ] && install -m 644 "$KEEP/$f" "$RUNDIR/"
done
python analyze.py "$RUNDIR" --formats png > "$EV/analyze.log" 2>&1 || { echo "analyze.py failed: $EV/analyze.log" >&2; exit 1; }
rm -rf "$EV/figures" "$EV/tables" && cp -r "$RUNDIR/figures" "$RUNDIR/tables" "$EV/"
echo "kept: $EV (summary.json, tab_dr.md, eval.log, figures/, tables/); analyze.py's input in $RUNDIR"
