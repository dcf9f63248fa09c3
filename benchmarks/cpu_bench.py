"""CPU solver timing: eager vs torch.compile, fp64 and fp32; and glibc's freed-memory setting.

    PYTHONPATH=. python benchmarks/cpu_bench.py 2                       # threads; mfu, B = 1, all four
    PYTHONPATH=. python benchmarks/cpu_bench.py 2 paper 2 float32 keep  # compiled, memory kept
    PYTHONPATH=. python benchmarks/cpu_bench.py 2 paper 2 float32 glibc # compiled, glibc's default
The fifth argument: keep = solver.keep_freed_memory() first (what every script's --threads does),
glibc = malloc as glibc sets it (each freed block above its threshold goes back to the OS).
"""
import resource, sys, time
import torch
import solver as S

threads = int(sys.argv[1])
torch.set_num_threads(threads)
if len(sys.argv) == 2:
    for comp in (False, True):
        for dt in (torch.float64, torch.float32):
            cfg = S.Config.preset("mfu", compile=comp)
            f = S.Channel(cfg, batch=1, dtype=dt)
            f.init_laminar(noise=0.2, vortices=0.2)
            f.advance(2)
            t = time.time(); f.advance(5); ms = (time.time() - t) / 5 * 1e3
            print(f"threads {threads} compile {comp} {dt}: {ms:.1f} ms/step", flush=True)
    sys.exit()
preset, batch, dt, mem = sys.argv[2], int(sys.argv[3]), getattr(torch, sys.argv[4]), sys.argv[5]
kept = S.keep_freed_memory() if mem == "keep" else False
f = S.Channel(S.Config.preset(preset, compile=True), batch=batch, dtype=dt)
f.init_laminar(noise=0.2, vortices=0.2)
f.advance(3)
n, f0, t = 10, resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.time()
f.advance(n)
ms = (time.time() - t) / n * 1e3
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n
print(f"{preset} B={batch} {sys.argv[4]} compiled, threads {threads}, memory {mem} (set: {kept}): "
      f"{ms:.0f} ms/step, {ms / batch:.0f} ms a flow-step, {faults:.0f} page faults/step", flush=True)
