"""Does a learnt controller's actuation change sign every interval by itself, or through the flow? Feed it
the same sensed plane (u', w') again and again, with its recurrent state and previous action carried as in a
run, and measure how its actions move from one call to the next. A frozen flow that gives a lag-1
correlation near +1 while the closed loop gives one near -1 puts the flip in the flow's answer to the wall.

    python benchmarks/frozen_flow_actions.py runs/mfu4_act_m0/stats_gru_marl.h5 policies/gru_marl_mfu.pt
    python benchmarks/frozen_flow_actions.py STATS POLICY --snapshot 2 --calls 64 --out frozen.json

STATS is an evaluate.py stats file whose snapshots/u, snapshots/w are the planes the controller sensed.
"""
import argparse
import os
import sys

import h5py
import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import policy as P  # noqa: E402
import solver as S  # noqa: E402
from analyze import lag1  # noqa: E402  (the lag-1 correlation of tab_actuation)


def frozen_run(net, u, w, calls, reset_every):
    """The controller's raw decisions and the y-average of its wall field over `calls` calls on one plane."""
    ctl = P.GRUController(net, batch=1, grid=tuple(u.shape[-2:]), reset_every=reset_every)
    a_s, ym = [], []
    for _ in range(calls):
        ww, a = ctl.act(u[None], w[None])
        a_s.append(a[0].numpy())
        ym.append(ww[0].mean(0).numpy())
    return np.array(a_s), np.array(ym)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stats", help="evaluate.py stats_<case>.h5 with snapshots/u and snapshots/w")
    ap.add_argument("policy", help="the controller's policy file")
    ap.add_argument("--snapshot", type=int, default=-1, help="which snapshot's plane to freeze (-1: every one)")
    ap.add_argument("--calls", type=int, default=32, help="calls on the frozen plane")
    ap.add_argument("--reset-every", type=int, default=16, help="zero the GRU state every this many calls, as evaluate.py")
    ap.add_argument("--out", default="", help="JSON file for the results (atomic)")
    args = ap.parse_args(argv)
    try:
        with h5py.File(args.stats, "r") as f:
            u_all, w_all = f["snapshots/u"][()], f["snapshots/w"][()]
        net = P.load_policy(args.policy)[0].float()
    except (OSError, KeyError, ValueError) as e:
        print(f"frozen_flow_actions.py: error: {e}", file=sys.stderr)
        return 2
    if args.calls < 3:
        print("frozen_flow_actions.py: error: --calls must be at least 3", file=sys.stderr)
        return 2
    picks = range(len(u_all)) if args.snapshot < 0 else [args.snapshot]
    rows = []
    with torch.no_grad():
        for k in picks:
            if not 0 <= k < len(u_all):
                print(f"frozen_flow_actions.py: error: no snapshot {k} ({len(u_all)} in the file)", file=sys.stderr)
                return 2
            u, w = (torch.tensor(x[k], dtype=torch.float32) for x in (u_all, w_all))
            a, ym = frozen_run(net, u, w, args.calls, args.reset_every)
            rows.append(dict(snapshot=k, lag1_actions=lag1(a), lag1_y_mean=lag1(ym)))
            print(f"snapshot {k}: lag-1 correlation of the raw decisions {rows[-1]['lag1_actions']:+.3f}, "
                  f"of the wall field's y-average {rows[-1]['lag1_y_mean']:+.3f} over {args.calls} calls")
    if args.out:
        out = dict(stats=args.stats, policy=args.policy, calls=args.calls, reset_every=args.reset_every, rows=rows)
        S.write_json(args.out, out, indent=1)   # atomic
    return 0


if __name__ == "__main__":
    sys.exit(main())
