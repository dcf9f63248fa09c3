"""solver.py: batched finite-difference DNS of a half channel in pure PyTorch.

The numerics are those of CaNS (Costa 2018), which the paper used: a staggered (MAC)
grid, second-order central differences in the symmetry-preserving (Verstappen &
Veldman) form, low-storage RK3 with one pressure projection per substep, wall-normal
diffusion by Crank-Nicolson, and an FFT/direct Poisson solver. The flow: periodic in
x (streamwise) and y (spanwise), no-slip wall with blowing/suction w_w(x, y) at z=0,
free-slip symmetry plane at z=H=1, constant flow rate U_b=1. As in the paper, w is the
WALL-NORMAL velocity.

Every tensor carries a leading batch axis B of independent flows on the same grid:
fields are (B, Nz, Ny, Nx) (x contiguous, the memory order of CaNS's u(i,j,k)), wall
planes (B, Ny, Nx) with axis -2 = y (span) and axis -1 = x (stream). Every operation is
vectorised over B; a step may run the batch in slabs of flows (Config.flow_chunk), which on
CUDA is the default for flows that fill the GPU alone (the paper grid: one flow at a time,
faster per flow than the whole batch at once).

Staggering (0-based index i, j, k of cell (i, j, k), which spans
[i dx, (i+1) dx] x [j dy, (j+1) dy] x [zf[k], zf[k+1]]), as CaNS stores it:
    u[k, j, i] at (x=(i+1) dx, y=(j+1/2) dy, z=zc[k])      east face
    v[k, j, i] at (x=(i+1/2) dx, y=(j+1) dy, z=zc[k])      north face
    w[k, j, i] at (x=(i+1/2) dx, y=(j+1/2) dy, z=zf[k+1])  top face (w[Nz-1] is the
                                                          symmetry plane, always 0)
    p[k, j, i] at the cell centre.  The wall face zf[0]=0 carries w = w_w (self.ww).

Launch:
    python solver.py --preset mfu --time 300 --run-name mfu_spinup         # spin-up + stats in runs/mfu_spinup
    python solver.py --preset paper --init runs/mfu_spinup/field.h5 --tile 4 4 --time 200 --run-name paper
    python solver.py --preset demo --time 50 --run-name demo --device cpu
    python solver.py --preset demo --time 100 --run-name demo --device cpu --resume   # continue it to t = 100
    python solver.py --help                                                 # every flag
Python API: see README ("Driving the solver from Python").

The file follows CaNS's operators: Config and Grid; momentum (mom.f90); the z-solves; the
Poisson solver (solver.f90); one RK3 substep (rk.f90, fillps.f90, correc.f90, updatep.f90);
Channel, which steps the batch; statistics; I/O; the command line.
"""
from __future__ import annotations

import argparse
import ctypes
import dataclasses
import functools
import json
import math
import os
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import torch

# cuBLAS workspaces of 8 x 16 KiB instead of PyTorch's 32 MiB (Hopper) per handle: 5 B/pt less on
# the paper grid at B = 1 in fp32, at the same speed there and on the mfu batch (H100). The
# variable is process-wide and read at the first GEMM on the GPU, so it is only a
# default here: a value the user set wins, and a process that ran a CUDA GEMM before importing
# this module keeps its workspaces. (":16:8" is also one of cuBLAS's deterministic settings.)
os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":16:8")

__all__ = ["Config", "PRESETS", "Grid", "Channel", "SolverError", "laminar_profile",
           "save_field", "load_field", "read_cans", "write_cans", "tile_field", "regrid_z",
           "read_grid", "write_grid"]


class SolverError(ValueError):
    """Bad input to the solver (grid, wall field, restart file): one clear line."""


# ----------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------
PRESETS = {
    # the paper's evaluation domain: (Lx+, Ly+, Lz+) ~ (1922, 576, 180), dx+ 7.5, dy+ 2.3
    "paper": dict(lx=10.68, ly=3.2, nx=256, ny=256, nz=100, gr=1.8, det_index=25),
    # the minimal flow unit the policy is trained on: (Lx+, Ly+) ~ (481, 144)
    "mfu": dict(lx=2.67, ly=0.8, nx=64, ny=64, nz=100, gr=1.5, det_index=20),
    # a coarse minimal channel that stays turbulent and runs on a laptop CPU
    "demo": dict(lx=2.67, ly=0.8, nx=32, ny=32, nz=48, gr=1.5, det_index=10),
}


@dataclass
class Config:
    """Grid, physics and numerics of one channel run (code units: H=1, U_b=1)."""
    lx: float = 2.67            # streamwise length L_x/H
    ly: float = 0.8             # spanwise length L_y/H
    lz: float = 1.0             # wall-to-symmetry-plane height H
    nx: int = 64                # cells in x (uniform)
    ny: int = 64                # cells in y (uniform)
    nz: int = 100               # cells in z (stretched towards the wall)
    gr: float = 1.5             # CaNS one-wall stretching zf = H[1 + tanh(gr(k/N-1))/tanh(gr)]; 0 = uniform
    zf: tuple | None = None     # explicit wall-normal grid: the nz+1 faces zf[0] = 0 (wall) .. zf[nz] = lz
                                # (symmetry plane), strictly increasing; cell widths dzf = diff(zf). It
                                # replaces the gr stretching (gr is then ignored); None = the gr grid
    grid_file: str = ""         # explicit grid from a file (read_grid; gr ignored): CaNS's grid.bin or grid.out
                                # (its cell widths dzf as CaNS computed them, so CaNS's grid is reproduced
                                # exactly: CaNS forms k/N in single precision, so its gr grid differs from
                                # ours by up to 3e-8 in z), a field file of save_field (.h5: the grid it was
                                # run on), a .npy or a text file of the nz+1 faces; '' = zf or the gr grid
    re_b: float = 2870.0        # bulk Reynolds number U_b H / nu
    dt: float = 0.0085          # fixed time step (paper: 0.0085, 50 steps per actuation)
    forcing: str = "exact"      # the uniform streamwise body force of each RK substep that drives the flow at
                                # U_b = 1: 'exact' chooses it so that U_b after the substep's implicit z-solve is 1
                                # to round-off (its round-off defect is taken out at the next substep and not
                                # counted in dp/dx); 'cans' is CaNS's f = 1 - <u*>, the volume mean of the
                                # predicted u* with the whole explicit z-diffusion, added before the
                                # Crank-Nicolson half of that diffusion is taken back and before the solve, and
                                # dp/dx = -sum(f)/dt. The no-slip solve does not keep that mean: with 'cans'
                                # U_b - 1 = -(f12/2) dtau_w/H, half the last substep's f12 = (gamma+rho) dt times
                                # its change of the mean wall shear nu dU/dz|_wall, ~1e-10 (-2.0e-10 .. 4.0e-11 over
                                # 100 steps from data/demo_field.h5, where dp/dx differs from 'exact' by up to
                                # 3.3e-10; a state that starts off U_b = 1 adds (1 - U_b)/dt to the first step's
                                # dp/dx, which 'exact' leaves out). 'cans' reproduces CaNS to round-off
                                # (VALIDATION.md); with explicit z-diffusion the two agree to round-off
    det_index: int = 20         # detection plane, CaNS 1-based index k: u at zc[k-1], w at zf[k]
    implicit_z: bool = True     # Crank-Nicolson wall-normal diffusion (paper's build); False = explicit
    poisson: str = "auto"       # z-direction Poisson solve: 'eig' (dense eigen-basis matmul) or 'sweep' (the
                                # Thomas solve per wavenumber pair, unrolled over z and fused by the compiler
                                # when the solver is compiled, else a loop); 'auto' = the fastest measured:
                                # sweep when compiled on the CPU, else eig (choose_z_solves)
    cn_solve: str = "auto"      # Crank-Nicolson z-solve: 'band' (truncated inverse, fused stencil), 'dense'
                                # (matmul) or 'sweep' (the Thomas loop unrolled, fused by the compiler);
                                # 'auto' = the fastest measured: band for compiled CPU runs, sweep for
                                # compiled float32 CUDA runs, else dense (choose_z_solves)
    cfl_max: float = 1.5        # a flow whose convective CFL exceeds this is flagged unhealthy
                                # (TRIP_CFL_MAX for a spin-up from the laminar trip)
    compile: bool | None = None  # torch.compile the stencils (None: on CUDA only)
    cuda_graph: bool | None = None  # capture one time step as a CUDA graph (None: on CUDA only)
    flow_chunk: int = 0         # flows per pass of the step's kernels: the batch is stepped in slabs of
                                # this many flows one after the other (in one CUDA graph); 0 = auto:
                                # one at a time in the big-flow layout (big_flow: the paper grid on
                                # CUDA), else the whole batch at once

    def __post_init__(self):
        if self.zf is not None and not isinstance(self.zf, str):   # a list (e.g. from JSON) held as a tuple
            try:
                self.zf = tuple(float(z) for z in np.asarray(self.zf, dtype=np.float64).reshape(-1))
            except (TypeError, ValueError):
                raise SolverError("zf must be a sequence of nz+1 numbers (the wall-normal faces)") from None

    @staticmethod
    def preset(name: str, **overrides) -> "Config":
        if name not in PRESETS:
            raise SolverError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})")
        return Config(**{**PRESETS[name], **overrides})

    @property
    def nu(self) -> float:
        return self.lz / self.re_b  # U_b = 1

    def check(self) -> None:
        if min(self.nx, self.ny) < 4 or self.nz < 4:
            raise SolverError(f"grid {self.nx}x{self.ny}x{self.nz} too small: need nx, ny, nz >= 4")
        if self.nx % 2 or self.ny % 2:
            raise SolverError(f"nx={self.nx}, ny={self.ny} must be even (real FFT in x and y)")
        if min(self.lx, self.ly, self.lz) <= 0 or self.re_b <= 0 or self.dt <= 0:
            raise SolverError("lengths, re_b and dt must be positive")
        if not 1 <= self.det_index <= self.nz - 1:
            raise SolverError(f"det_index={self.det_index} outside 1..{self.nz - 1}")
        if self.poisson not in ("auto", "eig", "sweep"):
            raise SolverError(f"poisson='{self.poisson}': choose 'auto', 'eig' or 'sweep'")
        if self.gr < 0:
            raise SolverError("gr must be >= 0")
        if self.zf is not None:
            if self.grid_file:
                raise SolverError("give the explicit grid as zf or as grid_file, not both")
            check_faces(self.zf, self.nz, self.lz, "zf")
        if self.forcing not in ("exact", "cans"):
            raise SolverError(f"forcing='{self.forcing}': choose 'exact' or 'cans'")
        if self.cn_solve not in ("auto", "band", "dense", "sweep"):
            raise SolverError(f"cn_solve='{self.cn_solve}': choose 'auto', 'band', 'dense' or 'sweep'")
        if self.flow_chunk < 0:
            raise SolverError(f"flow_chunk={self.flow_chunk}: must be >= 1 (or 0 = auto)")


# ----------------------------------------------------------------------------------
# Grid
# ----------------------------------------------------------------------------------
class Grid:
    """Face and centre coordinates in z (float64 numpy), uniform spacing in x and y."""

    def __init__(self, cfg: Config):
        cfg.check()
        self.cfg = cfg
        n = cfg.nz
        self.explicit = bool(cfg.grid_file) or cfg.zf is not None
        if cfg.grid_file:
            g = read_grid(cfg.grid_file, n, cfg.lz)
            zf, self.dzf, self.zc = g["zf"], g["dzf"], g["zc"]
        elif cfg.zf is not None:
            zf = np.array(cfg.zf, dtype=np.float64)
            self.dzf = np.diff(zf)
            self.zc = 0.5 * (zf[:-1] + zf[1:])
        else:
            s = np.arange(n + 1) / n
            if cfg.gr > 0:
                zf = cfg.lz * (1.0 + np.tanh(cfg.gr * (s - 1.0)) / np.tanh(cfg.gr))
            else:
                zf = cfg.lz * s
            zf[0], zf[-1] = 0.0, cfg.lz
            self.dzf = np.diff(zf)                     # (n) cell widths
            self.zc = 0.5 * (zf[:-1] + zf[1:])         # (n) cell centres
        self.zf = zf                                   # (n+1) faces, zf[0] wall, zf[n] symmetry
        # distance between centres k and k+1 (face k+1); the last uses a mirrored ghost cell
        self.dzc = 0.5 * (self.dzf + np.append(self.dzf[1:], self.dzf[-1]))
        self.dzc_wall = self.dzf[0]                    # centre 0 to its mirrored ghost centre
        self.dx, self.dy = cfg.lx / cfg.nx, cfg.ly / cfg.ny
        self.z_u_det = self.zc[cfg.det_index - 1]      # where u' is sensed
        self.z_w_det = self.zf[cfg.det_index]          # where w' is sensed

    # z-operators as dense float64 matrices (for CN and the Poisson eigen-basis)
    def lap_centre(self, wall: str) -> np.ndarray:
        """d2/dz2 at cell centres; wall='dirichlet' (u=0 ghost) or 'neumann'; top Neumann."""
        n, dzf, dzc = self.cfg.nz, self.dzf, self.dzc
        A = np.zeros((n, n))
        for k in range(n):
            if k < n - 1:
                A[k, k + 1] += 1 / (dzf[k] * dzc[k])
                A[k, k] -= 1 / (dzf[k] * dzc[k])
            if k > 0:
                A[k, k - 1] += 1 / (dzf[k] * dzc[k - 1])
                A[k, k] -= 1 / (dzf[k] * dzc[k - 1])
        if wall == "dirichlet":                        # ghost u[-1] = -u[0]
            A[0, 0] -= 2 / (dzf[0] * self.dzc_wall)
        return A

    def lap_face(self) -> tuple[np.ndarray, np.ndarray]:
        """d2/dz2 at faces 1..n for w (w[n-1]=0 held); returns (A, b) with L w = A w + b w_w."""
        n, dzf, dzc = self.cfg.nz, self.dzf, self.dzc
        A = np.zeros((n, n))
        b = np.zeros(n)
        for k in range(n - 1):
            if k + 1 < n - 1:
                A[k, k + 1] += 1 / (dzc[k] * dzf[k + 1])
            A[k, k] -= 1 / (dzc[k] * dzf[k + 1]) + 1 / (dzc[k] * dzf[k])
            if k > 0:
                A[k, k - 1] += 1 / (dzc[k] * dzf[k])
            else:
                b[0] = 1 / (dzc[0] * dzf[0])
        return A, b


def check_faces(zf, nz: int, lz: float, what: str) -> np.ndarray:
    """The nz+1 wall-normal faces zf as float64, or a SolverError saying what is wrong with them."""
    try:
        z = np.asarray(zf, dtype=np.float64)
    except (TypeError, ValueError):
        raise SolverError(f"{what}: not an array of numbers") from None
    if z.ndim != 1 or z.size != nz + 1:
        raise SolverError(f"{what}: {z.size} faces, expected nz+1 = {nz + 1}")
    if not np.all(np.isfinite(z)):
        raise SolverError(f"{what}: faces are not all finite")
    if not np.all(np.diff(z) > 0):
        raise SolverError(f"{what}: faces are not strictly increasing")
    if abs(z[0]) > 1e-12 * lz or abs(z[-1] - lz) > 1e-9 * lz:
        raise SolverError(f"{what}: faces span [{z[0]:.12g}, {z[-1]:.12g}], expected [0, lz = {lz:g}]")
    return z


