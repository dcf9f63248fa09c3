"""The DR a controller scores in its first WINDOW time units (what an ES candidate is ranked by: 70
actuations, 29.75 t.u., after the settling actuations) against the DR of the whole evaluation, per
start, from evaluate.py run folders: one folder per start, each with stats_noctrl.h5 and the case's.

    python benchmarks/window_dr.py runs/eval_es_m0 runs/eval_es_m1 --case es --window 29.75 --out window.json

In each folder the first-window DR is against the non-actuated run over the same times (the same
field and start, as in the ES episode), and the whole-window DR against the non-actuated run's whole
window, as evaluate.py reports it. With more than one start the paired difference is given as mean and
standard error over the starts.

--offsets 10,20 also gives the DR of the same window started that many t.u. later (against the
non-actuated run over the same times): what a search that settled that much longer would have scored.

    python benchmarks/window_dr.py results/paper/eval/parts/es --offsets 5,10,20,40

--blocks 30,150 cuts the whole run at those times (t.u. after its first sample) and gives each piece's DR
against the non-actuated run's whole window, as evaluate.py reads the whole: how the DR moves over the run.
"""
import argparse
import json
import os
import sys

import h5py
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import policy as P  # noqa: E402
import solver as S  # noqa: E402
from pool_members import mean_se  # noqa: E402


def series(path):
    if not os.path.isfile(path):
        raise ValueError(f"{path} not found")
    with h5py.File(path, "r") as f:
        return f["timeseries/t"][:], f["timeseries/dpdx"][:]


def read_runs(folder, case):
    """(t0, dp/dx of noctrl, t, dp/dx of case) of one run folder."""
    return (*series(os.path.join(folder, "stats_noctrl.h5")), *series(os.path.join(folder, f"stats_{case}.h5")))


def window_dr(runs, window, offset=0.0, folder=""):
    """(DR over the window that starts offset t.u. after the first sample, whole-window DR, t0, t1 of that
    window, samples in it) of one folder's read_runs; the window's DR against the non-actuated run over the
    same times."""
    t0, p0, t, p = runs
    eps = 1e-9 * max(1.0, window + offset)              # sample times are sums of float steps
    a, b = t[0] + offset - eps, t[0] + offset + window + eps
    w, w0 = (t > a) & (t <= b), (t0 > a) & (t0 <= b)
    if min(t[-1], t0[-1]) < b - 2 * eps:
        raise ValueError(f"{folder}: the runs are shorter than the window of {window} t.u."
                         + (f" started {offset} t.u. in" if offset else ""))
    if w.sum() != w0.sum() or not np.allclose(t[w], t0[w0]):
        raise ValueError(f"{folder}: the case and noctrl were not sampled at the same times")
    return (float(P.drag_reduction(p[w].mean(), p0[w0].mean())), float(P.drag_reduction(p.mean(), p0.mean())),
            float(t[w][0]), float(t[w][-1]), int(w.sum()))


def block_dr(runs, cuts, folder=""):
    """DR of each piece of the run cut at `cuts` (t.u. after its first sample) against the non-actuated
    run's whole-window mean: {"from-to": DR}."""
    _, p0, t, p = runs
    edges = [0.0, *cuts, float("inf")]
    out = {}
    for a, b in zip(edges[:-1], edges[1:]):
        m = (t >= t[0] + a - 1e-9) & (t < t[0] + b - 1e-9)
        if not m.any():
            raise ValueError(f"{folder}: no samples between {a:g} and {b:g} t.u.")
        out[f"{a:g}-{b:g}" if np.isfinite(b) else f"{a:g}-end"] = float(P.drag_reduction(p[m].mean(), p0.mean()))
    return out


def floats(flag, text):
    """The comma-separated numbers of a flag, each > 0, in increasing order."""
    try:
        x = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if x != sorted(x) or any(not v > 0 for v in x):
        raise ValueError(f"{flag} must be increasing and > 0, got {text}")
    return x


def one_start(folder, case, window, offsets, cuts):
    runs = read_runs(folder, case)
    return dict(folder=folder, **dict(zip(("dr_window", "dr_whole", "t_from", "t_to", "samples"),
                                          window_dr(runs, window, folder=folder))),
                dr_window_from={f"{o:g}": window_dr(runs, window, o, folder)[0] for o in offsets},
                dr_blocks=block_dr(runs, cuts, folder) if cuts else {})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", help="evaluate.py run folders, one per start")
    ap.add_argument("--case", default="es", help="the controlled case (stats_CASE.h5)")
    ap.add_argument("--window", type=float, default=29.75, help="length of the first window in t.u. (ES: 70 x 0.425)")
    ap.add_argument("--out", default="", help="JSON file for the per-start rows and the pooled numbers (atomic)")
    ap.add_argument("--offsets", default="", help="comma-separated t.u.: the same window also started that much "
                                                  "later, each against the non-actuated run over the same times")
    ap.add_argument("--blocks", default="", help="comma-separated t.u.: the whole run cut there, each piece's DR "
                                                 "against the non-actuated run's whole window")
    a = ap.parse_args(argv)
    try:
        cuts, offsets = floats("--blocks", a.blocks), floats("--offsets", a.offsets)
        if not a.window > 0:
            raise ValueError(f"--window must be > 0, got {a.window}")
        rows = [one_start(d, a.case, a.window, offsets, cuts) for d in a.folders]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"window_dr.py: error: {e}")
    pooled = {k: mean_se([r[k] for r in rows]) for k in ("dr_window", "dr_whole")}
    pooled["whole_minus_window"] = mean_se([r["dr_whole"] - r["dr_window"] for r in rows])
    later = {f"dr_window_from_{o:g}": mean_se([r["dr_window_from"][f"{o:g}"] for r in rows]) for o in offsets}
    mean_row = lambda vals: "| mean ± s.e. | " + " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in vals) + " |"  # noqa: E731
    print(f"| start | DR, first {a.window:g} t.u. | DR, whole window | difference |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['folder']} | {r['dr_window']:.3f} | {r['dr_whole']:.3f} | {r['dr_whole'] - r['dr_window']:+.3f} |")
    if len(rows) > 1:
        print(mean_row(pooled.values()))
    if offsets:
        print("\n| start | " + " | ".join(f"DR, {a.window:g} t.u. from +{o:g}" for o in offsets) + " |\n|---|"
              + "---|" * len(offsets))
        for r in rows:
            print(f"| {r['folder']} | " + " | ".join(f"{v:.3f}" for v in r["dr_window_from"].values()) + " |")
        if len(rows) > 1:
            print(mean_row(later.values()))
    if cuts:
        keys = list(rows[0]["dr_blocks"])
        print("\n| start | " + " | ".join(f"DR over {k} t.u." for k in keys) + " |\n|---|" + "---|" * len(keys))
        for r in rows:
            print(f"| {r['folder']} | " + " | ".join(f"{r['dr_blocks'][k]:.3f}" for k in keys) + " |")
    pooled.update(later)
    if a.out:
        S.write_json(a.out, dict(what=f"DR of {a.case} over its first {a.window} t.u. against its whole window "
                                      "(benchmarks/window_dr.py)", case=a.case, window=a.window, starts=rows,
                                 pooled={k: dict(mean=m, se=s) for k, (m, s) in pooled.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
