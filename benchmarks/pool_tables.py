"""analyze.py's per-case tables (tab_quadrant, tab_decomp, ...) pooled over independent starts: the mean
over the starts of each number with its standard error (spread / sqrt(n)), as markdown and JSON.

    for m in 0 1 2 3 4 5 6; do python analyze.py runs/eval_m$m --formats png; done
    python benchmarks/pool_tables.py runs/eval_m*/tables --tables tab_quadrant,tab_decomp --out pooled_tables.json

Every folder must hold each table with the same cases and columns; a case missing from one start is
an error rather than a mean over fewer starts.
"""
import argparse
import csv
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import solver as S  # noqa: E402
from pool_members import mean_se  # noqa: E402


def pool_table(folders, name):
    """{case: {column: (mean, s.e.)}} of one table over the folders (tables/ of analyze.py runs)."""
    per, cols = {}, None
    for d in folders:
        path = os.path.join(d, f"{name}.csv")
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise ValueError(f"{path}: no rows")
        c = [k for k in rows[0] if k != "case"]
        if cols is not None and c != cols:
            raise ValueError(f"{path}: columns {c}, expected {cols}")
        cols = c
        cases = {r["case"]: [float(r[k]) for k in cols] for r in rows}
        if per and set(cases) != set(per):
            raise ValueError(f"{path}: cases {sorted(cases)}, the first folder has {sorted(per)}")
        for k, v in cases.items():
            per.setdefault(k, []).append(v)
    return cols, {case: {col: mean_se([v[j] for v in vals]) for j, col in enumerate(cols)}
                  for case, vals in per.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", help="analyze.py tables/ folders, one per start")
    ap.add_argument("--tables", default="tab_quadrant,tab_decomp", help="comma-separated table names")
    ap.add_argument("--out", default="", help="JSON file for the pooled tables (written atomically)")
    a = ap.parse_args()
    doc = dict(what="analyze.py tables pooled over independent starts (benchmarks/pool_tables.py): mean, s.e.",
               sources=a.folders, tables={})
    try:
        for name in a.tables.split(","):
            cols, pooled = pool_table(a.folders, name)
            print(f"\n**{name}**, mean ± s.e. over {len(a.folders)} starts\n")
            print("| case | " + " | ".join(cols) + " |")
            print("|---|" + "---|" * len(cols))
            for case, v in pooled.items():
                print(f"| {case} | " + " | ".join(f"{m:+.3f} ± {s:.3f}" for m, s in v.values()) + " |")
            doc["tables"][name] = {case: {c: dict(mean=m, se=s) for c, (m, s) in v.items()} for case, v in pooled.items()}
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"pool_tables.py: error: {e}")
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        S.write_json(a.out, doc, indent=1)


if __name__ == "__main__":
    main()