def laminar_profile(z: np.ndarray, lz: float = 1.0) -> np.ndarray:
    """Half-channel Poiseuille profile with bulk velocity 1: U = 3(z/H - z^2/(2H^2))."""
    s = z / lz
    return 3.0 * (s - 0.5 * s * s)


# ----------------------------------------------------------------------------------
# Momentum (CaNS mom.f90): neighbours with the boundary ghosts, symmetry-preserving
# advection and diffusion
# ----------------------------------------------------------------------------------
# z-neighbours with the ghost layers of the wall and the symmetry plane. Compiled: a roll along z plus a boundary plane chosen by the plane index, pure
# index arithmetic that inductor fuses into the consumer's kernel. Inductor lowers a torch.cat
# as a ConcatKernel (the shifted field written to memory and read back) on the CPU always, and
# on the GPU unless its inputs and users qualify for its pointwise cat (compiled CPU mfu
# 51 -> 38 ms/step fp64; the GPU is untimed). Eager: the torch.cat, one pass where roll +
# where take three.
_compiling = torch.compiler.is_compiling


def _plane(a):
    """The z index of each plane, shaped to broadcast against a (B, Nz, Ny, Nx) field."""
    return torch.arange(a.shape[1], device=a.device).view(1, -1, 1, 1)


def _zp_c(a):
    """a[k+1] at centres, Neumann (symmetry) ghost a[n] = a[n-1]."""
    if _compiling():
        return torch.where(_plane(a) == a.shape[1] - 1, a, torch.roll(a, -1, 1))
    return torch.cat([a[:, 1:], a[:, -1:]], dim=1)


def _zm_c(a):
    """a[k-1] at centres, no-slip ghost a[-1] = -a[0]."""
    if _compiling():
        return torch.where(_plane(a) == 0, -a, torch.roll(a, 1, 1))
    return torch.cat([-a[:, :1], a[:, :-1]], dim=1)


def _zm_0(a):
    """a[k-1], zero below the first plane (a flux through the wall face that is zero)."""
    if _compiling():
        return torch.where(_plane(a) == 0, 0.0, torch.roll(a, 1, 1))
    return torch.cat([torch.zeros_like(a[:, :1]), a[:, :-1]], dim=1)


def _zm_w(w, ww):
    """w at the face below face k: the wall face carries w_w."""
    if _compiling():
        return torch.where(_plane(w) == 0, ww.unsqueeze(1), torch.roll(w, 1, 1))
    return torch.cat([ww.unsqueeze(1), w[:, :-1]], dim=1)


def _zp_w(w):
    """w at the face above face k; above the symmetry face the mirror -w[n-2] (unused)."""
    if _compiling():
        return torch.where(_plane(w) == w.shape[1] - 1, -torch.roll(w, 1, 1), torch.roll(w, -1, 1))
    return torch.cat([w[:, 1:], -w[:, -2:-1]], dim=1)


def _xp(a):
    return torch.roll(a, -1, -1)


def _xm(a):
    return torch.roll(a, 1, -1)


def _yp(a):
    return torch.roll(a, -1, -2)


def _ym(a):
    return torch.roll(a, 1, -2)


@dataclass(frozen=True, eq=False)
class Stencil:
    """The grid's coefficients in the stencils (CaNS's dxi, dyi, dzci, dzfi, ...): floats, and
    z-profiles (Nz, 1, 1) in the working dtype that broadcast against (B, Nz, Ny, Nx) fields."""
    dxi: float
    dyi: float
    nu: float
    dzfi: torch.Tensor          # 1/dzf_k, the cell widths
    dzci: torch.Tensor          # 1/dzc_k, centre k to centre k+1 (the last to its mirrored ghost)
    dzci_m: torch.Tensor        # 1/dzc_k-1 (at k = 0: to the wall's mirrored ghost centre)
    dzfi_p: torch.Tensor        # 1/dzf_k+1 (the last cell's own)
    # dzf_k/dzc_k and dzf_k+1/dzc_k (they sum to 2): with the 0.25 of the VV fluxes, the
    # volume-weighted face average of u, v times the x- or y-average of w
    rdzm: torch.Tensor
    rdzp: torch.Tensor
    wmask: torch.Tensor         # 1 on the faces 1..Nz-1, 0 on the symmetry face (w = 0 there)

    @staticmethod
    def of(g: "Grid", device, dtype) -> "Stencil":
        col = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype).view(-1, 1, 1)
        dzf_next = np.append(g.dzf[1:], g.dzf[-1])
        return Stencil(dxi=1.0 / g.dx, dyi=1.0 / g.dy, nu=g.cfg.nu, dzfi=col(1 / g.dzf), dzci=col(1 / g.dzc),
                       dzci_m=col(np.concatenate([[1 / g.dzc_wall], 1 / g.dzc[:-1]])), dzfi_p=col(1 / dzf_next),
                       rdzm=col(g.dzf / g.dzc), rdzp=col(dzf_next / g.dzc),
                       wmask=col(np.r_[np.ones(g.cfg.nz - 1), 0.0]))


def momentum_rhs(u, v, w, ww, c: Stencil, explicit_z: bool):
    """CaNS's *_a_vv (advection) and *_d (diffusion): explicit right-hand sides (advection + x/y diffusion [+ z diffusion]) and the
    wall-normal diffusion of the current fields, returned separately for Crank-Nicolson.
    Returns (ru, rv, rw, du, dv, dw); du, dv, dw are None with explicit_z (then in ru, rv, rw)."""
    dxi, dyi, nu = c.dxi, c.dyi, c.nu
    dzfi, dzci, dzci_m = c.dzfi, c.dzci, c.dzci_m
    up, um, vp, vm = _zp_c(u), _zm_c(u), _zp_c(v), _zm_c(v)
    wm = _zm_w(w, ww)
    # u-momentum at (x face, y centre, z centre)
    xpu, xmu = _xp(u), _xm(u)
    vxp = v + _xp(v)
    vym = _ym(v)
    wxp, wmxp = w + _xp(w), wm + _xp(wm)
    ru = (dxi * (0.25 * (u + xmu) * xmu - 0.25 * (u + xpu) * xpu)
          + dyi * (0.25 * (vym + _xp(vym)) * _ym(u) - 0.25 * vxp * _yp(u))
          + dzfi * (0.25 * wmxp * um - 0.25 * wxp * up)
          + nu * (dxi * dxi * (xpu - 2 * u + xmu) + dyi * dyi * (_yp(u) - 2 * u + _ym(u))))
    # v-momentum at (x centre, y face, z centre)
    ypv, ymv = _yp(v), _ym(v)
    uyp = u + _yp(u)
    uxm = _xm(u)
    wyp, wmyp = w + _yp(w), wm + _yp(wm)
    rv = (dxi * (0.25 * (uxm + _yp(uxm)) * _xm(v) - 0.25 * uyp * _xp(v))
          + dyi * (0.25 * (v + ymv) * ymv - 0.25 * (v + ypv) * ypv)
          + dzfi * (0.25 * wmyp * vm - 0.25 * wyp * vp)
          + nu * (dxi * dxi * (_xp(v) - 2 * v + _xm(v)) + dyi * dyi * (ypv - 2 * v + ymv)))
    # w-momentum at (x centre, y centre, z face); u, v interpolated to the face with
    # volume weights (CaNS rdzm/rdzp) so the discrete advection stays skew-symmetric
    rdzm, rdzp = c.rdzm, c.rdzp
    uf = rdzm * u + rdzp * up
    vf = rdzm * v + rdzp * vp
    wp = _zp_w(w)
    ufm = _xm(uf)
    vfm = _ym(vf)
    rw = (dxi * (0.25 * ufm * _xm(w) - 0.25 * uf * _xp(w))
          + dyi * (0.25 * vfm * _ym(w) - 0.25 * vf * _yp(w))
          + dzci * (0.25 * (w + wm) * wm - 0.25 * (w + wp) * wp)
          + nu * (dxi * dxi * (_xp(w) - 2 * w + _xm(w)) + dyi * dyi * (_yp(w) - 2 * w + _ym(w))))
    # wall-normal diffusion (no-slip ghost at the wall, symmetry at the top)
    du = nu * dzfi * ((up - u) * dzci - (u - um) * dzci_m)
    dv = nu * dzfi * ((vp - v) * dzci - (v - vm) * dzci_m)
    dw = nu * dzci * ((wp - w) * c.dzfi_p - (w - wm) * dzfi)
    rw = rw * c.wmask
    dw = dw * c.wmask                                  # the symmetry face stays at w=0
    if explicit_z:
        return ru + du, rv + dv, rw + dw, None, None, None
    return ru, rv, rw, du, dv, dw


# ----------------------------------------------------------------------------------
# z-solves along the wall-normal direction: the Crank-Nicolson and Poisson solves
# that 'auto' picks (choose_z_solves)
# ----------------------------------------------------------------------------------
def choose_z_solves(cfg: Config, device, dtype, compiled: bool) -> tuple[str, str]:
    """(Crank-Nicolson z-solve, Poisson z-solve) of a run, 'auto' resolved to the fastest measured
    (BENCHMARKS.md). CN: on CUDA compiled, the Thomas sweep in float32 (H100, paper grid, B = 1:
    1.856 ms/step against 2.118 for the dense GEMM) and the dense GEMM in float64 (3.386 against
    4.769 for the sweep); compiled on the CPU, the band (mfu fp32: 23 against 59 ms/step dense;
    on the H100 it is L2-bound, 2b+1 shifted plane loads); eager, the dense GEMM. Poisson:
    compiled on the CPU, the sweep (mfu fp64, band CN: 31-33 against 33-38 ms/step eig; equal
    in fp32); else the eigen basis (H100, paper fp32 with the CN sweep: the Poisson sweep cost
    1.17 ms/step more). 'explicit' CN: no implicit z-solve (cfg.implicit_z False)."""
    cuda = torch.device(device).type == "cuda"
    if not cfg.implicit_z:
        cn = "explicit"
    elif cfg.cn_solve != "auto":
        cn = cfg.cn_solve
    elif compiled:
        cn = ("sweep" if dtype == torch.float32 else "dense") if cuda else "band"
    else:
        cn = "dense"
    poisson = cfg.poisson if cfg.poisson != "auto" else ("sweep" if compiled and not cuda else "eig")
    return cn, poisson


def band_matrix(M: np.ndarray, b: int) -> np.ndarray:
    """Diagonals of M as C[j, k] = M[k, k + j - b], j = 0..2b (zero outside the matrix)."""
    n = M.shape[0]
    C = np.zeros((2 * b + 1, n))
    for j in range(2 * b + 1):
        off = j - b
        k = np.arange(max(0, -off), min(n, n - off))
        C[j, k] = M[k, k + off]
    return C


def band_width(Ms, eps: float) -> int:
    """Smallest half-bandwidth b whose dropped entries sum to <= eps/8 in every row of every M:
    (I - cA)^-1 decays geometrically off the diagonal, so the truncation is exact to round-off."""
    n = Ms[0].shape[0]
    i, j = np.indices((n, n))
    for b in range(n):
        if all(np.where(np.abs(i - j) > b, np.abs(M), 0.0).sum(axis=1).max() <= eps / 8 for M in Ms):
            return b
    return n - 1


def apply_band(C, a):
    """sum_j C[j] * a[k + j - b] in z: a (2b+1)-point stencil, fused by the compiler into one
    memory-bound pass instead of a compute-bound dense (Nz x Nz) matmul."""
    b = (C.shape[0] - 1) // 2
    n = a.shape[1]
    ap = torch.nn.functional.pad(a, (0, 0, 0, 0, b, b))
    out = C[b] * a
    for j in range(2 * b + 1):
        if j != b:
            out = out + C[j] * ap[:, j:j + n]
    return out


def zmatmul(M, a, out=None):
    """M (n x n) applied along z of a (B, n, Ny, Nx): one (n x n) @ (n x Ny Nx) GEMM per flow
    (torch.matmul of a 2-D by a 3-D operand goes through transposed copies); out: a contiguous
    buffer of a's shape to write into, other than a."""
    B, n = a.shape[0], a.shape[1]
    a2 = a.reshape(B, n, -1)
    if B == 1:
        r = torch.mm(M, a2[0], out=None if out is None else out.view(n, -1))
    else:
        r = torch.bmm(M.expand(B, n, n), a2, out=None if out is None else out.view(B, n, -1))
    return r.view_as(a) if out is None else out


def thomas_sweeps(lo, di, up):
    """LU of a tridiagonal system along axis 0 (lo[0] and up[-1] unused; trailing axes are
    independent systems): returns (den, cp) of the Thomas sweeps
    y_k = (r_k - lo_k y_k-1) / den_k,  x_k = y_k - cp_k x_k+1."""
    den, cp = np.zeros_like(di), np.zeros_like(di)
    for k in range(di.shape[0]):
        den[k] = di[k] - (lo[k] * cp[k - 1] if k else 0.0)
        cp[k] = up[k] / den[k] if k < di.shape[0] - 1 else 0.0
    return den, cp


def thomas_factors(T: np.ndarray):
    """(lo, cp, deni) of a tridiagonal T: its lower diagonal (lo[0] = 0), the back-substitution
    coefficients cp_k = up_k / den_k (cp[-1] = 0) and the inverse Thomas pivots, in float64."""
    lo, up = np.r_[0.0, np.diag(T, -1)], np.r_[np.diag(T, 1), 0.0]
    den, cp = thomas_sweeps(lo, np.diag(T).copy(), up)
    return lo, cp, 1.0 / den


def tri_sweep(r, lo, cp, deni, scale=None):
    """The Thomas solve along z (dim 1) written out plane by plane,
    y_k = (r_k - lo_k y_k-1) deni_k, x_k = y_k - cp_k x_k+1 (lo: the lower diagonal; deni:
    1/pivot; cp_k = up_k/pivot_k; from float64; all broadcastable against a plane r[:, k]:
    (Nz, 1, 1) for the CN operators, per wavenumber pair for the Poisson). Every statement is
    pointwise over the wall-parallel points, so the compiler fuses the unrolled loop into one
    kernel that reads r once and writes x once, a thread per column, where a dense (Nz x Nz)
    GEMM is compute-bound. cp is its own array, not up_k * deni_k: the back-substitution then
    needs no pivot, which one kernel would otherwise keep live in registers from the forward
    sweep (Nz more values a column). (The Poisson's pivots are spectrum-sized; made on the fly
    in float32 they would cost 1e-5 relative error at the low wavenumbers.) scale: returns
    scale * x, applied in the back-substitution (a free multiply in registers; the Poisson
    folds the inverse FFT's 1/N into it instead of a pass of its own)."""
    n = r.shape[1]
    y = [r[:, 0] * deni[0]]
    for k in range(1, n):
        y.append((r[:, k] - lo[k] * y[k - 1]) * deni[k])
    sc = (lambda a: a) if scale is None else (lambda a: a * scale)
    x = [None] * n
    x[n - 1] = sc(y[n - 1])
    for k in range(n - 2, -1, -1):
        x[k] = sc(y[k]) - cp[k] * x[k + 1]
    return torch.stack(x, dim=1)


