"""The DR a controller scores in its first WINDOW time units (what an ES candidate is ranked by: 70
actuations, 29.75 t.u., after the settling actuations) against the DR of the whole evaluation, per
start, from evaluate.py run folders: one folder per start, each with stats_noctrl.h5 and the case's.

    python benchmarks/window_dr.py runs/eval_es_m0 runs/eval_es_m1 --case es --window 29.75 --out window.json

In each folder the first-window DR is against the non-actuated run over the same times (the same
field and start, as in the ES episode), and the whole-window DR against the non-actuated run's whole
window, as evaluate.py reports it. With more than one start the paired difference is given as mean and
standard error over the starts.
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


def window_dr(folder, case, window):
    """(first-window DR, whole-window DR, t0, t1 of the first window, samples in it) of one run folder."""
    t0, p0 = series(os.path.join(folder, "stats_noctrl.h5"))
    t, p = series(os.path.join(folder, f"stats_{case}.h5"))
    eps = 1e-9 * max(1.0, window)                       # sample times are sums of float steps
    w, w0 = t <= t[0] + window + eps, t0 <= t[0] + window + eps
    if min(t[-1], t0[-1]) < t[0] + window - eps:
        raise ValueError(f"{folder}: the runs are shorter than the window of {window} t.u.")
    if w.sum() != w0.sum() or not np.allclose(t[w], t0[w0]):
        raise ValueError(f"{folder}: {case} and noctrl were not sampled at the same times")
    return (float(P.drag_reduction(p[w].mean(), p0[w0].mean())), float(P.drag_reduction(p.mean(), p0.mean())),
            float(t[w][0]), float(t[w][-1]), int(w.sum()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", help="evaluate.py run folders, one per start")
    ap.add_argument("--case", default="es", help="the controlled case (stats_CASE.h5)")
    ap.add_argument("--window", type=float, default=29.75, help="length of the first window in t.u. (ES: 70 x 0.425)")
    ap.add_argument("--out", default="", help="JSON file for the per-start rows and the pooled numbers (atomic)")
    a = ap.parse_args(argv)
    try:
        if not a.window > 0:
            raise ValueError(f"--window must be > 0, got {a.window}")
        rows = [dict(folder=d, **dict(zip(("dr_window", "dr_whole", "t_from", "t_to", "samples"),
                                          window_dr(d, a.case, a.window)))) for d in a.folders]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"window_dr.py: error: {e}")
    print(f"| start | DR, first {a.window:g} t.u. | DR, whole window | difference |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['folder']} | {r['dr_window']:.3f} | {r['dr_whole']:.3f} | {r['dr_whole'] - r['dr_window']:+.3f} |")
    pooled = {k: mean_se([r[k] for r in rows]) for k in ("dr_window", "dr_whole")}
    pooled["whole_minus_window"] = mean_se([r["dr_whole"] - r["dr_window"] for r in rows])
    if len(rows) > 1:
        print("| mean ± s.e. | " + " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in pooled.values()) + " |")
    if a.out:
        S.write_json(a.out, dict(what=f"DR of {a.case} over its first {a.window} t.u. against its whole window "
                                      "(benchmarks/window_dr.py)", case=a.case, window=a.window, starts=rows,
                                 pooled={k: dict(mean=m, se=s) for k, (m, s) in pooled.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
