#!/usr/bin/env bash
# One device call of GPU measurements, every stage time-boxed and switchable (1 = run):
#   BENCH   solver rows of benchmarks/solver_bench.py --plan "$PLAN" (CHECK=0 skips its eager check;
#           ISO=1 runs each row in its own process, killed after ROW_S s)
#   BASE    (when runs/base exists: an older tree, made with benchmarks/make_base.sh COMMIT and
#           carried) its rows BASE_PLAN first, the same-machine baseline for the new rows
#   CODE    pack inductor's generated code (the compiled graphs and their kernels) as inductor_code.tgz
#   PROFILE kernel profile of the paper grid, fp32, B=PROFILE_B (1) (env POISSON, CN: the z-solves; VARIANT: a
#           bench variant's options and switches; PROFILE_S)
#   ES      a paper field tiled from the mfu field, then one short ES generation (time per actuation)
#   EVAL    the four-case evaluation on the paper domain over short windows (timing)
#   PAPEROPP noctrl + opposition (re-sensed every step) on the paper domain, the paper's 100 t.u.
#   OPP     opposition held (every 0) vs continuous (every 1) on the mfu, window WOPP t.u.
#   MARL    a one-episode pretraining chunk on the mfu (throughput)
# First runs compile: the float32 CUDA default (the compiled CN sweep) autotunes for 60-120 s per
# grid shape on a fresh machine, hence the stage time-outs (env *_S).
# Small results are packed into $OUT/results.tgz (the device returns at most 8 files). Needs
# runs/fields/mfu_field.h5 (carry runs/fields). Examples:
#   bash benchmarks/device_measure.sh                                  # bench + profile + ES
#   PLAN=paper:float32:1:compile+graph,paper:float32:1:dense,paper:float32:1:sweep+c1 ES=0 CHECK=0 \
#     bash benchmarks/device_measure.sh                                # the next solver variants
set -uo pipefail
export PYTHONUNBUFFERED=1
R=$OUT/r; mkdir -p $R runs/fields
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
PLAN=${PLAN:-paper:float32:1:compile+graph,paper:float64:1:compile+graph,paper:float32:24:compile+graph}
NOCHECK=$([ "${CHECK:-1}" = 1 ] || echo --no-check)
ISOLATE=$([ "${ISO:-0}" = 1 ] && echo "--isolate --row-timeout ${ROW_S:-240}")
if [ -d runs/base ]; then
  # the base rows run first on the machine and so pay its cold start (CUDA, Triton and inductor caches
  # empty): one paper row did not finish in 115 s on a fresh H100, hence ROW_S a row by default
  BP=${BASE_PLAN:-paper:float32:1:compile+graph}; NB=$(( $(tr -cd , <<< "$BP" | wc -c) + 1 ))
  (cd runs/base && timeout ${BASE_S:-$(( NB * ${ROW_S:-240} ))} python benchmarks/solver_bench.py --no-check --isolate --row-timeout ${ROW_S:-240} \
     --plan "$BP" --out $R/base > $R/base.log 2>&1); el "base rc=$?"
fi
if [ "${BENCH:-1}" = 1 ]; then
  timeout ${BENCH_S:-150} python benchmarks/solver_bench.py $NOCHECK $ISOLATE --plan "$PLAN" --out $R > $R/bench.log 2>&1; el "bench rc=$?"
fi
if [ "${CODE:-0}" = 1 ]; then
  find /tmp/torchinductor_* -name '*.py' -size -2M 2>/dev/null | tar czf $R/inductor_code.tgz -T - 2>/dev/null; el "code packed"
fi
if [ "${PROFILE:-1}" = 1 ]; then
  timeout ${PROFILE_S:-150} python benchmarks/solver_bench.py --profile > $R/profile.txt 2>&1; el "profile rc=$?"
fi
[ -f runs/random_policy.pt ] || python -c "import policy as P; P.save_policy('runs/random_policy.pt', P.PolicyNet(), {'note': 'random init, timing only'})"
if [ "${ES:-1}" = 1 ] || [ "${EVAL:-0}" = 1 ] || [ "${PAPEROPP:-0}" = 1 ]; then
  timeout ${TILE_S:-150} python solver.py --preset paper --init runs/fields/mfu_field.h5 --tile 4 4 --time ${TILE_T:-0.085} \
    --run-name paper_tile --overwrite > $R/tile.log 2>&1; el "tile rc=$?"
  cp runs/paper_tile/field.h5 runs/fields/paper_field.h5
fi
if [ "${ES:-1}" = 1 ]; then
  timeout ${ES_S:-200} python refine_es.py --preset paper --generations 1 --settle 1 --score 4 --run-name es_timing \
    --warm-start runs/random_policy.pt --init runs/fields/paper_field.h5 --overwrite > $R/es_timing.log 2>&1; el "es rc=$?"
  cp runs/es_timing/es_summary.json $R/ 2>/dev/null
fi
if [ "${EVAL:-0}" = 1 ]; then
  timeout ${EVAL_S:-200} python evaluate.py --preset paper --init runs/fields/paper_field.h5 --spinup-time 0 --settle 0.425 \
    --window-learnt 8.5 --window-baseline 4.25 --block-min 1 --no-progress \
    --gru-marl runs/random_policy.pt --es runs/random_policy.pt --run-name eval_timing --overwrite > $R/eval_timing.log 2>&1; el "eval rc=$?"
fi
if [ "${PAPEROPP:-0}" = 1 ]; then
  timeout ${PAPEROPP_S:-300} python evaluate.py --preset paper --init runs/fields/paper_field.h5 --spinup-time 0 \
    --cases noctrl,opposition --no-progress --run-name eval_opp --overwrite > $R/eval_opp.log 2>&1; el "paper opposition rc=$?"
  cp runs/eval_opp/summary.json $R/opp_summary.json 2>/dev/null
fi
if [ "${OPP:-0}" = 1 ]; then
  for E in 0 1; do
    timeout ${OPP_S:-150} python evaluate.py --preset mfu --init runs/fields/mfu_field.h5 --init-member 1 --spinup-time 0 \
      --cases noctrl,opposition --opposition-every $E --window-baseline ${WOPP:-40} --block-min 5 --no-progress \
      --run-name opp_every$E --overwrite > $R/opp_every$E.log 2>&1; el "opposition every=$E rc=$?"
    cp runs/opp_every$E/summary.json $R/opp_every${E}_summary.json 2>/dev/null
  done
fi
if [ "${MARL:-0}" = 1 ]; then
  timeout ${MARL_S:-180} python pretrain_marl.py --preset mfu --bank runs/fields/mfu_field.h5 --run-name marl_tp \
    --episodes 1 --episode-actuations 30 --baseline-actuations 4 --learning-starts 8 --save-every 1 --eval-every 0 \
    > $R/marl.log 2>&1; el "marl rc=$?"
  cp runs/marl_tp/summary.json $R/marl_summary.json 2>/dev/null
fi
tar czf $OUT/results.tgz -C $R .
for f in base.log bench.log es_timing.log eval_timing.log eval_opp.log marl.log; do [ -f $R/$f ] && { echo "== $f"; grep -v "^[{|]" $R/$f | tail -4; }; done
[ -f $R/base.log ] && grep "^{" $R/base.log | cut -c1-300
[ -f $R/bench.log ] && grep "^|" $R/bench.log
[ -f $R/profile.txt ] && grep -A16 "Name" $R/profile.txt | cut -c1-75,150-230
true
