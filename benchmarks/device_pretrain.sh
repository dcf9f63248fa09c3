#!/usr/bin/env bash
# One resumable chunk of the mfu pre-training on a GPU machine, its files copied to $OUT (8 at most).
#   BUDGET=470 bash benchmarks/device_pretrain.sh            # resumes runs/$RUN, else the committed
#   BENCH=1 BUDGET=430 bash benchmarks/device_pretrain.sh    # checkpoint in results/pretrain/$RUN
#   BENCH=1 BENCH_ROWS=tf32+compile,tf32+compile+batched,tf32+compile+cl BENCH_PROFILE=1 AUTO_LEARNER=1 ...
#        # learner rows, a profile, and the training with the options that were faster
#   EVAL=100 BUDGET=330 bash benchmarks/device_pretrain.sh    # then the actor evaluated on the mfu, 100 t.u.
#   OVERLAP=1 DEADLINE=... bash benchmarks/device_pretrain.sh  # then benchmarks/overlap_bench.py (~1.5 min; not with EVAL: 8 files)
#   STREAMS_CHECK=1 ...   # first the CUDA test that --overlap-updates streams computes what lag does
#   STREAMS_CHECK=1 AUTO_STREAMS=1 ...   # and, if it passes, the training with --overlap-updates streams
#   DEADLINE=$(( $(date +%s) + 500 )) bash benchmarks/device_pretrain.sh   # training ends by then (budget, hard stop)
# CACHE (default runs/compile_cache.bin): torch.compile's portable cache, read at the start and written at the
# end. It is too big to come back whole (16 MiB a file), so it returns gzipped in parts of 15 MiB
# (compile_cache.bin.gz.partNN) when the 8 files have room for them; keep_pretrain_chunk.sh joins them
# into runs/compile_cache.bin.gz, and a run call that carries that file gives a fresh machine the cache.
# On a machine that ran the previous chunk, runs/$RUN/buffer.pt continues the replay buffer exactly;
# on a fresh one the run refills it (pretrain_marl.py logs that as a flush).
set -uo pipefail
export PYTHONUNBUFFERED=1
RUN=${RUN:-mfu_marl}; BUDGET=${BUDGET:-470}; CACHE=${CACHE:-runs/compile_cache.bin}; KEEP=results/pretrain/$RUN; PRESET=${PRESET:-mfu}
OUT=${OUT:-runs/out}; mkdir -p "$OUT" "runs/$RUN"
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
if [ ! -f "$CACHE" ] && [ -f "$CACHE.gz" ]; then   # carried from the machine before
  gzip -dc "$CACHE.gz" > "$CACHE.part" && mv "$CACHE.part" "$CACHE" && echo "compile cache unpacked from $CACHE.gz"
fi
if [ ! -f "runs/$RUN/checkpoint.pt" ] && [ -f "$KEEP/checkpoint.pt" ]; then
  cp "$KEEP/checkpoint.pt" "runs/$RUN/" && echo "fresh machine: checkpoint restored from $KEEP"
fi
if [ -f "runs/$RUN/checkpoint.pt" ]; then ARGS="--resume"; else ARGS="--preset $PRESET"; fi
# BENCH_ROWS: learner_bench.py's --rows; BENCH_PROFILE=1: its profile table too
[ -n "${BENCH:-}" ] && timeout "${BENCH_LIMIT:-150}" python benchmarks/learner_bench.py --out "$OUT/learner_bench.json" \
  --rows "${BENCH_ROWS:-tf32,tf32+compile}" ${BENCH_PROFILE:+--profile "$OUT/learner_profile.txt"} 2>&1 | grep '^{'
# AUTO_LEARNER=1 (with BENCH rows X, X+batched, X+cl): train with each option whose row was 10 % faster than X
if [ -n "${AUTO_LEARNER:-}" ] && [ -f "$OUT/learner_bench.json" ]; then
  PICK=$(python benchmarks/learner_bench.py --options-from "$OUT/learner_bench.json")
  echo "learner options from the bench rows: ${PICK:-none}"; EXTRA="${EXTRA:-} $PICK"
fi
if [ -n "${STREAMS_CHECK:-}" ]; then   # AUTO_STREAMS=1: train with the side stream only where this check passed
  timeout "${STREAMS_LIMIT:-240}" python -m pytest -q -x tests/test_pretrain_marl.py -k streams_equal_lag_on_cuda \
    > "runs/streams_check.log" 2>&1; src=$?
  tail -4 runs/streams_check.log; echo "streams check rc=$src"
  [ $src -eq 0 ] && grep -q " passed" runs/streams_check.log && [ -n "${AUTO_STREAMS:-}" ] && \
    EXTRA="${EXTRA:-} --overlap-updates streams" && echo "training with --overlap-updates streams"
fi
if [ -n "${DEADLINE:-}" ]; then   # DEADLINE: epoch seconds by which the training must have ended
  LIMIT=$(( DEADLINE - $(date +%s) )); BUDGET=$(( LIMIT - ${MARGIN:-60} )); echo "training: budget $BUDGET s, hard stop $LIMIT s"
