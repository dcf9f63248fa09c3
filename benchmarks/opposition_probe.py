"""Why does opposition control diverge on the paper domain? A diagnostic run (GPU).

    python benchmarks/opposition_probe.py --field runs/fields/paper_field.h5 --time 60 --out runs/opp_probe

Runs one batch from the same field: noctrl, opposition held over each 50-step actuation (as
evaluate.py does) and opposition re-sensed every step, in float32, plus held opposition in
float64 as a separate flow; logs per actuation each member's CFL, max and rms of w_w, the
share of w_w's variance at high wavenumbers (|kx| > Nx/4 or |ky| > Ny/4), where the largest
|u|/dx + |v|/dy + |w|/dz sits (z index and dominant term), and dp/dx. Writes log.jsonl.
"""
import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import policy as P  # noqa: E402
import solver as S  # noqa: E402


def where_max(flow, b):
    c = flow.c
    terms = [flow.u[b].abs() * c.dxi, flow.v[b].abs() * c.dyi, flow.w[b].abs() * c.dzci]
    tot = terms[0] + terms[1] + terms[2]
    i = int(tot.argmax())
    k = i // (flow.cfg.ny * flow.cfg.nx)
    parts = [float(t.flatten()[i]) * flow.cfg.dt for t in terms]
    return k, parts


def hi_k_share(ww):
    f = torch.fft.fft2(ww.double())
    e = f.abs() ** 2
    ny, nx = ww.shape[-2:]
    ky = torch.fft.fftfreq(ny, 1 / ny, device=ww.device).abs().view(-1, 1)
    kx = torch.fft.fftfreq(nx, 1 / nx, device=ww.device).abs().view(1, -1)
    hi = (kx > nx / 4) | (ky > ny / 4)
    tot = e.sum((-2, -1))
    return (e * hi).sum((-2, -1)) / tot.clamp_min(1e-300)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--field", default="runs/fields/paper_field.h5", help="initial field (member 0)")
    ap.add_argument("--preset", default="paper", help="solver preset of the field")
    ap.add_argument("--time", type=float, default=60.0, help="time units to run")
    ap.add_argument("--out", default="runs/opp_probe", help="output folder")
    ap.add_argument("--fp64", type=int, default=1, help="also run held opposition in float64")
    ap.add_argument("--device", default="cuda", help="cuda or cpu (a smoke test)")
    ap.add_argument("--gr", type=float, default=None, help="override the preset's grid stretching "
                    "(the field is regridded in z)")
    ap.add_argument("--det-index", type=int, default=None, help="override the detection index")
    ap.add_argument("--member", type=int, default=0, help="member of the field file")
    ap.add_argument("--members", default="noctrl,held,every1", help="float32 members")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    f = S.load_field(a.field)
    fields = {k: f[k][a.member] for k in ("u", "v", "w", "p")}
    over = {k: v for k, v in (("gr", a.gr), ("det_index", a.det_index)) if v is not None}
    cfg = S.Config.preset(a.preset, compile=True, **over)
    src = S.Config(**{k: v for k, v in f["config"].items() if k in S.Config.__dataclass_fields__})
    if src.gr != cfg.gr or src.nz != cfg.nz:
        fields = S.regrid_z(fields, S.Grid(src), S.Grid(cfg))
    print(f"grid gr={cfg.gr} det_index={cfg.det_index}, dz1={S.Grid(cfg).zf[1]:.5f}", flush=True)
    nact = int(round(a.time / (50 * cfg.dt)))
    runs = [("f32", torch.float32, a.members.split(","))]
    if a.fp64:
        runs.append(("f64", torch.float64, ["held"]))
    log = open(os.path.join(a.out, "log.jsonl"), "w")
    for tag, dt, members in runs:
        flow = S.Channel(cfg, batch=len(members), device=a.device, dtype=dt)
        flow.load_state(fields)
        flow.project()
        flow.record = True
        alive = [True] * len(members)
        opposition = P.Opposition()
        t0 = time.time()
        for n in range(nact):
            def sense():
                ww = opposition.act(*flow.detection_plane())[0]
                for b, m in enumerate(members):
                    if m == "noctrl" or not alive[b]:
                        ww[b] = 0
                return ww
            if "every1" in members:
                for s in range(50):
                    ww = sense()
                    held = [b for b, m in enumerate(members) if m == "held"]
                    if s > 0:
                        ww[held] = flow.ww[held]
                    flow.set_wall_velocity(ww, check=False)
                    flow.advance(1)
            else:
                flow.set_wall_velocity(sense(), check=False)
                flow.advance(50)
            lg = flow.pop_log()
            hk = hi_k_share(flow.ww)
            rec = dict(run=tag, n=n, t=round(flow.t, 4))
            for b, m in enumerate(members):
                k, parts = where_max(flow, b)
                rec[m] = dict(cfl=float(lg["cfl"][:, b].max()), dpdx=float(lg["dpdx"][:, b].mean()),
                              ww_max=float(flow.ww[b].abs().max()), ww_rms=float(flow.ww[b].double().pow(2).mean().sqrt()),
                              hi_k=float(hk[b]), kmax=k, parts=[round(x, 4) for x in parts])
                if alive[b] and not (rec[m]["cfl"] < 1.5):
                    alive[b] = False
                    print(f"{tag} {m} diverged at t={flow.t:.2f}", flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if n % 10 == 0 or n == nact - 1:
                print(tag, n, rec["t"], {m: (round(rec[m]["cfl"], 3), round(rec[m]["ww_rms"], 4),
                                             round(rec[m]["ww_max"], 3), round(rec[m]["hi_k"], 3), rec[m]["kmax"])
                                         for m in members}, flush=True)
            if not any(alive[b] for b, m in enumerate(members) if m != "noctrl"):
                break
        print(f"{tag}: {time.time() - t0:.1f} s", flush=True)
        flow = None                                   # free the batch before the next precision
        torch.cuda.empty_cache() if a.device == "cuda" else None


if __name__ == "__main__":
    main()
