#!/usr/bin/env bash
# Where the mfu pre-training's time goes on this GPU, and which learner settings shorten it (~6 min):
#   bash benchmarks/device_learner_measure.sh        # files to $OUT (default runs/out)
# 1. learner_bench.py: the compiled update step-wise, batched (--learner-unroll) and with channels-last
#    critics (--critic-channels-last), with a profile;
# 2. the same compiled row with PyTorch's default cuBLAS workspaces (solver.py sets small ones);
# 3. the CUDA test that --overlap-updates streams computes what lag does;
# 4. overlap_bench.py: off / lag / streams episodes, with the options that won in 1.
# CACHE (default runs/compile_cache.bin) is read and written by 4.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/out}; CACHE=${CACHE:-runs/compile_cache.bin}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.used,memory.total --format=csv,noheader
timeout "${BENCH_LIMIT:-220}" python benchmarks/learner_bench.py \
  --rows tf32+compile,tf32+compile+batched,tf32+compile+cl --profile "$OUT/learner_profile.txt" \
  --out "$OUT/learner_bench.json" 2>&1 | grep '^{'
CUBLAS_WORKSPACE_CONFIG=:4096:8 timeout 90 python benchmarks/learner_bench.py --rows tf32+compile \
  --out "$OUT/learner_bench_ws.json" 2>&1 | grep '^{'
timeout 240 python -m pytest -q -x tests/test_pretrain_marl.py -k streams_equal_lag_on_cuda 2>&1 | tail -3
OPTS=$(python benchmarks/learner_bench.py --options-from "$OUT/learner_bench.json" 2>/dev/null)
echo "overlap_bench with the learner options: ${OPTS:-none}"
timeout "${OVERLAP_LIMIT:-130}" python benchmarks/overlap_bench.py $OPTS --compile-cache "$CACHE" \
  --out "$OUT/overlap.json" 2>&1 | tail -1 | cut -c1-2000
ls -la "$OUT"
