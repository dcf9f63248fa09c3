"""plot_tile_memory.py: how a 4 x 4 tiled field forgets its tiling, from make_paper_field.py's JSON.

r_x and r_y (the correlation of u' at z+ ~ 14 at a shift of one tile in x and y) and tile_share (the
share of the u' variance in the modes that a 4 x 4 tiling has energy in) against time. An untiled
flow keeps some share in those modes (the largest scales of the domain are among them), so the
tiling counts as forgotten from the first time the share falls to the highest value it takes over
the run's second half (its own late level, as measured).

Launch:
    python benchmarks/plot_tile_memory.py runs/fields/paper_field.json --out results/validation/paper_tiling.png
"""
import argparse
import json
import os
import sys

import numpy as np


def forgotten_at(t, share):
    """(time, level): the first time tile_share is at most level, its maximum over the second half."""
    share = np.asarray(share)
    level = float(share[len(share) // 2:].max())
    return float(t[np.nonzero(share <= level)[0][0]]), level


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("summary", help="the JSON make_paper_field.py writes beside the field (its 'memory' rows)")
    ap.add_argument("--out", required=True, help="the PNG written")
    a = ap.parse_args(argv)
    if not os.path.isfile(a.summary):
        print(f"error: {a.summary}: not found", file=sys.stderr)
        return 2
    s = json.load(open(a.summary))
    rows = s["memory"]
    t = np.array([r["t"] for r in rows])
    ty, tx = s["tile"]
    share = [r["tile_share"] for r in rows]
    t_f, level = forgotten_at(t, share)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.plot(t, share, "k-o", ms=3, label="tile share of u' variance")
    for k, style in (("r_x", "C0--"), ("r_y", "C1--")):
        if k in rows[0]:
            ax.plot(t, [r[k] for r in rows], style, label=f"{k}: corr. of u' at one tile's shift")
    ax.axhline(level, color="0.5", lw=0.8, ls=":", label=f"late level of the share ({level:.3f})")
    ax.axvline(t_f, color="C3", lw=0.8, label=f"share at the late level from t = {t_f:g}")
    ax.set_xlabel("t (H/U_b) after the tiling")
    ax.set_ylabel("memory of the tiling")
    ax.set_title(f"{s['preset']} domain tiled {ty} x {tx} from {os.path.basename(s['tiled_from'])}, "
                 f"{s['dtype']}, {s['device']}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out, dpi=120)
    print(json.dumps(dict(forgotten_at=t_f, late_level=level, end=float(t[-1]), late_mean=s.get("late_mean"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