fi
# LIMIT: a hard stop (s) below the call's own, so that whatever was written still gets copied
train() { timeout -s INT "${LIMIT:-560}" python pretrain_marl.py --run-name "$RUN" $ARGS --time-budget "$BUDGET" --compile-cache "$CACHE" ${EXTRA:-} "$@"; }
# each episode's checkpoint (its history holds the log; written whole by one rename) copied to $OUT
# as it appears: a call cut short by the device's own limit still brings back the last finished episode
snapshot() {
  local last="" m
  while sleep 5; do
    m=$(stat -c %Y "runs/$RUN/checkpoint.pt" 2>/dev/null) || continue
    [ "$m" = "$last" ] && continue
    cp "runs/$RUN/checkpoint.pt" "$OUT/checkpoint.pt.part" && mv "$OUT/checkpoint.pt.part" "$OUT/checkpoint.pt" && last=$m
  done
}
snapshot & SNAP=$!
train > "$OUT/train.log" 2>&1; rc=$?
# the compiled learner (--learner-compile, the CUDA default) failing to build: the rest of the time eager
if [ $rc -ne 0 ] && [ $rc -ne 124 ] && grep -q -E "_dynamo|_inductor|BackendCompilerFailed" "$OUT/train.log"; then
  [ -n "${DEADLINE:-}" ] && LIMIT=$(( DEADLINE - $(date +%s) )) && BUDGET=$(( LIMIT - ${MARGIN:-60} ))
  [ -f "runs/$RUN/checkpoint.pt" ] && ARGS="--resume"
  echo "the compiled learner failed (rc $rc): again with --no-learner-compile, budget $BUDGET s" | tee -a "$OUT/train.log"
  train --no-learner-compile >> "$OUT/train.log" 2>&1; rc=$?
fi
kill "$SNAP" 2>/dev/null; wait "$SNAP" 2>/dev/null; rm -f "$OUT/checkpoint.pt.part"
tr '\r' '\n' < "$OUT/train.log" | grep -v -E "^(marl|spin-up):" | tail -30
# a bank spun up by the run (no data/mfu_bank.h5) comes back first: a resume needs the same one
[ -f "$OUT/mfu_bank.h5" ] || [ -f data/mfu_bank.h5 ] || cp "runs/$RUN/bank.h5" "$OUT/mfu_bank.h5" 2>/dev/null
for f in checkpoint.pt log.jsonl summary.json training_curve.png policy.pt; do   # 8 files come back at most
  [ "$(ls "$OUT" | wc -l)" -lt 8 ] && cp "runs/$RUN/$f" "$OUT/" 2>/dev/null
done
if [ -n "${EVAL:-}" ]; then   # EVAL=T: the actor as it stands, evaluated on the mfu over T time units
  E=eval_${PRESET}_$RUN; T=$EVAL; INIT=${EVAL_INIT:-data/mfu_bank.h5}; [ -f "$INIT" ] || INIT=runs/$RUN/bank.h5
  timeout "${EVAL_LIMIT:-150}" python evaluate.py --preset "$PRESET" --init "$INIT" --gru-marl "runs/$RUN/policy.pt" \
    --cases noctrl,opposition,gru_marl --window-learnt "$T" --window-baseline "$T" --run-name "$E" --overwrite \
    --no-progress --compile-cache "$CACHE" ${EVAL_EXTRA:-} > "$OUT/eval.log" 2>&1; echo "eval rc=$?"; tail -12 "$OUT/eval.log"
  cp "runs/$E/summary.json" "$OUT/eval_summary.json" 2>/dev/null
fi
if [ -n "${OVERLAP:-}" ]; then   # could the updates run beside the next actuation? (after the training: its cache)
  timeout "${OVERLAP_LIMIT:-150}" python benchmarks/overlap_bench.py --compile-cache "$CACHE" --out "$OUT/overlap.json" \
    2>&1 | tail -3; echo "overlap rc=$?"
fi
if [ -f "$CACHE" ] && [ -z "${NO_CACHE_BACK:-}" ]; then   # the cache in gzipped parts, if all of them fit
  rm -f runs/cache_back.gz.part*; gzip -1 -c "$CACHE" > runs/cache_back.gz && split -b 15M -d runs/cache_back.gz runs/cache_back.gz.part
  n=$(ls runs/cache_back.gz.part* | wc -l); free=$(( 8 - $(ls "$OUT" | wc -l) ))
  used=$(du -cb "$OUT"/* 2>/dev/null | tail -1 | cut -f1); size=$(stat -c %s runs/cache_back.gz)
  echo "compile cache: $(stat -c %s "$CACHE") bytes, gzipped $size in $n part(s); $free file(s) free"
  if [ "$n" -le "$free" ] && [ $(( used + size )) -lt $(( 63 * 1048576 )) ]; then
    for f in runs/cache_back.gz.part*; do cp "$f" "$OUT/compile_cache.bin.gz.${f##*.gz.}"; done
  fi
fi
python - "$OUT/log.jsonl" <<'PY' 2>/dev/null
import json, sys
for l in open(sys.argv[1]):
    h = json.loads(l)
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in h.items()
           if k in ("kind", "episode", "env_actuations", "dr", "noise", "updates", "critic_loss", "q", "q_pi",
                    "wall_s", "env_s", "update_s", "ms_per_update", "unstable", "reason")})
PY
ls -la "$OUT"
exit $rc