def compiled_sweep(nz: int, scale=None):
    """tri_sweep compiled into one kernel; y stays in registers, Nz values a column. Its inductor
    options: an unrolled sweep is 2-5 Nz nodes, which the default max_fusion_size (64) would cut
    into many kernels, each boundary a round trip of the planes through memory; and the spill
    threshold of pointwise autotuning is lifted. Inductor scores a launch configuration that
    spills more than 16 registers as infinitely slow, and when both of its candidates spill, as
    a sweep over Nz planes can, it keeps the first one untimed (512 elements on 2 warps, 8
    columns a thread: torch 2.13's autotune_to_one_config). Without the lifted threshold the CN
    sweep took 95 us a field on the H100, where a tuned 256-element block took 20 us; with it
    (and the precomputed cp) the float32 CN sweep beats the dense GEMM (choose_z_solves)."""
    options = {"max_fusion_size": 8 * nz + 64, "triton.spill_threshold": 1 << 16}
    return torch.compile(functools.partial(tri_sweep, scale=scale), dynamic=False, options=options)


# ----------------------------------------------------------------------------------
# Poisson solver (CaNS solver.f90): FFT in x and y, a z-solve per wavenumber pair
# ----------------------------------------------------------------------------------
def spectral_divide(gr, lam, lxy, scale: float):
    """In place, gr *= scale / (lam_k + lxy_ji), and 0 for the null mode (where the sum is 0):
    the eig Poisson's division of the spectrum, gr = view_as_real of it (B, Nz, Ny, Nx/2+1, 2)."""
    den = lam + lxy
    gr.mul_(torch.where(den == 0, 0.0, scale / den).unsqueeze(-1))
    return gr


class Poisson:
    """Solves D_xx phi + D_yy phi + D_zz phi = f with periodic x, y and homogeneous
    Neumann z; the mean (the null space) is set to zero volume-weighted mean.

    'eig': D_zz = V diag(lam) V^-1 (from the symmetric form D^1/2 L D^-1/2), applied as
    two dense (Nz x Nz) matmuls in physical space around an FFT + pointwise division.
    'sweep': the tridiagonal (Thomas) solve per wavenumber pair, tri_sweep: compiled, one
    memory-bound kernel over the wavenumber pairs, a thread per column; eager, a loop over z."""

    def __init__(self, grid: Grid, device, dtype, method: str = "eig", compiled: bool = False,
                 on_the_fly: bool = False):
        cfg = grid.cfg
        if method not in ("eig", "sweep"):
            raise SolverError(f"Poisson method '{method}': choose 'eig' or 'sweep'")
        self.method, self.nx, self.ny, self.nz = method, cfg.nx, cfg.ny, cfg.nz
        self.on_the_fly = on_the_fly and method == "eig"
        kx = np.arange(cfg.nx // 2 + 1)
        ky = np.fft.fftfreq(cfg.ny, 1.0 / cfg.ny)
        lx = (2 * np.cos(2 * np.pi * kx / cfg.nx) - 2) / grid.dx ** 2
        ly = (2 * np.cos(2 * np.pi * ky / cfg.ny) - 2) / grid.dy ** 2
        lxy = ly[:, None] + lx[None, :]                 # (Ny, Nx/2+1), <= 0
        A = grid.lap_centre("neumann")
        t = lambda a: torch.tensor(a, dtype=dtype, device=device)
        if method == "eig":
            d = np.sqrt(grid.dzf)
            S = (d[:, None] * A) / d[None, :]           # D^1/2 A D^-1/2, symmetric
            S = 0.5 * (S + S.T)
            lam, Q = np.linalg.eigh(S)
            k0 = int(np.argmin(np.abs(lam)))            # the constant (null) mode
            lam[k0] = 0.0
            V = Q / d[:, None]                          # D^-1/2 Q
            Vi = Q.T * d[None, :]                       # Q^T D^1/2
            self.V, self.Vi = t(V), t(Vi)
            self.scale = 1.0 / (cfg.nx * cfg.ny)        # the inverse FFT's 1/N, saving it a pass
            if self.on_the_fly:
                # the eigenvalues of D_xx + D_yy + D_zz, lam_k + lxy_ji, summed in the division's
                # compiled kernel instead of stored (a spectrum-sized array: 2 B/pt in float32, a
                # 14 MiB segment on the paper grid). Both terms are <= 0, so the sum does not
                # cancel; it is exactly zero only for the null mode (lam[k0], lxy[0, 0] exact zeros)
                self.lam, self.lxy = t(lam).view(-1, 1, 1), t(lxy)
                self._divide = torch.compile(spectral_divide, dynamic=False) if compiled else spectral_divide
            else:
                den = lam[:, None, None] + lxy[None]
                den[k0, 0, 0] = 1.0
                inv = self.scale / den
                inv[k0, 0, 0] = 0.0                     # null space -> zero volume mean
                self.inv = t(inv)
        else:
            n = cfg.nz
            lo = np.array([A[k, k - 1] if k > 0 else 0.0 for k in range(n)])
            up = np.array([A[k, k + 1] if k < n - 1 else 0.0 for k in range(n)])
            di = np.diag(A)[:, None, None] + lxy[None]
            lo3 = np.broadcast_to(lo[:, None, None], di.shape).copy()
            up3 = np.broadcast_to(up[:, None, None], di.shape).copy()
            # the singular (0,0) mode: pin phi[0] = 0, the mean is removed afterwards
            di[0, 0, 0], up3[0, 0, 0] = 1.0, 0.0
            self.wz = t(grid.dzf / grid.dzf.sum())
            den, cp = thomas_sweeps(lo3, di, up3)
            deni = 1.0 / den
            deni[0, 0, 0] = 0.0                         # the pinned row: phi[0] of the (0,0) mode = 0
            # coefficients per wavenumber pair, (..., 1) so they broadcast over the real/imaginary
            # pair of the spectrum's real view
            scale = 1.0 / (cfg.nx * cfg.ny)             # the inverse FFT's 1/N, folded into the z-solve
            self._zsolve = compiled_sweep(n, scale) if compiled else \
                functools.partial(tri_sweep, scale=scale)
            self._zargs = (t(lo).view(-1, 1, 1, 1), t(cp)[..., None], t(deni)[..., None])

    def solve(self, f, overwrite: bool = False, scratch=None):
        """phi with D phi = f; overwrite=True lets the solve reuse f's memory (a temporary of
        the caller): every field-sized buffer saved is 4-8 bytes per grid point. scratch: a
        field-sized buffer whose contents are dead (eig: it holds the solve's physical-space
        intermediate instead of a new buffer; phi never aliases it)."""
        if self.method == "eig":
            g = zmatmul(self.Vi, f, out=scratch)
            # f is not needed again: with overwrite it is the caller's temporary, and Python >= 3.11
            # hands a call its argument's only reference, so it is freed here. Then two
            # field-sized buffers are live at once (g and its spectrum, then g and phi), not three
            del f
            gh = torch.fft.rfft2(g)
            if self.on_the_fly:
                self._divide(torch.view_as_real(gh), self.lam, self.lxy, self.scale)
            else:
                gh.mul_(self.inv)
            torch.fft.irfft2(gh, s=(self.ny, self.nx), norm="forward", out=g)   # unscaled: 1/N is in the division
            del gh
            return zmatmul(self.V, g)
        fh = torch.view_as_real(torch.fft.rfft2(f))
        ph = self._zsolve(fh, *self._zargs)
        del fh
        # the (0, 0) mode was pinned at phi[0] = 0: move it to zero volume mean (in place, in
        # eager code: inside a compiled pass it would cost a copy of the whole spectrum)
        p00 = ph[:, :, 0, 0, :]
        p00 -= (p00 * self.wz.view(1, -1, 1)).sum(dim=1, keepdim=True)
        out = f if overwrite else torch.empty_like(f)
        # unscaled (norm="forward"): the 1/N is in the z-solve, where cuFFT's backward norm would
        # cost a multiply pass over the field
        return torch.fft.irfft2(torch.view_as_complex(ph), s=(self.ny, self.nx), norm="forward", out=out)


# ----------------------------------------------------------------------------------
# One RK3 substep (CaNS rk.f90, fillps.f90, correc.f90, updatep.f90)
# ----------------------------------------------------------------------------------
RK_GAMMA = (8.0 / 15.0, 5.0 / 12.0, 3.0 / 4.0)
RK_RHO = (0.0, -17.0 / 60.0, -5.0 / 12.0)


@dataclass(frozen=True, eq=False)
class Substep:
    """The coefficients and z-operators of one RK3 substep (substeps() builds the three). The
    coefficients are 0-d tensors, not Python floats, so that one compiled graph serves all three
    substeps instead of a specialisation each."""
    f1: torch.Tensor            # gamma dt: the weight of this substep's right-hand side
    f2: torch.Tensor            # rho dt: the previous substep's
    f12: torch.Tensor           # (gamma + rho) dt: the pressure gradient's and the projection's
    f12i: torch.Tensor          # 1 / f12
    half: torch.Tensor          # f12 / 2: the explicit half of Crank-Nicolson (0 with explicit z)
    cdiff: torch.Tensor         # nu f12 / 2: the diffusion of phi in the pressure update
    gu: torch.Tensor            # M 1, (Nz, 1, 1): u after the z-solve of a unit uniform increment
    gw: torch.Tensor            # cdiff M b, (Nz, 1, 1): the wall velocity's share of w after the z-solve
    wbulk: torch.Tensor         # (Nz,) float64: U_b after the z-solve from the plane sums of u* before it
    gu_bulk: float              # U_b of gu
    first: bool                 # rho = 0: the previous right-hand side is not read
    zsolve: str                 # the Crank-Nicolson z-solve: 'band', 'dense', 'sweep' or 'explicit' (none)
    # its operators for u, v (cu) and for w (cw): band, the diagonals (2b+1, Nz, 1, 1) of the
    # truncated inverse; dense, the inverse M (Nz, Nz); sweep, the Thomas factors (lo, cp, deni),
    # each (Nz, 1, 1); explicit, None
    cu: typing.Any
    cw: typing.Any


def substeps(g: "Grid", zsolve: str, device, dtype) -> tuple[list[Substep], int | None]:
    """The three substeps of RK3 with the Crank-Nicolson z-solve `zsolve`, and the band's
    half-width (None unless zsolve is 'band'). Per substep, M = (I - cdiff A)^-1 is the implicit
    operator (A: D_zz of u, v at the centres with the no-slip ghost, of w at the faces with
    w = w_w at the wall: D_zz w = A w + b w_w)."""
    cfg, n = g.cfg, g.cfg.nz
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)
    col = lambda a: t(a).view(-1, 1, 1)
    Au, (Aw, bw) = g.lap_centre("dirichlet"), g.lap_face()
    implicit = zsolve != "explicit"
    cds = [0.5 * cfg.nu * (gam + rho) * cfg.dt if implicit else 0.0 for gam, rho in zip(RK_GAMMA, RK_RHO)]
    Ms = [(np.linalg.inv(np.eye(n) - cd * Au), np.linalg.inv(np.eye(n) - cd * Aw)) for cd in cds]
    band = band_width([M for pair in Ms for M in pair], torch.finfo(dtype).eps) if zsolve == "band" else None
    out = []
    for (gam, rho), cd, (Mu, Mw) in zip(zip(RK_GAMMA, RK_RHO), cds, Ms):
        f12 = (gam + rho) * cfg.dt
        cu = cw = None
        if zsolve == "band":
            # the operators as applied: the truncated band (U_b and g_w stay consistent with it)
            keep = np.abs(np.subtract.outer(np.arange(n), np.arange(n))) <= band
            Mu, Mw = np.where(keep, Mu, 0.0), np.where(keep, Mw, 0.0)
            cu, cw = (t(C).view(*C.shape, 1, 1) for C in (band_matrix(Mu, band), band_matrix(Mw, band)))
        elif zsolve == "dense":
            cu, cw = t(Mu), t(Mw)
        elif zsolve == "sweep":
            cu, cw = (tuple(col(x) for x in thomas_factors(np.eye(n) - cd * A)) for A in (Au, Aw))
        gu = Mu.sum(axis=1)
        out.append(Substep(
            f1=t(gam * cfg.dt), f2=t(rho * cfg.dt), f12=t(f12), f12i=t(1.0 / f12),
            half=t(0.5 * f12 if implicit else 0.0), cdiff=t(cd), gu=col(gu), gw=col(cd * Mw @ bw),
            wbulk=torch.as_tensor(Mu.T @ g.dzf / cfg.lz, device=device),
            gu_bulk=float(np.sum(gu * g.dzf) / cfg.lz), first=(rho == 0.0), zsolve=zsolve, cu=cu, cw=cw))
    return out, band


def rk_predictor(u, v, w, p, ww, r, c: Stencil, s: Substep, in_place: bool = False):
    """The predictor of one RK3 substep (CaNS rk.f90),
        u* = u + f1 RHS + f2 RHS_old - f12 grad p + half D_z u,
    RHS the explicit terms and D_z u the wall-normal diffusion, whose other half the implicit
    z-solve takes: the band solve here, the dense and sweep solves after it. One function, so
    that the compiler fuses it and D_z u never reaches memory. r: the previous substep's RHS
    (not read in the first substep, rho = 0); in_place: overwrite r with this substep's (one set
    of RHS buffers lives instead of an old and a new set). Returns (u*, v*, w*, the float64
    plane sums of u* before the z-solve, the new RHS or None when in place)."""
    explicit = s.zsolve == "explicit"
    ru, rv, rw, du, dv, dw = momentum_rhs(u, v, w, ww, c, explicit)
    ruo, rvo, rwo = (0.0, 0.0, 0.0) if s.first else r
    dpz = (_zp_c(p) - p) * c.dzci                     # zero on the top plane
    us = u + s.f1 * ru + s.f2 * ruo - s.f12 * c.dxi * (_xp(p) - p)
    vs = v + s.f1 * rv + s.f2 * rvo - s.f12 * c.dyi * (_yp(p) - p)
    ws = w + s.f1 * rw + s.f2 * rwo - s.f12 * dpz * c.wmask
    if not explicit:
        us = us + s.half * du
        vs = vs + s.half * dv
        ws = ws + s.half * dw
    rhs = (ru, rv, rw)
    if in_place:
        for old, new in zip(r, rhs):
            old.copy_(new)
        rhs = None
    us_sum = us.sum(dim=(-2, -1), dtype=torch.float64)   # for U_b, float64 accumulation
    if s.zsolve == "band":
        us, vs = apply_band(s.cu, us), apply_band(s.cu, vs)
        ws = apply_band(s.cw, ws) + s.gw * ww.unsqueeze(1)
    return us, vs, ws, us_sum, rhs


