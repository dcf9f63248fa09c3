"""Could the learner's updates run beside the environments' next actuation on the GPU? On the mfu
set-up of pretrain_marl.py (its B = 32 flows from the bank, one actuation = 50 solver steps,
the actor acting; updates of the mfu batch on synthetic windows, learner_bench.py's), this times
per batch actuation:
  env      the actuation alone (act, 50 steps, the interval's metrics read back, as the loop does);
  updates  the --updates gradient steps that follow it (the schedule makes 3.2 on average);
  serial   both in turn on one stream: the training loop as it is;
  overlap  updates of actuation t on a second stream while actuation t + 1 runs, the acting actor a
           copy of the learner's taken once the previous updates are done (a lag of one actuation).
If overlap is close to max(env, updates) rather than their sum, an overlapped loop would cut an
episode's wall by the smaller of the two; if close to serial, the GPU is already full.

    python benchmarks/overlap_bench.py --out results/bench/overlap.json      # on the GPU (~2 min)
"""
import argparse
import copy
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
from learner_bench import windows  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=10, help="timed batch actuations per mode")
    ap.add_argument("--updates", type=int, default=3, help="gradient steps per batch actuation")
    ap.add_argument("--envs", type=int, default=0, help="flows in the batch (0 = the mfu preset's)")
    ap.add_argument("--preset", default="mfu", choices=("mfu", "demo"), help="pretrain_marl preset (demo: a "
                    "CPU check of the script)")
    ap.add_argument("--learner-compile", action=argparse.BooleanOptionalAction, default=True,
                    help="compiled actors and critics in the updates (the CUDA default)")
    ap.add_argument("--compile-cache", default="", help=S.COMPILE_CACHE_HELP)
    ap.add_argument("--out", default="", help="JSON file of the timings ('' = print only)")
    a = ap.parse_args()
    S.load_compile_cache(a.compile_cache)
    dev = S.pick_device("auto")
    cuda = dev.type == "cuda"
    args = pm.Args(preset=a.preset, learner_compile=a.learner_compile)
    if a.envs:
        args.envs = a.envs
    cfg = pm.resolve(args, dev)
    grid, patches = (cfg.ny, cfg.nx), (cfg.ny // 4, cfg.nx // 4)
    flow = S.Channel(cfg, batch=args.envs, device=dev, dtype=torch.float32)
    bank = pm.load_bank(pm.bank_path(args, cfg), cfg, dev, torch.float32)
    rng = np.random.default_rng(0)
    pm.reset_envs(flow, bank, rng)
    torch.manual_seed(0)
    learner = pm.Learner(args, grid, dev, torch.float32)
    acting = copy.deepcopy(learner.actor).requires_grad_(False)
    ctrl = P.GRUController(acting, flow.B, grid, reset_every=args.reset_every)
    batch = windows(args.batch_size, args.burn_in, args.seq_len, grid, patches, dev)
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def env():
        u_d, w_d = flow.detection_plane()
        ww, _ = ctrl.act(u_d, w_d)
        flow.set_wall_velocity(ww)
        flow.advance(args.steps_per_actuation)
        pm.interval_metrics(flow.pop_log(), -0.0037, cfg.lz)[0].cpu()   # the loop's read-back

    def updates():
        with learner.precision():
            for _ in range(a.updates):
                learner.update(batch)

    def snapshot():
        with torch.no_grad():
            for p, q in zip(acting.parameters(), learner.actor.parameters()):
                p.copy_(q)

    t0 = time.perf_counter()
    env(), updates(), snapshot()
    sync()
    first_s = time.perf_counter() - t0
    for _ in range(2):
        env(), updates()
    sync()

    def timed(fn):
        sync()
        t0 = time.perf_counter()
        for _ in range(a.reps):
            fn()
        sync()
        return 1e3 * (time.perf_counter() - t0) / a.reps

    side = torch.cuda.Stream() if cuda else None
    main_s = torch.cuda.current_stream() if cuda else None
    done = [None]

    def overlap():
        if cuda:
            if done[0] is not None:
                main_s.wait_event(done[0])   # the acting copy: the learner after the previous updates
            snapshot()
            ready = torch.cuda.Event()
            ready.record(main_s)
            with torch.cuda.stream(side):    # actuation t's updates (windows ready), beside t + 1
                side.wait_event(ready)
                updates()
                done[0] = torch.cuda.Event()
                done[0].record(side)
            env()
        else:
            snapshot(), updates(), env()

    rows = dict(env_ms=timed(env), updates_ms=timed(updates), serial_ms=timed(lambda: (env(), updates())),
                overlap_ms=timed(overlap))
    rows["max_ms"] = max(rows["env_ms"], rows["updates_ms"])
    rows["saving_vs_serial"] = 1 - rows["overlap_ms"] / rows["serial_ms"]
    out = dict(device=torch.cuda.get_device_name() if cuda else "cpu", torch=torch.__version__,
               preset=a.preset, envs=flow.B, updates=a.updates, batch=args.batch_size, reps=a.reps,
               learner_compile=bool(args.learner_compile and cuda), first_s=first_s, commit=S.git_commit(),
               **{k: round(v, 4) for k, v in rows.items()})
    print(json.dumps(out))
    if a.out:
        S.write_json(a.out, out)
    S.save_compile_cache(a.compile_cache)


if __name__ == "__main__":
    main()
