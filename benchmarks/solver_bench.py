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


# a variant is a base name and optional '+' modifiers, e.g. 'sweep+c1', 'compile+graph+small'.
# base name: (torch.compile, CUDA graph, Poisson z-solve, Crank-Nicolson z-solve)
BASES = {
    "eager": (False, False, "auto", "auto"), "compile": (True, False, "auto", "auto"),
    "graph": (False, True, "auto", "auto"), "compile+graph": (True, True, "auto", "auto"),
    "dense": (True, True, "eig", "dense"), "sweep": (True, True, "eig", "sweep"),
    "band": (True, True, "eig", "band"), "psweep": (True, True, "sweep", "auto"),
    "allsweep": (True, True, "sweep", "sweep"),
}
# modifiers: cN = the batch in slabs of N flows (Config.flow_chunk), vec = the whole batch at once,
# big / small = the big-flow layout forced on / off (Channel's big: slabs of one flow, the RHS in
# place, the Poisson inverse on the fly, the fields in one allocation), ws = cuBLAS workspaces of
# 8 x 16 KiB (the solver's own default, kept so that recorded row names run), ws32 = PyTorch's
# own 32 MiB workspaces
MODIFIERS = ("vec", "big", "small", "ws", "ws32")


def parse_variant(variant):
    """{compile, graph, poisson, cn, chunk (None = auto, 'vec' = the batch), big, env} of a variant."""
    name = "compile+graph" if variant.startswith("compile+graph") else variant.split("+")[0]
    if name not in BASES:
        raise ValueError(f"unknown variant '{variant}' (bases: {', '.join(BASES)})")
    compile_, graph, poisson, cn = BASES[name]
    out = dict(compile=compile_, graph=graph, poisson=poisson, cn=cn, chunk=None, big=None, env={})
    for m in filter(None, variant[len(name):].split("+")):
        if m[:1] == "c" and m[1:].isdigit():
            out["chunk"] = int(m[1:])
        elif m not in MODIFIERS:
            raise ValueError(f"unknown modifier '+{m}' in '{variant}' (cN, {', '.join(MODIFIERS)})")
        elif m == "vec":
            out["chunk"] = "vec"
        elif m in ("big", "small"):
            out["big"] = m == "big"
        else:
            out["env"]["CUBLAS_WORKSPACE_CONFIG"] = ":16:8" if m == "ws" else ":4096:8"
    return out


def flow_chunk(v, batch):
    return batch if v["chunk"] == "vec" else (v["chunk"] or 0)


def run(preset, dtype, batch, variant, n=60):
    v = parse_variant(variant)
    os.environ.update(v["env"])                        # read by cuBLAS at its first GEMM in this process
    cfg = S.Config.preset(preset, compile=v["compile"], cuda_graph=v["graph"], poisson=v["poisson"],
                          cn_solve=v["cn"], flow_chunk=flow_chunk(v, batch))
    gc.collect()                                       # objects of earlier rows must not be freed mid-row
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    base_reserved = torch.cuda.memory_reserved()
    t0 = time.time()
    flow = S.Channel(cfg, batch=batch, device="cuda", dtype=dtype, big=v["big"])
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
    allocator (in one process they depend on how earlier rows' blocks fell: 63 against 89 B/pt
    for the same row were seen), and a row that hangs compiling is killed after `timeout` s
    instead of blocking the rest."""
    row = f"{preset}:{str(dtype).split('.')[-1]}:{batch}:{variant}"
    cmd = [sys.executable, os.path.abspath(__file__), "--no-check", "--plan", row, "--row-only"]
    try:
        env = {**os.environ, **parse_variant(variant)["env"]}
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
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
    ap.add_argument("--variants", default="eager,compile,compile+graph",
                    help="comma-separated BASE[+MOD...]: bases " + ", ".join(BASES) + "; modifiers cN, "
                    + ", ".join(MODIFIERS))
    ap.add_argument("--profile", action="store_true", help="only profile paper/float32 kernels (env PROFILE_B: "
                    "batch, default 1; VARIANT: a variant; POISSON, CN: its z-solves)")
    ap.add_argument("--no-check", action="store_true", help="skip the compile+graph vs eager check")
    ap.add_argument("--plan", default="", help="explicit rows preset:dtype:batch:variant,... "
                    "(e.g. paper:float32:1:compile+graph); overrides --quick/--variants")
    ap.add_argument("--isolate", action="store_true",
                    help="run every row in its own process (clean memory figures; hung rows are killed)")
    ap.add_argument("--row-timeout", type=float, default=300.0, help="seconds per row with --isolate")
    ap.add_argument("--row-only", action="store_true", help=argparse.SUPPRESS)   # child of --isolate
    a = ap.parse_args()
    if a.profile:
        v = parse_variant(os.environ.get("VARIANT", "compile"))
        os.environ.update(v["env"])
        B = int(os.environ.get("PROFILE_B", "1"))      # batch size of the profiled flows
        cfg = S.Config.preset("paper", compile=v["compile"], cuda_graph=False,
                              poisson=os.environ.get("POISSON", v["poisson"]),
                              cn_solve=os.environ.get("CN", v["cn"]), flow_chunk=flow_chunk(v, B))
        flow = S.Channel(cfg, batch=B, device="cuda", dtype=torch.float32, big=v["big"])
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