def divergence(u, v, w, ww, c: Stencil, scale=1.0, gw=None):
    """Discrete divergence at cell centres (CaNS fillps.f90), times scale; gw: w += gw*w_w
    first (the implicit solve's wall term, fused here rather than given its own pass)."""
    if gw is not None:
        w = w + gw * ww.unsqueeze(1)
    return (c.dxi * (u - _xm(u)) + c.dyi * (v - _ym(v)) + c.dzfi * (w - _zm_w(w, ww))) * scale


def correct(u, v, w, p, phi, ww, force, c: Stencil, s: Substep, star=None):
    """The projection u = u* - f12 grad(phi), the uniform body force's velocity increment
    force g_u(z) (force: (B,)), and the pressure update p += phi - cdiff D_z phi (CaNS
    correc.f90, updatep.f90), written in place into u, v, w, p (the state buffers: no copies,
    and a CUDA graph's outputs are its inputs). star: (u*, v*, w*), or None when u* is in u, v, w
    already (each point is read before it is written). After the dense or sweep z-solve w*
    lacks g_w w_w, added here as in divergence."""
    us, vs, ws = (u, v, w) if star is None else star
    if s.zsolve in ("dense", "sweep"):
        ws = ws + s.gw * ww.unsqueeze(1)
    dphz = _zp_c(phi) - phi                            # zero on the top plane
    un = us - s.f12 * c.dxi * (_xp(phi) - phi) + force.view(-1, 1, 1, 1) * s.gu
    vn = vs - s.f12 * c.dyi * (_yp(phi) - phi)
    wn = ws - s.f12 * c.dzci * dphz * c.wmask
    if s.zsolve != "explicit":
        flux = dphz * c.dzci                           # zero flux at the wall and the top
        lap = c.dzfi * (flux - _zm_0(flux))
        pn = p + phi - s.cdiff * lap
    else:
        pn = p + phi
    u.copy_(un)
    v.copy_(vn)
    w.copy_(wn)
    p.copy_(pn)


def plane_sums(u):
    """float64 sums over each z-plane (B, Nz), accumulated without a float64 copy of u."""
    return u.sum(dim=(-2, -1), dtype=torch.float64)


def max_speed(u, v, w, c: Stencil):
    """max of |u|/dx + |v|/dy + |w|/dz per flow (the convective CFL / dt)."""
    return (u.abs() * c.dxi + v.abs() * c.dyi + w.abs() * c.dzci).amax(dim=(1, 2, 3))


# ----------------------------------------------------------------------------------
# The channel: state, time stepping, flow-rate forcing, sensing, energy terms
# ----------------------------------------------------------------------------------
# A flow of at least this many grid points fills an H100 on its own (the paper grid, 6.6 M; the
# mfu is 0.4 M): such flows take the big-flow layout of the step (Channel, big_flow)
BIG_FLOW_POINTS = 2 ** 22
# The transition from the laminar trip overshoots: on the mfu (seed 0, 8 flows, fp32) the CFL climbs
# to 1.5-1.76 around t = 5-6 (Re_tau ~ 200-280) and falls below 1 by t = 9, every flow finite. A
# spin-up from the trip is checked against this instead of cfg.cfl_max; NaN is caught either way.
TRIP_CFL_MAX = 2.0


def big_flow(cfg: Config, device) -> bool:
    """Whether a flow fills the GPU on its own (CUDA, >= BIG_FLOW_POINTS): Channel's default layout."""
    return torch.device(device).type == "cuda" and cfg.nx * cfg.ny * cfg.nz >= BIG_FLOW_POINTS


SCALARS = ("dpdx", "tau_w", "wall_power", "ke_flux", "u_bulk", "cfl")
HEALTH_EVERY = 50   # advance() checks the steps' scalars in groups of at most this many (on the device)


