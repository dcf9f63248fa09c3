#!/usr/bin/env bash
# Short device call: solver rows, profile, and the ES timing on the paper grid (field tiled from the mfu).
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R runs/fields
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float64:1:compile+graph,paper:float32:24:compile+graph,mfu:float32:1:compile+graph,mfu:float64:1:compile+graph,mfu:float32:128:compile+graph}
timeout 150 python benchmarks/solver_bench.py --plan "$PLAN" --out $R > $R/bench.log 2>&1; el "bench rc=$?"
[ "${PROFILE:-1}" = 1 ] && timeout 30 python benchmarks/solver_bench.py --profile > $R/profile.txt 2>&1; el "profile rc=$?"
timeout 40 python solver.py --preset paper --init runs/fields/mfu_field.h5 --tile 4 4 --time 0.085 \
  --out runs/paper_tile > $R/tile.log 2>&1; el "tile rc=$?"
cp runs/paper_tile/field.h5 runs/fields/paper_field.h5
python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
timeout 80 python refine_es.py --preset paper --generations 1 --settle 1 --score 4 --name es_timing \
  --warm_start runs/random_policy.pt --init runs/fields/paper_field.h5 > $R/es_timing.log 2>&1; el "es rc=$?"
[ "${MARL:-1}" = 1 ] && timeout 70 python pretrain_marl.py --preset mfu --bank runs/fields/mfu_field.h5 --run-name marl_tp \
  --episodes 1 --episode-actuations 30 --baseline-actuations 4 --learning-starts 8 --save-every 1 --eval-every 0 > $R/marl.log 2>&1; el "marl rc=$?"
cp runs/marl_tp/summary.json $R/marl_summary.json 2>/dev/null
tar czf $OUT/results.tgz -C $R .
grep -v "^{" $R/bench.log | tail -9; grep -A16 "Name" $R/profile.txt | cut -c1-75,150-230; tail -3 $R/es_timing.log; tail -c 1500 $R/marl.log
