#!/usr/bin/env bash
# The whole pipeline at demo scale on a CPU: pretrain -> refine -> evaluate -> analyze, from
# the shipped data/demo_field.h5. It demonstrates the chain of stages and their files; the
# numbers mean nothing physically (coarse grid, minutes of training, windows of a few eddy
# turnovers). Figures and tables: runs/demo_eval/figures/, runs/demo_eval/tables/.
# THREADS sets every stage's --threads (default 1). Measured on the 2-core machine, idle:
# 15.4 min with THREADS=1 (pretrain 1.7, refine 2.2, evaluate 10.5 min), 8.5 min with
# THREADS=2 (1.2, 1.5, 4.9 min).
set -euo pipefail
T=(--threads "${THREADS:-1}")
python pretrain_marl.py --preset demo --episodes 4 --episode-actuations 12 --steps-per-actuation 50 \
  --run-name demo_pretrain "${T[@]}"
python refine_es.py --preset demo --warm-start runs/demo_pretrain/policy.pt --pairs 2 --generations 3 \
  --settle 2 --score 6 --sigma 0.05 --run-name demo_es "${T[@]}"
python evaluate.py --preset demo --init data/demo_field.h5 --gru-marl runs/demo_pretrain/policy.pt \
  --es runs/demo_es/policy_deployed.pt --window-learnt 20 --window-baseline 20 --run-name demo_eval --no-progress "${T[@]}"
python analyze.py runs/demo_eval
