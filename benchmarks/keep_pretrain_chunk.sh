#!/usr/bin/env bash
# Copy what one chunk of benchmarks/device_pretrain.sh brought back (its $OUT folder) into the
# committed run folder, so that the next chunk can continue from a fresh machine:
#   bash benchmarks/keep_pretrain_chunk.sh FOLDER [RUN]      # RUN: mfu_marl
set -euo pipefail
SRC=${1:?usage: keep_pretrain_chunk.sh FOLDER [RUN]}; RUN=${2:-mfu_marl}; KEEP=results/pretrain/$RUN
[ -f "$SRC/checkpoint.pt" ] || { echo "keep_pretrain_chunk.sh: error: no checkpoint.pt in $SRC" >&2; exit 2; }
mkdir -p "$KEEP"
python - "$SRC" "$KEEP" <<'PY'
import json, os, sys, torch
src, keep = sys.argv[1:]
c = torch.load(os.path.join(src, "checkpoint.pt"), map_location="cpu", weights_only=True)   # data, not code
print(f"checkpoint: episode {c['state']['episode']}, {c['state']['env_actuations']:,} env-actuations")
if not os.path.exists(os.path.join(src, "summary.json")):
    # a call cut short: only the per-episode snapshot came back; the log is the checkpoint's history
    with open(os.path.join(keep, "log.jsonl"), "w") as f:
        f.writelines(json.dumps(h) + "\n" for h in c["state"]["history"])
    print("keep_pretrain_chunk.sh: no summary.json (the call was cut short): log.jsonl written from the "
          "checkpoint; summary.json, policy.pt and the curve stay those of the last complete chunk")
PY
for f in checkpoint.pt log.jsonl summary.json training_curve.png policy.pt eval_summary.json learner_bench.json; do
  [ -f "$SRC/$f" ] && install -m 644 "$SRC/$f" "$KEEP/$f"   # writable copies of read-only returns
done
# the console log without the progress bars
[ -f "$SRC/train.log" ] && tr '\r' '\n' < "$SRC/train.log" | grep -v -E "^(marl|spin-up|noctrl):" | grep -v '^\s*$' > "$KEEP/train.log"
[ -f "$SRC/eval.log" ] && tr '\r' '\n' < "$SRC/eval.log" | grep -v '^\s*$' | tail -40 > "$KEEP/eval.log"
# benchmarks/overlap_bench.py's timings (OVERLAP=1), raw output behind BENCHMARKS.md
[ -f "$SRC/overlap.json" ] && mkdir -p results/bench && install -m 644 "$SRC/overlap.json" results/bench/overlap.json
# the compile cache stays out of git: its gzipped parts joined in runs/, carried to the next machine
# (carry runs/compile_cache.bin.gz; device_pretrain.sh unpacks it)
if ls "$SRC"/compile_cache.bin.gz.part* >/dev/null 2>&1; then
  mkdir -p runs && cat "$SRC"/compile_cache.bin.gz.part* > runs/compile_cache.bin.gz.tmp && gzip -t runs/compile_cache.bin.gz.tmp \
    && mv runs/compile_cache.bin.gz.tmp runs/compile_cache.bin.gz && echo "compile cache: runs/compile_cache.bin.gz"
fi
ls -la "$KEEP"
