"""Make the CaNS reference data of tests/data/cans (VALIDATION.md, "CaNS reference states").

    python benchmarks/cans_reference.py --cans PATH/TO/cans --work /tmp/cans_ref --out tests/data/cans

With a CaNS executable (one MPI rank, double precision, built as VALIDATION.md says):
  1. CaNS is run once from its laminar profile for its own grid (data/grid.bin) of the case:
     16x16x24 half channel, Lx x Ly x H = 2.67 x 0.8 x 1 (the demo box), one-wall stretching
     gr = 1.5, Re_b = 2870, dt = 0.0085, U_b forced to 1, Crank-Nicolson in z (is_impdiff_1d);
  2. the initial state: data/demo_field.h5 averaged over 2 x 2 x 2 cells onto that grid (z by
     interpolation), made divergence-free on CaNS's grid, U_b = 1;
  3. CaNS restarts from it for 1 step and, again from it, for NSTEPS steps (forcing.out every step).
Writes OUT/: grid.bin and grid.out, input.nml (of the NSTEPS run), in/, step1/, stepN/ (fld_{u,v,w,p}.bin each), forcing.out
(time, dp/dx, dp/dy, dp/dz, U_b, V_b, W_b per step, of the NSTEPS run), and prints how far this
solver's replay (Config(grid_file=grid.bin, forcing='cans'), float64 CPU) lands from CaNS, and
with the exact forcing or the gr grid instead. Without --cans it only replays OUT.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import solver as S  # noqa: E402

NX, NY, NZ, LX, LY, GR, RE_B, DT = 16, 16, 24, 2.67, 0.8, 1.5, 2870.0, 0.0085

NAMELIST = """&dns
ng(1:3) = {nx}, {ny}, {nz}
l(1:3) = {lx}, {ly}, 1.
gtype = 2, gr = {gr}
cfl = 0.95, dtmax = 1.e5, dt_f = {dt}
visci = {re_b}
inivel = 'poi'
is_wallturb = F
nstep = {nstep}, time_max = 1.e9, tw_max = 1.e9
stop_type(1:3) = T, F, F
restart = {restart}, is_overwrite_save = T, nsaves_max = 0
icheck = 1, iout0d = 1, iout1d = 0, iout2d = 0, iout3d = 0, isave = {nstep}
cbcvel(0:1,1:3,1) = 'P','P',  'P','P',  'D','N'
cbcvel(0:1,1:3,2) = 'P','P',  'P','P',  'D','N'
cbcvel(0:1,1:3,3) = 'P','P',  'P','P',  'D','D'
cbcpre(0:1,1:3)   = 'P','P',  'P','P',  'N','N'
bcvel(0:1,1:3,1) =  0.,0.,   0.,0.,   0.,0.
bcvel(0:1,1:3,2) =  0.,0.,   0.,0.,   0.,0.
bcvel(0:1,1:3,3) =  0.,0.,   0.,0.,   0.,0.
bcpre(0:1,1:3)   =  0.,0.,   0.,0.,   0.,0.
bforce(1:3) = 0., 0., 0.
is_forced(1:3) = T, F, F
velf(1:3) = 1., 0., 0.
dims(1:2) = 1, 1, ipencil_axis = 3
/
&numerics
is_impdiff = T, is_impdiff_1d = T
is_poisson_dtdma = F
/
&other_options
is_debug = F, is_timing = F
/
&io
io_backend = 'mpiio'
/
"""


def config(grid_file: str) -> S.Config:
    return S.Config(lx=LX, ly=LY, nx=NX, ny=NY, nz=NZ, gr=GR, re_b=RE_B, dt=DT, det_index=6,
                    grid_file=grid_file, forcing="cans")


def run_cans(exe: str, folder: str, nstep: int, restart: bool):
    os.makedirs(os.path.join(folder, "data"), exist_ok=True)
    with open(os.path.join(folder, "input.nml"), "w") as fh:
        fh.write(NAMELIST.format(nx=NX, ny=NY, nz=NZ, lx=LX, ly=LY, gr=GR, dt=DT, re_b=RE_B, nstep=nstep,
                                 restart="T" if restart else "F"))
    r = subprocess.run([exe], cwd=folder, capture_output=True, text=True)
    if r.returncode != 0 or "Fim" not in r.stdout:
        sys.exit(f"error: CaNS failed in {folder}:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")


def initial_state(grid_file: str) -> S.Channel:
    """The demo field averaged 2 x 2 in x, y and interpolated in z onto CaNS's grid, projected."""
    fld = S.load_field(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                    "data", "demo_field.h5"))
    fine = S.Grid(S.Config.preset("demo"))
    flow = S.Channel(config(grid_file), dtype=torch.float64)
    f = S.regrid_z({k: fld[k][0].astype(np.float64) for k in "uvwp"}, fine, flow.grid)
    for k in "uvwp":
        a = f[k]
        f[k] = 0.25 * (a[:, 0::2, 0::2] + a[:, 1::2, 0::2] + a[:, 0::2, 1::2] + a[:, 1::2, 1::2])
    f["w"][-1] = 0.0
    f["ww"] = None
    flow.load_state(f)
    flow.project()
    flow._hold_bulk()
    return flow