class Channel:
    """B independent half-channel flows on one grid, advanced together.

    flow = Channel(Config.preset('mfu'), batch=8, device='cuda')
    flow.init_laminar(noise=0.3, seed=0); flow.set_wall_velocity(ww); flow.advance(50)
    u_d, w_d = flow.detection_plane(); s = flow.scalars()   # dict of (B,) float64
    """

    def __init__(self, cfg: Config, batch: int = 1, device="cpu", dtype=torch.float64, big: bool | None = None):
        """big: the big-flow layout on or off; None = big_flow(cfg, device), i.e. on for the paper grid
        on CUDA. Forcing it is for tests and benchmarks: it changes memory and speed, not the flow."""
        cfg.check()
        if batch < 1:
            raise SolverError("batch must be >= 1")
        self.cfg, self.B = cfg, batch
        self.device, self.dtype = torch.device(device), dtype
        # The big-flow layout (H100 measurements, BENCHMARKS.md). A batch of big flows steps one
        # flow at a time (paper fp32 B = 24: 1.806 ms a flow against 1.902 with the batch whole;
        # slabs of 2 gained 0.7 % for 1.5 B/pt more and kernels of their own; smaller flows step
        # as one batch: mfu B = 128, 0.121 ms a flow). The new right-hand sides are written over
        # the previous ones (one set of RHS buffers lives instead of two: 12 B/pt in float32)
        # and the eig Poisson makes 1/(lam + lxy) in its division kernel instead of reading a
        # stored spectrum-sized array (2 B/pt): paper fp32 B = 1, 1.851 ms/step and 60.2 B/pt
        # against 1.865 and 62.4 without both; on the mfu batch (B = 128) they were 4-16 %
        # slower. The fields are views of one allocation, which saves the caching allocator's
        # 1 MiB padding of each 25 MiB paper-grid field (small fields are not padded so).
        self.big = big_flow(cfg, self.device) if big is None else bool(big)
        self.chunk = min(batch, cfg.flow_chunk) if cfg.flow_chunk > 0 else (1 if self.big else batch)
        self.grid = g = Grid(cfg)
        on_cuda = self.device.type == "cuda"
        self.use_compile = on_cuda if cfg.compile is None else cfg.compile
        self.use_graph = on_cuda if cfg.cuda_graph is None else (cfg.cuda_graph and on_cuda)
        n = cfg.nz
        self.c = Stencil.of(g, self.device, dtype)
        self.dzf64 = torch.as_tensor(g.dzf, device=self.device, dtype=torch.float64)
        self.cn_mode, self.poisson_mode = choose_z_solves(cfg, self.device, dtype, self.use_compile)
        self.poisson = Poisson(g, self.device, dtype, self.poisson_mode, compiled=self.use_compile,
                               on_the_fly=self.big)
        self.rk, self.cn_band = substeps(g, self.cn_mode, self.device, dtype)
        shape = (batch, n, cfg.ny, cfg.nx)
        # k zeroed fields of b flows; big: views of one allocation (the caching allocator rounds a
        # segment of > 10 MiB up to 2 MiB)
        def fields(k, b):
            if self.big:
                return torch.zeros((k, b) + shape[1:], device=self.device, dtype=dtype).unbind(0)
            return tuple(torch.zeros((b,) + shape[1:], device=self.device, dtype=dtype) for _ in range(k))
        self.u, self.v, self.w, self.p = fields(4, batch)
        # the RK3 right-hand sides, carried between substeps (not between steps: the first
        # substep does not read them, so they are no part of the state or of a restart):
        # replaced each substep, or buffers overwritten in place (big)
        self.rhs_in_place = self.big
        # (one slab's worth: a slab's RHS is dead once the slab has stepped)
        self._r = fields(3, self.chunk) if self.rhs_in_place else (None, None, None)
        self.ww = torch.zeros((batch, cfg.ny, cfg.nx), device=self.device, dtype=dtype)
        self._scal = torch.zeros((batch, len(SCALARS)), device=self.device, dtype=torch.float64)
        self._ub = torch.ones(batch, device=self.device, dtype=torch.float64)   # U_b of the state
        self._speed = torch.zeros(batch, device=self.device, dtype=dtype)
        self.t, self.nstep = 0.0, 0
        # health, per flow, on the device: False from the first step whose scalars are not finite or
        # whose CFL exceeds cfg.cfl_max (checked every step, read by the host only when asked);
        # bad_time / bad_step: the time and step count at the end of that step (NaN / -1 while healthy)
        self.healthy = torch.ones(batch, dtype=torch.bool, device=self.device)
        self.bad_time = torch.full((batch,), math.nan, dtype=torch.float64, device=self.device)
        self.bad_step = torch.full((batch,), -1, dtype=torch.int64, device=self.device)
        self.record = True
        self._log: list[torch.Tensor] = []
        self._graph = None
        self._pred, self._div, self._corr, self._speedf = rk_predictor, divergence, correct, max_speed
        self._psum = plane_sums
        self._cnz = tri_sweep
        if self.use_compile:
            # one process may build channels of several shapes (benchmarks, evaluation):
            # each is a guarded specialisation, so allow more than the default 8
            torch._dynamo.config.recompile_limit = max(64, torch._dynamo.config.recompile_limit)
            comp = functools.partial(torch.compile, dynamic=False)
            self._pred, self._div, self._corr = comp(rk_predictor), comp(divergence), comp(correct)
            self._speedf, self._psum = comp(max_speed), comp(plane_sums)
            self._cnz = compiled_sweep(n)
        self.stats = Statistics(self)

    # ---- initial fields -----------------------------------------------------------
    def init_laminar(self, noise: float = 0.0, seed: int = 0, vortices: float = 0.0):
        """Laminar profile, optionally with a trip: random noise (relative amplitude
        `noise`, damped towards the symmetry plane) and streamwise vortex pairs of
        amplitude `vortices`, made divergence-free by one projection."""
        g, cfg = self.grid, self.cfg
        U = torch.as_tensor(laminar_profile(g.zc, cfg.lz), device=self.device, dtype=self.dtype)
        self.u.copy_(U.view(1, -1, 1, 1).expand_as(self.u))
        self.v.zero_(); self.w.zero_(); self.p.zero_(); self.ww.zero_()
        gen = torch.Generator(device="cpu").manual_seed(seed)
        if noise > 0 or vortices > 0:
            shape = self.u.shape
            zc = torch.as_tensor(g.zc, dtype=torch.float64).view(1, -1, 1, 1)
            env = (zc * (2 - zc)).to(self.device, self.dtype)   # vanishes at the wall
            for a in (self.u, self.v, self.w):
                a += noise * env * torch.randn(shape, generator=gen, dtype=torch.float64).to(self.device, self.dtype)
            if vortices > 0:
                y = (torch.arange(cfg.ny, dtype=torch.float64) + 0.5) * g.dy
                x = (torch.arange(cfg.nx, dtype=torch.float64) + 0.5) * g.dx
                ky = 2 * math.pi * max(1, round(cfg.ly / 1.0)) / cfg.ly
                kx = 2 * math.pi / cfg.lx
                zf = torch.as_tensor(g.zf[1:], dtype=torch.float64).view(1, -1, 1, 1)
                # w = A sin(ky y) z^2 (1-z)^2 (1 + 0.5 cos(kx x)) and a streak in u
                mod = 1 + 0.5 * torch.cos(kx * x).view(1, 1, 1, -1)
                self.w += (vortices * 16 * torch.sin(ky * y).view(1, 1, -1, 1)
                           * (zf * (1 - zf)) ** 2 * mod).to(self.device, self.dtype)
                self.u += (vortices * 4 * torch.cos(ky * y).view(1, 1, -1, 1) * zc * (1 - zc)
                           * mod).to(self.device, self.dtype)
            self.w[:, -1] = 0
        self.project()
        self._hold_bulk()

    def project(self):
        """Make (u, v, w) discretely divergence-free (pressure untouched)."""
        phi = self.poisson.solve(divergence(self.u, self.v, self.w, self.ww, self.c))
        z = torch.zeros(self.B, device=self.device, dtype=self.dtype)
        # the correction with f12 = 1, no force and no diffusion of phi, in place (the buffers
        # may be graph inputs); the pressure update goes to a scratch copy
        s = dataclasses.replace(self.rk[0], f12=1.0, gu=0.0, zsolve="explicit")
        correct(self.u, self.v, self.w, self.p.clone(), phi, self.ww, z, self.c, s)
        self.refresh()

    def _hold_bulk(self):
        ub = self.bulk_velocity()
        self.u += (1.0 - ub).to(self.dtype).view(-1, 1, 1, 1)
        self.refresh()

    def refresh(self):
        """Re-measure the state's U_b (float64); call after writing u directly (e.g. resetting
        one member of the batch), so the next step's forcing accounts for it."""
        self._ub.copy_(self.bulk_velocity())

    # ---- the wall actuation ---------------------------------------------------------
    def set_wall_velocity(self, ww: torch.Tensor, check: bool = True):
        """Hold w_w(x, y) (B, Ny, Nx) at the wall from now on. Its spatial mean must be
        zero to round-off (zero net mass flux); the round-off residual is removed."""
        if ww.shape != self.ww.shape:
            raise SolverError(f"wall field shape {tuple(ww.shape)} != {tuple(self.ww.shape)}")
        ww = ww.to(self.device, self.dtype)
        mean = ww.mean(dim=(-2, -1), dtype=torch.float64)
        if check:
            amp = ww.abs().amax(dim=(-2, -1)).double()
            if not bool(torch.all(mean.abs() <= 64 * torch.finfo(self.dtype).eps * amp)):
                bad = float(mean.abs().max())
                raise SolverError(f"wall velocity has nonzero spatial mean {bad:.3e}: zero net mass flux is required")
        self.ww.copy_(ww - mean.to(self.dtype).view(-1, 1, 1))

    # ---- time stepping ----------------------------------------------------------------
    def _substep(self, s: Substep, st):
        """One RK3 substep of the flows in `st` (views of a slab of the batch), in place in the
        state; st.r: the RHS carried to the next substep. Returns the bulk increment f12*F
        (float64, (flows,)) that counts as pressure gradient."""
        c, cfg = self.c, self.cfg
        # In float32, adding the (nearly uniform) forcing increment to values of one binade
        # rounds them all the same way, leaving U_b off by up to ~5e-8; the next substep
        # removes that defect. Removing it is not a pressure gradient, and would otherwise
        # dominate dp/dx per step (the CaNS single-precision problem), so it is not counted.
        defect = st.ub - 1.0                             # U_b measured when this state was made
        u, v, w, p, ww = st.u, st.v, st.w, st.p, st.ww
        cans = cfg.forcing == "cans"
        if cans:                                         # the wall plane's mean, before u* may overwrite u
            u0 = u[:, 0].mean(dim=(-2, -1), dtype=torch.float64)
        us, vs, ws, us_sum, rhs = self._pred(u, v, w, p, ww, st.r, c, s, self.rhs_in_place)
        if rhs is not None:
            st.r = rhs                                   # the previous set is freed here
        # U_b after the implicit solve, from the plane means before it (M acts in z only):
        # float64 and free of the solve's float32 rounding (elementwise products and sums:
        # a (B, n) @ (n,) matvec launches a split-K GEMM of ~13 us)
        ub = (us_sum * s.wbulk).sum(-1) / (cfg.nx * cfg.ny)
        if s.zsolve == "sweep":
            # one at a time, so each input is freed before the next output is allocated
            us = self._cnz(us, *s.cu)
            vs = self._cnz(vs, *s.cu)
            ws = self._cnz(ws, *s.cw)
        elif s.zsolve == "dense":
            # the state's u, v, w are dead from the predictor to the correction, which writes
            # them without reading them: the GEMMs write u* there, so u*, v*, w* hold no buffers
            # of their own through the Poisson phase (3 fields: 12 B/pt in fp32)
            us = zmatmul(s.cu, us, u)
            vs = zmatmul(s.cu, vs, v)
            ws = zmatmul(s.cw, ws, w)
        # after these two z-solves w* lacks g_w w_w, fused into the next two passes
        gw = s.gw if s.zsolve in ("dense", "sweep") else None
        if cans:
            # CaNS: f = 1 - <u*>, u* with the whole explicit z-diffusion D u, i.e. the predictor's u*
            # (which holds half of it) plus the other half; the volume mean of D u is the wall term
            # -2 nu <u_0> / (dzf_0 H) (the interior fluxes cancel, the symmetry plane has none)
            ubs = (us_sum * self.dzf64).sum(-1) / (cfg.nx * cfg.ny * cfg.lz)
            inc = 1.0 - (ubs - s.half.double() * (2 * cfg.nu / (self.grid.dzf[0] * cfg.lz)) * u0)
        else:
            # uniform body force F holding U_b = 1: its velocity increment is f12 F g_u(z)
            inc = (1.0 - ub) / s.gu_bulk                 # = f12 F
        # without u* in the state, the state's u is dead until the correction: the Poisson's scratch
        phi = self.poisson.solve(self._div(us, vs, ws, ww, c, s.f12i, gw), overwrite=True,
                                 scratch=None if us is u else u)
        star = None if us is u else (us, vs, ws)         # u* in the state: the correction updates it in place
        self._corr(u, v, w, p, phi, ww, inc.to(self.dtype), c, s, star)
        del us, vs, ws, star, phi
        # U_b of the new state (in place: graph-safe)
        st.ub.copy_(self._bulk(u))
        return inc if cans else inc + defect            # CaNS counts all of f in dp/dx

    def _slab(self, lo: int, hi: int):
        """The per-flow state of flows lo..hi-1: views (contiguous: the batch dimension leads)."""
        sl = slice(lo, hi)
        r = tuple(a[:hi - lo] for a in self._r) if self.rhs_in_place else (None, None, None)
        return SimpleNamespace(u=self.u[sl], v=self.v[sl], w=self.w[sl], p=self.p[sl], ww=self.ww[sl],
                               ub=self._ub[sl], r=r)

    def _step_impl(self):
        # the batch in slabs of flow_chunk flows, one after the other: each slab's intermediates
        # (the RK right-hand sides, u*, the Poisson's) are freed before the next slab allocates
        # its own, so the scratch is one slab's; unless written in place, the RHS lives only in the step
        forces = []
        for lo in range(0, self.B, self.chunk):
            st = self._slab(lo, min(lo + self.chunk, self.B))
            force = 0.0
            for s in self.rk:
                force = force + self._substep(s, st)
            forces.append(force)
            del st
        force = forces[0] if len(forces) == 1 else torch.cat(forces)
        self._speed.copy_(self._speedf(self.u, self.v, self.w, self.c))   # CFL of the new state
        self._update_scalars(-force / self.cfg.dt)

    def _update_scalars(self, dpdx):
        g = self.grid
        u0 = self.u[:, 0]
        tau = (2 * self.cfg.nu / g.dzf[0]) * u0.mean(dim=(-2, -1), dtype=torch.float64)
        p0 = self.p[:, 0]
        wp = -(self.ww * p0).mean(dim=(-2, -1), dtype=torch.float64)
        ke = 0.5 * (self.ww ** 3).mean(dim=(-2, -1), dtype=torch.float64)
        cfl = self.cfg.dt * self._speed.double()
        self._scal.copy_(torch.stack([dpdx, tau, wp, ke, self._ub, cfl], dim=1))

    def advance(self, nsteps: int = 1):
        """Advance every flow by nsteps fixed steps with the current wall field. Every step's
        scalars are checked on the device (healthy, bad_time, bad_step); nothing here waits
        for the GPU."""
        t0, n0, steps = self.t, self.nstep, []
        for _ in range(nsteps):
            if self.use_graph:
                self._graph_step()
            else:
                self._step_impl()
            self.t += self.cfg.dt
            self.nstep += 1
            steps.append(self._scal.clone())            # the log's copy, checked below
            if self.record:
                self._log.append(steps[-1])
            self.stats.maybe_accumulate()
            if len(steps) == HEALTH_EVERY:              # a few small kernels per HEALTH_EVERY steps
                self._check_health(torch.stack(steps), t0, n0)
                t0, n0, steps = self.t, self.nstep, []
        if steps:
            self._check_health(torch.stack(steps), t0, n0)

    def _check_health(self, scal, t0: float, n0: int):
        """scal: (n, B, len(SCALARS)) of the steps n0+1 .. n0+n just taken (from time t0)."""
        ok = torch.isfinite(scal).all(dim=2) & (scal[:, :, 5] <= self.cfg.cfl_max)   # (n, B)
        first = (~ok).to(torch.int8).argmax(dim=0)      # the first bad step of each flow (0 if none)
        new = self.healthy & ~ok.all(dim=0)
        k = first.to(torch.int64) + 1
        self.bad_step.copy_(torch.where(new, n0 + k, self.bad_step))
        self.bad_time.copy_(torch.where(new, t0 + k.double() * self.cfg.dt, self.bad_time))
        self.healthy &= ~new

    def _graph_step(self):
        if self._graph is None:
            # warm up (compilation, cuFFT plans, cuBLAS handles) on a side stream, then
            # capture one whole step; the state tensors are the graph's static buffers,
            # updated in place, so a replay needs no copies
            st = torch.cuda.Stream()
            st.wait_stream(torch.cuda.current_stream())
            bufs = (self.u, self.v, self.w, self.p, self._ub)
            saved = [a.clone() for a in bufs]
            with torch.cuda.stream(st):
                for _ in range(3):
                    self._step_impl()
            torch.cuda.current_stream().wait_stream(st)
            for a, b in zip(bufs, saved):
                a.copy_(b)
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g):
                self._step_impl()
            self._graph = g
            # cuBLAS keeps a workspace per (handle, stream), 32 MiB at PyTorch's default size:
            # the default stream's, the warm-up stream's and the capture's (in the graph's
            # private pool). H100 memory snapshots at that size show three 32 MiB segments
            # (15 B/pt of the paper grid at B = 1) in every variant with GEMMs and none in the
            # all-sweep one. Replays use only the captured workspace, which the private pool
            # keeps; the map is cleared here (as inductor's CUDA-graph trees do) so the other two
            # can be released, and an eager GEMM later makes one anew. (The release has no GPU
            # timing of its own.)
            if hasattr(torch._C, "_cuda_clearCublasWorkspaces"):
                torch._C._cuda_clearCublasWorkspaces()
        self._graph.replay()

    # ---- diagnostics --------------------------------------------------------------
    def bulk_velocity(self) -> torch.Tensor:
        """U_b per flow (B,), accumulated in float64."""
        return self._bulk(self.u)

    def _bulk(self, u):
        cfg = self.cfg
        return (self._psum(u) * self.dzf64).sum(-1) / (cfg.nx * cfg.ny * cfg.lz)

    def max_divergence(self) -> torch.Tensor:
        d = divergence(self.u, self.v, self.w, self.ww, self.c)
        return d.abs().amax(dim=(1, 2, 3)).double()

    def scalars(self) -> dict:
        """Last step's per-flow scalars, each (B,) float64: dpdx (mean pressure gradient),
        tau_w (mean wall shear), wall_power W_w = -<w_w p_wall> (the paper's Eq. powers),
        ke_flux = <w_w^3>/2, u_bulk, cfl."""
        return {k: self._scal[:, i] for i, k in enumerate(SCALARS)}

    def pop_log(self) -> dict:
        """Per-step scalars since the last call, each (nsteps, B) float64; clears the log."""
        if not self._log:
            return {k: torch.zeros((0, self.B), dtype=torch.float64) for k in SCALARS}
        a = torch.stack(self._log)
        self._log = []
        return {k: a[:, :, i] for i, k in enumerate(SCALARS)}

    def kinetic_energy(self) -> torch.Tensor:
        """Volume-averaged kinetic energy per flow (B,): u, v weighted by dzf, w by dzc."""
        m = lambda a: a.mean(dim=(-2, -1), dtype=torch.float64)
        dzc = torch.as_tensor(self.grid.dzc, device=self.device, dtype=torch.float64).clone()
        dzc[-1] = 0.0                                   # the symmetry face (w = 0)
        e = (m(self.u ** 2) + m(self.v ** 2)) @ self.dzf64 + m(self.w ** 2) @ dzc
        return 0.5 * e / self.cfg.lz

    def energy_rates(self) -> dict:
        """Semi-discrete kinetic-energy budget at the current state, per unit volume (B,):
        advection (net KE flux through the wall, ~ <w_w^3>/2 / H), pressure (work of the wall
        pressure, <p_wall w_w> / H: the discrete identity sum u.grad p = -<p0 w_w> holds for a
        divergence-free field), dissipation (-sum u.D u >= 0), pumping (-dpdx U_b). Their sum
        (pumping + pressure + advection - dissipation) is dE/dt."""
        c = self.c
        ru, rv, rw, du, dv, dw = momentum_rhs(self.u, self.v, self.w, self.ww, c, False)
        ra, rva, rwa = momentum_rhs(self.u, self.v, self.w, self.ww, dataclasses.replace(c, nu=0.0), False)[:3]
        dzc = torch.as_tensor(self.grid.dzc, device=self.device, dtype=torch.float64).clone()
        dzc[-1] = 0.0
        m = lambda a: a.mean(dim=(-2, -1), dtype=torch.float64)
        dot = lambda a, b, cc: (m(self.u * a) + m(self.v * b)) @ self.dzf64 + m(self.w * cc) @ dzc
        adv = dot(ra, rva, rwa) / self.cfg.lz
        diff = dot(ru - ra + du, rv - rva + dv, rw - rwa + dw) / self.cfg.lz
        dpz = (_zp_c(self.p) - self.p) * c.dzci
        gp = dot(c.dxi * (_xp(self.p) - self.p), c.dyi * (_yp(self.p) - self.p), dpz * c.wmask)
        return dict(advection=adv, pressure=-gp / self.cfg.lz, dissipation=-diff,
                    pumping=-self._scal[:, 0] * self.bulk_velocity())

    def detection_plane(self, index: int | None = None):
        """(u', w') at the detection plane, each (B, Ny, Nx), fluctuations about the plane
        mean. CaNS 1-based index k: u at the cell centre zc[k-1] (x face, y centre), w at the
        face zf[k] (x centre, y centre), i.e. the same storage index of both arrays."""
        k = (self.cfg.det_index if index is None else index) - 1
        u, w = self.u[:, k], self.w[:, k]
        return u - u.mean(dim=(-2, -1), keepdim=True), w - w.mean(dim=(-2, -1), keepdim=True)

    def wall_shear(self) -> torch.Tensor:
        """Wall shear stress field nu du/dz|_wall (B, Ny, Nx) at the u locations."""
        return (2 * self.cfg.nu / self.grid.dzf[0]) * self.u[:, 0]

    def wall_pressure(self) -> torch.Tensor:
        """Pressure at the first cell centre (B, Ny, Nx): the discrete wall pressure of the
        energy budget (the Neumann ghost equals it)."""
        return self.p[:, 0]

    # ---- state for checkpoints ------------------------------------------------------
    def state(self) -> dict:
        return dict(u=self.u, v=self.v, w=self.w, p=self.p, ww=self.ww)

    def load_state(self, fields: dict, t: float = 0.0, nstep: int = 0):
        for k in ("u", "v", "w", "p"):
            a = torch.as_tensor(fields[k])
            if a.dim() == 3:
                a = a.unsqueeze(0).expand(self.B, *a.shape)
            if a.shape != self.u.shape:
                raise SolverError(f"field {k} has shape {tuple(a.shape)}, expected {tuple(self.u.shape)}")
            getattr(self, k).copy_(a.to(self.device, self.dtype))
        if fields.get("ww") is not None:
            a = torch.as_tensor(fields["ww"])
            if a.dim() == 2:
                a = a.unsqueeze(0).expand(self.B, *a.shape)
            self.ww.copy_(a.to(self.device, self.dtype))
        else:
            self.ww.zero_()                             # a state without a wall field: uncontrolled
        self.t, self.nstep = float(t), int(nstep)
        self.healthy.fill_(True)                        # a new state: its health is its own
        self.bad_time.fill_(math.nan)
        self.bad_step.fill_(-1)
        self.refresh()


# ----------------------------------------------------------------------------------
# Running statistics on the GPU (float64 accumulators of plane means)
# ----------------------------------------------------------------------------------
class Statistics:
    """Plane-averaged first and second moments at cell centres, accumulated every
    `every` steps once `start()` is called. Velocities are interpolated to cell
    centres (u in x, v in y, w in z) before the products are formed."""

    NAMES = ("U", "V", "W", "P", "uu", "vv", "ww", "uv", "uw", "vw")

    def __init__(self, flow: Channel):
        self.flow, self.every, self.on = flow, 10, False
        self.reset()

    def reset(self):
        f = self.flow
        self.sum = torch.zeros((f.B, len(self.NAMES), f.cfg.nz), device=f.device, dtype=torch.float64)
        self.n = 0

    def start(self, every: int = 10):
        self.every, self.on = every, True

    def maybe_accumulate(self):
        if self.on and self.flow.nstep % self.every == 0:
            self.accumulate()

    def accumulate(self):
        f = self.flow
        uc = 0.5 * (f.u + _xm(f.u))
        vc = 0.5 * (f.v + _ym(f.v))
        wc = 0.5 * (f.w + _zm_w(f.w, f.ww))
        m = lambda a: a.mean(dim=(-2, -1), dtype=torch.float64)
        self.sum += torch.stack([m(uc), m(vc), m(wc), m(f.p), m(uc * uc), m(vc * vc), m(wc * wc),
                                 m(uc * vc), m(uc * wc), m(vc * wc)], dim=1)
        self.n += 1

    def pop(self) -> tuple[torch.Tensor, int]:
        """(sums (B, 10, Nz) float64, number of samples) since the last pop; resets both.
        For callers that accumulate windows of their own (evaluate.py)."""
        out = (self.sum.clone(), self.n)
        self.sum.zero_()
        self.n = 0
        return out

    def profiles(self) -> dict:
        """Time-averaged profiles (B, Nz) numpy: means and Reynolds stresses <a'b'>."""
        if self.n == 0:
            raise SolverError("no statistics accumulated")
        s = (self.sum / self.n).cpu().numpy()
        d = {k: s[:, i] for i, k in enumerate(self.NAMES)}
        U, V, W = d["U"], d["V"], d["W"]
        for k, (a, b) in dict(uu=(U, U), vv=(V, V), ww=(W, W), uv=(U, V), uw=(U, W), vw=(V, W)).items():
            d[k] = d[k] - a * b
        return d


