#!/usr/bin/env bash
# The shipped mfu bank data/mfu_bank.h5: 8 independent flows spun up for 200 time units from the
# laminar trip (seed 0) on the 64 x 64 x 100 minimal flow unit; the members that stay turbulent are
# kept as int16-packed u, v, w (solver.pack_compact, exact to 1.25e-4).
#   bash benchmarks/make_mfu_bank.sh        # ~1.5-2 min on one H100; OUT=DIR also copies the bank there
#   SOLVER_EXTRA="--device cpu --compile --threads 2" RESUME=1 bash benchmarks/make_mfu_bank.sh   # CPU
# (the spin-up is resumable: save every 25 t.u.; RESUME=1 continues runs/mfu_bank8)
set -euo pipefail
export PYTHONUNBUFFERED=1
T=${TIME:-200}
CMD="python solver.py --preset mfu --batch 8 --time $T --save-every 25 --seed 0 ${SOLVER_EXTRA:-}"
if [ -n "${RESUME:-}" ] && [ -f runs/mfu_bank8/field.h5 ]; then GO="--resume"; else GO="--overwrite"; fi
$CMD --run-name mfu_bank8 $GO 2>&1 | tr '\r' '\n' | grep -v -E "it/s|s/it|step/s" | tail -8
MADE_BY="$CMD" python - <<'PY'
import json, os, torch, solver as S, pretrain_marl as pm
f = S.load_field("runs/mfu_bank8/field.h5")
s = json.load(open("runs/mfu_bank8/summary.json"))
# a minimal flow unit can relaminarise (Re_tau -> ~105 here): only the members that stayed turbulent
# over the second half (Re_tau > 150) go into the bank
keep = [i for i, r in enumerate(s["re_tau"]) if r > 150]
print(f"members kept (turbulent over the second half): {keep}; dropped: "
      f"{[i for i in range(len(s['re_tau'])) if i not in keep]}")
pm.save_bank("data/mfu_bank.h5", {k: torch.as_tensor(f[k])[keep] for k in "uvw"}, S.Config.preset("mfu"),
             dict(time=f["time"], seed=0, members_of_the_run=keep, made_by=os.environ["MADE_BY"]))
print("bank data/mfu_bank.h5 written; Re_tau of the members over the second half:", s.get("re_tau"))
print(json.dumps({k: s[k] for k in ("sim_time", "ms_per_step", "re_tau", "u_tau", "dpdx_mean", "device_name")
                  if k in s}))
PY
ls -l data/mfu_bank.h5
# the bank run's second half (8 flows x TIME/2 t.u.) is also an mfu validation against MKM: PNG, JSON, CSV
mkdir -p runs/mfu_bank8/valid && python benchmarks/compare_mkm.py runs/mfu_bank8 --out runs/mfu_bank8/valid/mfu_bank \
  && cp runs/mfu_bank8/summary.json runs/mfu_bank8/valid/mfu_bank_summary.json || echo "MKM comparison failed"
if [ -n "${OUT:-}" ]; then   # files over 16 MiB do not come back from a lent machine: halves then
  tar czf "$OUT/mfu_bank_valid.tgz" -C runs/mfu_bank8/valid . 2>/dev/null
  if [ "$(stat -c %s data/mfu_bank.h5)" -le 16777216 ]; then cp data/mfu_bank.h5 "$OUT/"
  else split -n 2 -d data/mfu_bank.h5 "$OUT/mfu_bank.h5.part"; echo "bank split: cat mfu_bank.h5.part0* > data/mfu_bank.h5"; fi
fi
