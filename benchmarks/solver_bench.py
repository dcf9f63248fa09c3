"""Solver speed and memory on the GPU: ms/step, ns per grid point per step, peak bytes per
grid point, against the bandwidth floor (measured copy bandwidth x the fewest bytes a
step must move). One call measures every variant and prints a Markdown table.

    python benchmarks/solver_bench.py                      # all presets, dtypes, batches
    python benchmarks/solver_bench.py --quick              # paper and mfu, B=1 only
    python benchmarks/solver_bench.py --isolate --plan paper:float32:1:compile+graph,paper:float32:24:compile+graph
                                                           # each row in its own process
"""
import argparse
import gc
import json
import os
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import solver as S  # noqa: E402


def copy_bandwidth():
    """Device-to-device copy, bytes read + written per second (median of 20)."""
    a = torch.empty(512 * 2 ** 20 // 4, dtype=torch.float32, device="cuda")
    b = torch.empty_like(a)
    ts = []
    for _ in range(25):
        s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        s.record(); b.copy_(a); e.record(); torch.cuda.synchronize()
        ts.append(s.elapsed_time(e) / 1e3)
    ts = sorted(ts[5:])
    return 2 * a.numel() * 4 / ts[len(ts) // 2]


def time_steps(flow, n, t0=None):
    t0 = time.time() if t0 is None else t0
    flow.advance(3)                                    # compile / capture / warm up
    torch.cuda.synchronize()
    flow.warmup_s = time.time() - t0                   # from t0: construction + first projection too
    s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    s.record()
    flow.advance(n)
    e.record()
    torch.cuda.synchronize()
    flow.pop_log()
    return s.elapsed_time(e) / n


VARIANTS = {  # name: (torch.compile, CUDA graph, Poisson z-solve, Crank-Nicolson z-solve)
    "eager": (False, False, "auto", "auto"), "compile": (True, False, "auto", "auto"),
    "compile+graph": (True, True, "auto", "auto"), "graph": (False, True, "auto", "auto"),
    "v5": (True, True, "eig", "dense"),                # session 3's default, the CUDA default again since session 6
    "thomas": (True, True, "thomas", "auto"), "scan": (True, True, "scan", "auto"),
    "band": (True, True, "eig", "band"), "dense": (True, True, "eig", "dense"),
    "cnscan": (True, True, "eig", "scan"), "allscan": (True, True, "scan", "scan"),
    "bigfuse": (True, True, "eig", "auto"), "autotune": (True, True, "eig", "auto"),
    "sweep": (True, True, "eig", "sweep"), "psweep": (True, True, "sweep", "auto"),
    "allsweep": (True, True, "sweep", "sweep"), "sweep+cd": (True, True, "eig", "sweep"),
    "inline": (True, True, "sweep", "sweep"),          # allsweep, intermediates recomputed, not stored
    "psum": (True, True, "eig", "sweep"),              # CN sweep, u*'s plane sums in their own pass
    "allsweep+psum": (True, True, "sweep", "sweep"),
    "inplace": (True, True, "eig", "sweep"),           # CN sweep, RHS written over the previous
    "allsweep+inplace": (True, True, "sweep", "sweep"),
    "dense+inplace": (True, True, "eig", "dense"), "dense+psum": (True, True, "eig", "dense"),
    "sweep2": (True, True, "eig", "sweep"), "allsweep2": (True, True, "sweep", "sweep"),   # two-pass sweeps
    "sweep+mat": (True, True, "eig", "sweep"), "allsweep+mat": (True, True, "sweep", "sweep"),
    "sweep4": (True, True, "eig", "sweep"), "allsweep4": (True, True, "sweep", "sweep"),
    "dense+cnbuf": (True, True, "eig", "dense"),      # the CN GEMMs into buffers of their own (session 6's timed default)
    "dense+bigfuse": (True, True, "eig", "dense"), "dense+inline": (True, True, "eig", "dense"),
    # the band-truncated CN inverse as block-tridiagonal batched GEMMs over overlapping z-windows
    "block": (True, True, "eig", "block"), "block+inplace": (True, True, "eig", "block"),
    # +ws: cuBLAS workspaces of 8 x 16 KiB (CUBLAS_WORKSPACE_CONFIG=:16:8) instead of 32 MiB each
    "sweep+ws": (True, True, "eig", "sweep"), "inplace+ws": (True, True, "eig", "sweep"),
    "dense+inplace+ws": (True, True, "eig", "dense"),
    "sweep+ws+fly": (True, True, "eig", "sweep"),    # + the eig Poisson's 1/eigenvalue on the fly
    "inplace+ws+fly": (True, True, "eig", "sweep"),  # + RHS_IN_PLACE
    "sweep+loop": (True, True, "eig", "sweep"),      # B > 1: the eig Poisson's GEMMs one flow at a time
    "dense+loop": (True, True, "eig", "dense"),      # B > 1: every z-GEMM one flow at a time
    # the batch stepped in slabs of c flows (Config.flow_chunk), one after the other in one graph
    "sweep+c1": (True, True, "eig", "sweep"), "sweep+c2": (True, True, "eig", "sweep"),
    "sweep+c4": (True, True, "eig", "sweep"), "sweep+c8": (True, True, "eig", "sweep"),
    "sweep+ws+c1": (True, True, "eig", "sweep"), "sweep+ws+fly+c1": (True, True, "eig", "sweep"),
    "inplace+ws+fly+c1": (True, True, "eig", "sweep"), "dense+c1": (True, True, "eig", "dense"),
    "dense+c4": (True, True, "eig", "dense"),
    "inplace+fly": (True, True, "eig", "sweep"), "inplace+fly+c1": (True, True, "eig", "sweep"),
    "dense+inplace+fly": (True, True, "eig", "dense"), "dense+inplace+ws+fly": (True, True, "eig", "dense"),
    # +vec: the whole batch at once; s8+vec: session 8's float32 CUDA default (the RHS replaced,
    # the stored inverse). A switch a variant does not name takes the solver's default, auto since
    # session 9: on the paper grid plain 'sweep' (and the '+cN' rows) now run RHS_IN_PLACE and
    # INV_ON_THE_FLY, which session 9's call-1 rows sweep, sweep+c1/c2/c4 ran without
    "s8+vec": (True, True, "eig", "sweep"), "sweep+vec": (True, True, "eig", "sweep"),
    "arena": (True, True, "auto", "auto"), "arena+ws": (True, True, "auto", "auto"),  # the defaults + FIELD_ARENA
    # session 9's defaults: separate field allocations, PyTorch's 32 MiB cuBLAS workspaces (:4096:8 is
    # its Hopper default size); since session 10 the solver sets :16:8 and big flows take FIELD_ARENA
    "s9": (True, True, "auto", "auto"), "dense+vec": (True, True, "eig", "dense"),
}
# flows per slab (Config.flow_chunk) of the '+cN' variants; '+vec' rows take the whole batch, others auto
CHUNKS = {v: int(v.rsplit("+c", 1)[1]) for v in VARIANTS if v.rsplit("+c", 1)[-1].isdigit()}


def flow_chunk(variant, batch):
    return batch if variant.endswith("+vec") else CHUNKS.get(variant, 0)


# environment of a variant's row (read by CUDA libraries at their first use: set in the isolated
# row's process before it starts, and by configure for rows run in this process). Since session 10
# importing solver sets :16:8 itself, so the '+ws' rows equal their plain names and 's9' restores
# PyTorch's own size
ENVS = {v: {"CUBLAS_WORKSPACE_CONFIG": ":16:8"} for v in VARIANTS if "+ws" in v}
ENVS["s9"] = {"CUBLAS_WORKSPACE_CONFIG": ":4096:8"}
# inductor options of the variants that differ only in how the passes are compiled
OPTIONS = {"bigfuse": {"max_fusion_size": 512}, "dense+bigfuse": {"max_fusion_size": 512},
           "autotune": {"max_autotune_pointwise": True, "coordinate_descent_tuning": True},
           # inductor stores a pointwise node read by several stencil taps (realize_*); with
           # the thresholds out of reach everything is recomputed in its consumer's kernel
           "inline": {"realize_reads_threshold": 1000, "realize_opcount_threshold": 100000,
                      "realize_acc_reads_threshold": 1000}}
OPTIONS["dense+inline"] = OPTIONS["inline"]
# options for the compiled Thomas sweeps only (their launch configuration; 'sweep' itself now
# autotunes, as session 4's 'sweep+at' row did)
SWEEP_OPTS = {"sweep+cd": {"coordinate_descent_tuning": True},
              "sweep+mat": {"max_autotune_pointwise": True}, "allsweep+mat": {"max_autotune_pointwise": True},
              # session 4's timed sweep+at fusion limit (4 Nz + 64 for Nz = 100)
              "sweep4": {"max_fusion_size": 464}, "allsweep4": {"max_fusion_size": 464},
              # the sweeps keep inductor's defaults: each y_k has two users, and recomputing
              # both would grow the unrolled recurrence exponentially
              "inline": {"realize_reads_threshold": 4, "realize_opcount_threshold": 30,
                         "realize_acc_reads_threshold": 8}}


# the solver's kernel-layout switches (module constants, read at construction) per variant
SWITCH_DEFAULTS = {"FUSED_PLANE_SUM": S.FUSED_PLANE_SUM, "RHS_IN_PLACE": S.RHS_IN_PLACE,
                   "SWEEP_PASSES": S.SWEEP_PASSES, "CN_IN_STATE": S.CN_IN_STATE,
                   "INV_ON_THE_FLY": S.INV_ON_THE_FLY, "ZMATMUL_PER_FLOW": S.ZMATMUL_PER_FLOW,
                   "FIELD_ARENA": S.FIELD_ARENA}
SWITCHES = {"psum": {"FUSED_PLANE_SUM": False}, "allsweep+psum": {"FUSED_PLANE_SUM": False},
            "inplace": {"RHS_IN_PLACE": True}, "allsweep+inplace": {"RHS_IN_PLACE": True},
            "dense+inplace": {"RHS_IN_PLACE": True}, "dense+psum": {"FUSED_PLANE_SUM": False},
            "sweep2": {"SWEEP_PASSES": 2}, "allsweep2": {"SWEEP_PASSES": 2},
            "dense+cnbuf": {"CN_IN_STATE": False}, "block+inplace": {"RHS_IN_PLACE": True},
            "inplace+ws": {"RHS_IN_PLACE": True}, "dense+inplace+ws": {"RHS_IN_PLACE": True},
            "sweep+ws+fly": {"INV_ON_THE_FLY": True}, "inplace+ws+fly": {"INV_ON_THE_FLY": True, "RHS_IN_PLACE": True},
            "sweep+loop": {"ZMATMUL_PER_FLOW": True}, "dense+loop": {"ZMATMUL_PER_FLOW": True},
            "sweep+ws+fly+c1": {"INV_ON_THE_FLY": True},
            "inplace+ws+fly+c1": {"INV_ON_THE_FLY": True, "RHS_IN_PLACE": True}}
for _v in ("inplace+fly", "inplace+fly+c1", "dense+inplace+fly", "dense+inplace+ws+fly"):
    SWITCHES[_v] = {"INV_ON_THE_FLY": True, "RHS_IN_PLACE": True}
SWITCHES["s8+vec"] = {"INV_ON_THE_FLY": False, "RHS_IN_PLACE": False}
SWITCHES["arena"] = SWITCHES["arena+ws"] = {"FIELD_ARENA": True}
SWITCHES["s9"] = {"FIELD_ARENA": False}


def configure(variant):
    """Set the solver's inductor options and kernel-layout switches for a variant ('' = defaults)."""
    S.COMPILE_OPTIONS.clear()
    S.COMPILE_OPTIONS.update(OPTIONS.get(variant, {}))
    S.SWEEP_OPTIONS.clear()
    S.SWEEP_OPTIONS.update(SWEEP_OPTS.get(variant, {}))
    for name, default in SWITCH_DEFAULTS.items():
        setattr(S, name, SWITCHES.get(variant, {}).get(name, default))
    os.environ.update(ENVS.get(variant, {}))


def run(preset, dtype, batch, variant, n=60):
    compile_, graph, poisson, cn = VARIANTS[variant]
    configure(variant)
    cfg = S.Config.preset(preset, compile=compile_, cuda_graph=graph, poisson=poisson, cn_solve=cn,
                          flow_chunk=flow_chunk(variant, batch))
    gc.collect()                                       # objects of earlier rows must not be freed mid-row
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    base_reserved = torch.cuda.memory_reserved()
    t0 = time.time()
    flow = S.Channel(cfg, batch=batch, device="cuda", dtype=dtype)
    flow.init_laminar(noise=0.2, vortices=0.2)         # its projection compiles the Poisson solve
    ms = time_steps(flow, n, t0)
    warm = flow.warmup_s
    peak = torch.cuda.max_memory_allocated() - base     # includes compile/warm-up transients
    # steady state of a long run: the fields plus the CUDA graph's private pool, which stays
    # reserved (not "allocated") between replays; empty_cache drops the warm-up's cached blocks
    torch.cuda.synchronize()
    torch.cuda.empty_cache()
    resident = torch.cuda.memory_reserved() - base_reserved
    # what the reserved segments hold: active blocks (state, constants, what stays referenced
    # after a replay) against the rest (the CUDA graph's intermediates, which its replays
    # reuse at fixed addresses, plus free space: the pool's fragmentation)
    segs = torch.cuda.memory_snapshot()
    seg_total = sum(sg["total_size"] for sg in segs)
    seg_active = sum(bl["size"] for sg in segs for bl in sg["blocks"] if bl["state"] == "active_allocated")
    seg_sizes = sorted((sg["total_size"] for sg in segs), reverse=True)[:12]
    # segments by memory pool: (0, 0) is the default pool, any other one a CUDA graph's
    pools = {}
    for sg in segs:
        key = str(tuple(sg.get("segment_pool_id", (0, 0))))
        pools[key] = pools.get(key, 0) + sg["total_size"]
    npts = batch * cfg.nx * cfg.ny * cfg.nz
    ok = bool(flow.healthy.all()) and abs(float(flow.bulk_velocity().max()) - 1) < 1e-5
    div = float(flow.max_divergence().max())
    del flow
    gc.collect()                                       # free the CUDA graph's memory pool
    torch.cuda.empty_cache()
    return dict(preset=preset, dtype=str(dtype).split(".")[-1], batch=batch, variant=variant,
                ms_per_step=ms, ns_per_point=1e6 * ms / npts, peak_bytes_per_point=peak / npts,
                resident_bytes_per_point=resident / npts, warmup_s=warm,
                segments_bytes_per_point=seg_total / npts, active_bytes_per_point=seg_active / npts,
                largest_segments_mib=[round(x / 2 ** 20, 1) for x in seg_sizes],
                pools_bytes_per_point={k: round(v / npts, 2) for k, v in pools.items()},
                ok=ok, max_div=div)


def run_isolated(preset, dtype, batch, variant, timeout):
    """One row in a fresh process: its memory figures then start from an empty caching
    allocator (in one process they depend on how earlier rows' blocks fell: 63 vs 89 B/pt for
    the same row in session 3), and a row that hangs compiling is killed after `timeout` s
    instead of blocking the rest."""
    row = f"{preset}:{str(dtype).split('.')[-1]}:{batch}:{variant}"
    cmd = [sys.executable, os.path.abspath(__file__), "--no-check", "--plan", row, "--row-only"]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **ENVS.get(variant, {})})
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
        if p.returncode == 0 and lines:
            return json.loads(lines[-1])
        err = (p.stderr.strip().splitlines() or ["no output"])[-1]
    except subprocess.TimeoutExpired:
        err = f"timed out after {timeout} s"
    return dict(preset=preset, dtype=str(dtype), batch=batch, variant=variant, error=err[:200])