# ----------------------------------------------------------------------------------
# I/O: HDF5 restart files (+ XDMF sidecar), grid files, CaNS binary restart files
# ----------------------------------------------------------------------------------
def atomic_write(path, write, fsync: bool = False):
    """Write the file at `path` whole or not at all: write(tmp) writes it under the temporary name
    path + '.tmp' (a name, so h5py, torch.save, numpy and open all take it; matplotlib needs its
    format= then), which replaces path in one os.replace. The folder is made when missing; fsync
    flushes the file to the disk first; a write that fails leaves no temporary file behind."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    try:
        write(tmp)
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def file_sha256(path: str) -> str:
    """sha256 of a file's bytes, read in 1 MiB pieces (a bank, a policy checkpoint)."""
    import hashlib
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_compile_cache(path: str) -> bool:
    """Read torch.compile's portable cache (torch.compiler.save_cache_artifacts) written by an earlier
    run on the same GPU architecture and torch version: the kernels it holds are loaded instead of
    rebuilt, so a fresh machine skips most of the compile. A missing or unusable file only costs the
    full compile (a message says why); True when it was loaded."""
    if not path or not os.path.isfile(path):
        return False
    try:
        with open(path, "rb") as f:
            info = torch.compiler.load_cache_artifacts(f.read())
    except Exception as e:   # a foreign torch version, a truncated file: compile from scratch
        info, why = None, f"{type(e).__name__}: {e}"
    else:
        why = "unreadable: torch's warning above says why"
    if info is None:
        print(f"compile cache {path} not used ({why})")
        return False
    print(f"compile cache {path} loaded ({os.path.getsize(path) / 2**20:.1f} MiB)")
    return True


def save_compile_cache(path: str) -> bool:
    """Write what this process compiled (and loaded) as one portable cache file, atomically, for
    load_compile_cache on the next machine; True when there was something to write."""
    if not path:
        return False
    try:
        art = torch.compiler.save_cache_artifacts()
    except Exception as e:
        print(f"compile cache not written ({type(e).__name__}: {e})")
        return False
    if art is None:
        return False

    def write(tmp):
        with open(tmp, "wb") as fh:
            fh.write(art[0])
    atomic_write(path, write)
    print(f"compile cache {path} written ({len(art[0]) / 2**20:.1f} MiB)")
    return True


def field_sha256(f: dict) -> str:
    """Content checksum of member 0 of a field's u, v, w, p as stored: the initial state every
    candidate starts from, recorded in es_state.pt (a regenerated field need not be bit-identical)."""
    import hashlib
    h = hashlib.sha256()
    for k in ("u", "v", "w", "p"):
        x = np.ascontiguousarray(np.asarray(f[k][0]))
        h.update(k.encode() + str(x.dtype).encode() + str(x.shape).encode())
        h.update(x.tobytes())
    return h.hexdigest()


def write_text(path, text: str):
    """A text file, written atomically (atomic_write)."""
    def write(tmp):
        with open(tmp, "w") as fh:
            fh.write(text)
    atomic_write(path, write)


def write_json(path, obj, indent: int | None = 2):
    """Strict JSON (strict_json: NaN and inf as null, numpy scalars as Python's), atomically."""
    write_text(path, json.dumps(strict_json(obj), indent=indent, allow_nan=False) + "\n")


def save_field(path: str, flow: Channel, extra: dict | None = None, arrays: dict | None = None):
    """Write all B flows (u, v, w, p, w_w in the flow's precision) with grid, config and time to HDF5,
    atomically, plus an XDMF sidecar (member 0) that ParaView opens. `extra` goes to attributes,
    `arrays` to datasets under run/ (a long run's accumulators, so --resume loses nothing)."""
    import h5py
    g = flow.grid

    def write(tmp):
        with h5py.File(tmp, "w") as h:
            for k, a in flow.state().items():
                h.create_dataset(k, data=a.detach().cpu().numpy())   # the flow's own precision
            h.create_dataset("grid/zf", data=g.zf)
            h.create_dataset("grid/zc", data=g.zc)
            h.create_dataset("grid/dzf", data=g.dzf)         # as the run used them (read_grid reads all three)
            h.attrs["config"] = json.dumps(dataclasses.asdict(flow.cfg))
            h.attrs["time"] = flow.t
            h.attrs["step"] = flow.nstep
            h.attrs["layout"] = ("arrays (B, Nz, Ny, Nx); u at x faces, v at y faces, w at z faces "
                                 "zf[1..Nz] (w[:, k] at zf[k+1]), p at centres; ww = wall w at zf[0]")
            for k, v in (extra or {}).items():
                h.attrs[k] = v
            for k, v in (arrays or {}).items():
                h.create_dataset("run/" + k, data=torch.as_tensor(v).detach().cpu().numpy())
    atomic_write(path, write)
    _write_xdmf(path, flow)


def _write_xdmf(path: str, flow: Channel):
    cfg, g = flow.cfg, flow.grid
    x = (np.arange(cfg.nx) + 0.5) * g.dx
    y = (np.arange(cfg.ny) + 0.5) * g.dy
    base = os.path.basename(path)
    coords = path + ".coords.h5"
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w") as h:
            h["x"], h["y"], h["z"] = x, y, g.zc
    atomic_write(coords, write)
    dims = f"{cfg.nz} {cfg.ny} {cfg.nx}"
    items = "".join(
        f'<Attribute Name="{k}" Center="Node"><DataItem ItemType="HyperSlab" Dimensions="{dims}" Type="HyperSlab">'
        f'<DataItem Dimensions="3 4" Format="XML">0 0 0 0 1 1 1 1 1 {dims}</DataItem>'
        f'<DataItem Dimensions="{flow.B} {dims}" NumberType="Float" Precision="8" Format="HDF">{base}:/{k}</DataItem>'
        f'</DataItem></Attribute>' for k in ("u", "v", "w", "p"))
    cb = os.path.basename(coords)
    xml = (f'<?xml version="1.0"?><Xdmf Version="3.0"><Domain><Grid Name="channel" GridType="Uniform">'
           f'<Topology TopologyType="3DRectMesh" Dimensions="{dims}"/><Geometry GeometryType="VXVYVZ">'
           f'<DataItem Dimensions="{cfg.nx}" NumberType="Float" Precision="8" Format="HDF">{cb}:/x</DataItem>'
           f'<DataItem Dimensions="{cfg.ny}" NumberType="Float" Precision="8" Format="HDF">{cb}:/y</DataItem>'
           f'<DataItem Dimensions="{cfg.nz}" NumberType="Float" Precision="8" Format="HDF">{cb}:/z</DataItem>'
           f'</Geometry><Time Value="{flow.t}"/>{items}</Grid></Domain></Xdmf>\n')
    write_text(path + ".xmf", xml)


# A compact bank (pretrain_marl.save_bank) keeps u, v, w as int16: round(a / BANK_QUANTUM) differenced
# along y. Neighbours in y differ far less than the values, so gzip packs the 7-member mfu bank into
# 6.5 MiB, against 10.9 for float16; every value is exact to BANK_QUANTUM / 2 (U_b units), and the
# projection on load removes the rounding's divergence. No p: it starts at zero.
BANK_QUANTUM = 2.5e-4


def pack_compact(a) -> np.ndarray:
    """(..., Ny, Nx) float -> int16 y-differences of round(a / BANK_QUANTUM)."""
    q = np.rint(np.asarray(a, dtype=np.float64) / BANK_QUANTUM).astype(np.int64)
    d = np.diff(q, axis=-2, prepend=0)
    if np.abs(d).max(initial=0) > np.iinfo(np.int16).max:
        raise SolverError("field too rough for a compact bank: a y-difference exceeds "
                          f"{np.iinfo(np.int16).max * BANK_QUANTUM:.1f} U_b")
    return d.astype(np.int16)


def _read_velocity(ds) -> np.ndarray:
    """A field's u, v or w dataset as written: float32/64 as is, a compact bank's int16 unpacked."""
    if ds.dtype == np.int16:
        return np.cumsum(ds[...].astype(np.int64), axis=-2) * float(ds.attrs["quantum"])
    return ds[...]


def load_field(path: str) -> dict:
    """Read an HDF5 field written by save_field: {u, v, w, p, ww, config, time, step, run, grid};
    grid: {zf, dzf, zc} of the run that wrote it (read_grid), also for files older than grid/dzf."""
    import h5py
    if not os.path.isfile(path):
        raise SolverError(f"field file not found: {path}")
    try:
        with h5py.File(path, "r") as h:
            out = {k: _read_velocity(h[k]) for k in ("u", "v", "w")}
            out["p"] = np.asarray(h["p"]) if "p" in h else np.zeros_like(out["u"])
            out["ww"] = np.asarray(h["ww"]) if "ww" in h else None
            out["config"] = json.loads(h.attrs["config"])
            out["time"], out["step"] = float(h.attrs.get("time", 0.0)), int(h.attrs.get("step", 0))
            out["run"] = {k: np.asarray(v) for k, v in h["run"].items()} if "run" in h else {}
            has_grid = "grid/zf" in h
    except (OSError, KeyError, ValueError) as e:
        raise SolverError(f"corrupt or incomplete field file {path}: {e}") from None
    shp = out["u"].shape
    if any(out[k].shape != shp for k in ("v", "w", "p")) or len(shp) != 4:
        raise SolverError(f"inconsistent field shapes in {path}")
    if out["ww"] is None:
        out["ww"] = np.zeros((shp[0], shp[2], shp[3]))
    if has_grid:
        out["grid"] = read_grid(path, shp[1], float(out["config"].get("lz", 1.0)))
    else:                                               # a bank written without its grid: the config's
        g = Grid(Config(**{k: v for k, v in out["config"].items() if k in Config.__dataclass_fields__}))
        out["grid"] = dict(zf=g.zf, dzf=g.dzf, zc=g.zc)
    return out


