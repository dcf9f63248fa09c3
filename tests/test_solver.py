"""Physics tests of solver.py on small CPU grids (float64 unless stated)."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import solver as S
import warm_runs
from side_by_side import side_by_side

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
F64 = torch.float64


def small(**kw):
    base = dict(lx=1.0, ly=1.0, nx=8, ny=8, nz=16, gr=1.5, re_b=2870.0, dt=0.005, det_index=4)
    base.update(kw)
    return S.Config(**base)


def random_flow(cfg, batch=1, seed=0, amp=0.2, dtype=F64, big=None):
    f = S.Channel(cfg, batch=batch, dtype=dtype, big=big)
    f.init_laminar(noise=amp, vortices=amp, seed=seed)
    return f


def random_wall(cfg, batch=1, seed=1, amp=0.02):
    g = torch.Generator().manual_seed(seed)
    ww = amp * torch.randn(batch, cfg.ny, cfg.nx, generator=g, dtype=F64)
    return ww - ww.mean(dim=(-2, -1), keepdim=True)


def test_poiseuille_second_order():
    """Laminar steady state on a stretched grid: U and dp/dx converge at second order. 300 steps
    (15 time units, 7 of the slowest viscous mode's decay times 4/(pi^2 nu)) reach the discrete steady
    state: the errors equal those after 1200 steps to 12 digits, and further steps leave U unchanged."""
    errs = []
    for nz in (12, 24):
        cfg = S.Config(lx=1.0, ly=1.0, nx=4, ny=4, nz=nz, gr=1.5, re_b=5.0, dt=0.05, det_index=2)
        f = S.Channel(cfg, dtype=F64)
        f.init_laminar()
        f.advance(300)
        U = f.u[0, :, 0, 0].numpy()
        f.advance(20)
        assert np.max(np.abs(f.u[0, :, 0, 0].numpy() - U)) < 1e-13      # steady
        err_u = np.max(np.abs(U - S.laminar_profile(f.grid.zc)))
        err_p = abs(f.scalars()["dpdx"].item() + 3 * cfg.nu) / (3 * cfg.nu)
        errs.append((err_u, err_p))
        assert torch.allclose(f.bulk_velocity(), torch.ones(1, dtype=F64), atol=1e-13)
    (u1, p1), (u2, p2) = errs
    assert u1 < 2e-2 and p1 < 2e-2
    assert u1 / u2 > 3.3 and p1 / p2 > 3.3, errs


def _mode_rate(ny, nz):
    """Decay rate of u = sin(2 pi y) sin(pi z / 2) on top of the laminar flow: an exact
    solution of the Navier-Stokes equations (the advection of u(y, z) vanishes)."""
    cfg = S.Config(lx=0.5, ly=1.0, nx=4, ny=ny, nz=nz, gr=1.2, re_b=100.0, dt=0.01, det_index=2)
    f = S.Channel(cfg, dtype=F64)
    f.init_laminar()
    y = (torch.arange(ny, dtype=F64) + 0.5) * f.grid.dy
    zc = torch.as_tensor(f.grid.zc)
    shape_z = torch.sin(np.pi * zc / 2)
    f.u += 1e-3 * torch.sin(2 * np.pi * y).view(1, 1, -1, 1) * shape_z.view(1, -1, 1, 1)
    dzf = torch.as_tensor(f.grid.dzf)

    def amp():
        a = (f.u[0, :, :, 0] * torch.sin(2 * np.pi * y)).mean(dim=1) * 2
        return float((a * shape_z * dzf).sum() / (shape_z ** 2 * dzf).sum())

    a0 = amp()
    f.advance(200)
    rate = -np.log(amp() / a0) / f.t
    exact = cfg.nu * ((2 * np.pi) ** 2 + (np.pi / 2) ** 2)
    return abs(rate / exact - 1)


def test_viscous_mode_decay_rate():
    e1, e2 = _mode_rate(8, 16), _mode_rate(16, 32)
    assert e1 < 5e-2 and e2 < e1 / 3.0, (e1, e2)


def _poisson_error(n, method):
    cfg = S.Config(lx=2.0, ly=1.0, nx=n, ny=n, nz=n, gr=1.3, det_index=2)
    g = S.Grid(cfg)
    ps = S.Poisson(g, "cpu", F64, method)
    x = (np.arange(n) + 0.5) * g.dx
    y = (np.arange(n) + 0.5) * g.dy
    Z, Y, X = np.meshgrid(g.zc, y, x, indexing="ij")
    kx, ky = 2 * np.pi / cfg.lx, 2 * np.pi / cfg.ly
    phi = np.cos(kx * X) * np.cos(ky * Y) * np.cos(np.pi * Z) + 0.3 * np.cos(2 * np.pi * Z)
    lap = (-(kx ** 2 + ky ** 2 + np.pi ** 2) * np.cos(kx * X) * np.cos(ky * Y) * np.cos(np.pi * Z)
           - 0.3 * 4 * np.pi ** 2 * np.cos(2 * np.pi * Z))
    w = g.dzf[:, None, None] / g.dzf.sum()
    lap = lap - (lap * w).sum() / (n * n)               # discrete compatibility (Neumann)
    sol = ps.solve(torch.tensor(lap)[None]).numpy()[0]
    ref = phi - (phi * w).sum() / (w.sum() * n * n)     # zero volume mean, like the solver
    return np.max(np.abs(sol - ref))


def test_poisson_second_order_and_methods_agree():
    e = [_poisson_error(n, "eig") for n in (8, 16, 32)]
    assert e[0] / e[1] > 3.3 and e[1] / e[2] > 3.6, e
    assert abs(_poisson_error(16, "sweep") - e[1]) < 1e-10


@pytest.mark.parametrize("compiled", [False, True])
def test_poisson_methods_identical_on_random_rhs(compiled):
    """The Thomas sweep per wavenumber pair (a loop over z eager, one unrolled kernel compiled)
    equals the eigen-basis solve. The grid and batch are those of test_compiled_path_equals_eager,
    whose compiled sweep kernel this shares."""
    cfg = small(nz=16, dt=0.0085)
    g = S.Grid(cfg)
    f = torch.randn(2, cfg.nz, cfg.ny, cfg.nx, dtype=F64)
    f -= ((f * torch.as_tensor(g.dzf).view(1, -1, 1, 1)).sum(dim=(1, 2, 3), keepdim=True)
          / (g.dzf.sum() * cfg.nx * cfg.ny))
    a = S.Poisson(g, "cpu", F64, "eig").solve(f)
    b = S.Poisson(g, "cpu", F64, "sweep", compiled=compiled).solve(f)
    assert torch.allclose(a, b, atol=1e-10), (a - b).abs().max()
    with pytest.raises(S.SolverError, match="Poisson method"):
        S.Poisson(g, "cpu", F64, "thomas")


@pytest.mark.parametrize("method", ["eig", "sweep"])
def test_poisson_float32_accuracy_on_stretched_grid(method):
    """In float32 every z-solve stays at round-off of the float64 solve on the paper's z-grid
    (gr 1.8, 100 cells), the low wavenumbers included: pivots made in the working precision
    instead of from float64 would miss this by 20x."""
    cfg = S.Config(**{**S.Config.preset("paper").__dict__, "nx": 16, "ny": 16})
    g = S.Grid(cfg)
    gen = torch.Generator().manual_seed(0)
    f = torch.randn(1, cfg.nz, cfg.ny, cfg.nx, dtype=F64, generator=gen)
    f -= (f * torch.as_tensor(g.dzf).view(1, -1, 1, 1)).sum() / (g.dzf.sum() * cfg.nx * cfg.ny)
    ref = S.Poisson(g, "cpu", F64, "eig").solve(f)
    p = S.Poisson(g, "cpu", torch.float32, method).solve(f.float()).double()
    assert float((p - ref).abs().max() / ref.abs().max()) < 2e-6


@pytest.mark.parametrize("dtype,compiled,tol", [(F64, False, 1e-13), (torch.float32, False, 2e-6),
                                               (torch.float32, True, 2e-6)])
def test_poisson_inverse_on_the_fly_equals_stored(dtype, compiled, tol):
    """on_the_fly (big flows): the eig solve's 1/(lam + lxy) made in the division kernel gives the
    stored inverse's solution (paper z-grid, float32 against float64), the null mode included:
    the solution keeps zero volume mean."""
    cfg = S.Config(**{**S.Config.preset("paper").__dict__, "nx": 16, "ny": 8})
    g = S.Grid(cfg)
    gen = torch.Generator().manual_seed(1)
    f = torch.randn(2, cfg.nz, cfg.ny, cfg.nx, dtype=F64, generator=gen)
    f -= (f * torch.as_tensor(g.dzf).view(1, -1, 1, 1)).sum(dim=(1, 2, 3), keepdim=True) / (g.dzf.sum() * 128)
    ref = S.Poisson(g, "cpu", F64, "eig").solve(f)
    ps = S.Poisson(g, "cpu", dtype, "eig", compiled=compiled, on_the_fly=True)
    assert ps.on_the_fly and not hasattr(ps, "inv")
    p = ps.solve(f.to(dtype)).double()
    assert float((p - ref).abs().max() / ref.abs().max()) < tol
    mean = (p * torch.as_tensor(g.dzf).view(1, -1, 1, 1)).sum(dim=(1, 2, 3)) / ref.abs().max()
    assert float(mean.abs().max()) < 1e3 * tol


@pytest.mark.parametrize("batch", [1, 3])
def test_zmatmul_applies_the_matrix_along_z(batch):
    """zmatmul (one GEMM of one flow, a batched GEMM of several) gives M a along z, into a
    given buffer and into a new one."""
    gen = torch.Generator().manual_seed(2)
    M = torch.randn(10, 10, dtype=F64, generator=gen)
    a = torch.randn(batch, 10, 4, 6, dtype=F64, generator=gen)
    ref = torch.einsum("kl,blyx->bkyx", M, a)
    out = torch.empty_like(a)
    assert S.zmatmul(M, a, out) is out
    assert torch.allclose(out, ref, atol=1e-13) and torch.allclose(S.zmatmul(M, a), ref, atol=1e-13)


def test_divergence_free_after_every_substep_with_transpiration():
    cfg = small()
    f = random_flow(cfg, batch=2)
    f.set_wall_velocity(random_wall(cfg, batch=2))
    divs = []
    corr = f._corr

    def spy(*args):
        out = corr(*args)                                # writes the new state in place
        divs.append(S.divergence(f.u, f.v, f.w, f.ww, f.c).abs().max().item())
        return out

    f._corr = spy
    f.advance(4)
    assert len(divs) == 12
    assert max(divs) < 1e-11, divs
    # the wall field really enters: the wall-face flux is w_w
    assert f.scalars()["wall_power"].abs().max() > 0


def test_bulk_velocity_held_and_dpdx_recorded():
    cfg = small()
    f = random_flow(cfg, batch=3)
    f.set_wall_velocity(random_wall(cfg, batch=3))
    f.advance(10)
    assert torch.allclose(f.bulk_velocity(), torch.ones(3, dtype=F64), atol=1e-13)
    log = f.pop_log()
    assert log["dpdx"].shape == (10, 3)
    assert bool((log["dpdx"] < 0).all())


def test_nonzero_mean_wall_field_refused():
    cfg = small()
    f = S.Channel(cfg)
    with pytest.raises(S.SolverError, match="nonzero spatial mean"):
        f.set_wall_velocity(random_wall(cfg) + 1e-3)
    with pytest.raises(S.SolverError, match="shape"):
        f.set_wall_velocity(torch.zeros(1, 3, 3, dtype=F64))


def test_restart_bitwise(tmp_path):
    cfg = small()
    a = random_flow(cfg, batch=2)
    a.set_wall_velocity(random_wall(cfg, batch=2))
    b = S.Channel(cfg, batch=2)
    a.advance(3)
    S.save_field(str(tmp_path / "f.h5"), a)
    fld = S.load_field(str(tmp_path / "f.h5"))
    b.load_state(fld, fld["time"], fld["step"])
    a.advance(3)
    b.advance(3)
    for k in "uvwp":
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    assert b.nstep == 6 and abs(b.t - a.t) < 1e-15
    assert os.path.isfile(str(tmp_path / "f.h5.xmf"))


def test_cans_round_trip(tmp_path):
    cfg = small(nx=6, ny=4, nz=5)
    f = random_flow(cfg)
    f.advance(2)
    for layout, name in (("single", "fld.bin"), ("split", "fld.bin")):
        S.write_cans(str(tmp_path / name), f, layout=layout)
        path = str(tmp_path / ("fld.bin" if layout == "single" else "fld_u.bin"))
        r = S.read_cans(path, cfg.nx, cfg.ny, cfg.nz)
        for k in "uvwp":
            assert np.array_equal(r[k], getattr(f, k)[0].numpy())
        assert r["step"] == 2 and abs(r["time"] - f.t) < 1e-15
    # Fortran order: the first values are u(1:nx, 1, 1)
    raw = np.fromfile(str(tmp_path / "fld.bin"))
    assert np.array_equal(raw[:cfg.nx], f.u[0, 0, 0].numpy())
    with pytest.raises(S.SolverError, match="expected"):
        S.read_cans(str(tmp_path / "fld.bin"), cfg.nx + 2, cfg.ny, cfg.nz)


def test_batch_member_equals_single_run():
    cfg = small()
    fb = random_flow(cfg, batch=3, seed=5)
    wb = random_wall(cfg, batch=3)
    f1 = S.Channel(cfg, batch=1)
    f1.load_state({k: getattr(fb, k)[1:2] for k in "uvwp"})
    fb.set_wall_velocity(wb)
    f1.set_wall_velocity(wb[1:2])
    fb.advance(5)
    f1.advance(5)
    for k in "uvwp":
        assert torch.allclose(getattr(fb, k)[1], getattr(f1, k)[0], atol=1e-13, rtol=0), k


@pytest.mark.parametrize("cn,comp,big", [("dense", False, False), ("dense", False, True), ("sweep", False, False),
                                         ("sweep", False, True), ("sweep", True, True)])   # compiled: the CUDA default
def test_flow_chunk_slabs_equal_the_whole_batch(cn, comp, big):
    """Stepping the batch in slabs of flow_chunk flows (3 = 2 + 1 and 1 + 1 + 1) computes the
    vectorised batch's flow and scalars, with the RHS returned or (big) written in place; also
    through the compiled passes (the slabs are views at storage offsets, as on CUDA). Compiled, the
    slabs of one flow (the CUDA default) are held against the eager vectorised batch with the same
    z-solves: compiling for 3 or 2 flows would add kernel sets of their own, the most expensive part of
    the suite, and compiled = eager is test_compiled_path_equals_eager's (dt and nz are those of the
    other compiled tests, whose kernels the slabs of one flow share)."""
    poisson = S.choose_z_solves(small(cn_solve=cn), "cpu", F64, comp)[1]   # the compiled choice, for all
    out = []
    for chunk in ((3, 1) if comp else (3, 2, 1)):
        cfg = small(dt=0.0085, cn_solve=cn, poisson=poisson, flow_chunk=chunk, compile=comp and chunk < 3)
        f = random_flow(cfg, batch=3, seed=6, big=big)
        assert f.chunk == chunk and f.rhs_in_place == big and f.use_compile == (comp and chunk < 3)
        f.set_wall_velocity(random_wall(f.cfg, batch=3))
        f.advance(4)
        out.append([getattr(f, k).clone() for k in "uvwp"] + [f.pop_log()["dpdx"], f._ub.clone()])
    for other in out[1:]:
        for a, b in zip(out[0], other):
            assert torch.allclose(a, b, atol=1e-12 if comp else 1e-13, rtol=0), float((a - b).abs().max())
    with pytest.raises(S.SolverError, match="flow_chunk"):
        S.Channel(small(flow_chunk=-1))


def test_auto_choices_for_big_flows():
    """flow_chunk = 0 and big = None: one flow at a time, the RHS in place, the inverse
    eigenvalues on the fly and the fields in one allocation only for flows of >= BIG_FLOW_POINTS
    on CUDA; a CPU channel keeps the vectorised batch, the stored inverse and separate fields,
    and big=True forces the big-flow layout on it."""
    paper, mfu = S.Config.preset("paper"), S.Config.preset("mfu")
    assert S.big_flow(paper, "cuda") and not S.big_flow(mfu, "cuda") and not S.big_flow(paper, "cpu")
    assert S.Config().flow_chunk == 0
    for big in (None, True):
        f = S.Channel(small(), batch=3, big=big)
        on = big is True
        assert f.big == on and f.chunk == (1 if on else 3) and f.rhs_in_place == on and f.poisson.on_the_fly == on
        assert len({a.untyped_storage().data_ptr() for a in (f.u, f.v, f.w, f.p)}) == (1 if on else 4)   # arena
    assert S.Channel(small(flow_chunk=5), batch=3).chunk == 3


def test_auto_z_solves_per_device_and_precision():
    """choose_z_solves, the one place 'auto' is resolved: compiled CUDA takes the CN sweep in float32
    and the dense CN in float64 with the eig Poisson; compiled CPU the band CN and the sweep
    Poisson; eager, anywhere, the dense CN and eig. An explicit choice wins; explicit_z has no CN."""
    cfg = small()
    for device in ("cpu", "cuda"):
        for dtype in (torch.float32, F64):
            for compiled in (False, True):
                want = ("dense", "eig")
                if compiled:
                    want = ("band", "sweep") if device == "cpu" else \
                        ("sweep" if dtype == torch.float32 else "dense", "eig")
                assert S.choose_z_solves(cfg, device, dtype, compiled) == want, (device, dtype, compiled)
    assert S.choose_z_solves(small(cn_solve="sweep", poisson="sweep"), "cuda", F64, True) == ("sweep", "sweep")
    assert S.choose_z_solves(small(implicit_z=False), "cuda", torch.float32, True) == ("explicit", "eig")


def test_solver_sets_small_cublas_workspaces_unless_the_user_did():
    """Importing solver sets CUBLAS_WORKSPACE_CONFIG=:16:8 (5 B/pt less on the paper grid, timed
    on the GPU), and leaves a value the user set alone."""
    code = "import os, solver; print(os.environ['CUBLAS_WORKSPACE_CONFIG'])"
    env = {k: v for k, v in os.environ.items() if k != "CUBLAS_WORKSPACE_CONFIG"}
    presets = ((None, ":16:8"), (":4096:8", ":4096:8"))
    outs = side_by_side(*(lambda e=(env if preset is None else {**env, "CUBLAS_WORKSPACE_CONFIG": preset}):
                          subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e,
                                         cwd=ROOT, timeout=120) for preset, _ in presets))
    for out, (_, want) in zip(outs, presets):
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == want


def test_field_arena_views_one_allocation():
    """The big-flow layout: u, v, w, p are views of one allocation and the in-place RHS of another
    (one slab's size), and the flow is bitwise the one of separate fields."""
    out = []
    for big in (False, True):
        f = random_flow(small(flow_chunk=2), batch=3, seed=7, big=big)
        ptrs = {a.untyped_storage().data_ptr() for a in (f.u, f.v, f.w, f.p)}
        assert len(ptrs) == (1 if big else 4) and all(a.is_contiguous() for a in (f.u, f.v, f.w, f.p))
        if big:
            assert len({a.untyped_storage().data_ptr() for a in f._r}) == 1
            assert f._r[0].shape[0] == 2 and all(a.is_contiguous() for a in f._r)
        f.set_wall_velocity(random_wall(f.cfg, batch=3))
        f.advance(4)
        out.append([getattr(f, k).clone() for k in "uvwp"] + [f.pop_log()["dpdx"]])
    for a, b in zip(*out):
        assert torch.equal(a, b)


def test_float32_tracks_float64():
    cfg = small()
    f64 = random_flow(cfg, seed=2)
    f32 = S.Channel(cfg, dtype=torch.float32)
    f32.load_state({k: getattr(f64, k) for k in "uvwp"})
    ww = random_wall(cfg)
    f64.set_wall_velocity(ww)
    f32.set_wall_velocity(ww.float())
    f64.advance(20)
    f32.advance(20)
    rel = (f32.u.double() - f64.u).norm() / f64.u.norm()
    assert rel < 1e-5, rel
    assert abs(f32.bulk_velocity().item() - 1) < 1e-6
    d = abs(f32.scalars()["dpdx"].item() / f64.scalars()["dpdx"].item() - 1)
    assert d < 1e-3, d


def test_energy_budget_closes_laminar_with_transpiration():
    """dE/dt from the run equals pumping + wall pressure work + wall KE flux - dissipation."""
    cfg = S.Config(lx=2.0, ly=1.0, nx=16, ny=4, nz=24, gr=1.5, re_b=500.0, dt=2e-4, det_index=4)
    f = S.Channel(cfg)
    f.init_laminar()
    x = (torch.arange(cfg.nx, dtype=F64) + 0.5) * f.grid.dx
    ww = 0.05 * torch.cos(2 * np.pi * x / cfg.lx).view(1, 1, -1).expand(1, cfg.ny, cfg.nx)
    f.set_wall_velocity(ww.contiguous())
    f.advance(200)                                      # let the pressure respond
    e0 = f.kinetic_energy()
    f.advance(1)
    r = f.energy_rates()
    wp, ke = f.scalars()["wall_power"].clone(), f.scalars()["ke_flux"].clone()
    f.advance(1)
    dedt = (f.kinetic_energy() - e0) / (2 * cfg.dt)
    pred = r["pumping"] + r["pressure"] + r["advection"] - r["dissipation"]
    assert float(r["dissipation"]) > 0 and abs(float(r["pressure"])) > 1e-6
    assert abs(float(dedt - pred)) < 2e-3 * abs(float(r["pumping"])), (float(dedt), float(pred))
    # the discrete pressure work is exactly the wall term <p_wall w_w>/H = -W_w/H
    assert torch.allclose(r["pressure"], -wp / cfg.lz, rtol=1e-8, atol=1e-15)
    # the advective term is the discrete wall KE flux: <w_w^3>/2 (zero for this cosine)
    # plus O(dz^2) terms in the first-cell velocities, negligible against the pumping
    assert abs(float(r["advection"] - ke / cfg.lz)) < 1e-3 * abs(float(r["pumping"]))


def test_detection_plane_locations_paper_grid():
    g = S.Grid(S.Config.preset("paper"))
    assert abs(g.z_w_det * 180 - 13.83) < 0.05       # w at the face zf[25]
    assert abs(g.z_u_det * 180 - 13.44) < 0.05       # u at the centre below it
    g = S.Grid(S.Config.preset("mfu"))
    assert 13.5 < g.z_w_det * 180 < 14.5


def test_bad_grid_and_files(tmp_path):
    with pytest.raises(S.SolverError):
        S.Config.preset("mfu", nx=63).check()
    with pytest.raises(S.SolverError):
        S.Config.preset("nope")
    with pytest.raises(S.SolverError, match="not found"):
        S.load_field(str(tmp_path / "missing.h5"))
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(S.SolverError, match="corrupt"):
        S.load_field(str(bad))


def test_cli_runs_and_reports(tmp_path):
    out = tmp_path / "run"
    r = warm_runs.run([sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo",
                       "--time", "0.3", "--stats-from", "0.1", "--save-every", "100", "--device", "cpu",
                       "--runs-dir", str(tmp_path), "--run-name", "run"],
                      env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    s = json.load(open(out / "summary.json"))
    for k in ("re_tau", "u_tau", "dpdx_mean", "bulk_velocity", "max_divergence", "steps",
              "sim_time", "ms_per_step", "device", "dtype", "grid"):
        assert k in s, k
    assert os.path.isfile(out / "field.h5")
    # statistics start at --stats-from even when no restart file falls in between
    assert s["stats_samples"] >= 1 and os.path.isfile(out / "profiles.npz")
    r = warm_runs.run([sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo",
                       "--init", str(tmp_path / "nope.h5"), "--runs-dir", str(tmp_path),
                       "--run-name", "run"])
    assert r.returncode != 0 and "error: field file not found" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_unstable_member_is_flagged_and_others_unaffected():
    cfg = small()
    f = random_flow(cfg, batch=3, seed=4)
    ref = S.Channel(cfg, batch=1)
    ref.load_state({k: getattr(f, k)[2:3] for k in "uvwp"})
    f.w[1] += 50.0 * torch.randn_like(f.w[1])           # member 1 blows up
    f.w[1, -1] = 0
    f.advance(5)
    ref.advance(5)
    assert f.healthy.tolist() == [True, False, True]
    assert torch.allclose(f.u[2], ref.u[0], atol=1e-13, rtol=0)
    assert torch.isfinite(f.u[0]).all()


@pytest.mark.parametrize("record", [True, False])
def test_health_is_checked_every_step_and_dates_the_first_bad_one(record):
    """A NaN that appears at step 31 of a 120-step advance is dated there (not at the call's end, nor
    at the host's next look); the other member stays healthy; a new state is healthy again."""
    cfg = small()
    f = random_flow(cfg, batch=2, seed=4)
    f.record = record
    f.advance(30)
    assert f.healthy.tolist() == [True, True] and f.bad_step.tolist() == [-1, -1]
    f.u[1, 3, 2, 2] = float("nan")                      # member 1 goes bad in its 31st step
    f.advance(120)
    assert f.healthy.tolist() == [True, False]
    assert f.bad_step.tolist() == [-1, 31]
    assert math.isnan(float(f.bad_time[0])) and float(f.bad_time[1]) == pytest.approx(31 * cfg.dt, abs=1e-12)
    f.advance(60)                                       # the date of the first bad step stays
    assert f.bad_step.tolist() == [-1, 31]
    f.load_state({k: getattr(f, k)[0].clone() for k in "uvwp"})
    assert f.healthy.tolist() == [True, True] and f.bad_step.tolist() == [-1, -1]


def test_cli_reports_a_blow_up_at_its_step_and_keeps_no_restart_of_it(tmp_path):
    """The CLI reads the health every few steps: a field that is bad from the start is reported at
    step 1, one line, exit 2, and nothing is written (the run folder is not left behind)."""
    f = S.Channel(S.Config.preset("demo"), batch=1, dtype=torch.float32)
    f.init_laminar(noise=0.3, seed=0)
    f.w[0, 5, 3, 3] = float("inf")
    S.save_field(str(tmp_path / "bad.h5"), f)
    out = tmp_path / "run"
    r = warm_runs.run([sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo", "--device", "cpu",
                       "--time", "2", "--save-every", "1", "--init", str(tmp_path / "bad.h5"),
                       "--runs-dir", str(tmp_path), "--run-name", "run"],
                      env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 2, r.stderr
    err = [ln for ln in r.stderr.replace("\r", "\n").splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "became unstable" in err[0] and "(step 1)" in err[0], r.stderr
    assert not out.exists()


def test_cli_refuses_a_previous_run_unless_resumed_or_overwritten(tmp_path):
    out = tmp_path / "run"
    base = [sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo", "--device", "cpu",
            "--time", "0.034", "--runs-dir", str(tmp_path), "--run-name", "run"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    assert warm_runs.run(base, env=env).returncode == 0
    first = json.load(open(out / "summary.json"))
    r = warm_runs.run(base, env=env)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "--overwrite" in r.stderr, r.stderr
    assert json.load(open(out / "summary.json")) == first     # untouched
    r = warm_runs.run(base[:-6] + ["--time", "0.068", *base[-4:], "--resume"], env=env)
    assert r.returncode == 0 and json.load(open(out / "summary.json"))["steps"] == 8, r.stderr
    r = warm_runs.run(base + ["--overwrite"], env=env)
    assert r.returncode == 0 and json.load(open(out / "summary.json"))["steps"] == 4, r.stderr


def test_cli_dt_sets_the_step_and_a_resume_keeps_it(tmp_path):
    """--dt 0.017 takes half the steps of the preset's 0.0085; a resume keeps the step it began with and
    refuses another."""
    base = [sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo", "--device", "cpu",
            "--runs-dir", str(tmp_path), "--run-name", "run"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = warm_runs.run(base + ["--time", "0.068", "--dt", "0.017"], env=env)
    s = json.load(open(tmp_path / "run" / "summary.json"))
    assert r.returncode == 0 and s["steps"] == 4 and s["dt"] == 0.017, r.stderr
    r = warm_runs.run(base + ["--time", "0.136", "--resume"], env=env)
    s = json.load(open(tmp_path / "run" / "summary.json"))
    assert r.returncode == 0 and s["steps"] == 8 and s["dt"] == 0.017, r.stderr
    r = warm_runs.run(base + ["--time", "0.2", "--resume", "--dt", "0.0085"], env=env)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "--dt 0.017" in r.stderr, r.stderr


def test_explicit_and_implicit_diffusion_agree_for_small_dt():
    out = []
    for implicit in (True, False):
        cfg = small(dt=2e-4, implicit_z=implicit, re_b=500.0)
        f = random_flow(cfg, seed=6)
        f.advance(20)
        out.append(f.u.clone())
    rel = (out[0] - out[1]).norm() / out[1].norm()
    assert rel < 1e-5, rel


def test_regrid_z_keeps_a_smooth_profile():
    src, dst = S.Grid(small(gr=1.5, nz=24)), S.Grid(small(gr=1.8, nz=20))
    f = {k: np.zeros((24, 8, 8)) for k in "uvwp"}
    f["u"][:] = S.laminar_profile(src.zc)[:, None, None]
    f["w"][:] = np.sin(np.pi * src.zf[1:])[:, None, None]
    g = S.regrid_z(f, src, dst)
    assert g["u"].shape == (20, 8, 8)
    assert np.max(np.abs(g["u"][:, 0, 0] - S.laminar_profile(dst.zc))) < 1e-2
    assert np.max(np.abs(g["w"][:, 0, 0] - np.sin(np.pi * dst.zf[1:]))) < 1e-2


def test_cli_resume_equals_uninterrupted(tmp_path):
    """A run continued with --resume reports the same statistics as one run straight through."""
    base = [sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo", "--device", "cpu",
            "--dtype", "float64", "--stats-from", "0.1", "--save-every", "0.085"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    base += ["--runs-dir", str(tmp_path)]

    def chunked():
        for t, extra in (("0.17", []), ("0.34", ["--resume"])):
            r = warm_runs.run(base + ["--time", t, "--run-name", "b", *extra], env=env)
            assert r.returncode == 0, r.stderr

    # the uninterrupted run in a new interpreter, the chunks in warm children (tests/warm_runs.py)
    r, _ = side_by_side(lambda: warm_runs.run(base + ["--time", "0.34", "--run-name", "a"], env=env, cold=True),
                        chunked)
    assert r.returncode == 0, r.stderr
    sa, sb = (json.load(open(tmp_path / d / "summary.json")) for d in "ab")
    assert sa["steps"] == sb["steps"] == 40 and sa["stats_samples"] == sb["stats_samples"] > 0
    assert sa["dpdx_mean"] == sb["dpdx_mean"]
    pa, pb = np.load(tmp_path / "a" / "profiles.npz"), np.load(tmp_path / "b" / "profiles.npz")
    assert np.array_equal(pa["uu"], pb["uu"]) and np.array_equal(pa["U"], pb["U"])


@pytest.mark.parametrize("mode", ["band", "sweep"])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-13), (torch.float32, 2e-6)])
def test_banded_and_sweep_crank_nicolson_equal_dense(mode, dtype, tol):
    """The truncated-band CN inverse (a stencil) and the Thomas sweep are the dense inverse to
    round-off."""
    cfg = small(nz=40, gr=1.8, dt=0.0085)
    out = []
    for mode in (mode, "dense"):
        f = random_flow(S.Config(**{**cfg.__dict__, "cn_solve": mode}), batch=2, seed=8, dtype=dtype)
        f.set_wall_velocity(random_wall(cfg, batch=2))
        f.advance(10)
        out.append((f.u.double().clone(), f.w.double().clone(), f.pop_log()["dpdx"]))
    assert f.cn_mode == "dense" and 2 <= S.band_width(  # the band really is narrower than the matrix
        [np.linalg.inv(np.eye(40) - 1e-6 * S.Grid(cfg).lap_centre("dirichlet"))], 2.2e-16) < 39
    for a, b in zip(out[0], out[1]):
        assert (a - b).abs().max() < tol * max(1.0, float(b.abs().max())), (a - b).abs().max()


def test_reset_member_after_blowup_is_clean():
    """State buffers are updated in place: a blown-up member, reloaded, evolves exactly as a fresh
    flow (nothing stale, e.g. the previous substep's right-hand side, leaks in)."""
    cfg = small(cn_solve="band")
    f = random_flow(cfg, batch=2, seed=4)
    good = {k: getattr(f, k).clone() for k in "uvwp"}
    f.w[1] += 1e3 * torch.randn_like(f.w[1])
    f.w[1, -1] = 0
    f.advance(3)
    assert not bool(f.healthy[1]) and not torch.isfinite(f.u[1]).all()
    f.load_state(good)
    ref = S.Channel(cfg, batch=2)
    ref.load_state(good)
    f.advance(3)
    ref.advance(3)
    assert torch.equal(f.u, ref.u) and torch.equal(f.p, ref.p)



@pytest.mark.parametrize("cn,poisson", [("auto", "auto"), ("sweep", "sweep"), ("dense", "eig")])
def test_compiled_path_equals_eager(cn, poisson):
    """The GPU code path (torch.compile'd fused stencils, in-place state updates; the banded CN
    and sweep Poisson of compiled CPU runs, the unrolled Thomas sweeps, or the dense CN GEMM
    writing into the state + eig Poisson: the compiled CUDA defaults), compiled here for the
    CPU, computes the eager flow to round-off."""
    cfg = small(nz=16, dt=0.0085, cn_solve=cn, poisson=poisson)
    out = []
    for comp in (False, True):
        f = random_flow(S.Config(**{**cfg.__dict__, "compile": comp}), batch=2, seed=9)
        f.set_wall_velocity(random_wall(cfg, batch=2))
        f.advance(3)
        out.append((f.u.clone(), f.p.clone(), f.pop_log()["dpdx"]))
    assert f.cn_mode == {"auto": "band"}.get(cn, cn) and f.poisson_mode == {"auto": "sweep"}.get(poisson, poisson)
    for a, b in zip(*out):
        assert (a - b).abs().max() < 1e-12 * max(1.0, float(b.abs().max()))


@pytest.mark.parametrize("cn,poisson", [("sweep", "eig"), ("dense", "auto")])
def test_big_flow_layout_keeps_the_flow(cn, poisson):
    """The big-flow layout (the new RHS written over the previous, the eig Poisson's inverse
    eigenvalues made on the fly, the fields as views of one allocation, slabs of one flow)
    computes the same flow as the small-flow one: bitwise in eager code, to round-off through
    the compiled passes (sweep CN + eig Poisson: the float32 CUDA path of the paper grid)."""
    cfg = small(nz=16, dt=0.0085, cn_solve=cn, poisson=poisson)
    for comp in (False, True):
        out = []
        for big in (False, True):
            f = random_flow(S.Config(**{**cfg.__dict__, "compile": comp}), batch=2, seed=4, big=big)
            f.set_wall_velocity(random_wall(cfg, batch=2))
            f.advance(3)
            out.append((f.u.clone(), f.pop_log()["dpdx"]))
        for a, b in zip(*out):
            err = float((a - b).abs().max())
            assert err == 0.0 if not comp else err < 1e-12 * max(1.0, float(b.abs().max())), err


def test_sweep_is_the_thomas_solve():
    """tri_sweep from thomas_factors solves the tridiagonal system (against a dense solve), with
    the Poisson's scale."""
    g = torch.Generator().manual_seed(2)
    n = 12
    lo, up = torch.rand(n, generator=g, dtype=torch.float64), torch.rand(n, generator=g, dtype=torch.float64)
    lo[0], up[-1] = 0.0, 0.0
    di = 3.0 + torch.rand(n, generator=g, dtype=torch.float64)
    T = torch.diag(di) + torch.diag(lo[1:], -1) + torch.diag(up[:-1], 1)
    lo_, cp, deni = (torch.tensor(a).view(-1, 1, 1) for a in S.thomas_factors(T.numpy()))
    assert torch.equal(lo_.flatten(), lo)
    r = torch.randn(2, n, 3, 5, generator=g, dtype=torch.float64)
    one = S.tri_sweep(r, lo_, cp, deni, scale=0.25)
    ref = 0.25 * torch.linalg.solve(T, r.movedim(1, -1).unsqueeze(-1)).squeeze(-1).movedim(-1, 1)
    assert (one - ref).abs().max() < 1e-13


def test_time_integration_converges_at_second_order_or_better():
    """RK3 + Crank-Nicolson with a projection per substep, nonlinear flow with transpiration:
    the error at a fixed time against a 16x finer step falls at least 4x per halving
    (measured ~8x: the CN error is small at these parameters). The initial field must be
    consistent with the wall velocity: switched on impulsively, w_w makes the error O(dt)
    (measured ratio ~2.2), the price of every zero-order-hold actuation change."""
    base = dict(lx=1.0, ly=1.0, nx=8, ny=8, nz=16, gr=1.5, re_b=500.0, det_index=4)
    T = 0.2
    f0 = random_flow(S.Config(**base, dt=0.01), seed=3, amp=0.3)
    f0.set_wall_velocity(random_wall(S.Config(**base, dt=0.01), amp=0.05))
    f0.project()                       # an initial field consistent with the wall transpiration
    state = {k: v.clone() for k, v in f0.state().items()}
    out = {}
    for n in (10, 20, 40, 160):
        f = S.Channel(S.Config(**base, dt=T / n), batch=1)
        f.load_state(state)
        f.advance(n)
        out[n] = f.u.clone()
    e = [float((out[n] - out[160]).abs().max()) for n in (10, 20, 40)]
    assert e[0] / e[1] > 4.0 and e[1] / e[2] > 3.8, e


def test_no_rhs_is_held_between_steps():
    """The next step's first substep (rho = 0) does not read the previous RHS, so a step
    releases them (3 fields of live memory); written in place (big) the buffers persist by design."""
    for big in (False, True):
        f = random_flow(small(nz=8), batch=1, seed=1, big=big)
        f.advance(2)
        assert all((r is None) != big for r in f._r)


# 20 fp64 CPU steps of the demo grid from data/demo_field.h5 (default Config): the values the
# default numerical path gave before the explicit-grid and forcing options existed
PINNED_DPDX = [-0.00419923671248747, -0.00419966075514315, -0.00420008179880081,
               -0.00420049950213481, -0.00420091379364658, -0.00420132460408457,
               -0.00420173186620909, -0.00420213551454404, -0.00420253548495892,
               -0.00420293171456428, -0.00420332414176401, -0.00420371270582423,
               -0.00420409734704307, -0.00420447800680296, -0.00420485462715264,
               -0.0042052271510814, -0.00420559552251914, -0.00420595968616653,
               -0.0042063195876387, -0.00420667517339996]
PINNED_FIELDS = {  # sum, sum of squares, value at [k=5, j=7, i=11]
    "u": (42999.261183484276, 42586.56965131939, 0.8045426663725214),
    "v": (66.17263811288448, 118.92252381070408, 0.09139742122312068),
    "w": (0.0, 64.06831834079347, -0.016315385600072847),
    "p": (5.787734896941761, 2.141859566981789, 0.005920022053392877),
}


def demo_steps(nsteps=20, **over):
    fld = S.load_field(os.path.join(ROOT, "data", "demo_field.h5"))
    f = S.Channel(S.Config.preset("demo", **over), dtype=F64)
    f.load_state({k: fld[k][0] for k in ("u", "v", "w", "p", "ww")})
    f.advance(nsteps)
    return f


def test_default_path_pinned_demo_20_steps():
    f = demo_steps()
    dpdx = f.pop_log()["dpdx"][:, 0].numpy()
    # dp/dx is the bulk correction over dt: the cancellation in 1 - <u*> lifts its round-off to ~1e-11
    # relative, and a CPU of another vector width sums in another order (fields agree to 1e-14)
    np.testing.assert_allclose(dpdx, PINNED_DPDX, rtol=1e-10, atol=0)
    for k, (s, s2, pt) in PINNED_FIELDS.items():
        a = getattr(f, k)[0]
        assert abs(float(a.sum()) - s) <= 1e-12 * max(1.0, abs(s)) + 1e-12, k
        assert abs(float((a * a).sum()) - s2) <= 1e-12 * s2, k
        assert abs(float(a[5, 7, 11]) - pt) <= 1e-12 * abs(pt) + 1e-15, k
    assert abs(float(f.bulk_velocity()[0]) - 1.0) <= 1e-14
    assert abs(float(f.scalars()["tau_w"][0]) - 0.004206851585665289) <= 1e-12 * 0.0042


# ---- CaNS interop: explicit grids, CaNS's bulk forcing, CaNS's own states --------------------
CANS = os.path.join(ROOT, "tests", "data", "cans")
CANS_FILES = ["grid.bin", "grid.out", "forcing.out"] + [f"{d}/fld_{k}.bin" for d in ("in", "step1", "step100") for k in "uvwp"]


def cans_config(**over):
    """The case of tests/data/cans (benchmarks/cans_reference.py, VALIDATION.md)."""
    base = dict(lx=2.67, ly=0.8, nx=16, ny=16, nz=24, gr=1.5, re_b=2870.0, dt=0.0085, det_index=6,
                grid_file=os.path.join(CANS, "grid.bin"), forcing="cans")
    base.update(over)
    return S.Config(**base)


def cans_errors(flow, name):
    """max |ours - CaNS| of u, v, w and of p up to a constant (the Neumann Poisson's free gauge)."""
    r = S.read_cans(os.path.join(CANS, name, "fld_u.bin"), 16, 16, 24)
    d = {k: getattr(flow, k)[0].numpy() - r[k] for k in "uvwp"}
    d["p"] = d["p"] - d["p"].mean()
    return {k: float(np.abs(v).max()) for k, v in d.items()}


@pytest.mark.skipif(not all(os.path.isfile(os.path.join(CANS, f)) for f in CANS_FILES),
                    reason="tests/data/cans lacks the CaNS reference states")
def test_cans_reference_states_reproduced():
    """Restart from CaNS's own files on CaNS's grid with CaNS's forcing: CaNS's next state, the
    state 100 steps on and dp/dx of every step (measured: 2.2e-15 after 1 step, 1.1e-13 after 100,
    dp/dx to 5.1e-13: dp/dx = -sum(f)/dt carries the round-off of 1 - <u*> times 1/dt)."""
    ref = np.loadtxt(os.path.join(CANS, "forcing.out"), ndmin=2)   # time, dp/dx, dp/dy, dp/dz, U_b, V_b, W_b
    flow = S.Channel(cans_config(), dtype=F64)
    flow.load_state(S.read_cans(os.path.join(CANS, "in", "fld_u.bin"), 16, 16, 24))
    flow.advance(1)
    e1 = cans_errors(flow, "step1")
    assert max(e1.values()) < 1e-14, e1
    flow.advance(99)
    e100 = cans_errors(flow, "step100")
    assert max(e100.values()) < 5e-13, e100
    log = flow.pop_log()
    assert np.abs(log["dpdx"][:, 0].numpy() - ref[:, 1]).max() < 2e-12
    assert np.abs(log["u_bulk"][:, 0].numpy() - ref[:, 4]).max() < 1e-13
    assert abs(ref[-1, 4] - 1) > 1e-11                  # CaNS's forcing leaves U_b off 1; ours follows it
    # either difference alone is far above round-off: today's gr grid, or the exact forcing
    for over, floor in ((dict(grid_file=""), 1e-9), (dict(forcing="exact"), 1e-11)):
        f = S.Channel(cans_config(**over), dtype=F64)
        f.load_state(S.read_cans(os.path.join(CANS, "in", "fld_u.bin"), 16, 16, 24))
        f.advance(1)
        assert cans_errors(f, "step1")["u"] > floor, over


def test_explicit_grid_equal_to_the_gr_grid_is_bitwise(tmp_path):
    """The gr grid given as faces (zf), as a CaNS grid.bin, as a text file or as a field file
    steps exactly like the default."""
    cfg = small()
    g = S.Grid(cfg)
    S.write_grid(str(tmp_path / "grid.bin"), g)
    np.savetxt(str(tmp_path / "faces.txt"), g.zf, fmt="%.17g")
    ref = random_flow(cfg, seed=3)
    S.save_field(str(tmp_path / "f.h5"), ref)
    init = {k: getattr(ref, k).clone() for k in "uvwp"}
    ref.advance(3)
    for over in (dict(zf=tuple(g.zf)), dict(grid_file=str(tmp_path / "grid.bin")),
                 dict(grid_file=str(tmp_path / "faces.txt")), dict(grid_file=str(tmp_path / "f.h5"))):
        f = S.Channel(small(gr=0.7, **over), dtype=F64)      # gr is ignored
        assert f.grid.explicit and np.array_equal(f.grid.dzf, g.dzf) and np.array_equal(f.grid.zf, g.zf)
        f.load_state(init)
        f.advance(3)
        for k in "uvwp":
            assert torch.equal(getattr(f, k), getattr(ref, k)), (over, k)


def test_cans_grid_files_read_alike_and_bad_grids_refused(tmp_path):
    if os.path.isfile(os.path.join(CANS, "grid.bin")):
        a = S.read_grid(os.path.join(CANS, "grid.bin"), 24)
        gr = S.Grid(cans_config(grid_file=""))
        # CaNS's k/N in single precision: its gr grid is 3e-8 off ours
        assert 1e-8 < np.abs(a["zf"] - gr.zf).max() < 1e-7
        raw = np.fromfile(os.path.join(CANS, "grid.bin"))
        assert np.array_equal(S.Grid(cans_config()).dzc, raw[:24])   # CaNS's dzc from its dzf
        b = S.read_grid(os.path.join(CANS, "grid.out"))             # its text twin: the same digits
        assert all(np.array_equal(a[k], b[k]) for k in a)
    cfg = small()
    g = S.Grid(cfg)
    np.save(str(tmp_path / "faces.npy"), g.zf)
    assert np.array_equal(S.read_grid(str(tmp_path / "faces.npy"))["dzf"], g.dzf)
    # grid.out as CaNS writes it: rows k = 0..nz+1 of 0, zf, zc, dzf, dzc
    zc = np.r_[-0.5 * g.dzf[0], g.zc, g.zf[-1] + 0.5 * g.dzf[-1]]
    rows = np.c_[np.zeros(cfg.nz + 2), np.r_[g.zf, g.zf[-1] + g.dzf[-1]], zc,
                 np.r_[g.dzf[0], g.dzf, g.dzf[-1]], np.r_[g.dzf[0], g.dzc, g.dzc[-1]]]
    np.savetxt(str(tmp_path / "grid.out"), rows, fmt="%.17g")
    out = S.read_grid(str(tmp_path / "grid.out"), cfg.nz)
    assert np.array_equal(out["dzf"], g.dzf) and np.array_equal(out["zf"], g.zf)
    bad = {"missing.bin": None, "short.bin": np.zeros(10), "down.txt": g.zf[::-1],
           "few.txt": g.zf[:-2], "long.txt": g.zf * 1.5}
    msgs = {"missing.bin": "not found", "short.bin": "expected 4 nz", "down.txt": "strictly increasing",
            "few.txt": "expected nz\\+1", "long.txt": "expected \\[0, lz"}
    for name, arr in bad.items():
        path = str(tmp_path / name)
        if arr is not None:
            (arr.tofile(path) if name.endswith(".bin") else np.savetxt(path, arr))
        with pytest.raises(S.SolverError, match=msgs[name]) as e:
            S.Grid(small(grid_file=path))
        assert "\n" not in str(e.value)
    (tmp_path / "junk.txt").write_text("a b c\n")
    with pytest.raises(S.SolverError, match="unreadable grid file"):
        S.read_grid(str(tmp_path / "junk.txt"))
    with pytest.raises(S.SolverError, match="not both"):
        small(zf=tuple(g.zf), grid_file=str(tmp_path / "faces.npy")).check()
    with pytest.raises(S.SolverError, match="faces"):
        small(zf=(0.0, 0.5, 1.0)).check()
    with pytest.raises(S.SolverError, match="forcing"):
        small(forcing="nope").check()
    for bad in (dict(poisson="thomas"), dict(poisson="scan"), dict(cn_solve="block"), dict(cn_solve="scan")):
        with pytest.raises(S.SolverError, match=next(iter(bad))):
            small(**bad).check()


def test_cans_forcing_leaves_ub_off_and_equals_exact_with_explicit_diffusion():
    f = demo_steps(10, forcing="cans")
    ub = f.pop_log()["u_bulk"][:, 0].numpy() - 1
    assert 1e-12 < np.abs(ub).max() < 1e-9
    g = demo_steps(10, forcing="exact")
    assert np.abs(g.pop_log()["u_bulk"][:, 0].numpy() - 1).max() < 1e-14
    cfg = small(implicit_z=False, dt=0.002)
    a, b = random_flow(cfg, seed=2), random_flow(S.Config(**{**cfg.__dict__, "forcing": "cans"}), seed=2)
    a.advance(5)
    b.advance(5)
    for k in "uvwp":
        assert torch.allclose(getattr(a, k), getattr(b, k), rtol=0, atol=1e-14), k
    assert torch.allclose(a.pop_log()["dpdx"], b.pop_log()["dpdx"], rtol=0, atol=1e-12)


def test_restart_carries_its_explicit_grid(tmp_path):
    """A field run on an explicit grid keeps it through --init and --resume; other grids are
    interpolated onto the run's, a resume onto another grid is refused."""
    cfg = S.Config.preset("demo")
    zf = S.Grid(cfg).zf ** 1.1                           # a grid no gr gives
    np.savetxt(str(tmp_path / "faces.txt"), zf, fmt="%.17g")
    run = str(tmp_path / "run")
    args = ["--preset", "demo", "--device", "cpu", "--dtype", "float64", "--time", "0.017",
            "--save-every", "100", "--runs-dir", str(tmp_path), "--run-name", "run"]
    assert S.main(args + ["--grid", str(tmp_path / "faces.txt"), "--forcing", "cans"]) == 0
    fld = S.load_field(os.path.join(run, "field.h5"))
    assert np.array_equal(fld["grid"]["zf"], zf) and fld["config"]["forcing"] == "cans"
    a = S.RunArgs(preset="demo", init=os.path.join(run, "field.h5"))
    flow = S.initial_flow(a, cfg, "cpu", F64)
    assert np.array_equal(flow.grid.zf, zf) and np.array_equal(flow.grid.dzf, fld["grid"]["dzf"])
    assert np.allclose(flow.u[0].numpy(), fld["u"][0], rtol=0, atol=1e-8)   # not interpolated (projected)
    b = S.RunArgs(preset="demo", init=a.init, gr=1.5)    # a grid asked for: interpolated onto it
    flow = S.initial_flow(b, S.Config.preset("demo", gr=1.5), "cpu", F64)
    assert np.array_equal(flow.grid.zf, S.Grid(cfg).zf) and not np.allclose(flow.u[0].numpy(), fld["u"][0], rtol=0, atol=1e-4)
    assert S.main(args + ["--resume", "--time", "0.034"]) == 0
    fld2 = S.load_field(os.path.join(run, "field.h5"))
    assert fld2["step"] == 4 and np.array_equal(fld2["grid"]["dzf"], fld["grid"]["dzf"])
    with pytest.raises(S.SolverError, match="another wall-normal grid"):
        S.main(args + ["--resume", "--time", "0.05", "--gr", "1.5"])


def test_cfl_max_flag_stops_a_run_at_its_threshold(tmp_path):
    """--cfl-max: a field with CFL ~1.7 (a uniform spanwise drift on the laminar flow) stops at
    step 1 under the default for an --init run (1.5) and runs under --cfl-max 2; from the laminar
    trip the default threshold is TRIP_CFL_MAX (the transition's overshoot)."""
    cfg = S.Config.preset("demo")
    f = S.Channel(cfg, batch=1, dtype=torch.float32)
    f.init_laminar()
    speed = float(S.max_speed(f.u, f.v, f.w, f.c)[0])
    f.v += (1.7 / cfg.dt - speed) * f.grid.dy            # dt*(|u|/dx + |v|/dy) = 1.7
    S.save_field(str(tmp_path / "fast.h5"), f)
    run = lambda *extra, name: warm_runs.run(
        [sys.executable, os.path.join(ROOT, "solver.py"), "--preset", "demo", "--device", "cpu", "--time",
         str(3 * cfg.dt), "--save-every", "1", "--init", str(tmp_path / "fast.h5"), "--runs-dir", str(tmp_path),
         "--run-name", name, *extra], env={**os.environ, "OMP_NUM_THREADS": "1"})
    r, r2 = side_by_side(lambda: run(name="a"), lambda: run("--cfl-max", "2", name="b"))
    assert r.returncode == 2 and "CFL > 1.5" in r.stderr, r.stderr
    assert r2.returncode == 0, r2.stderr
    assert S.TRIP_CFL_MAX > 1.8 and S.Config().cfl_max == 1.5


def test_compile_cache_carries_compiled_kernels_to_a_fresh_cache(tmp_path, monkeypatch):
    """save_compile_cache after a compile, then, with the in-memory caches reset and an empty
    inductor cache folder (a fresh machine), load_compile_cache: the same compile is served from
    the file (an FX-graph cache hit); a missing or corrupt file is reported and falls back."""
    from torch._dynamo.utils import counters
    fn = lambda x: torch.sin(x) * 2 + 1   # noqa: E731
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "machine1"))
    torch.compiler.reset()
    assert torch.allclose(torch.compile(fn)(torch.ones(4)), fn(torch.ones(4)))
    assert S.save_compile_cache(str(tmp_path / "cache.bin"))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "machine2"))
    torch.compiler.reset()
    (tmp_path / "bad.bin").write_bytes(b"not a cache")
    assert not S.load_compile_cache(str(tmp_path / "bad.bin"))
    assert not S.load_compile_cache(str(tmp_path / "missing.bin")) and not S.save_compile_cache("")
    assert S.load_compile_cache(str(tmp_path / "cache.bin"))
    assert any((tmp_path / "machine2" / "fxgraph").rglob("*"))   # the graph came from the file
    counters.clear()
    assert torch.allclose(torch.compile(fn)(torch.ones(4)), fn(torch.ones(4)))
    assert counters["inductor"]["fxgraph_cache_hit"] == 1 and counters["inductor"]["fxgraph_cache_miss"] == 0
    torch.compiler.reset()
