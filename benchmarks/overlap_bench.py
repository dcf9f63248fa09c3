"""Does --overlap-updates streams shorten pretrain_marl.py's episodes on the GPU? Runs the training
loop itself (pretrain_marl.run_episode) on the mfu set-up (its B = 32 flows from the bank, 50 solver
steps an actuation, the schedule's 3.2 gradient steps per batch actuation of the mfu batch) for
short episodes in each mode, after one warm-up episode that compiles and fills the buffer:
  off      the steps after each actuation, before the next (the default);
  lag      the same steps one actuation later, on one stream (what streams computes);
  streams  those steps on a second CUDA stream beside the next actuation.
Reported per batch actuation: the wall and its environment and update parts (for streams the
update part is the time to launch the steps). If streams
comes close to max(env, updates) rather than their sum, an overlapped run saves the smaller part.

    python benchmarks/overlap_bench.py --out results/bench/overlap.json      # on the GPU (~2 min)
    python benchmarks/overlap_bench.py --preset demo --actuations 4          # a CPU check of the script
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import policy as P  # noqa: E402
import pretrain_marl as pm  # noqa: E402
import solver as S  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--actuations", type=int, default=40, help="batch actuations of each timed episode")
    ap.add_argument("--preset", default="mfu", choices=("mfu", "demo"), help="pretrain_marl preset")
    ap.add_argument("--modes", default="off,lag,streams", help="comma list of --overlap-updates modes")
    ap.add_argument("--learner-compile", action=argparse.BooleanOptionalAction, default=True,
                    help="compiled actors and critics in the updates (the CUDA default)")
    ap.add_argument("--learner-unroll", default="step", choices=("step", "batched"),
                    help="pretrain_marl's --learner-unroll for the updates")
    ap.add_argument("--critic-channels-last", action="store_true", help="pretrain_marl's --critic-channels-last")
    ap.add_argument("--compile-cache", default="", help=S.COMPILE_CACHE_HELP)
    ap.add_argument("--out", default="", help="JSON file of the timings ('' = print only)")
    a = ap.parse_args()
    if not set(a.modes.split(",")) <= {"off", "lag", "streams"}:
        ap.error(f"--modes {a.modes!r}: a comma list of off, lag, streams")
    S.load_compile_cache(a.compile_cache)
    dev = S.pick_device("auto")
    args = pm.Args(preset=a.preset, learner_compile=a.learner_compile, episode_actuations=a.actuations,
                   random_actuations=0, learner_unroll=a.learner_unroll,
                   critic_channels_last=a.critic_channels_last)
    cfg = pm.resolve(args, dev)
    args.learning_starts = args.batch_size * args.seq_len   # updates from the first windows on
    flow = S.Channel(cfg, batch=args.envs, device=dev, dtype=torch.float32)
    bank = pm.load_bank(pm.bank_path(args, cfg), cfg, dev, torch.float32)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    learner = pm.Learner(args, (cfg.ny, cfg.nx), dev, torch.float32)
    buffer = pm.SequenceBuffer(args.buffer_size)
    ctrl = P.GRUController(learner.actor, flow.B, (cfg.ny, cfg.nx), reset_every=args.reset_every)
    state = dict(env_actuations=0, updates=0, credit=0.0)

    def episode(mode):
        args.overlap_updates = mode
        t0 = time.perf_counter()
        m = pm.run_episode(flow, ctrl, bank, rng, args, -0.0037, 0.15, learner, buffer, state)
        if dev.type == "cuda":
            torch.cuda.synchronize()   # off leaves its last steps queued
        wall = time.perf_counter() - t0
        return dict(ms_per_actuation=1e3 * wall / a.actuations, env_ms=1e3 * m["t_env"] / a.actuations,
                    update_ms=1e3 * m["t_upd"] / a.actuations, updates=m["n_updates"])

    t0 = time.perf_counter()
    episode("off")
    warm_s = time.perf_counter() - t0
    rows = {mode: episode(mode) for mode in a.modes.split(",")}
    out = dict(device=torch.cuda.get_device_name() if dev.type == "cuda" else "cpu", torch=torch.__version__,
               commit=S.git_commit(), preset=a.preset, envs=flow.B, batch=args.batch_size,
               actuations=a.actuations, learner_compile=bool(args.learner_compile and dev.type == "cuda"),
               learner_unroll=args.learner_unroll, critic_channels_last=args.critic_channels_last,
               warm_up_s=warm_s, rows=rows)
    print(json.dumps(out))
    if a.out:
        S.write_json(a.out, out)
    S.save_compile_cache(a.compile_cache)


if __name__ == "__main__":
    main()
