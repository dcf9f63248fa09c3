#!/usr/bin/env bash
# Copy what one job of benchmarks/device_es_paper.sh brought back (its $OUT folder) into results/paper/es/,
# so that the next job can resume the refinement on a fresh machine:
#   bash benchmarks/keep_es_chunk.sh FOLDER
#   KEEP=results/paper/es_unreg bash benchmarks/keep_es_chunk.sh FOLDER     # another run (Appendix A)
set -euo pipefail
SRC=${1:?usage: keep_es_chunk.sh FOLDER}; KEEP=${KEEP:-results/paper/es}
[ -f "$SRC/es_state.pt" ] || { echo "keep_es_chunk.sh: error: no es_state.pt in $SRC" >&2; exit 2; }
mkdir -p "$KEEP"
python -c "import sys, torch; s = torch.load(sys.argv[1], map_location='cpu', weights_only=True); \
print(f\"es_state.pt: generation {s['generation']}\")" "$SRC/es_state.pt"
for f in es_state.pt es_log.jsonl es_summary.json es_curve.png policy_deployed.pt policy_mean.pt; do
  [ -f "$SRC/$f" ] && install -m 644 "$SRC/$f" "$KEEP/$f"   # writable copies of read-only returns
done
# the console log without the progress bars, appended: each job's output follows the last one's
[ -f "$SRC/es.log" ] && tr '\r' '\n' < "$SRC/es.log" | grep -v -E "act/s|it/s|s/it" | grep -v '^\s*$' >> "$KEEP/es.log"
# the paper field's uncontrolled validation against MKM (made by a fresh machine's field spin-up)
if [ -f "$SRC/paper_field.tgz" ]; then
  mkdir -p results/paper/field && tar xzf "$SRC/paper_field.tgz" -C results/paper/field \
    && echo "field record: results/paper/field (its README names the field's checksum: update it if it changed)"
fi
ls -la "$KEEP"