def check():
    """The fast path computes the same flow: compile + CUDA graph against eager, float64."""
    ref = S.Channel(S.Config.preset("mfu", compile=False, cuda_graph=False), batch=2, device="cuda")
    ref.init_laminar(noise=0.2, vortices=0.2)
    fast = S.Channel(S.Config.preset("mfu"), batch=2, device="cuda")
    fast.load_state(ref.state())
    ref.advance(20)
    fast.advance(20)
    print(f"check: compile+graph vs eager after 20 steps (float64): max |du| = "
          f"{float((ref.u - fast.u).abs().max()):.2e}, dpdx {float(ref.scalars()['dpdx'][0]):.8f} vs "
          f"{float(fast.scalars()['dpdx'][0]):.8f}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="paper and mfu at B=1 only")
    ap.add_argument("--out", default=os.environ.get("OUT", "runs/bench"), help="folder for bench.json")
    ap.add_argument("--variants", default="eager,compile,compile+graph,thomas",
                    help="comma-separated: " + ", ".join(VARIANTS))
    ap.add_argument("--profile", action="store_true", help="only profile paper/float32 kernels (env PROFILE_B: batch, default 1)")
    ap.add_argument("--no-check", action="store_true", help="skip the compile+graph vs eager check")
    ap.add_argument("--plan", default="", help="explicit rows preset:dtype:batch:variant,... "
                    "(e.g. paper:float32:1:compile+graph); overrides --quick/--variants")
    ap.add_argument("--isolate", action="store_true",
                    help="run every row in its own process (clean memory figures; hung rows are killed)")
    ap.add_argument("--row-timeout", type=float, default=300.0, help="seconds per row with --isolate")
    ap.add_argument("--row-only", action="store_true", help=argparse.SUPPRESS)   # child of --isolate
    a = ap.parse_args()
    if a.profile:
        configure(os.environ.get("VARIANT", ""))         # a variant's options and switches (z-solves: POISSON, CN)
        B = int(os.environ.get("PROFILE_B", "1"))      # batch size of the profiled flows
        cfg = S.Config.preset("paper", cuda_graph=False, poisson=os.environ.get("POISSON", "auto"),
                              cn_solve=os.environ.get("CN", "auto"),
                              flow_chunk=flow_chunk(os.environ.get("VARIANT", ""), B))
        flow = S.Channel(cfg, batch=B, device="cuda", dtype=torch.float32)
        flow.init_laminar(noise=0.2, vortices=0.2)
        flow.advance(5)
        torch.cuda.synchronize()
        print(f"Crank-Nicolson z-solve: {flow.cn_mode} (half-bandwidth {flow.cn_band})")
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
            flow.advance(10)
            torch.cuda.synchronize()
        print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=25, max_name_column_width=70))
        return
    bw = copy_bandwidth()
    print(f"device {torch.cuda.get_device_name()}, torch {torch.__version__}, copy bandwidth {bw / 1e12:.2f} TB/s", flush=True)
    if not a.no_check:
        check()
    rows = []
    batches = {"paper": [1] if a.quick else [1, 8, 24], "mfu": [1] if a.quick else [1, 32, 128]}
    variants = a.variants.split(",")
    plan = []
    for preset in ("paper", "mfu"):
        for dtype in (torch.float32, torch.float64):
            for B in batches[preset]:
                for v in variants:
                    # the variants are compared on paper/float32/B=1; elsewhere eager vs the fastest
                    if B != 1 and v != "compile+graph":
                        continue
                    if (preset, dtype) != ("paper", torch.float32) and v not in ("eager", "compile+graph"):
                        continue
                    plan.append((preset, dtype, B, v))
    if a.plan:
        dt = {"float32": torch.float32, "float64": torch.float64}
        plan = [(p, dt[d], int(b), v) for p, d, b, v in (row.split(":") for row in a.plan.split(","))]
    for preset, dtype, B, v in plan:
        t0 = time.time()
        if a.isolate:
            r = run_isolated(preset, dtype, B, v, a.row_timeout)
        else:
            try:
                r = run(preset, dtype, B, v)
            except Exception as e:  # report and continue: a failed variant is data too
                r = dict(preset=preset, dtype=str(dtype), batch=B, variant=v, error=repr(e)[:200])
        r["wall_s"] = time.time() - t0
        cfg = S.Config.preset(preset)
        nb = 4 if dtype == torch.float32 else 8
        # floor: 3 substeps x (read u,v,w,p,ru,rv,rw + write the same) per point
        r["floor_ms"] = 1e3 * 3 * 14 * nb * B * cfg.nx * cfg.ny * cfg.nz / bw
        rows.append(r)
        print(json.dumps(r), flush=True)
    if a.row_only:                                     # the parent collects the JSON line
        return
    S.write_json(os.path.join(a.out, "bench.json"), dict(device=torch.cuda.get_device_name(), torch=torch.__version__,
                                                          copy_bandwidth=bw, rows=rows), indent=1)
    print("\n| preset | dtype | B | variant | ms/step | ns/pt/step | peak B/pt | resident B/pt | floor ms | ok |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['preset']} | {r['dtype']} | {r['batch']} | {r['variant']} | error: {r['error'][:60]} |")
        else:
            print(f"| {r['preset']} | {r['dtype']} | {r['batch']} | {r['variant']} | {r['ms_per_step']:.3f} | "
                  f"{r['ns_per_point']:.3f} | {r['peak_bytes_per_point']:.1f} | {r['resident_bytes_per_point']:.1f} | "
                  f"{r['floor_ms']:.3f} | {r['ok']} |")


if __name__ == "__main__":
    main()
