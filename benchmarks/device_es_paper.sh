#!/usr/bin/env bash
# One resumable job of the paper-domain refinement on a GPU machine, its files copied to $OUT (8 at most).
#   GENS=2 bash benchmarks/device_es_paper.sh      # two more generations (168-177 s each on one H100)
#   GENS=2 DEADLINE=$(( $(date +%s) + 585 )) bash benchmarks/device_es_paper.sh   # refine_es.py --time-budget:
#        # it stops after the last generation that ends by DEADLINE - MARGIN (default 25 s), its state written
#   bash benchmarks/keep_es_chunk.sh FOLDER        # then: what came back, kept in results/paper/es/
#   RUN=es_unreg KEEP=results/paper/es_unreg EXTRA="--objective net_saving" GENS=2 bash ...   # Appendix A;
#        # then KEEP=results/paper/es_unreg bash benchmarks/keep_es_chunk.sh FOLDER
#   PRESET=demo FIELD_ARGS="--preset demo --bank data/demo_field.h5 --tile 1 1 --time 1 --device cpu" GENS=1 \
#     EXTRA="--device cpu --pairs 1 --settle 1 --score 2 --steps-per-actuation 5" bash ...   # a CPU check
# A fresh machine first makes runs/fields/paper_field.h5 (benchmarks/make_paper_field.py, ~3 min) and
# restores the ES state committed in results/paper/es/; refine_es.py compares that field's checksum with
# the state's and re-measures the uncontrolled reference if it differs.
set -uo pipefail
export PYTHONUNBUFFERED=1
RUN=${RUN:-es_paper}; KEEP=${KEEP:-results/paper/es}; GENS=${GENS:-2}; PRESET=${PRESET:-paper}
POLICY=${POLICY:-policies/gru_marl_mfu.pt}; FIELD=runs/fields/paper_field.h5
CACHE=${CACHE:-runs/compile_cache.bin}   # torch.compile's portable cache (carry it): a fresh machine compiles less
OUT=${OUT:-runs/out}; mkdir -p "$OUT" "runs/$RUN" runs/fields
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
if [ ! -f "$CACHE" ] && [ -f "$CACHE.gz" ]; then   # carried from the machine before
  gzip -dc "$CACHE.gz" > "$CACHE.part" && mv "$CACHE.part" "$CACHE" && echo "compile cache unpacked from $CACHE.gz"
fi
. benchmarks/paper_field.sh
if [ ! -f "$FIELD" ]; then
  make_field "$FIELD" runs/fields/paper_field.log || exit 1
  # the spin-up's second half is the uncontrolled paper-domain validation against MKM (PNG, JSON, CSV)
  mkdir -p runs/fields/valid && cp runs/fields/paper_field.json runs/fields/valid/ \
    && python benchmarks/compare_mkm.py runs/fields/paper_stats --out runs/fields/valid/paper > /dev/null \
    && cp runs/fields/paper_stats/summary.json runs/fields/valid/paper_summary.json || echo "MKM comparison failed"
fi
tar czf "$OUT/paper_field.tgz" -C runs/fields/valid . 2>/dev/null
if [ ! -f "runs/$RUN/es_state.pt" ] && [ -f "$KEEP/es_state.pt" ]; then
  cp "$KEEP"/es_state.pt "$KEEP"/es_log.jsonl "runs/$RUN/" && echo "fresh machine: ES state restored from $KEEP"
fi
DONE=0; ARGS=""
if [ -f "runs/$RUN/es_state.pt" ]; then
  DONE=$(python -c "import torch; print(torch.load('runs/$RUN/es_state.pt', weights_only=True)['generation'])"); ARGS="--resume"
fi
TOTAL=$(( DONE + GENS )); [ "$TOTAL" -gt "${MAX_GENS:-8}" ] && TOTAL=${MAX_GENS:-8}
echo "generations done: $DONE; running to $TOTAL"
if [ -n "${DEADLINE:-}" ]; then   # DEADLINE: epoch seconds by which refine_es.py must have ended
  LIMIT=$(( DEADLINE - $(date +%s) )); ARGS="$ARGS --time-budget $(( LIMIT - ${MARGIN:-25} ))"
  echo "refinement: budget $(( LIMIT - ${MARGIN:-25} )) s, hard stop $LIMIT s"
fi
timeout -s INT "${LIMIT:-540}" python refine_es.py --preset "$PRESET" --init "$FIELD" --warm-start "$POLICY" \
  --run-name "$RUN" --generations "$TOTAL" --compile-cache "$CACHE" $ARGS ${EXTRA:-} > "$OUT/es.log" 2>&1; rc=$?
tr '\r' '\n' < "$OUT/es.log" | grep -v -E "it/s|s/it|act/s" | tail -25
for f in es_state.pt es_log.jsonl es_summary.json es_curve.png policy_deployed.pt policy_mean.pt; do
  cp "runs/$RUN/$f" "$OUT/" 2>/dev/null
done
ls -la "$OUT"
exit $rc
