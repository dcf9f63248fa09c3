#!/usr/bin/env bash
# Uncontrolled-channel validation and the fields every later stage starts from (VALIDATION.md).
#   mfu:   continued from runs/fields/mfu_field.h5 if present (else the laminar trip), statistics
#   paper: the mfu field tiled 4 x 4 (+2% noise), 50 t.u. to decorrelate, then statistics
#   demo:  spin-up from the laminar trip; its final field is the CPU demo's initial state
# Outputs under ${OUT:-runs/validate} (a previous validation there is replaced); fields copied to runs/fields/.
set -euo pipefail
O=${OUT:-runs/validate}
MFU_T=${MFU_T:-250}; PAPER_T=${PAPER_T:-250}; DEMO_T=${DEMO_T:-300}
mkdir -p runs/fields
MFU_INIT=""; [ -f runs/fields/mfu_field.h5 ] && MFU_INIT="--init runs/fields/mfu_field.h5"
python solver.py --preset mfu $MFU_INIT --time "$MFU_T" --stats-from 50 --batch 2 --runs-dir "$O" --run-name mfu \
  --save-every 125 --overwrite
cp "$O/mfu/field.h5" runs/fields/mfu_field.h5
python solver.py --preset paper --init runs/fields/mfu_field.h5 --tile 4 4 --time "$PAPER_T" --stats-from 50 \
  --runs-dir "$O" --run-name paper --save-every 1000 --overwrite
cp "$O/paper/field.h5" runs/fields/paper_field.h5
python solver.py --preset demo --time "$DEMO_T" --stats-from 150 --runs-dir "$O" --run-name demo --save-every 150 --overwrite
cp "$O/demo/field.h5" runs/fields/demo_field.h5
