# Sourced by the device scripts (device_transfer.sh, device_es_paper.sh, device_eval_full.sh):
#   make_field FIELD LOG
# makes the paper-domain initial field once per machine with benchmarks/make_paper_field.py (the shipped
# mfu bank tiled 4 x 4, seed 0, 300 t.u. uncontrolled; statistically the same on every machine, not
# bitwise), so that every stage run on one machine starts from the same field.
# FIELD_ARGS replaces "--time 300" (a CPU check: "--preset demo --bank data/demo_field.h5 --tile 1 1
# --time 2 --device cpu"); FIELD_LIMIT caps it in seconds; FIELD_SEED (0) seeds the noise (another start).
make_field() {
  local field=$1 log=$2 t0 rc
  [ -f "$field" ] && return 0
  t0=$(date +%s); mkdir -p "$(dirname "$field")"
  timeout "${FIELD_LIMIT:-300}" python benchmarks/make_paper_field.py ${FIELD_ARGS:---time 300} --seed "${FIELD_SEED:-0}" \
    --out "$field" --stats "$(dirname "$field")/paper_stats" > "$log" 2>&1; rc=$?
  echo "field rc=$rc after $(( $(date +%s) - t0 )) s"; tr '\r' '\n' < "$log" | tail -2
  [ -f "$field" ] || { echo "error: no $field" >&2; return 2; }
}
