#!/usr/bin/env bash
# An older solver + bench as runs/base (ignored; carry it), so a device call times the old
# code beside the new on the same machine (device_measure.sh's BASE stage):
#   bash benchmarks/make_base.sh 20ea29f    # then run(..., carry=["runs/base"])
set -euo pipefail
rm -rf runs/base && mkdir -p runs/base/benchmarks
git show "$1:solver.py" > runs/base/solver.py
git show "$1:benchmarks/solver_bench.py" > runs/base/benchmarks/solver_bench.py
echo "runs/base = solver.py and benchmarks/solver_bench.py of $(git rev-parse --short "$1")" > runs/base/COMMIT
