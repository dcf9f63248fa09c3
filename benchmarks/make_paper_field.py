"""make_paper_field.py: the paper-domain initial field, made from the shipped mfu bank.

Member 0 of data/mfu_bank.h5 (64 x 64 x 100, Lx+ ~ 481, Ly+ ~ 144) tiled 4 x 4 onto the paper
domain (256 x 256 x 100), seeded 2 % noise on u, v, w, projected, then spun up uncontrolled. A tiled
field is exactly periodic over one mfu tile; the run measures how long the flow takes to forget
that, from u' at the detection plane (z+ ~ 14):
  r_x, r_y   the two-point correlation of u' at a shift of one tile in x (Lx/4) and in y (Ly/4),
             averaged over the flow; 1 for the tiled field, the turbulence's own value once forgotten
  tile_share the share of the u' variance in Fourier modes whose kx and ky are both multiples of 4
             (the only modes a 4 x 4 tiling has energy in): 1 for the tiled field
every --every time units, written to runs/fields/paper_field.jsonl. The field after --time is
runs/fields/paper_field.h5 (solver.py's format); its content checksum (sha256 of u, v, w, p of
member 0, solver.field_sha256, which refine_es.py records) goes to runs/fields/paper_field.json. The spin-up's second half
(--stats-from) also gives the uncontrolled statistics, runs/fields/paper_stats/ (solver.py's profiles.npz
and summary.json), which benchmarks/compare_mkm.py compares with Moser-Kim-Mansour.

Launch (GPU; 300 time units in 145-163 s on one H100, two spin-ups, 4.1-4.6 ms a step with the statistics and monitoring):
    python benchmarks/make_paper_field.py                         # runs/fields/paper_field.h5 (+ .json, .jsonl)
    python benchmarks/make_paper_field.py --time 300 --every 5 --seed 0
    python benchmarks/make_paper_field.py --compile-cache runs/compile_cache.bin   # kernels read, not built, on a
        # fresh machine (the device scripts leave it off: a field made with other autotuned kernels may differ
        # bit for bit, and the refinement compares candidates only within one field)
    python benchmarks/make_paper_field.py --device cpu --compile --threads 2 --time 100   # CPU, ~0.5 s a step
    python benchmarks/make_paper_field.py --preset demo --bank data/demo_field.h5 --tile 1 1 --time 2   # CPU check
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import solver as S  # noqa: E402

num = S.number


@dataclass
class Args:
    preset: str = S.option("paper", "target grid preset", choices=tuple(S.PRESETS))
    bank: str = S.option("data/mfu_bank.h5", "the field to tile (member 0 is used)")
    tile: tuple = S.option((4, 4), "tile the field TY TX times in y and x", nargs=2, type=num(int, lo=1),
                           metavar=("TY", "TX"))
    time: float = S.option(300.0, "time units of uncontrolled spin-up after the tiling",
                           type=num(float, lo=0, above=True))
    every: float = S.option(5.0, "time units between two measurements of the tiling's memory",
                            type=num(float, lo=0, above=True))
    stats_from: float = S.option(-1.0, "time from which the uncontrolled statistics (profiles.npz and summary.json "
                                 "in STATS, for benchmarks/compare_mkm.py) are accumulated; -1 = half-way",
                                 type=num(float, lo=-1))
    stats: str = S.option("runs/fields/paper_stats", "folder of the statistics")
    seed: int = S.option(0, "seed of the noise added to the tiled field")
    out: str = S.option("runs/fields/paper_field.h5", "the field written (and .json, .jsonl beside it)")
    device: str = S.option("auto", "cuda, cuda:N, cpu or auto", type=S.device_name)
    dtype: str = S.option("float32", "float32 or float64", choices=("float32", "float64"))
    threads: int = S.option(1, S.THREADS_HELP, type=num(int, lo=0))
    compile: bool = S.option(False, "torch.compile the stencils on the CPU as well (always on with CUDA)")
    compile_cache: str = S.option("", S.COMPILE_CACHE_HELP)


def tile_memory(u: torch.Tensor, ty: int, tx: int) -> dict:
    """r_x, r_y (correlation of u' at one tile's shift) and tile_share, from u' (B, Ny, Nx)."""
    u = u.double()
    ny, nx = u.shape[-2:]
    s = torch.fft.rfft2(u).abs().pow(2)                  # (B, Ny, Nx/2+1)
    r = torch.fft.irfft2(s, s=(ny, nx)).mean(0)          # two-point correlation (Wiener-Khinchin)
    r = r / r[0, 0]
    wx = torch.full((nx // 2 + 1,), 2.0, dtype=s.dtype, device=s.device)
    wx[0] = 1.0
    wx[-1] = 1.0                                         # rfft: interior kx stand for +-kx
    e = s * wx
    ky = torch.arange(ny, device=e.device)[:, None]
    kx = torch.arange(nx // 2 + 1, device=e.device)[None, :]
    tiled = ((ky % ty == 0) & (kx % tx == 0)).to(s.dtype)
    out = dict(tile_share=float((e * tiled).sum() / e.sum()))
    if tx > 1:
        out["r_x"] = float(r[0, nx // tx])
    if ty > 1:
        out["r_y"] = float(r[ny // ty, 0])
    return out


def main(argv=None) -> int:
    a, _ = S.parse_config(Args, argv, __doc__)
    return S.report_errors(lambda: run(a), S.SolverError)


def run(a: Args) -> int:
    from tqdm import tqdm
    S.set_threads(a.threads)
    device = S.pick_device(a.device)
    dtype = {"float32": torch.float32, "float64": torch.float64}[a.dtype]
    if not os.path.isfile(a.bank):
        raise S.SolverError(f"bank not found: {a.bank}")
    cfg = S.Config.preset(a.preset)
    if a.compile:
        cfg = dataclasses.replace(cfg, compile=True)
    ra = S.RunArgs(preset=a.preset, init=a.bank, tile=tuple(a.tile), batch=1, seed=a.seed, dtype=a.dtype,
                   compile=a.compile)
    t0 = time.time()
    S.load_compile_cache(a.compile_cache)                # a fresh machine: kernels read, not built
    flow = S.initial_flow(ra, cfg, device, dtype)        # tiled, noise, projected, U_b held
    ty, tx = a.tile
    n = max(1, round(a.every / cfg.dt))
    chunks = max(1, round(a.time / (n * cfg.dt)))
    rows = []
    zero = lambda: torch.zeros(flow.B, dtype=torch.float64, device=flow.device)
    dp = dict(all=zero(), win=zero(), n_all=0, n_win=0)   # dp/dx sums over all steps and the statistics window

    def measure():
        u, _ = flow.detection_plane()
        log = flow.pop_log()["dpdx"]                     # (steps, B)
        row = dict(t=round(flow.t, 6), **tile_memory(u, ty, tx))
        if log.numel():
            row["dpdx"] = float(log.mean())
            dp["all"] += log.sum(0)
            dp["n_all"] += log.shape[0]
            if flow.stats.on:
                dp["win"] += log.sum(0)
                dp["n_win"] += log.shape[0]
        rows.append(row)
        return row

    measure()
    stats_step = chunks // 2 if a.stats_from < 0 else int(round(a.stats_from / (n * cfg.dt)))
    bar = tqdm(range(chunks), desc="spin-up", unit="chunk")
    for c in bar:
        if c == stats_step:
            flow.stats.start(every=10)
        flow.advance(n)
        if not bool(flow.healthy.all()):
            raise S.SolverError(f"the tiled flow blew up at t = {float(flow.bad_time.min()):.3f}")
        row = measure()
        bar.set_postfix({k: f"{v:.3f}" for k, v in row.items() if k != "t"})
    if device.type == "cuda":
        torch.cuda.synchronize()
    wall = time.time() - t0
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    S.save_field(a.out, flow, extra=dict(made_by=" ".join(["benchmarks/make_paper_field.py"] + sys.argv[1:]),
                                         tiled_from=S.project_path(a.bank), tile=json.dumps(list(a.tile)),
                                         noise_seed=a.seed))
    # the checksum of what save_field wrote (the same arrays), without reading the file back
    sha = S.field_sha256({k: v.detach().cpu().numpy() for k, v in flow.state().items()})
    if flow.stats.n:                                     # solver.py's profiles.npz and summary.json, for compare_mkm.py
        os.makedirs(a.stats, exist_ok=True)
        S.write_outputs(ra, cfg, flow, a.stats, wall, 0, dp["win"], dp["n_win"], dp["all"], dp["n_all"])
    stem = os.path.splitext(a.out)[0]
    S.write_text(stem + ".jsonl", "".join(json.dumps(S.strict_json(r), allow_nan=False) + "\n" for r in rows))
    late = rows[len(rows) // 2:]
    summary = dict(field=S.project_path(a.out), sha256=sha, preset=a.preset, tiled_from=S.project_path(a.bank),
                   tile=list(a.tile), noise_seed=a.seed, time=flow.t, steps=flow.nstep, dtype=a.dtype,
                   device=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                   wall_s=round(wall, 1), commit=S.git_commit(),
                   late_mean={k: float(np.mean([r[k] for r in late])) for k in late[0] if k != "t"},
                   memory=rows)
    S.write_json(stem + ".json", summary)
    S.save_compile_cache(a.compile_cache)
    print(json.dumps({k: v for k, v in summary.items() if k != "memory"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