def read_grid(path: str, nz: int | None = None, lz: float = 1.0) -> dict:
    """Read a wall-normal grid: {zf (nz+1 faces), dzf (nz widths), zc (nz centres)}, float64.
    path: CaNS's grid.bin (stream of dzc, dzf, zc, zf over k = 1..nz; zf[0] = 0 is implicit) or
    grid.out (text rows 0, zf, zc, dzf, dzc over k = 0..nz+1): dzf and zc as CaNS has them (CaNS
    sums zf and zc up from the widths, so diff(zf) need not equal its dzf to the last bit);
    a field file of save_field (.h5, grid/zf and grid/dzf); a .npy or text file of the nz+1 faces
    (dzf = diff(zf), zc the face midpoints). nz: the expected cell count (None: from the file)."""
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise SolverError(f"grid file not found: {path}")
    zc = dzf = None
    try:
        if path.endswith(".bin"):
            raw = np.fromfile(path, dtype=np.float64)
            n = raw.size // 4 if nz is None else nz
            if n < 1 or raw.size != 4 * n:
                raise SolverError(f"grid file {name}: {raw.size} float64 values, expected 4 nz = {4 * n} "
                                  "(CaNS grid.bin: dzc, dzf, zc, zf over k = 1..nz)")
            dzf, zc = raw[n:2 * n].copy(), raw[2 * n:3 * n].copy()
            zf = np.concatenate([[0.0], raw[3 * n:]])
        elif path.endswith((".h5", ".hdf5")):
            import h5py
            with h5py.File(path, "r") as h:
                zf = np.asarray(h["grid/zf"], dtype=np.float64)
                dzf = np.asarray(h["grid/dzf"], dtype=np.float64) if "grid/dzf" in h else None
                zc = np.asarray(h["grid/zc"], dtype=np.float64) if "grid/zc" in h else None
        elif path.endswith(".npy"):
            zf = np.load(path, allow_pickle=False).astype(np.float64)
        else:
            a = np.loadtxt(path, dtype=np.float64, ndmin=2)
            if a.shape[1] == 5:                          # CaNS grid.out, k = 0..nz+1
                zf, zc, dzf = a[:-1, 1].copy(), a[1:-1, 2].copy(), a[1:-1, 3].copy()
            elif a.shape[1] == 1 or a.shape[0] == 1:
                zf = a.reshape(-1)
            else:
                raise SolverError(f"grid file {name}: {a.shape[0]}x{a.shape[1]} table; expected one face per "
                                  "line or CaNS's grid.out (5 columns)")
    except SolverError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise SolverError(f"unreadable grid file {name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    if zf.ndim != 1:
        raise SolverError(f"grid file {name}: expected a one-dimensional list of faces")
    n = zf.size - 1 if nz is None else nz
    zf = check_faces(zf, n, lz, f"grid file {name}")
    for what, a in (("dzf", dzf), ("zc", zc)):
        if a is not None and a.shape != (n,):
            raise SolverError(f"grid file {name}: {what} has {a.size} values, expected nz = {n}")
    if dzf is None:
        dzf = np.diff(zf)
    elif not (np.all(dzf > 0) and np.allclose(np.cumsum(dzf), zf[1:], rtol=0, atol=1e-12 * lz)):
        raise SolverError(f"grid file {name}: cell widths dzf do not add up to the faces zf")
    if zc is None:
        zc = 0.5 * (zf[:-1] + zf[1:])
    elif not np.allclose(zc, 0.5 * (zf[:-1] + zf[1:]), rtol=0, atol=1e-12 * lz):
        raise SolverError(f"grid file {name}: cell centres zc are not midway between the faces")
    return dict(zf=zf, dzf=dzf, zc=zc)


def write_grid(path: str, grid: "Grid"):
    """Write a grid as CaNS's grid.bin (dzc, dzf, zc, zf over k = 1..nz, float64 stream), which
    read_grid (and Config.grid_file) reads back exactly."""
    def write(tmp):
        with open(tmp, "wb") as fh:
            for a in (grid.dzc, grid.dzf, grid.zc, grid.zf[1:]):
                fh.write(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    atomic_write(path, write)


def write_cans(path: str, flow: Channel, member: int = 0, layout: str = "single"):
    """Write one flow as a CaNS restart: layout 'single' writes fld.bin (u, v, w, p, then
    time and step; the paper's fork), 'split' writes fld_u.bin ... fld_p.bin (current
    CaNS), each float64 Fortran-order interior arrays (nx, ny, nz) without ghosts."""
    arrs = {k: getattr(flow, k)[member].detach().double().cpu().numpy() for k in "uvwp"}
    tail = np.array([flow.t, float(flow.nstep)])
    # (Nz, Ny, Nx) C-order is the memory of a Fortran (nx, ny, nz) array
    def writer(keys):
        def write(tmp):
            with open(tmp, "wb") as fh:
                for k in keys:
                    fh.write(np.ascontiguousarray(arrs[k]).tobytes())
                fh.write(tail.tobytes())
        return write
    if layout == "single":
        atomic_write(path, writer("uvwp"))
    elif layout == "split":
        root, ext = os.path.splitext(path)
        for k in "uvwp":
            atomic_write(f"{root}_{k}{ext or '.bin'}", writer(k))
    else:
        raise SolverError(f"unknown CaNS layout '{layout}'")


def read_cans(path: str, nx: int, ny: int, nz: int) -> dict:
    """Read a CaNS restart (fld.bin, or fld_u.bin with its siblings fld_v/w/p.bin);
    returns {u, v, w, p} as (Nz, Ny, Nx) float64 arrays, time and step."""
    n = nx * ny * nz
    root, ext = os.path.splitext(path)
    split = root.endswith("_u")
    files = {k: f"{root[:-2]}_{k}{ext}" for k in "uvwp"} if split else None
    out = {}
    try:
        if split:
            for k, pth in files.items():
                raw = np.fromfile(pth, dtype=np.float64)
                if raw.size != n + 2:
                    raise SolverError(f"{pth}: {raw.size} values, expected {n + 2} for {nx}x{ny}x{nz}")
                out[k] = raw[:n].reshape(nz, ny, nx)
                out["time"], out["step"] = float(raw[n]), int(raw[n + 1])
        else:
            raw = np.fromfile(path, dtype=np.float64)
            if raw.size != 4 * n + 2:
                raise SolverError(f"{path}: {raw.size} values, expected {4 * n + 2} for {nx}x{ny}x{nz}")
            for i, k in enumerate("uvwp"):
                out[k] = raw[i * n:(i + 1) * n].reshape(nz, ny, nx)
            out["time"], out["step"] = float(raw[4 * n]), int(raw[4 * n + 1])
    except FileNotFoundError as e:
        raise SolverError(f"CaNS file not found: {e.filename}") from None
    return out


def regrid_z(fields: dict, src: Grid, dst: Grid) -> dict:
    """Interpolate a field linearly in z from one wall-normal grid to another (e.g. the mfu's
    gr = 1.5 onto the paper's gr = 1.8): u, v, p at cell centres, w at faces (w = 0 at the
    wall and at the symmetry plane). Divergence is restored by the caller's projection."""
    from scipy.interpolate import interp1d
    out = dict(fields)
    for k in ("u", "v", "p"):
        a = np.asarray(fields[k])
        out[k] = interp1d(src.zc, a, axis=-3, fill_value="extrapolate")(dst.zc)
    w = np.asarray(fields["w"])
    zw = np.concatenate([[0.0], src.zf[1:]])
    w0 = np.concatenate([np.zeros_like(w[..., :1, :, :]), w], axis=-3)
    out["w"] = interp1d(zw, w0, axis=-3)(dst.zf[1:])
    return out


def tile_field(fields: dict, ty: int, tx: int, noise: float = 0.0, seed: int = 0) -> dict:
    """Tile a (Nz, Ny, Nx) or (B, Nz, Ny, Nx) field ty x tx times in the wall-parallel
    directions (e.g. an mfu field 4 x 4 onto the paper domain), optionally adding
    relative noise to break the imposed periodicity (divergence restored by the caller)."""
    rng = np.random.default_rng(seed)
    out = {}
    for k in ("u", "v", "w", "p", "ww"):
        if fields.get(k) is None:
            continue
        a = np.asarray(fields[k])
        reps = [1] * (a.ndim - 2) + [ty, tx]
        a = np.tile(a, reps)
        if noise > 0 and k in "uvw":
            a = a + noise * a.std() * rng.standard_normal(a.shape)
        out[k] = a
    return out


# ----------------------------------------------------------------------------------
# Command-line helpers of every stage: config dataclass -> flags, devices, run folders, provenance
# ----------------------------------------------------------------------------------
class ArgParser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one line on stderr, 'error: ...', status 2."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """--help: every option's help as its config field writes it, then its default unless the
    help already tells it; the epilog (the script's launch lines) as written."""

    def _get_help_string(self, action):
        text, d = (action.help or "").replace("%", "%%"), action.default
        if not action.option_strings or "default" in text or d is None or d is argparse.SUPPRESS:
            return text
        if isinstance(d, bool):
            shown = "on" if d else "off"
        elif isinstance(d, (list, tuple)):
            shown = " ".join(map(str, d)) or "none"
        else:
            shown = d if d != "" else "none"
        return f"{text} (default: {str(shown).replace('%', '%%')})"


def option(default=dataclasses.MISSING, help: str = "", **argparse_kw):
    """A field of a script's config dataclass that is also its command-line option: --NAME, the
    field's name with hyphens (the field name is argparse's dest). `help` is written once, here,
    and is what --help prints; argparse_kw (type, choices, nargs, metavar, action) go to
    add_argument. A list default is copied for every instance."""
    meta = dict(help=help, argparse=argparse_kw)
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def launch_block(doc: str) -> str:
    """The indented lines under a module docstring's 'Launch:' line (the --help epilog)."""
    lines, out, on = (doc or "").splitlines(), [], False
    for line in lines:
        if line.strip() == "Launch:":
            on = True
        elif on and line.strip() and not line[:1].isspace():
            break
        elif on:
            out.append(line)
    text = "\n".join(out).strip("\n")
    return f"launch:\n{text}" if text else ""


def parse_config(cls, argv=None, doc: str = "", positional=(), description: str | None = None):
    """The config dataclass `cls` filled from the command line: one option per field (option()),
    bool fields as --NAME / --no-NAME, int and float fields as finite numbers unless the option
    names its own type; the names in `positional` are positional arguments. doc, the script's
    module docstring, gives --help its description (the first line, unless `description` is
    given) and epilog (the Launch: block). Returns (config, parser): parser.error reports a later
    check the same way."""
    lines = (doc or "").strip().splitlines()
    ap = ArgParser(description=description or (lines[0] if lines else None), epilog=launch_block(doc),
                   formatter_class=HelpFormatter)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kw = dict(f.metadata.get("argparse", {}))
        help_ = f.metadata.get("help", "")
        typ = hints.get(f.name)
        if type(None) in typing.get_args(typ):         # Optional[X] (None: a default filled in later)
            typ = next(t for t in typing.get_args(typ) if t is not type(None))
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if f.name in positional:
            ap.add_argument(f.name, help=help_, **kw)
        elif typ is bool:
            act = ap.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=default,
                                  action=argparse.BooleanOptionalAction, help=help_)
            act.help = help_                              # without the default BooleanOptionalAction appends
        else:
            if "action" not in kw and "type" not in kw:
                kw["type"] = number(typ) if typ in (int, float) else str
            ap.add_argument("--" + f.name.replace("_", "-"), dest=f.name, default=default, help=help_, **kw)
    return cls(**vars(ap.parse_args(argv))), ap


def number(kind=float, lo=None, hi=None, above=False, keep=None):
    """An argparse type: a finite int or float, >= lo (> lo with above=True) and <= hi; `keep`
    is a sentinel value accepted as it is (e.g. -1 = keep the preset's)."""
    what = "an integer" if kind is int else "a number"

    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if keep is not None and v == keep:
            return v
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r}: must be finite")
        bounds = ([f"> {lo:g}" if above else f">= {lo:g}"] if lo is not None else []) + \
                 ([f"<= {hi:g}"] if hi is not None else [])
        if (lo is not None and (v < lo or (above and v == lo))) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {' and '.join(bounds)}"
                                             + (f" (or {keep:g})" if keep is not None else ""))
        return v
    parse.__name__ = kind.__name__                     # argparse names the type in its messages
    return parse


def device_name(text):
    """An argparse type: auto, cpu, cuda or cuda:N."""
    t = text.strip().lower()
    if t in ("auto", "cpu", "cuda") or (t.startswith("cuda:") and t[5:].isdigit()):
        return t
    raise argparse.ArgumentTypeError(f"{text!r}: choose auto, cpu, cuda or cuda:N")


def pick_device(name: str = "auto") -> torch.device:
    """--device: auto (cuda when available, else cpu), cpu, cuda or cuda:N, checked: a CUDA device
    that is not there is a one-line SolverError."""
    try:
        name = device_name(name)
    except argparse.ArgumentTypeError as e:
        raise SolverError(f"--device {e}") from None
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SolverError(f"--device {name} requested but CUDA is not available")
        if ":" in name and int(name.split(":")[1]) >= torch.cuda.device_count():
            raise SolverError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(name)


# --threads of every stage that runs torch on the CPU. 1 by default: on a shared 2-core machine two
# threads were 1.6x faster than one when the machine was idle and 5x slower when another process
# held a core (50 demo steps, README); 1 is never far from the best there.
THREADS_HELP = ("CPU torch threads (1 is the robust choice on a small shared machine: README); 0 = torch's "
                "default, which follows OMP_NUM_THREADS, else the core count")
COMPILE_CACHE_HELP = ("file of compiled kernels (torch.compiler's portable cache), read at the start and "
                      "rewritten at the end: a run on a fresh machine of the same GPU architecture and torch "
                      "skips most of the compile ('' = off)")


def set_threads(n: int) -> None:
    """--threads: n > 0 sets torch's CPU threads to n; 0 keeps torch's default. Also keeps freed
    CPU memory in the process (keep_freed_memory)."""
    if n > 0:
        torch.set_num_threads(n)
    keep_freed_memory()


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed blocks for reuse instead of returning them to the OS. By
    default a block above its mmap threshold (at most 32 MiB) is unmapped when freed and faulted
    back in page by page when the next step allocates it again: a paper-grid field of two flows in
    float32 is 52 MiB, and a compiled paper step of B = 2 on 2 threads took 1552 ms so against 911
    with the memory kept (BENCHMARKS.md, CPU). Process-wide, like CUDA's
    caching allocator; a MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_ the user set wins, and
    off glibc this does nothing. True if set here."""
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        big = ctypes.c_int(2 ** 31 - 1)                 # mallopt takes a C int
        return bool(libc.mallopt(-3, big)) and bool(libc.mallopt(-1, big))   # M_MMAP_, M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        return False


def grid_config(preset: str, nx: int = 0, ny: int = 0, nz: int = 0, det_index: int = -1, **overrides) -> Config:
    """The preset's Config with a command line's grid (0 keeps the preset's nx, ny, nz; -1 its
    detection plane), checked. A detection plane that does not fit the grid is a one-line error
    that names --det-index (a preset's own index is never moved to fit)."""
    over = {k: v for k, v in dict(nx=nx, ny=ny, nz=nz).items() if v}
    cfg = Config.preset(preset, **over, **({} if det_index == -1 else dict(det_index=det_index)), **overrides)
    if not 1 <= cfg.det_index <= cfg.nz - 1:
        whose = f" (the {preset} preset's)" if det_index == -1 else ""
        raise SolverError(f"--det-index {cfg.det_index}{whose} does not fit nz = {cfg.nz}: give --det-index "
                          f"1..{cfg.nz - 1}")
    cfg.check()
    return cfg


def one_line(e) -> str:
    """An exception's message on one line (its lines joined by '; ')."""
    return "; ".join(t.strip() for t in str(e).splitlines() if t.strip()) or type(e).__name__


def report_errors(run, *errors, interrupted: str | None = None) -> int:
    """run() -> exit status, with a SolverError or one of `errors` reported as one stderr line,
    'error: ...', and status 2; Ctrl-C prints `interrupted` (when given) and gives 130."""
    try:
        return run()
    except (SolverError, *errors) as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if interrupted is None:
            raise
        from tqdm import tqdm
        tqdm.write(interrupted, file=sys.stderr)   # on a line of its own, not after a progress bar's
        return 130


def git_commit() -> str | None:
    """The project's commit (40 hex digits, '-dirty' when the tree differs from it), or None."""
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=40"],
                             cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True, text=True,
                             timeout=10)
        return out.stdout.strip() or None
    except Exception:
        return None


def new_dirs(path) -> list:
    """The folders that os.makedirs(path) would create, deepest first (for discard_new_dirs)."""
    out, p = [], os.path.abspath(path)
    while not os.path.exists(p):
        out.append(p)
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return out


def discard_new_dirs(dirs):
    """Remove the folders of new_dirs that are still empty (a run that failed before writing)."""
    for d in dirs:
        try:
            os.rmdir(d)
        except OSError:
            break


def claim_run_folder(path, outputs, resume, overwrite, state, other="another --run-name"):
    """Check a run's output folder before anything is written there.

    outputs: the file names (glob patterns) a run of this script leaves in the folder; state:
    the one --resume continues from. A folder holding any of them is refused unless --resume
    (its state must exist) or --overwrite (they are removed, so no stale file outlives the new
    run). Returns the files to remove (when overwriting); raises SolverError with a one-line
    message."""
    import glob
    if resume and overwrite:
        raise SolverError("--resume and --overwrite exclude each other")
    if resume:
        if not os.path.isfile(os.path.join(path, state)):
            raise SolverError(f"--resume: no {os.path.join(path, state)} to continue "
                              "(leave out --resume to start a new run)")
        return []
    found = sorted({os.path.basename(f) for pat in outputs for f in glob.glob(os.path.join(glob.escape(path), pat))})
    if found and not overwrite:
        shown = ", ".join(found[:4]) + (", ..." if len(found) > 4 else "")
        cont = "--resume to continue it, " if os.path.isfile(os.path.join(path, state)) else ""
        raise SolverError(f"{path} holds a previous run ({shown}): pass {cont}--overwrite to replace it, "
                          f"or choose {other}")
    return found                                        # the caller removes them once its inputs are good


def project_path(path: str) -> str:
    """A path as results record it: relative to the project when inside it, else relative to the
    working directory when inside that, else the path as given when relative, else its last
    component (a run's name): no absolute machine paths in results."""
    if not path:
        return path
    full = os.path.abspath(path)
    for base in (os.path.dirname(os.path.abspath(__file__)), os.getcwd()):
        if os.path.commonpath([full, base]) == base:
            return os.path.relpath(full, base)
    return path if not os.path.isabs(path) else os.path.basename(full.rstrip(os.sep))


