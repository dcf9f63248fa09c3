"""Time one MADDPG update of pretrain_marl.Learner (critic step + actor step + Polyak) on
synthetic windows of the mfu preset's shape: its batch of windows of K + L = 4 + 16 actuations,
16 x 16 patches, 64 x 64 wall. Rows (--rows): fp32 matmuls, TF32 matmuls (the default on CUDA),
bf16 autocast (timing only: the Q values, ~100, would keep 3 significant digits), each eager or
with the actors and critics compiled ('+compile', pretrain_marl's --learner-compile, the CUDA
default), with the actor's encoder run once on all rows of a window ('+batched',
--learner-unroll batched), and with the critics' weights in channels-last layout ('+cl', so that
their convolutions run as NHWC, --critic-channels-last).

    python benchmarks/learner_bench.py --out results/bench/learner.json     # on the GPU
"""
import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import pretrain_marl as pm  # noqa: E402


def windows(n, K, L, grid, patches, device):
    W = K + L
    g = torch.Generator(device="cpu").manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g).to(device)
    return dict(obs=0.06 * r(n, W + 1, 2, *grid), act=r(n, W, *patches).clamp(-1, 1), rew=r(n, W),
                prev0=r(n, *patches).clamp(-1, 1), h0=torch.zeros(n, patches[0] * patches[1], 64, device=device),
                t0=torch.full((n,), 12, dtype=torch.long, device=device),
                rows_ok=torch.ones(n, W + 1, dtype=torch.bool, device=device),
                steps_ok=torch.ones(n, W, dtype=torch.bool, device=device))


# a row's modifier and the pretrain_marl options it times
OPTIONS = {"batched": "--learner-unroll batched", "cl": "--critic-channels-last"}


def faster_options(path, gain=0.9):
    """The pretrain_marl options whose row X+mod of a --out file took under gain x row X's time."""
    with open(path) as f:
        ms = {r["precision"]: r["ms_per_update"] for r in json.load(f)["rows"]}
    return [opt for mod, opt in OPTIONS.items()
            if any(k.endswith("+" + mod) and k[:-len(mod) - 1] in ms and v < gain * ms[k[:-len(mod) - 1]]
                   for k, v in ms.items())]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=20, help="timed updates per row")
    ap.add_argument("--batch-size", type=int, default=pm.PRESET_DEFAULTS["mfu"]["batch_size"],
                    help="windows per update (default: the mfu preset's)")
    ap.add_argument("--rows", default="tf32,tf32+compile",
                    help="comma list of fp32, tf32, bf16-autocast, each optionally +compile, +batched, +cl")
    ap.add_argument("--out", default="", help="JSON file for the rows ('' = print only)")
    ap.add_argument("--profile", default="", help="text file for a torch.profiler table of 2 updates of each "
                                                  "row, by device time ('' = none)")
    ap.add_argument("--options-from", default="", metavar="JSON",
                    help="print the pretrain_marl options whose rows in this --out file were 10 %% faster than "
                         "the same row without them, and exit")
    a = ap.parse_args()
    if a.options_from:
        print(" ".join(faster_options(a.options_from)))
        return
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args = pm.Args(preset="mfu")
    for k, v in pm.PRESET_DEFAULTS["mfu"].items():
        setattr(args, k, v)
    args.batch_size = a.batch_size
    grid, patches = (64, 64), (16, 16)
    batch = windows(a.batch_size, args.burn_in, args.seq_len, grid, patches, dev)
    rows = []
    for name in a.rows.split(","):
        prec, *mods = name.split("+")
        if prec not in ("fp32", "tf32", "bf16-autocast") or not set(mods) <= {"compile", "batched", "cl"}:
            sys.exit(f"learner_bench.py: error: unknown row {name!r} (fp32, tf32, bf16-autocast, +compile, +batched, "
                     "+cl)")
        args.learner_precision = "tf32" if prec == "tf32" else "fp32"
        args.learner_compile = "compile" in mods
        args.learner_unroll = "batched" if "batched" in mods else "step"
        args.critic_channels_last = "cl" in mods
        torch.manual_seed(0)
        learner = pm.Learner(args, grid, dev, torch.float32)
        amp = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=prec == "bf16-autocast")

        def step():
            with learner.precision(), amp:
                info = learner.update(batch)
            return info

        t0 = time.perf_counter()
        step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        first = time.perf_counter() - t0
        for _ in range(3):
            step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        t0 = time.perf_counter()
        for _ in range(a.reps):
            info = step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ms = 1e3 * (time.perf_counter() - t0) / a.reps
        row = dict(precision=name, ms_per_update=ms, first_update_s=first, batch=a.batch_size,
                   seq=args.burn_in + args.seq_len, critic_loss=float(info["critic_loss"]),
                   peak_gib=torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else None)
        rows.append(row)
        print(json.dumps(row))
        if a.profile:   # where the update's time goes: kernels by self device time
            from torch.profiler import ProfilerActivity, profile
            acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
            with profile(activities=acts) as prof:
                for _ in range(2):
                    step()
                if dev.type == "cuda":
                    torch.cuda.synchronize()
            key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
            with open(a.profile, "a") as f:
                f.write(f"== {name}: 2 updates, {ms:.1f} ms each untraced\n")
                f.write(prof.key_averages().table(sort_by=key, row_limit=25, max_name_column_width=70) + "\n")
    out = dict(device=torch.cuda.get_device_name() if dev.type == "cuda" else "cpu", torch=torch.__version__,
               rows=rows)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
