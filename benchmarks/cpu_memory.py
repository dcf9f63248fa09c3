"""Live memory of one solver step on the CPU (torch.profiler memory timeline), in fields
(one field = Nx*Ny*Nz values), of the tensors the profiler tracks in that window. A proxy for where the
GPU's peak sits: the CPU inductor backend fuses differently, so confirm on the device.

    PYTHONPATH=. python benchmarks/cpu_memory.py [dense|band|sweep] [auto|eig|sweep]   # CN, Poisson
"""
import json
import os
import sys
import tempfile

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

import solver as S

torch.set_num_threads(2)
cfg = S.Config.preset("mfu", compile=True, cn_solve=sys.argv[1] if len(sys.argv) > 1 else "dense",
                      poisson=sys.argv[2] if len(sys.argv) > 2 else "auto")
f = S.Channel(cfg, batch=1, dtype=torch.float32)
f.init_laminar(noise=0.2, vortices=0.2)
f.advance(3)                                           # compile first
with profile(activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True) as prof:
    for a in (f.u, f.v, f.w, f.p, *(r for r in f._r if r is not None)):
        a.add_(0)                                      # touched, so the state counts as tracked too
    f.advance(1)
path = os.path.join(tempfile.mkdtemp(), "mem.json")
prof.export_memory_timeline(path, device="cpu")
fields = np.array(json.load(open(path))[1]).sum(axis=1) / (cfg.nx * cfg.ny * cfg.nz * 4)
# the profiler tracks the tensors it sees allocated or used in the window; the state is touched
# first, so the peak is the whole step's live set (state + transients) and the end the state
print(f"cn_solve={cfg.cn_solve}, poisson={f.poisson_mode}: peak of the live memory {fields.max():.1f} fields "
      f"({4 * fields.max():.0f} B/pt in float32), end of step {fields[-1]:.1f}")
print("timeline (every 3rd event):", " ".join(f"{x:.1f}" for x in fields[::3]))
