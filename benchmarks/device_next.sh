#!/usr/bin/env bash
# The next solver measurements (issue 2), one device call of ~5 min: the candidate variants
# against the current default on the paper grid (fp32, B=1), the steady-state memory of the
# default (resident = reserved after empty_cache), and the profile.
#   cnscan / allscan: Crank-Nicolson (and the Poisson) as associative scans instead of GEMMs
#   bigfuse: inductor max_fusion_size 512 (the predictor is split into two kernels by default)
#   autotune: inductor pointwise autotuning + coordinate-descent tuning
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R
PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float32:1:cnscan,paper:float32:1:allscan,paper:float32:1:bigfuse,paper:float32:1:autotune,paper:float64:1:compile+graph,paper:float32:24:compile+graph}
timeout ${BENCH_S:-300} python benchmarks/solver_bench.py --no-check --plan "$PLAN" --out $R > $R/bench.log 2>&1; echo "bench rc=$?"
timeout 40 python benchmarks/solver_bench.py --profile > $R/profile.txt 2>&1; echo "profile rc=$?"
tar czf $OUT/results.tgz -C $R .
grep -v "^{" $R/bench.log | tail -12; grep -A14 "Name" $R/profile.txt | cut -c1-75,150-230
