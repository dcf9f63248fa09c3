#!/usr/bin/env bash
# One device call: solver benchmark rows + kernel profile + an ES timing on the paper grid.
# Results are packed into $OUT/results.tgz (the device returns at most 8 files).
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R
PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float32:1:scan,paper:float32:1:dense,paper:float64:1:compile+graph,paper:float32:24:compile+graph,paper:float32:8:compile+graph,mfu:float32:1:compile+graph,mfu:float64:1:compile+graph,mfu:float32:128:compile+graph}
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv > $R/gpu.txt
timeout ${BENCH_S:-330} python benchmarks/solver_bench.py --plan "$PLAN" --out $R > $R/bench.log 2>&1; echo "bench rc=$?"
timeout 90 python benchmarks/solver_bench.py --profile > $R/profile.txt 2>&1; echo "profile rc=$?"
if [ "${ES:-1}" = 1 ]; then
python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
timeout ${ES_S:-170} python refine_es.py --preset paper --generations 1 --settle 1 --score 4 --name es_timing \
  --warm_start runs/random_policy.pt > $R/es_timing.log 2>&1; echo "es timing rc=$?"
cp runs/es_timing/es_summary.json $R/ 2>/dev/null
fi
tar czf $OUT/results.tgz -C $R .
grep -v "^{" $R/bench.log | tail -20; grep -B2 -A40 "Name" $R/profile.txt | head -45 | cut -c1-80,150-230; tail -8 $R/es_timing.log
