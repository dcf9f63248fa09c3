#!/usr/bin/env bash
# The whole pipeline at demo scale on a CPU (about 10 minutes on 2 cores): pretrain ->
# refine -> evaluate -> analyze, from the shipped data/demo_field.h5. It demonstrates the
# chain of stages and their files; the numbers mean nothing physically (coarse grid,
# minutes of training, windows of a few eddy turnovers).
set -euo pipefail
python pretrain_marl.py --preset demo --episodes 4 --episode-actuations 12 --steps-per-actuation 50 \
  --run-name demo_pretrain
python refine_es.py --preset demo --warm-start runs/demo_pretrain/policy.pt --pairs 2 --generations 3 \
  --settle 2 --score 6 --sigma 0.05 --run-name demo_es
python evaluate.py --preset demo --init data/demo_field.h5 --gru-marl runs/demo_pretrain/policy.pt \
  --es runs/demo_es/policy_deployed.pt --window-learnt 20 --window-baseline 20 --run-name demo_eval --no-progress
python analyze.py runs/demo_eval
