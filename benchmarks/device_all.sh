#!/usr/bin/env bash
# One device call, every stage time-boxed (<= ~570 s in all): solver benchmark rows, kernel
# profile, a paper field tiled from the mfu field, an ES timing on the paper grid, the
# four-case evaluation timing on short windows, and opposition held vs continuous on the mfu.
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R runs/fields
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float32:1:scan,paper:float64:1:compile+graph,paper:float32:24:compile+graph,mfu:float32:1:compile+graph}
timeout 150 python benchmarks/solver_bench.py --plan "$PLAN" --out $R > $R/bench.log 2>&1; el "bench rc=$?"
timeout 40 python benchmarks/solver_bench.py --profile > $R/profile.txt 2>&1; el "profile rc=$?"
timeout 60 python solver.py --preset paper --init runs/fields/mfu_field.h5 --tile 4 4 --time 0.425 \
  --out runs/paper_tile > $R/tile.log 2>&1; el "tile rc=$?"
cp runs/paper_tile/field.h5 runs/fields/paper_field.h5
python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
timeout 110 python refine_es.py --preset paper --generations 1 --settle 1 --score 4 --name es_timing \
  --warm_start runs/random_policy.pt --init runs/fields/paper_field.h5 > $R/es_timing.log 2>&1; el "es rc=$?"
cp runs/es_timing/es_summary.json $R/ 2>/dev/null
timeout 80 python evaluate.py --domain paper --init runs/fields/paper_field.h5 --spinup 0 --settle 0.425 \
  --window-learnt 8.5 --window-baseline 4.25 --block-min 1 --no-progress \
  --gru-marl runs/random_policy.pt --es runs/random_policy.pt --out runs/eval_timing > $R/eval_timing.log 2>&1; el "eval rc=$?"
for E in 0 1; do
timeout 55 python evaluate.py --domain mfu --init runs/fields/mfu_field.h5 --init-member 1 --spinup 0 \
  --cases noctrl,opposition --opposition-every $E --window-baseline ${WOPP:-40} --block-min 5 --no-progress \
  --out runs/opp_every$E > $R/opp_every$E.log 2>&1; el "opposition every=$E rc=$?"
cp runs/opp_every$E/summary.json $R/opp_every${E}_summary.json 2>/dev/null
done
tar czf $OUT/results.tgz -C $R .
grep -v "^{" $R/bench.log | tail -9; grep -A22 "Name" $R/profile.txt | cut -c1-75,150-230
tail -3 $R/es_timing.log; grep -v "^|" $R/eval_timing.log | tail -3; for E in 0 1; do grep "opposition\|non-act" $R/opp_every$E.log | head -2; done