def strict_json(x):
    """x with every non-finite float as None (NaN and inf are not JSON) and numpy scalars as
    Python ones; write with json.dump(..., allow_nan=False)."""
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [strict_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return strict_json(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# ----------------------------------------------------------------------------------
# Command line: spin up an uncontrolled channel and gather statistics
# ----------------------------------------------------------------------------------
num = number


@dataclass
class RunArgs:
    preset: str = option("mfu", "grid preset: paper (256x256x100), mfu (64x64x100) or demo (32x32x48)",
                         choices=tuple(PRESETS))
    time: float = option(300.0, "simulated time units to run (the total, counted from the initial field, when "
                         "resuming)", type=num(float, lo=0, above=True))
    stats_from: float = option(-1.0, "time (in this run) from which statistics are accumulated; -1 = half-way",
                               type=num(float, lo=0, keep=-1.0))
    run_name: str = option("", "run folder RUNS_DIR/NAME: summary.json, field.h5 (+.xmf), profiles.npz "
                           "(default: channel_PRESET)")
    runs_dir: str = option("runs", "parent folder of the run folders")
    init: str = option("", "initial field: an .h5 from this solver or a CaNS fld.bin (default: the laminar "
                       "profile + a trip)")
    tile: tuple = option((1, 1), "tile the initial field TY TX times in y and x (mfu onto paper: 4 4)",
                         type=num(int, lo=1), nargs=2, metavar=("TY", "TX"))
    batch: int = option(1, "number of independent flows advanced together in one tensor", type=num(int, lo=1))
    seed: int = option(0, "seed of the transition trip")
    device: str = option("auto", "cuda, cuda:N, cpu or auto (cuda when available)", type=device_name)
    dtype: str = option("float32", "float32 or float64", choices=("float32", "float64"))
    threads: int = option(1, THREADS_HELP, type=num(int, lo=0))
    nz: int = option(0, "override the preset's wall-normal cell count (>= 4; 0 keeps it)", type=num(int, lo=4, keep=0))
    gr: float = option(-1.0, "override the preset's wall-normal stretching (>= 0, 0 = uniform; -1 keeps it)",
                       type=num(float, lo=0, keep=-1.0))
    det_index: int = option(-1, "detection plane, CaNS 1-based index k (u at zc[k-1], w at zf[k]): only recorded "
                            "in the field files of an uncontrolled run; -1 keeps the preset's",
                            type=num(int, lo=1, keep=-1))
    grid: str = option("", "explicit wall-normal grid instead of the gr stretching: CaNS's grid.bin or grid.out, a "
                       "field .h5 of this solver, a .npy or a text file of the nz+1 faces; an --init or --resume "
                       "field run on an explicit grid keeps it unless --grid, --nz or --gr is given")
    dt: float = option(0.0, "time step in code units; 0 keeps the preset's (the paper's 0.0085); a resumed run "
                       "keeps the step it was started with", type=num(float, lo=0, above=True, keep=0.0))
    cfl_max: float = option(-1.0, "stop a run whose convective CFL dt*max(|u|/dx+|v|/dy+|w|/dz) exceeds this; "
                            f"-1 = {TRIP_CFL_MAX:g} from the laminar trip (its transition passes ~1.8 briefly), "
                            "else 1.5", type=num(float, lo=0, above=True, keep=-1.0))
    forcing: str = option("exact", "bulk forcing: exact (U_b held at 1 to round-off) or cans (CaNS's f = 1 - <u*>, "
                          "U_b ~1e-10 off)", choices=("exact", "cans"))
    explicit_z: bool = option(False, "treat wall-normal diffusion explicitly (default: Crank-Nicolson)")
    poisson: str = option("auto", "z-direction Poisson solve: auto (sweep when compiled on the CPU, else eig), eig "
                          "(dense eigen-basis) or sweep (Thomas, compiled with the solver, else a loop over z)",
                          choices=("auto", "eig", "sweep"))
    compile_cache: str = option("", COMPILE_CACHE_HELP)
    compile: bool = option(False, "torch.compile the stencils on the CPU as well (always on with CUDA); pays off "
                           "after a few hundred steps")
    flow_chunk: int = option(0, "flows per pass of the step's kernels, the batch stepped slab after slab; 0 = auto "
                             "(one flow at a time for grids of >= 2^22 points on CUDA, else the whole batch)",
                             type=num(int, lo=0))
    save_every: float = option(50.0, "time units between restart files (field.h5)", type=num(float, lo=0, above=True))
    resume: bool = option(False, "continue from RUNS_DIR/NAME/field.h5 (an error if there is none)")
    overwrite: bool = option(False, "start afresh in a run folder that holds a previous run, removing its files")


# what a run leaves in its folder (claim_run_folder); field.h5 is the state --resume continues
RUN_OUTPUTS = ("field.h5", "field.h5.xmf", "field.h5.coords.h5", "summary.json", "profiles.npz")


def _parse(argv=None) -> RunArgs:
    a, ap = parse_config(RunArgs, argv, __doc__)
    a.tile = tuple(a.tile)
    a.run_name = a.run_name or f"channel_{a.preset}"
    if a.stats_from >= 0 and a.stats_from > a.time:
        ap.error(f"--stats-from {a.stats_from:g} is after the end of the run (--time {a.time:g}): "
                 "no statistics would be gathered")
    return a


def explicit_source(src: dict | None) -> bool:
    """Whether a field file's config (load_field's 'config') ran on an explicit grid."""
    return bool(src) and (bool(src.get("grid_file")) or src.get("zf") is not None)


def carried_grid(a: RunArgs, cfg: Config, path: str, src: dict | None) -> Config:
    """cfg on the grid of the field file at path when that file ran on an explicit grid and the
    command line names no grid of its own (--grid, --nz, --gr): a restart keeps its grid."""
    if explicit_source(src) and not (a.grid or a.nz or a.gr >= 0) and src["nz"] == cfg.nz:
        return dataclasses.replace(cfg, grid_file=path, zf=None)
    return cfg


def same_grid(g: dict, grid: Grid) -> bool:
    return g["zf"].size == grid.zf.size and bool(np.all(g["zf"] == grid.zf)) and bool(np.all(g["dzf"] == grid.dzf))


def initial_flow(a: RunArgs, cfg: Config, device, dtype) -> Channel:
    if not a.init:
        flow = Channel(cfg, batch=a.batch, device=device, dtype=dtype)
        flow.init_laminar(noise=0.3, vortices=0.3, seed=a.seed)
        return flow
    if a.init.endswith(".bin"):
        f = read_cans(a.init, cfg.nx // a.tile[1], cfg.ny // a.tile[0], cfg.nz)
    else:
        f = load_field(a.init)
        # as many members as asked for if the file has them (an ensemble), else member 0
        nb = a.batch if f["u"].shape[0] >= a.batch and a.tile == (1, 1) else 1
        f = {k: (v[:nb] if nb > 1 else v[0]) if isinstance(v, np.ndarray) and v.ndim >= 3 else v
             for k, v in f.items()}
        cfg = carried_grid(a, cfg, a.init, f.get("config"))
    flow = Channel(cfg, batch=a.batch, device=device, dtype=dtype)
    src = f.get("config")
    if src and (src["nz"] != cfg.nz or abs(src["lz"] - cfg.lz) > 1e-12
                or (explicit_source(src) or flow.grid.explicit) and not same_grid(f["grid"], flow.grid)
                or not (explicit_source(src) or flow.grid.explicit) and abs(src["gr"] - cfg.gr) > 1e-12):
        sg = f["grid"]                                   # another wall-normal grid: interpolate
        f = regrid_z(f, SimpleNamespace(zf=sg["zf"], zc=sg["zc"]), flow.grid)
    if a.tile != (1, 1):
        f = tile_field(f, a.tile[0], a.tile[1], noise=0.02, seed=a.seed)
    f["ww"] = np.zeros((cfg.ny, cfg.nx))              # an uncontrolled run
    flow.load_state(f)
    flow.project()
    flow._hold_bulk()
    return flow


def main(argv=None):
    a = _parse(argv)
    made = new_dirs(os.path.join(a.runs_dir, a.run_name))
    load_compile_cache(a.compile_cache)
    try:
        return _run(a)
    finally:
        discard_new_dirs(made)                          # only if still empty: a run that failed first
        save_compile_cache(a.compile_cache)


def _run(a: RunArgs) -> int:
    from tqdm import tqdm
    set_threads(a.threads)
    device = pick_device(a.device)
    dtype = {"float32": torch.float32, "float64": torch.float64}[a.dtype]
    out = os.path.join(a.runs_dir, a.run_name)
    over = {}
    if a.gr != -1:
        over["gr"] = a.gr
    if a.grid:
        over["grid_file"] = a.grid
    if a.compile:
        over["compile"] = True
    if a.dt:
        over["dt"] = a.dt
    if a.cfl_max != -1 or not a.init:
        over["cfl_max"] = a.cfl_max if a.cfl_max != -1 else TRIP_CFL_MAX
    cfg = grid_config(a.preset, nz=a.nz, det_index=a.det_index, implicit_z=not a.explicit_z, poisson=a.poisson,
                      flow_chunk=a.flow_chunk, forcing=a.forcing, **over)
    if a.tile != (1, 1) and not a.init:
        raise SolverError("--tile needs an --init field to tile")
    if a.init and not a.resume and not a.init.endswith(".bin") and not os.path.isfile(a.init):
        raise SolverError(f"field file not found: {a.init}")
    ckpt = os.path.join(out, "field.h5")
    stale = claim_run_folder(out, RUN_OUTPUTS, a.resume, a.overwrite, "field.h5")
    run = {}
    if a.resume:
        f = load_field(ckpt)
        cfg = carried_grid(a, cfg, ckpt, f["config"])
        dt0 = (f["config"] or {}).get("dt", cfg.dt)
        if a.dt and a.dt != dt0:
            raise SolverError(f"{ckpt} was run with --dt {dt0:g}, not {a.dt:g} (resume with the step it was started "
                              "with)")
        cfg = dataclasses.replace(cfg, dt=dt0)
        flow = Channel(cfg, batch=f["u"].shape[0], device=device, dtype=dtype)
        if f["u"].shape[1] != cfg.nz or not same_grid(f["grid"], flow.grid):
            raise SolverError(f"{ckpt} was run on another wall-normal grid than this run's "
                              "(resume with the grid options it was started with)")
        flow.load_state(f, f["time"], f["step"])
        run = f["run"]
        if not run:
            raise SolverError(f"{ckpt} holds a field but no run accumulators: not a restart file of this script")
    else:
        flow = initial_flow(a, cfg, device, dtype)
    for name in stale:                                  # --overwrite: the inputs are good, the old run goes
        os.remove(os.path.join(out, name))
    os.makedirs(out, exist_ok=True)
    nsteps = int(round(a.time / cfg.dt))
    if flow.nstep > nsteps:
        raise SolverError(f"{ckpt} is at t={flow.t:.3f}, past --time {a.time:g}: give the total time to reach")
    stats_step = nsteps // 2 if a.stats_from < 0 else int(round(a.stats_from / cfg.dt))
    save_n = max(1, int(round(a.save_every / cfg.dt)))
    flow.record = True
    t0, done = time.time(), flow.nstep
    dev64 = lambda k: torch.as_tensor(run[k], dtype=torch.float64, device=flow.device).clone()
    zeros = torch.zeros(flow.B, dtype=torch.float64, device=flow.device)
    dpdx_sum, dpdx_all = (dev64("dpdx_sum"), dev64("dpdx_all")) if run else (zeros, zeros.clone())
    n_dpdx, n_all = (int(run["n_dpdx"]), int(run["n_all"])) if run else (0, 0)
    if run and int(run["stats_on"]):                    # the statistics continue where they were
        flow.stats.start(every=10)
        flow.stats.sum.copy_(dev64("stats_sum"))
        flow.stats.n = int(run["stats_n"])
    saved_t = flow.t if a.resume else None
    bar = tqdm(total=nsteps, initial=min(done, nsteps), desc=f"{a.preset} B={flow.B}", unit="step")
    # The host looks at the flows every `per_check` steps: at most HEALTH_EVERY (50 steps, one actuation
    # interval), fewer when steps are slow, so that the bar moves every ~2 s. Health itself is checked
    # on the device at every step (Channel.advance); this is where it is read.
    per_check, target_s = 1, 2.0
    while flow.nstep < nsteps:
        if flow.nstep >= stats_step and not flow.stats.on:
            flow.stats.start(every=10)
        chunk = min(per_check, save_n - flow.nstep % save_n, nsteps - flow.nstep)
        if flow.nstep < stats_step:                     # stop at the start of the statistics
            chunk = min(chunk, stats_step - flow.nstep)
        tc = time.time()
        flow.advance(chunk)
        log = flow.pop_log()["dpdx"]                     # (chunk, B)
        win = log[max(0, stats_step - (flow.nstep - chunk)):]  # steps inside the stats window
        dpdx_all += log.sum(0)
        n_all += log.shape[0]
        dpdx_sum += win.sum(0)
        n_dpdx += win.shape[0]
        s = flow.scalars()
        host = torch.stack([s["dpdx"].mean(), s["tau_w"].mean(), s["cfl"].max(),
                            flow.healthy.all().double()]).tolist()   # the one wait for the device
        per_check = max(1, min(HEALTH_EVERY, int(target_s * chunk / max(time.time() - tc, 1e-9))))
        bar.update(chunk)
        bar.set_postfix(t=f"{flow.t:.1f}", dpdx=f"{host[0]:.5f}", re_tau=f"{math.sqrt(max(host[1], 0)) / cfg.nu:.1f}",
                        cfl=f"{host[2]:.2f}")
        if host[3] < 0.5:
            bar.close()
            bad = ~flow.healthy
            since = f"; {ckpt} holds t={saved_t:.2f}" if saved_t is not None else ""
            print(f"error: flow(s) {torch.nonzero(bad).flatten().tolist()} became unstable (NaN or CFL > "
                  f"{cfg.cfl_max}) at t={float(flow.bad_time[bad].min()):.3f} (step {int(flow.bad_step[bad].min())})"
                  f"{since}", file=sys.stderr)
            return 2
        if flow.nstep % save_n == 0 or flow.nstep == nsteps:
            save_field(ckpt, flow, arrays=dict(dpdx_sum=dpdx_sum, dpdx_all=dpdx_all, n_dpdx=n_dpdx, n_all=n_all,
                                               stats_sum=flow.stats.sum, stats_n=flow.stats.n,
                                               stats_on=int(flow.stats.on)))
            saved_t = flow.t
    bar.close()
    if flow.device.type == "cuda":
        torch.cuda.synchronize()
    write_outputs(a, cfg, flow, out, time.time() - t0, done, dpdx_sum, n_dpdx, dpdx_all, n_all)
    return 0


def write_outputs(a: RunArgs, cfg: Config, flow: Channel, out: str, wall: float, done: int,
                  dpdx_sum, n_dpdx: int, dpdx_all, n_all: int) -> None:
    """summary.json (dp/dx, u_tau, Re_tau over the statistics window, speed, health) and
    profiles.npz (the time-averaged profiles) of a finished run."""
    summary = dict(preset=a.preset, grid=[cfg.nx, cfg.ny, cfg.nz], device=str(flow.device),
                   device_name=torch.cuda.get_device_name() if flow.device.type == "cuda" else "cpu",
                   dtype=a.dtype, batch=flow.B, dt=cfg.dt, steps=flow.nstep, sim_time=flow.t,
                   ms_per_step=1e3 * wall / max(1, flow.nstep - done),
                   bulk_velocity=flow.bulk_velocity().tolist(),
                   max_divergence=flow.max_divergence().tolist())
    # dp/dx over the statistics window (or, for a run too short to have one, all steps)
    dpdx = (dpdx_sum / n_dpdx if n_dpdx else dpdx_all / max(1, n_all)).cpu().numpy()
    u_tau = np.sqrt(np.maximum(-dpdx * cfg.lz, 0.0))
    summary.update(dpdx_mean=dpdx.tolist(), u_tau=u_tau.tolist(), re_tau=(u_tau / cfg.nu).tolist(),
                   stats_samples=flow.stats.n, stats_time=n_dpdx * cfg.dt)
    if flow.stats.n:
        pr = flow.stats.profiles()

        def write(tmp):
            with open(tmp, "wb") as fh:                 # a handle: savez would append .npz
                np.savez(fh, zc=flow.grid.zc, zf=flow.grid.zf, nu=cfg.nu, u_tau=u_tau, **pr)
        atomic_write(os.path.join(out, "profiles.npz"), write)
    summary = strict_json(summary)
    write_json(os.path.join(out, "summary.json"), summary)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("bulk_velocity", "max_divergence")},
                     allow_nan=False))


if __name__ == "__main__":
    sys.exit(report_errors(main, interrupted="interrupted: the last restart file in the run folder continues with "
                                             "--resume"))
