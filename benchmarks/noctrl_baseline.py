"""The uncontrolled mfu from each bank member over one training episode (350 actuations of 50
steps, 148.75 t.u.): the zero line of pretrain_marl's train-DR curve. The run's dp/dx0 comes from
a short run (17 t.u.) of the same starts; this gives what a controller that does nothing would
score in the train DR of an episode, and the long-time uncontrolled dp/dx of the bank's flows.

    python benchmarks/noctrl_baseline.py --device cpu --threads 2 --dpdx0 -0.0037437128131853994 \
        --out results/pretrain/mfu_marl/noctrl_baseline.json
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import pretrain_marl as pm  # noqa: E402
import solver as S  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="auto", help="cuda, cpu or auto")
    ap.add_argument("--threads", type=int, default=1, help="CPU torch threads")
    ap.add_argument("--dpdx0", type=float, required=True, help="the training run's dp/dx0 (negative)")
    ap.add_argument("--actuations", type=int, default=350, help="actuation intervals (one episode: 350)")
    ap.add_argument("--out", required=True, help="JSON file for the result")
    a = ap.parse_args()
    if not a.dpdx0 < 0:
        sys.exit("noctrl_baseline.py: error: --dpdx0 must be negative")
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if a.device == "auto" else a.device)
    S.set_threads(a.threads)
    args = pm.Args(preset="mfu", device=str(device), threads=a.threads,
                   solver="" if device.type == "cuda" else "compile=true")
    cfg = pm.resolve(args, device)
    bank = pm.load_bank(pm.bank_path(args, cfg), cfg, device, torch.float32)
    B0 = bank["u"].shape[0]
    flow = S.Channel(cfg, batch=B0, device=device, dtype=torch.float32)
    for k in "uvwp":   # every member once, unshifted (a roll is an exact symmetry)
        getattr(flow, k).copy_(bank[k])
    flow.refresh()
    flow.set_wall_velocity(torch.zeros_like(flow.ww))
    flow.pop_log()
    from tqdm import tqdm
    t0, rows = time.perf_counter(), []
    for _ in tqdm(range(a.actuations), desc="noctrl", unit="act"):
        flow.advance(args.steps_per_actuation)
        rows.append(flow.pop_log()["dpdx"].double().mean(0).cpu().numpy())   # (B0,) interval means
    dp = np.stack(rows)                                                       # (actuations, B0)
    if not np.isfinite(dp).all():
        sys.exit("noctrl_baseline.py: error: the uncontrolled flows blew up")
    dr = 1 - dp / a.dpdx0
    ep = dr.mean(0)                                                           # each member's episode DR
    out = dict(
        what="uncontrolled mfu from each bank member, one episode; train DR = 1 - dpdx / dpdx0",
        device=str(device), bank_sha256=S.file_sha256(pm.bank_path(args, cfg)), members=B0,
        actuations=a.actuations, time_units=a.actuations * args.steps_per_actuation * cfg.dt,
        dpdx0=a.dpdx0, dpdx_mean=float(dp.mean()), dpdx_member_means=dp.mean(0).tolist(),
        episode_dr_members=ep.tolist(), episode_dr_mean=float(ep.mean()),
        episode_dr_se=float(ep.std(ddof=1) / np.sqrt(B0)),
        first_17tu_dpdx=float(dp[:40].mean()), dpdx_per_actuation=dp.mean(1).tolist(),
        wall_s=time.perf_counter() - t0)
    S.write_json(a.out, out, indent=1)
    print(f"{B0} members x {out['time_units']:.2f} t.u.: dpdx {out['dpdx_mean']:.6f}; "
          f"episode train DR of no control {100 * out['episode_dr_mean']:.1f} % +- {100 * out['episode_dr_se']:.1f} % "
          f"(first 17 t.u.: dpdx {out['first_17tu_dpdx']:.6f})")


if __name__ == "__main__":
    main()
