"""How the drag moves with the box-length wave of the wall actuation over a run: the correlation, over the
actuation intervals, of the drag reduction with the variance of the wave (k_y = 0, k_x = +-1), with the
variance of the rest of the actuation, and with the wave's share; each series smoothed over --smooth intervals
first, the first --skip intervals left out (of the DR where the share is high or low, too). One row per run
folder (evaluate.py's, with actuation/*).

    python benchmarks/actuation_vs_drag.py runs/mfu4_act_m0 runs/mfu3_act_m1 --case es --out es.json
"""
import argparse
import os
import sys

import h5py
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import solver as S  # noqa: E402
from analyze import box_mode  # noqa: E402  (the wave of tab_actuation)


def smooth(x, n):
    return np.convolve(x, np.ones(n) / n, mode="valid") if n > 1 else x


def run_row(folder, case, n_smooth, skip):
    """The three correlations of one run folder, and the DR where the wave's share is above 0.3 and below 0.05."""
    with h5py.File(os.path.join(folder, "stats_noctrl.h5"), "r") as f:
        ref = f["timeseries/dpdx"][()].mean()
    with h5py.File(os.path.join(folder, f"stats_{case}.h5"), "r") as f:
        if "actuation/y_mean" not in f:
            raise ValueError(f"{folder}: stats_{case}.h5 has no actuation/* (evaluate.py keeps it since it exists)")
        dp, ym, var = f["timeseries/dpdx"][()], f["actuation/y_mean"][()], f["actuation/var"][()]
    box = 2.0 * np.abs(box_mode(ym)) ** 2
    # the start-up is left out of every measure: the correlations and the DR conditioned on the share
    dr, box, rest = (1.0 - dp / ref)[skip:], box[skip:], (var - box)[skip:]
    share = box / np.where(var[skip:] > 0, var[skip:], np.nan)
    s = [smooth(x, n_smooth) for x in (dr, box, rest, share)]
    corr = lambda a, b: float(np.corrcoef(a, b)[0, 1])  # noqa: E731
    return dict(folder=folder, case=case, corr_box=corr(s[0], s[1]), corr_rest=corr(s[0], s[2]),
                corr_share=corr(s[0], s[3]), dr_share_above_0p3=float(dr[share > 0.3].mean()) if (share > 0.3).any() else None,
                dr_share_below_0p05=float(dr[share < 0.05].mean()) if (share < 0.05).any() else None,
                n_above=int((share > 0.3).sum()), n_below=int((share < 0.05).sum()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="evaluate.py run folders with stats_noctrl.h5 and stats_CASE.h5")
    ap.add_argument("--case", default="es", help="the controlled case")
    ap.add_argument("--smooth", type=int, default=12, help="moving average over this many intervals")
    ap.add_argument("--skip", type=int, default=20, help="intervals left out at the start (the start-up)")
    ap.add_argument("--out", default="", help="JSON file for the rows (atomic)")
    a = ap.parse_args(argv)
    try:
        rows = [run_row(d, a.case, a.smooth, a.skip) for d in a.folders]
    except (OSError, KeyError, ValueError) as e:
        print(f"actuation_vs_drag.py: error: {e}", file=sys.stderr)
        return 2
    print("| run | corr(DR, box wave variance) | corr(DR, rest of the variance) | corr(DR, box share) |"
          " DR where share > 0.3 | DR where share < 0.05 |")
    print("|---|---|---|---|---|---|")
    fmt = lambda x, n: "–" if x is None else f"{100 * x:.1f} % ({n})"  # noqa: E731
    for r in rows:
        print(f"| {r['folder']} | {r['corr_box']:+.2f} | {r['corr_rest']:+.2f} | {r['corr_share']:+.2f} | "
              f"{fmt(r['dr_share_above_0p3'], r['n_above'])} | {fmt(r['dr_share_below_0p05'], r['n_below'])} |")
    if a.out:
        S.write_json(a.out, dict(case=a.case, smooth=a.smooth, skip=a.skip, rows=rows), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