def copy_state(src_data: str, dst: str):
    os.makedirs(dst, exist_ok=True)
    for k in "uvwp":
        shutil.copyfile(os.path.join(src_data, f"fld_{k}.bin"), os.path.join(dst, f"fld_{k}.bin"))


def replay(out: str, nsteps: int, label: str, **over):
    """This solver from OUT/in (CaNS's grid and forcing unless over says otherwise): the largest
    differences from CaNS's states (p up to a constant: the Neumann Poisson's free gauge) and dp/dx."""
    cfg = dataclasses.replace(config(os.path.join(out, "grid.bin")), **over)
    flow = S.Channel(cfg, dtype=torch.float64)
    flow.load_state(S.read_cans(os.path.join(out, "in", "fld_u.bin"), NX, NY, NZ))
    ref = np.loadtxt(os.path.join(out, "forcing.out"), ndmin=2)
    print(label)
    for n, name in ((1, "step1"), (nsteps - 1, f"step{nsteps}")):
        flow.advance(n)
        r = S.read_cans(os.path.join(out, name, "fld_u.bin"), NX, NY, NZ)
        d = {k: getattr(flow, k)[0].numpy() - r[k] for k in "uvwp"}
        d["p"] -= d["p"].mean()
        print(f"  after {flow.nstep} step(s): max |ours - CaNS| "
              + ", ".join(f"{k} {np.abs(v).max():.2e}" for k, v in d.items()))
    log = flow.pop_log()
    dpdx, ub = log["dpdx"][:, 0].numpy(), log["u_bulk"][:, 0].numpy()
    print(f"  dp/dx over {nsteps} steps: max |ours - CaNS| {np.abs(dpdx - ref[:, 1]).max():.2e} (first step "
          f"{abs(dpdx[0] - ref[0, 1]):.2e}; |dp/dx| ~ {np.abs(ref[:, 1]).mean():.3e}); U_b: max |ours - CaNS| "
          f"{np.abs(ub - ref[:, 4]).max():.2e}, CaNS's U_b - 1 in [{(ref[:, 4] - 1).min():.2e}, {(ref[:, 4] - 1).max():.2e}]")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cans", help="the CaNS executable (omit to only replay OUT)")
    ap.add_argument("--work", default="/tmp/cans_ref", help="scratch folder for the CaNS runs")
    ap.add_argument("--out", default="tests/data/cans")
    ap.add_argument("--nsteps", type=int, default=100)
    a = ap.parse_args(argv)
    if a.cans:
        exe = os.path.abspath(a.cans)
        shutil.rmtree(a.work, ignore_errors=True)
        run_cans(exe, os.path.join(a.work, "grid"), 1, restart=False)
        os.makedirs(a.out, exist_ok=True)
        grid = os.path.join(a.out, "grid.bin")
        for name in ("grid.bin", "grid.out"):
            shutil.copyfile(os.path.join(a.work, "grid", "data", name), os.path.join(a.out, name))
        flow = initial_state(grid)
        print(f"initial state: U_b - 1 = {float(flow.bulk_velocity()[0]) - 1:.2e}, "
              f"max |div| = {float(flow.max_divergence()[0]):.2e}")
        S.write_cans(os.path.join(a.out, "in", "fld.bin"), flow, layout="split")
        for n in (1, a.nsteps):
            folder = os.path.join(a.work, f"run{n}")
            copy_state(os.path.join(a.out, "in"), os.path.join(folder, "data"))
            run_cans(exe, folder, n, restart=True)
            copy_state(os.path.join(folder, "data"), os.path.join(a.out, f"step{n}"))
        shutil.copyfile(os.path.join(a.work, f"run{a.nsteps}", "data", "forcing.out"), os.path.join(a.out, "forcing.out"))
        shutil.copyfile(os.path.join(a.work, f"run{a.nsteps}", "input.nml"), os.path.join(a.out, "input.nml"))
    replay(a.out, a.nsteps, "CaNS's grid (grid.bin), forcing='cans':")
    replay(a.out, a.nsteps, "CaNS's grid, forcing='exact':", forcing="exact")
    replay(a.out, a.nsteps, "the gr = 1.5 grid of Grid, forcing='cans':", grid_file="")


if __name__ == "__main__":
    main()
