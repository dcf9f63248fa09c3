#!/usr/bin/env bash
# One device call: validation runs, then the ES and policy timings on the paper grid.
# Small results are packed into $OUT/results.tgz (the device returns at most 8 files).
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R
OUT=$R/validate timeout 330 bash benchmarks/validate_gpu.sh > $R/validate.log 2>&1; echo "validate rc=$?"
cp runs/fields/demo_field.h5 $OUT/demo_field.h5 2>/dev/null
timeout 40 python policy.py --bench > $R/policy_bench.log 2>&1; echo "policy bench rc=$?"
# one ES generation on the paper grid, shortened to 1 + 4 actuations: the timing per actuation
python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
timeout 200 python refine_es.py --preset paper --generations 1 --settle 1 --score 4 --run-name es_timing \
  --warm-start runs/random_policy.pt --overwrite > $R/es_timing.log 2>&1; echo "es timing rc=$?"
cp runs/es_timing/es_summary.json $R/ 2>/dev/null
find $R -name "*.h5" -delete
tar czf $OUT/results.tgz -C $R .
tail -3 $R/validate.log; tail -25 $R/policy_bench.log; tail -6 $R/es_timing.log
