"""Figures and tables of the paper's Results section, from the files evaluate.py and refine_es.py write.

Launch:

    python analyze.py runs/NAME                        # figures -> runs/NAME/figures, tables -> runs/NAME/tables
    python analyze.py runs/NAME --formats png          # PNG only (faster)
    python analyze.py runs/NAME --cases noctrl,es      # a subset of the cases
    python analyze.py runs/NAME --unreg runs/UNREG     # Appendix A table against a second ES folder
    python analyze.py --help                           # every option

Needs numpy, scipy, h5py and matplotlib (Agg); no torch.

Outputs (each figure as PNG and PDF, each table as Markdown, LaTeX booktabs and CSV; every
table is also printed to stdout as Markdown; all files written atomically, temp then os.replace):
    figures/escurve          refinement curve: best fitness and population-mean DR per generation
    figures/fik              FIK weighted Reynolds stress against z/H and its cumulative integral
    figures/stresses_uu      <u'u'>+ against z+ (own u_tau), MKM overlay on the non-actuated case
    figures/stresses_uw      <u'w'>+ against z+ (own u_tau), MKM overlay on the non-actuated case
    figures/aniso            anisotropy-invariant trajectories (xi, eta) in the Lumley triangle
    figures/policymap        mean actuation conditioned on (u', w') bins at z_d, controlled cases,
                             in each case's own wall units (w_w+ against u'+, w'+), as figures/quadrant
    figures/structure        instantaneous w_w at the wall, u' and w' at z_d, one row per case
    figures/quadrant         joint PDF of (u'+, w'+) at z_d; the boxes give the fraction of the time
                             spent in each quadrant (of the samples, over the plane and the window)
    figures/spectra_uu       premultiplied 1-D spectra of u' at z_d against lambda_x+ and lambda_y+
    figures/spectra_ww       premultiplied 1-D spectra of w' at z_d against lambda_x+ and lambda_y+
    figures/spectra_2d       premultiplied 2-D spectra kx ky E of u' and w' in (lambda_x+, lambda_y+)
                             (each spectrum's title gives its plane: z/H and z+)
    figures/smooth_actions   distribution of the raw per-patch decisions of the learnt controllers
    figures/actuation_xt     the wall actuation averaged over y against x and t, one panel per controlled
                             case (times (-1)^n, its envelope, where the box wave flips sign every
                             interval n), and the share of its variance in the box-length wave against t
    tables/tab_dr            DR, u_tau, Re_tau_eff (the paper's table)
    tables/tab_dr_extended   + DR standard error, net saving, W_w, P_p, momentum residual, actuation
    tables/tab_decomp        FIK fractions viscous / buffer / log+ and the Renard-Deck turbulent fraction
    tables/tab_fik_check     C_f, its FIK and RD reconstructions, and the DR the FIK integral implies
    tables/tab_quadrant      quadrant contributions Q1..Q4 and <u'w'>+ at z_d
    tables/tab_policy        correlation of w_w with u' and w', and how much of each map w' alone explains
    tables/tab_actuation     how much of the actuation is a pattern set by the box: its x and y averages,
                             the box-length wave, its phase speed and how much of it stands still
    tables/tab_unreg         regularised vs unregularised search (only when both runs exist)
    tables/vs_paper          every number of the paper's tables (and ES curve) beside ours, with the difference

INPUT SCHEMA (binding; written by evaluate.py, and by refine_es.py for the ES log)

runs/NAME/stats_<case>.h5, case in {noctrl, opposition, gru_marl, es}; any other name is drawn in
grey and labelled with its attr 'label'.
  Root attrs: case (str), label (str), nu, re_b, Lx, Ly, Nx, Ny, Nz, gr, det_index (int, CaNS
    1-based), z_det (z/H of the detection plane), t_window, n_samples, dpdx_mean, dpdx_ref
    (non-actuated), dr, dr_se (block standard error), u_tau, re_tau_eff, pumping_power,
    wall_power, ke_flux, net_saving, momentum_residual, actuation_rms, saturated_fraction.
    dr, dr_se, net_saving, momentum_residual are fractions (0.257, not 25.7).
  grid/zc (Nz) cell-centre z/H; grid/zf (Nz+1) face z/H (zf[0]=0 wall, zf[Nz]=1 symmetry plane).
  profiles/U, uu, vv, ww, uv, uw, vw (Nz, at zc): mean velocity and Reynolds stresses <u'u'> etc.
    in code units, not wall-scaled. w is the WALL-NORMAL velocity; uw = <u'w'> < 0 in the channel.
  timeseries/t, dpdx, wall_power, ke_flux, pumping_power, tau_w (n_samples each; not used here).
  spectra/kx (Nx//2+1), ky (Ny//2+1): angular wavenumbers 2 pi/lambda in code units, kx[0]=ky[0]=0,
    uniformly spaced. spectra/Euu_2d, Eww_2d (Ny//2+1, Nx//2+1): one-sided 2-D spectra at the
    detection plane, entries summing to <u'u'> (<w'w'>) there. spectra/Euu_x, Eww_x (Nx//2+1),
    Euu_y, Eww_y (Ny//2+1): 1-D spectra, each summing to the variance.
  pdf/u_edges, w_edges (nb+1): bin edges in the case's own wall units (u'+, w'+);
    pdf/joint (nb, nb): probability density of (u'+, w'+) at z_d, axis 0 = u'+ bin, axis 1 = w'+ bin
    (np.histogram2d(u, w) order), integrating to 1; pdf/quadrant (4,): contributions of Q1..Q4 to
    <u'w'>+ (summing to <u'w'>+ at z_d); pdf/occupation (4,): fraction of samples per quadrant.
    Q1 u'>0,w'>0; Q2 u'<0,w'>0 (ejections); Q3 u'<0,w'<0; Q4 u'>0,w'<0 (sweeps). Spectra, PDF and
    quadrants are sampled with the profiles (every phase of the actuation hold); optional
    pdf/quadrant_sensed, occupation_sensed (4,): the same at the instants the controllers sense.
  policy_map/u_edges, w_edges (nb+1, code units of u', w' at z_d); policy_map/mean_action (nb, nb):
    mean wall velocity w_w per bin, axis 0 = u' bin, axis 1 = w' bin, NaN where empty;
    policy_map/count (nb, nb); group attrs corr_u, corr_w (correlation of w_w with u', w').
    Present for every controlled case.
  actions/hist_edges (nh+1), actions/hist_counts (nh): histogram of the raw per-patch decisions
    a in [-1, 1] (gru_marl and es only); group attr mean.
  snapshots/ww, u, w (n_snap, Ny, Nx): wall actuation and detection-plane fluctuations
    (axis -2 = y spanwise, axis -1 = x streamwise).
  actuation/t (n), y_mean (n, Nx), x_mean (n, Ny), var (n): the wall field of every actuation interval,
    averaged over y and over x, and its variance over the wall (controlled cases; optional: without
    it tab_actuation reads the snapshots and figures/actuation_xt is skipped).
Optional:
  runs/NAME/es_log.jsonl: one JSON object per candidate with keys generation, index, fitness, dr,
    pen_t, pen_s, pen_0, pen_e, penalty, net_saving, wall_power, guard (bool), healthy (bool; a
    candidate that blew up has null numbers). Generations count from 1 (logs that start at 0 are
    shown from 1 too).
  runs/NAME/es_summary.json: per-generation lists best_fitness, mean_dr, mean_penalty, and
    'deployed' (read here as a dict with generation, index and/or fitness when present);
    generation_numbering "from 1" in refine_es.py's (older summaries count from 0).
  runs/NAME/unreg/ (or --unreg PATH): a second ES folder (stats_es.h5 + es_log.jsonl/es_summary.json)
    from the unregularised search, for Appendix A's table.
Attrs of a group may also sit on its main dataset or, prefixed (policy_corr_u...), at the root:
they are looked up in that order. Anything not listed above is ignored.

Conventions: the half channel runs from the wall z=0 to the symmetry plane z=H=1, U_b=1 and
rho=1 in code units, Re_b = U_b H / nu on the HALF height. Wall units use each case's own u_tau
unless a caption says otherwise.

Every figure carries a subtitle such as 'demo grid, short run (20 t.u. windows): not the paper's
statistics' when its inputs say so (run_note): a stats file's attr preset or es_summary.json's
preset is 'demo', or a case was averaged over less than the paper's window (t_window below 100 t.u.
for noctrl and opposition, 500 for the learnt cases), or the search ran fewer generations or scored
actuations than the paper's (es_summary.json's args generations < 8 or score < 70).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import os
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402

logging.getLogger("fontTools").setLevel(logging.ERROR)  # font subsetting chatter when writing PDFs

try:
    import h5py
except ImportError:  # reported as a one-line error in main()
    h5py = None


# ----------------------------------------------------------------------------- configuration
@dataclass
class Config:
    run_dir: str = field(default="", metadata=dict(
        help="results folder written by evaluate.py / refine_es.py (holds stats_<case>.h5)"))
    out: str = field(default="", metadata=dict(
        help="output root; figures go to OUT/figures, tables to OUT/tables (default: RUN_DIR)"))
    formats: str = field(default="png,pdf", metadata=dict(
        help="comma-separated figure formats understood by matplotlib"))
    cases: str = field(default="", metadata=dict(
        help="comma-separated cases to analyse, in plotting order (default: noctrl,opposition,"
             "gru_marl,es plus any other stats_*.h5 in RUN_DIR)"))
    baseline_case: str = field(default="noctrl", metadata=dict(
        help="non-actuated reference case: its u_tau scales the FIK figure and carries the MKM overlay"))
    unreg: str = field(default="", metadata=dict(
        help="folder of the unregularised ES run for tab_unreg (default: RUN_DIR/unreg if present)"))
    reference: str = field(default="", metadata=dict(
        help="MKM chan180.reystress file for the stress overlay (default: data/mkm_chan180/chan180.reystress)"))
    decomp_scaling: str = field(default="own", metadata=dict(
        help="u_tau that sets z+ = 5 and 30 in tab_decomp: 'own' (each case) or 'baseline'"))
    snapshot: int = field(default=0, metadata=dict(
        help="index of the snapshot drawn in figures/structure (negative counts from the end)"))
    min_count: int = field(default=5, metadata=dict(
        help="policy-map bins with fewer samples than this are left blank"))
    shift_fitness: bool = field(default=True, metadata=dict(
        help="shift the best-fitness curve by one constant so the deployed candidate reads its "
             "long-window DR, as in the paper (use --no-shift-fitness to plot raw fitness)"))
    dpi: int = field(default=200, metadata=dict(help="resolution of raster figures"))
    strict: bool = field(default=False, metadata=dict(
        help="raise on a failing figure or table instead of skipping it with a one-line note"))


def parse_args(argv=None) -> Config:
    # (solver.parse_config builds the other stages' command lines; this script runs without torch)
    launch = __doc__[__doc__.index("Launch:"):__doc__.index("Needs numpy")].strip()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=launch.replace("Launch:", "launch:"),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Config):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata["help"]
        if "default" not in help_ and f.name != "run_dir":
            help_ += f" (default: {f.default})"
        if f.name == "run_dir":
            p.add_argument("run_dir", help=help_)
        elif f.type in ("bool", bool):
            p.add_argument(flag, default=f.default, action=argparse.BooleanOptionalAction, help=help_)
        else:
            typ = int if f.type in ("int", int) else str
            p.add_argument(flag, type=typ, default=f.default, help=help_)
    return Config(**vars(p.parse_args(argv)))


KNOWN_CASES = ("noctrl", "opposition", "gru_marl", "es")
STYLE = {  # the paper's colours
    "noctrl": dict(color="#009988", label="non-actuated", ls="-"),
    "opposition": dict(color="#0077BB", label="opposition", ls="-"),
    "gru_marl": dict(color="#EE7733", label="GRU-MARL", ls="-"),
    "es": dict(color="#CC3311", label="ES", ls="-"),
}
GREYS = ("#777777", "#444444", "#AAAAAA")
OTHER_LS = ("--", "-.", ":")


class InputError(Exception):
    """A missing or unreadable input file: reported as one line, never as a traceback."""


# ----------------------------------------------------------------------------- loading
def _plain(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, np.generic):
        v = v.item()
    return v.decode() if isinstance(v, bytes) else v


@dataclass
class Case:
    name: str
    label: str
    color: str
    ls: str
    attrs: dict
    data: dict  # 'group/name' -> np.ndarray
    node_attrs: dict  # 'group' or 'group/name' -> attrs

    def a(self, key, default=float("nan")):
        v = self.attrs.get(key, default)
        return v if v is not None else default

    def has(self, *keys):
        return all(k in self.data for k in keys)

    def group_attr(self, group, key, dataset=None, default=float("nan")):
        for node in (group, f"{group}/{dataset}" if dataset else None):
            if node and key in self.node_attrs.get(node, {}):
                return self.node_attrs[node][key]
        for k in (f"{group}_{key}", f"policy_{key}" if group == "policy_map" else None,
                  f"action_{key}" if group == "actions" else None):
            if k and k in self.attrs:
                return self.attrs[k]
        return default

    @property
    def u_tau(self):
        return float(self.a("u_tau"))

    @property
    def nu(self):
        return float(self.a("nu"))


def load_stats(path: Path, name: str, other_index: int = 0) -> Case:
    """Read one stats_<case>.h5 completely into memory; InputError if it is not usable."""
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        data, node_attrs = {}, {}
        with h5py.File(path, "r") as f:
            attrs = {k: _plain(v) for k, v in f.attrs.items()}

            def visit(key, obj):
                if len(obj.attrs):
                    node_attrs[key] = {k: _plain(v) for k, v in obj.attrs.items()}
                if isinstance(obj, h5py.Dataset):
                    data[key] = np.asarray(obj[()])

            f.visititems(visit)
    except Exception as e:  # h5py raises OSError for truncated/garbage files, others for damage
        msg = str(e).splitlines()[0] if str(e) else ""
        raise InputError(f"{path}: not a readable HDF5 file ({type(e).__name__}: {msg})") from None
    if "u_tau" not in attrs and "dpdx_mean" in attrs:
        attrs["u_tau"] = math.sqrt(abs(float(attrs["dpdx_mean"])))  # tau_w = -dp/dx H, H = 1
    for key in ("nu", "u_tau"):
        if key not in attrs:
            raise InputError(f"{path}: root attribute '{key}' missing")
    if "grid/zc" not in data:
        raise InputError(f"{path}: dataset grid/zc missing")
    nz = data["grid/zc"].shape[0]
    for key, arr in data.items():
        if key.startswith("profiles/") and arr.shape != (nz,):
            raise InputError(f"{path}: {key} has shape {arr.shape}, grid/zc has {nz} points")
    if name in STYLE:
        st = STYLE[name]
        color, ls, default_label = st["color"], st["ls"], st["label"]
    else:
        color, ls, default_label = GREYS[other_index % 3], OTHER_LS[other_index % 3], name
    label = str(attrs.get("label") or default_label)
    return Case(name, label, color, ls, attrs, data, node_attrs)


def read_es_run(folder: Path):
    """(log rows, summary dict) of an ES run; None where absent. InputError if unreadable."""
    log, summary = None, None
    p = folder / "es_log.jsonl"
    if p.is_file():
        log = []
        try:
            lines = [ln for ln in p.read_text().splitlines() if ln.strip()]
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{p}: unreadable ({e})") from None
        for i, line in enumerate(lines):
            try:
                log.append(json.loads(line))
            except json.JSONDecodeError as e:
                if i == len(lines) - 1 and i > 0:  # refine_es.py may be appending right now
                    print(f"note: {p}: ignoring the unfinished last line")
                    break
                raise InputError(f"{p}: line {i + 1} is not JSON ({e})") from None
        if any("generation" not in r or "fitness" not in r for r in log):
            raise InputError(f"{p}: every line needs 'generation' and 'fitness'")
    p = folder / "es_summary.json"
    if p.is_file():
        try:
            summary = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(f"{p}: not JSON ({e})") from None
    return log, summary


# ----------------------------------------------------------------------------- diagnostics
# Profiles live at the cell centres zc. The integrals below add the two boundary values the
# schema implies: at the wall z=0, U=0 and <u'w'>=0 (u=0 there, even under blowing/suction);
# at the symmetry plane z=1, <u'w'>=0 and dU/dz=0. Integrals are trapezoidal.
def _with_ends(zc, f, f0=0.0, f1=0.0):
    return np.concatenate([[0.0], zc, [1.0]]), np.concatenate([[f0], f, [f1]])


def _int_upto(z, f, q):
    """Integral from 0 to q of the piecewise-linear interpolant of f(z)."""
    q = min(max(q, z[0]), z[-1])
    zz = np.concatenate([z[z < q], [q]])
    return float(np.trapezoid(np.interp(zz, z, f), zz))


def dudz(zc, U):
    """dU/dz at [0, zc..., 1]: second order on the non-uniform grid (exact for quadratics),
    with U(0)=0 at the wall and dU/dz=0 at the symmetry plane."""
    z = np.concatenate([[0.0], zc])
    g = np.gradient(np.concatenate([[0.0], U]), z, edge_order=2)
    return np.concatenate([z, [1.0]]), np.concatenate([g, [0.0]])


def bulk_velocity(zc, U):
    z, g = dudz(zc, U)
    # U at z=1 from the last centre with the slope falling linearly to zero over the last gap
    u_top = U[-1] + 0.5 * g[-2] * (1.0 - zc[-1])
    zz, uu = _with_ends(zc, U, 0.0, u_top)
    return float(np.trapezoid(uu, zz))


def cf_from_wall_shear(zc, U, nu, u_b=1.0):
    """C_f = tau_w / (U_b^2 / 2) with tau_w = nu dU/dz at the wall."""
    return 2.0 * nu * dudz(zc, U)[1][0] / u_b**2


def fik(zc, uw, nu, u_b=1.0):
    """Fukagata-Iwamoto-Kasagi identity for the half channel at constant flow rate.

    Derivation (code units, H = rho = 1): the steady mean momentum balance with a uniform
    pressure gradient gives the total stress nu dU/dz - <u'w'> = tau_w (1 - z), since it is
    tau_w at the wall and zero at the symmetry plane. (Under wall blowing/suction the wall value
    of <u'w'> is <u w_w> = 0 because u = 0 there, so no transpiration term appears, and the mean
    W is zero by zero net mass flux.) Integrating by parts with U(0) = 0,
        U_b = int_0^1 U dz = int_0^1 (1 - z) dU/dz dz
            = tau_w / (3 nu) - (1/nu) int_0^1 (1 - z)(-<u'w'>) dz,
    so tau_w = 3 nu U_b + 3 int (1 - z)(-<u'w'>) dz and, with C_f = 2 tau_w / U_b^2,
        C_f = 6 / Re_b + 6 int_0^1 (1 - z)(-<u'w'>) dz / U_b^2,   Re_b = U_b H / nu.
    So in these units both prefactors are 6. The paper's c = 12 matches FIK's laminar term 12/Re_b
    with Re_b on the full height 2H (12/Re_2H = 6/Re_H); its stress prefactor depends on how the
    stress is normalised, which the paper does not state, so we use the derivation above. It is
    checked three ways in tests/test_analyze.py: laminar U = 3(z - z^2/2) gives tau_w = 3 nu,
    C_f = 6/Re_b; a synthetic profile built to satisfy the momentum balance closes; and the MKM
    Re_tau=180 profiles close to 0.12% (prefactor 12 would be 75% off). The layer fractions and
    the normalised FIK figure do not depend on the prefactor.
    """
    z, f = _with_ends(zc, (1.0 - zc) * (-np.asarray(uw)))
    turb = 6.0 * float(np.trapezoid(f, z)) / u_b**2
    lam = 6.0 * nu / u_b
    return dict(cf_lam=lam, cf_turb=turb, cf=lam + turb, z=z, weighted=f)


def renard_deck(zc, U, uw, nu):
    """Renard & Deck (2016) decomposition of C_f for the half channel at constant flow rate.

    Implemented: the mean-flow kinetic-energy budget in the wall frame. Multiplying the mean
    momentum balance 0 = tau_w + d/dz(nu dU/dz - <u'w'>) by U and integrating from the wall
    (U=0) to the symmetry plane (total stress 0) gives
        tau_w U_b = nu int (dU/dz)^2 dz + int (-<u'w'>) dU/dz dz,
    i.e. C_f = C_f,nu + C_f,t with C_f,nu = 2 nu int (dU/dz)^2 dz / U_b^3 (direct viscous
    dissipation of the mean flow) and C_f,t = 2 int (-<u'w'>) dU/dz dz / U_b^3 (turbulent
    production). The turbulent fraction is C_f,t / (C_f,nu + C_f,t); the denominator is the sum
    of the two profile integrals, so it is insensitive to how u_tau was estimated (the closure
    against 2 u_tau^2 is reported in tab_fik_check). Laminar flow: fraction 0.
    """
    z, g = dudz(zc, U)
    _, r = _with_ends(zc, -np.asarray(uw))
    u_b = bulk_velocity(zc, U)
    visc = nu * float(np.trapezoid(g**2, z))
    turb = float(np.trapezoid(r * g, z))
    return dict(cf_visc=2 * visc / u_b**3, cf_turb=2 * turb / u_b**3,
                turb_fraction=turb / (visc + turb), u_b=u_b)


def layer_fractions(zc, uw, z_per_plus, bounds=(5.0, 30.0)):
    """Fractions of int_0^1 (1 - z)(-<u'w'>) dz in z+ < 5, 5 <= z+ < 30 and z+ >= 30.

    z_per_plus = nu / u_tau converts z+ to z/H. The fractions sum to 1 by construction.
    """
    z, f = _with_ends(zc, (1.0 - zc) * (-np.asarray(uw)))
    total = float(np.trapezoid(f, z))
    c1, c2 = (_int_upto(z, f, b * z_per_plus) for b in bounds)
    return c1 / total, (c2 - c1) / total, (total - c2) / total


def anisotropy_invariants(uu, vv, ww, uv, uw, vw):
    """Lumley-triangle coordinates (xi, eta), Pope's convention:
    b_ij = <u_i u_j>/<u_k u_k> - delta_ij/3, 6 eta^2 = b_ij b_ji, 6 xi^3 = b_ij b_jk b_ki."""
    R = np.moveaxis(np.array([[uu, uv, uw], [uv, vv, vw], [uw, vw, ww]], dtype=float), (0, 1), (-2, -1))
    k2 = np.trace(R, axis1=-2, axis2=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        b = R / k2[..., None, None] - np.eye(3) / 3.0
    ii = np.einsum("...ij,...ji->...", b, b)
    iii = np.einsum("...ij,...jk,...ki->...", b, b, b)
    return np.cbrt(iii / 6.0), np.sqrt(np.maximum(ii, 0.0) / 6.0)


def lumley_triangle(n=200):
    """Boundary of the realisable region: axisymmetric lines eta = -xi (xi<0), eta = xi (xi>0)
    and the two-component line eta = sqrt(1/27 + 2 xi^3) from (-1/6, 1/6) to (1/3, 1/3)."""
    xi = np.linspace(-1.0 / 6.0, 1.0 / 3.0, n)
    top = np.sqrt(1.0 / 27.0 + 2.0 * xi**3)
    return (np.array([-1 / 6, 0.0, 1 / 3]), np.array([1 / 6, 0.0, 1 / 3])), (xi, top)


def premultiplied_1d(k, E):
    """(k > 0, k E / dk) for a one-sided 1-D spectrum on a uniform wavenumber grid."""
    k, E = np.asarray(k, float), np.asarray(E, float)
    dk = k[1] - k[0]
    m = k > 0
    return k[m], k[m] * E[m] / dk


def premultiplied_2d(kx, ky, E):
    """(kx > 0, ky > 0, kx ky E / (dkx dky)) with E indexed [ky, kx]."""
    kx, ky, E = np.asarray(kx, float), np.asarray(ky, float), np.asarray(E, float)
    mx, my = kx > 0, ky > 0
    KX, KY = np.meshgrid(kx[mx], ky[my])
    return kx[mx], ky[my], KX * KY * E[np.ix_(my, mx)] / ((kx[1] - kx[0]) * (ky[1] - ky[0]))


def wavelength_plus(k, u_tau, nu):
    return 2.0 * np.pi / np.asarray(k) * u_tau / nu


def policy_map_shares(mean_action, count):
    """Share of the count-weighted variance of the map left unexplained by w' alone (first) and
    by u' alone (second). Opposition control, w_w = -w', must give ~0 for the first."""
    M = np.asarray(mean_action, float)
    C = np.where(np.isfinite(M), np.asarray(count, float), 0.0)
    M = np.where(C > 0, M, 0.0)
    tot_c = C.sum()
    if tot_c <= 0:
        return float("nan"), float("nan")
    mean = (C * M).sum() / tot_c
    total = (C * (M - mean) ** 2).sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        by_w = (C * M).sum(axis=0) / C.sum(axis=0)  # mean over u' at each w' bin (axis 1)
        by_u = (C * M).sum(axis=1) / C.sum(axis=1)
    res_w = np.nansum(C * (M - by_w[None, :]) ** 2)
    res_u = np.nansum(C * (M - by_u[:, None]) ** 2)
    return float(res_w / total), float(res_u / total)


def baseline_u_tau(cases, cfg):
    """Friction velocity of the non-actuated flow: the baseline case's, else sqrt|dpdx_ref|."""
    if cfg.baseline_case in cases:
        return cases[cfg.baseline_case].u_tau
    for c in cases.values():
        ref = c.a("dpdx_ref")
        if np.isfinite(ref) and ref != 0:
            return math.sqrt(abs(ref))
    return float("nan")


# ----------------------------------------------------------------------------- output helpers
class Writer:
    def __init__(self, cfg: Config):
        root = Path(cfg.out or cfg.run_dir)
        self.fig_dir, self.tab_dir = root / "figures", root / "tables"
        self.formats = [s.strip() for s in cfg.formats.split(",") if s.strip()]
        self.dpi = cfg.dpi
        self.note = ""   # run_note(): a subtitle for every figure of a demo or short run
        self.written = []

    @staticmethod
    def _atomic(path: Path, write):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            write(tmp)
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()

    def figure(self, fig, name):
        if self.note:
            title = fig.get_suptitle()
            fig.suptitle(f"{title}\n{self.note}" if title else self.note, fontsize=7, color="0.25")
        for fmt in self.formats:
            path = self.fig_dir / f"{name}.{fmt}"
            self._atomic(path, lambda t: fig.savefig(t, format=fmt, dpi=self.dpi, bbox_inches="tight"))
            self.written.append(path)
        plt.close(fig)

    def text(self, path: Path, s: str):
        self._atomic(path, lambda t: t.write_text(s))
        self.written.append(path)


def _tex_escape(s):
    return (str(s).replace("\\", r"\textbackslash{}").replace("&", r"\&").replace("%", r"\%")
            .replace("_", r"\_").replace("#", r"\#"))


def cell(md, tex=None, raw=None):
    """One table cell: Markdown text, LaTeX text (default: escaped Markdown), raw CSV value."""
    return (md, _tex_escape(md) if tex is None else tex, md if raw is None else raw)


def c_pct(x, nd=1, zero_as_0=False):
    if not np.isfinite(x):
        return cell("–", "--", "")
    if zero_as_0 and x == 0:
        return cell("0", "$0$", 0.0)
    s = f"{100 * x:.{nd}f}"
    if float(s) == 0:
        s = s.lstrip("-")  # no "-0.0%"
    return cell(f"{s}%", f"${s}\\%$", x)


def c_num(x, fmt=".4f"):
    if x is None or not np.isfinite(x):
        return cell("–", "--", "")
    s = format(x, fmt)
    return cell(s, s, x)


def c_sci(x, nd=1):
    if x is None or not np.isfinite(x):
        return cell("–", "--", "")
    if x == 0:
        return cell("0", "$0$", 0.0)
    e = int(math.floor(math.log10(abs(x))))
    m = x / 10**e
    if round(abs(m), nd) >= 10:
        m, e = m / 10, e + 1
    return cell(f"{m:.{nd}f}e{e:+03d}", f"${m:.{nd}f}\\times10^{{{e}}}$", x)


def _csv_value(x):
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return repr(float(x))
    return x


@dataclass
class Table:
    name: str
    label: str
    caption: str
    header_md: list
    header_tex: list
    header_csv: list
    rows: list  # list of lists of cells
    tex_caption: str = ""  # LaTeX caption; default: the Markdown caption, escaped

    def markdown(self):
        out = [f"**{self.name}** — {self.caption}", "",
               "| " + " | ".join(self.header_md) + " |",
               "|" + "|".join(["---"] * len(self.header_md)) + "|"]
        out += ["| " + " | ".join(c[0] for c in r) + " |" for r in self.rows]
        return "\n".join(out) + "\n"

    def latex(self):
        align = "l" + "c" * (len(self.header_tex) - 1)
        out = [r"\begin{table}[tb]", rf"\caption{{{self.caption_tex()}}}", rf"\label{{{self.label}}}",
               rf"\begin{{tabular}}{{{align}}}", r"\toprule", " & ".join(self.header_tex) + r" \\",
               r"\midrule"]
        out += [" & ".join(c[1] for c in r) + r" \\" for r in self.rows]
        out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        return "\n".join(out) + "\n"

    def caption_tex(self):
        return self.tex_caption or _tex_escape(self.caption)

    def csv(self):
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.header_csv)
        for r in self.rows:
            w.writerow([_csv_value(c[2]) for c in r])
        return buf.getvalue()

    def write(self, writer: Writer):
        for ext, s in (("md", self.markdown()), ("tex", self.latex()), ("csv", self.csv())):
            writer.text(writer.tab_dir / f"{self.name}.{ext}", s)
        print(self.markdown())


def _label_cell(c: Case):
    return cell(c.label, _tex_escape(c.label), c.name)


# ----------------------------------------------------------------------------- demo and short runs
PAPER_WINDOW = dict(noctrl=100.0, opposition=100.0)   # time units; every other (learnt) case: 500
PAPER_WINDOW_LEARNT = 500.0
PAPER_SEARCH = dict(generations=8, score=70)          # refine_es.py's paper set-up


def run_note(cases, es) -> str:
    """The subtitle of every figure when the inputs say they are not the paper's statistics:
    'demo grid' (a stats file's attr preset, or es_summary.json's preset, is 'demo') and/or
    'short run' (a case's t_window below the paper's window, PAPER_WINDOW; or an ES search of
    fewer generations or scored actuations than PAPER_SEARCH, from es_summary.json's args);
    '' when neither."""
    summary = es[1] if isinstance(es[1], dict) else {}
    presets = {str(c.a("preset", "")) for c in cases.values()} | {str(summary.get("preset", ""))}
    windows = sorted({round(float(c.a("t_window")), 1) for c in cases.values()
                      if np.isfinite(float(c.a("t_window")))
                      and float(c.a("t_window")) < 0.99 * PAPER_WINDOW.get(c.name, PAPER_WINDOW_LEARNT)})
    args = summary.get("args") if isinstance(summary.get("args"), dict) else {}
    short_search = any(isinstance(args.get(k), (int, float)) and args[k] < v for k, v in PAPER_SEARCH.items())
    parts = ["demo grid"] if "demo" in presets else []
    if windows:
        span = f"{windows[0]:g}" if len(windows) == 1 else f"{windows[0]:g}-{windows[-1]:g}"
        parts.append(f"short run ({span} t.u. windows)")
    elif short_search:
        parts.append("short run")
    return f"{', '.join(parts)}: not the paper's statistics" if parts else ""


def plane_text(cases, comp, sep=", "):
    """Where a detection-plane quantity sits: "$u'$ at $z/H$ = 0.0750, $z^+$ = 12.9-13.7 (own
    $u_tau$)". u' is sensed at the cell centre below the plane (attr z_det_u), w' on it (z_det);
    z+ uses each case's own u_tau. '' when the stats files do not record the plane."""
    key = "z_det_u" if comp == "u" else "z_det"
    zs = [(float(c.a(key, c.a("z_det"))), c.u_tau / c.nu) for c in cases]
    zs = [(z, s) for z, s in zs if np.isfinite(z) and np.isfinite(s)]
    if not zs:
        return ""
    zh = sorted({round(z, 4) for z, _ in zs})
    zp = [z * s for z, s in zs]
    lo, hi = min(zp), max(zp)
    zp_s = f"{lo:.1f}" if hi - lo < 0.05 else f"{lo:.1f}-{hi:.1f} (own $u_\\tau$)"
    return f"${comp}'$ at $z/H$ = {'/'.join(f'{z:.4f}' for z in zh)}{sep}$z^+$ = {zp_s}"


# ----------------------------------------------------------------------------- figures
plt.rcParams.update({"font.size": 8, "axes.labelsize": 8, "legend.fontsize": 7,
                     "xtick.labelsize": 7, "ytick.labelsize": 7, "lines.linewidth": 1.2,
                     "pdf.fonttype": 42, "savefig.pad_inches": 0.02, "legend.frameon": False})
COL = 3.4  # inches, one column of the paper


def _log_ticks(ax, axis="x"):
    """Label only the decades of a log axis (minor labels collide at this size)."""
    getattr(ax, f"{axis}axis").set_minor_formatter(NullFormatter())


def _es_generations(log, summary):
    """Per-generation arrays (gen, best fitness, mean DR, mean penalty) from the log, else the
    summary. Guard-tripped candidates (relaminarised) are left out of the best and the means."""
    from_one = (summary or {}).get("generation_numbering") == "from 1"
    if log:
        gens = sorted({int(r["generation"]) for r in log})
        best, mdr, mpen, nguard = [], [], [], 0
        for g in gens:
            rows = [r for r in log if int(r["generation"]) == g]
            ok = [r for r in rows if not r.get("guard", False)] or rows
            nguard += len(rows) - len(ok)
            # a candidate that blew up (healthy false; its fitness null) counts in neither the best nor the means
            vals = lambda k: [float(r[k]) for r in ok if r.get(k) is not None and r.get("healthy", True)]  # noqa: E731
            best.append(max(vals("fitness"), default=np.nan))
            mdr.append(np.mean(vals("dr")) if vals("dr") else np.nan)
            mpen.append(np.mean(vals("penalty")) if vals("penalty") else np.nan)
        # generations are shown from 1, as in the paper (refine_es.py numbers them so; older logs from 0)
        offset = 0 if from_one or gens[0] > 0 else 1
        return np.array(gens) + offset, np.array(best), np.array(mdr), np.array(mpen), offset, nguard
    if summary and summary.get("best_fitness"):
        n = len(summary["best_fitness"])
        get = lambda k: np.array([np.nan if v is None else v for v in (summary.get(k) or [None] * n)], float)  # noqa: E731
        return np.arange(1, n + 1), get("best_fitness"), get("mean_dr"), get("mean_penalty"), 0 if from_one else 1, 0
    return None


def _deployed(log, summary, offset):
    """(generation as plotted, fitness) of the deployed candidate, or None."""
    dep = (summary or {}).get("deployed")
    if not isinstance(dep, dict):
        return None
    gen, fit = dep.get("generation"), dep.get("fitness")
    if fit is None and gen is not None and dep.get("index") is not None and log:
        for r in log:
            if int(r["generation"]) == int(gen) and int(r["index"]) == int(dep["index"]):
                fit = r["fitness"]
    if gen is None:
        return None
    return int(gen) + offset, (float(fit) if fit is not None else None)


def fig_escurve(cases, es, cfg, w: Writer):
    log, summary = es
    gen_data = _es_generations(log, summary)
    if gen_data is None:
        return "no es_log.jsonl or es_summary.json"
    gens, best, mdr, mpen, offset, nguard = gen_data
    dep = _deployed(log, summary, offset)
    es_case = cases.get("es")
    shift, note = 0.0, ""
    if cfg.shift_fitness and dep and dep[1] is not None and es_case and np.isfinite(es_case.a("dr")):
        shift = float(es_case.a("dr")) - dep[1]
        note = f" (shifted {100 * shift:+.1f} pts)"
    fig, (ax, axp) = plt.subplots(2, 1, figsize=(COL, 3.0), sharex=True,
                                  gridspec_kw=dict(height_ratios=[3, 1.1], hspace=0.08))
    for name in ("opposition", "gru_marl"):
        c = cases.get(name)
        if c is None or not np.isfinite(c.a("dr")):
            continue
        dr, se = 100 * float(c.a("dr")), 100 * float(c.a("dr_se", 0.0) or 0.0)
        ax.axhline(dr, color=c.color, ls="--", lw=1.0, label=f"{c.label} ({dr:.1f}%)")
        if np.isfinite(se) and se > 0:
            ax.axhspan(dr - se, dr + se, color=c.color, alpha=0.15, lw=0)
    col = STYLE["es"]["color"]
    ax.plot(gens, 100 * (best + shift), "o-", color=col, ms=4, label="best fitness" + note)
    if np.any(np.isfinite(mdr)):
        ax.plot(gens, 100 * mdr, "s:", color=col, mfc="white", ms=3.5, label="population-mean DR")
    # the paper gives its curve in the text only: the population mean at generations 1 and 6, and the
    # mean penalty at the first and the last generation
    P = PAPER["escurve"]
    ax.plot([1, 6], [100 * P["mean_dr_gen1"], 100 * P["mean_dr_gen6"]], "x", color="0.4", ms=5,
            label="the paper, population mean")
    axp.plot([1, PAPER_SEARCH["generations"]], [P["mean_penalty_gen1"], P["mean_penalty_last"]], "x",
             color="0.4", ms=5)
    if dep and es_case and np.isfinite(es_case.a("dr")):
        se = 100 * float(es_case.a("dr_se", 0.0) or 0.0)
        ax.errorbar([dep[0]], [100 * float(es_case.a("dr"))], yerr=[se] if np.isfinite(se) else None,
                    fmt="*", color="k", ms=8, capsize=2, zorder=5,
                    label=f"deployed, {float(es_case.a('t_window', np.nan)):.0f} t.u.")
    ax.set_ylabel("DR, fitness (%)")
    ax.legend(loc="lower right", ncol=1)
    if np.any(np.isfinite(mpen)):
        axp.plot(gens, mpen, "d-", color="0.35", ms=3)
    axp.set_ylabel("mean penalty")
    axp.set_xlabel("generation")
    axp.set_xticks(gens)
    if nguard:
        ax.text(0.02, 0.97, f"{nguard} guard-tripped candidate(s) excluded", transform=ax.transAxes,
                va="top", fontsize=6, color="0.4")
    w.figure(fig, "escurve")


def fig_fik(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if c.has("profiles/uw")]
    if not ok:
        return "no profiles/uw"
    ut0 = baseline_u_tau(cases, cfg)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(2 * COL, 2.5), constrained_layout=True)
    for c in ok:
        zc = c.data["grid/zc"]
        z, f = _with_ends(zc, 3.0 * (1.0 - zc) * (-c.data["profiles/uw"]) / ut0**2)
        cum = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(z))])
        a1.plot(z, f, color=c.color, ls=c.ls, label=c.label)
        a2.plot(z, cum, color=c.color, ls=c.ls, label=f"{c.label}: {cum[-1]:.3f}")
    a1.set_xlabel("$z/H$")
    a1.set_ylabel(r"$3(1-z/H)(-\langle u'w'\rangle)/u_{\tau,0}^2$")
    a2.set_xlabel("$z/H$")
    a2.set_ylabel(r"cumulative, $C_{f,\mathrm{turb}}/C_{f,0}$")
    a1.legend()
    a2.legend(loc="lower right", title="value at $z/H=1$", title_fontsize=7)
    for a in (a1, a2):
        a.set_xlim(0, 1)
        a.set_ylim(bottom=0)
    w.figure(fig, "fik")


MKM_DIR = Path(__file__).resolve().parent / "data" / "mkm_chan180"   # shipped, see its README.md


def _mkm_path(cfg):
    return Path(cfg.reference) if cfg.reference else MKM_DIR / "chan180.reystress"


def _load_mkm(cfg):
    p = _mkm_path(cfg)
    if p is None or not p.is_file():
        return None
    try:
        d = np.loadtxt(p, comments="#")
        return dict(yp=d[:, 1], uu=d[:, 2], uw=d[:, 5], ww=d[:, 3])  # MKM v = our w
    except (OSError, ValueError, IndexError):
        return None


def fig_stresses(cases, cfg, w: Writer):
    mkm = _load_mkm(cfg)
    done = 0
    for comp, ylabel in (("uu", r"$\langle u'u'\rangle^+$"), ("uw", r"$\langle u'w'\rangle^+$")):
        ok = [c for c in cases.values() if c.has(f"profiles/{comp}")]
        if not ok:
            continue
        fig, ax = plt.subplots(figsize=(COL, 2.5), constrained_layout=True)
        for c in ok:
            zp = c.data["grid/zc"] * c.u_tau / c.nu
            ax.semilogx(zp, c.data[f"profiles/{comp}"] / c.u_tau**2, color=c.color, ls=c.ls, label=c.label)
        if mkm is not None and cfg.baseline_case in cases:
            m = mkm["yp"] > 0
            ax.semilogx(mkm["yp"][m], mkm[comp][m], "k:", lw=1.0, label=r"MKM $Re_\tau=180$")
        ax.set_xlabel("$z^+$")
        ax.set_ylabel(ylabel)
        ax.set_xlim(left=0.5)
        _log_ticks(ax)
        ax.legend()
        w.figure(fig, f"stresses_{comp}")
        done += 1
    if not done:
        return "no Reynolds-stress profiles"


def fig_aniso(cases, cfg, w: Writer):
    keys = [f"profiles/{k}" for k in ("uu", "vv", "ww", "uv", "uw", "vw")]
    ok = [c for c in cases.values() if c.has(*keys)]
    if not ok:
        return "no full Reynolds-stress tensor"
    fig, ax = plt.subplots(figsize=(COL, 2.9), constrained_layout=True)
    (lx, ly), (tx, ty) = lumley_triangle()
    ax.plot(lx, ly, color="0.5", lw=0.8)
    ax.plot(tx, ty, color="0.5", lw=0.8)
    ax.text(1 / 3, 1 / 3 + 0.01, "1C", ha="center", fontsize=6, color="0.4")
    ax.text(-1 / 6, 1 / 6 + 0.01, "2C", ha="center", fontsize=6, color="0.4")
    ax.text(0.0, -0.02, "iso", ha="center", va="top", fontsize=6, color="0.4")
    for c in ok:
        xi, eta = anisotropy_invariants(*(c.data[k] for k in keys))
        ax.plot(xi, eta, color=c.color, ls=c.ls, label=c.label, lw=1.0)
        ax.plot(xi[0], eta[0], "o", color=c.color, ms=4)  # first cell off the wall
        zp = c.data["grid/zc"] * c.u_tau / c.nu
        for mark in (5.0, 30.0):
            i = int(np.argmin(np.abs(zp - mark)))
            ax.plot(xi[i], eta[i], "^" if mark == 5 else "s", color=c.color, ms=3, mfc="white")
    ax.plot([], [], "ko", ms=3, label="first cell")
    ax.plot([], [], "k^", ms=3, mfc="white", label="$z^+=5$")
    ax.plot([], [], "ks", ms=3, mfc="white", label="$z^+=30$")
    ax.set_xlabel(r"$\xi$")
    ax.set_ylabel(r"$\eta$")
    ax.set_xlim(-0.19, 0.36)
    ax.set_ylim(-0.03, 0.36)
    ax.set_aspect("equal")
    ax.legend(loc="lower right", fontsize=6)
    w.figure(fig, "aniso")


def fig_policymap(cases, cfg, w: Writer):
    keys = ("policy_map/u_edges", "policy_map/w_edges", "policy_map/mean_action")
    ok = [c for c in cases.values() if c.has(*keys)]
    if not ok:
        return "no policy_map group in any case"
    # wall units of each case's own u_tau, as figures/quadrant (the stats hold code units)
    vmax = max(np.nanmax(np.abs(c.data["policy_map/mean_action"])) / c.u_tau for c in ok) or 1.0
    n = len(ok)
    fig, axs = plt.subplots(1, n, figsize=(max(COL, 1.45 * n + 0.6), 1.9), constrained_layout=True,
                            squeeze=False)
    for ax, c in zip(axs[0], ok):
        M = np.array(c.data["policy_map/mean_action"], float) / c.u_tau
        if "policy_map/count" in c.data:
            M[c.data["policy_map/count"] < cfg.min_count] = np.nan
        ue, we = c.data["policy_map/u_edges"] / c.u_tau, c.data["policy_map/w_edges"] / c.u_tau
        pm = ax.pcolormesh(ue, we, M.T, cmap="RdBu_r", vmin=-vmax, vmax=vmax, shading="flat",
                           rasterized=True)
        ax.axhline(0, color="k", lw=0.4)
        ax.axvline(0, color="k", lw=0.4)
        cu, cw = c.group_attr("policy_map", "corr_u", "mean_action"), c.group_attr("policy_map", "corr_w", "mean_action")
        ax.set_title(c.label, color=c.color, fontsize=8)
        ax.text(0.03, 0.04, f"$r_u$={cu:+.2f}\n$r_w$={cw:+.2f}", transform=ax.transAxes, fontsize=6,
                bbox=dict(fc="white", ec="none", alpha=0.8, pad=1))
        ax.set_xlabel("$u'^+$")
    axs[0, 0].set_ylabel("$w'^+$")
    fig.colorbar(pm, ax=list(axs[0]), label=r"$\langle w_w^+ \mid u'^+, w'^+\rangle$", shrink=0.9)
    fig.suptitle("mean wall velocity conditioned on $(u', w')$ at $z_d$, in wall units of each case's own "
                 "$u_\\tau$", fontsize=7)
    w.figure(fig, "policymap")


def fig_structure(cases, cfg, w: Writer):
    comps = (("snapshots/ww", r"$w_w$ (wall)"), ("snapshots/u", r"$u'$ at $z_d$"), ("snapshots/w", r"$w'$ at $z_d$"))
    ok = [c for c in cases.values() if any(k in c.data for k, _ in comps)]
    if not ok:
        return "no snapshots group"

    def frame(c, k):
        a = c.data.get(k)
        if a is None:
            return None
        a = np.asarray(a, float)
        return a[cfg.snapshot] if a.ndim == 3 else a

    lim = {}
    for k, _ in comps:
        vals = [np.abs(frame(c, k)) for c in ok if frame(c, k) is not None]
        lim[k] = max((np.percentile(v, 99.5) for v in vals), default=1.0) or 1.0
    c0 = ok[0]
    lx, ly = float(c0.a("Lx", 1.0)), float(c0.a("Ly", 1.0))
    panel_h = 2.2 * ly / lx  # three panels of ~2.2 in across a 7 in page
    fig, axs = plt.subplots(len(ok), 3, figsize=(7.0, 0.9 + len(ok) * (panel_h + 0.2)),
                            squeeze=False, constrained_layout=True)
    ims = {}
    for i, c in enumerate(ok):
        for j, (k, title) in enumerate(comps):
            ax = axs[i, j]
            f = frame(c, k)
            if f is None:
                ax.set_axis_off()
                continue
            ims[k] = ax.imshow(f, origin="lower", extent=(0, float(c.a("Lx", lx)), 0, float(c.a("Ly", ly))),
                               cmap="RdBu_r", vmin=-lim[k], vmax=lim[k], interpolation="nearest")
            if not np.any(f):
                ax.text(0.5, 0.5, "no actuation", transform=ax.transAxes, ha="center", va="center",
                        fontsize=7, color="0.4")
            if i == 0:
                ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{c.label}\n$y/H$", color=c.color)
            else:
                ax.set_yticklabels([])
            if i == len(ok) - 1:
                ax.set_xlabel("$x/H$")
            else:
                ax.set_xticklabels([])
    for j, (k, title) in enumerate(comps):
        if k in ims:
            fig.colorbar(ims[k], ax=list(axs[:, j]), orientation="horizontal", shrink=0.8, aspect=30,
                         label=title.split(" ")[0] + " (code units)")
    w.figure(fig, "structure")


def _case_cmap(color):
    return LinearSegmentedColormap.from_list("c", ["#FFFFFF", color])


def fig_quadrant(cases, cfg, w: Writer):
    keys = ("pdf/u_edges", "pdf/w_edges", "pdf/joint")
    ok = [c for c in cases.values() if c.has(*keys)]
    if not ok:
        return "no pdf group"
    n = len(ok)
    fig, axs = plt.subplots(1, n, figsize=(max(COL, 1.75 * n), 2.0), constrained_layout=True,
                            squeeze=False, sharey=True)
    # files without pdf/quadrant_sensed sampled the plane at the sensing instants only: their shares are of
    # those instants, not of the time (marked † as in tab_quadrant)
    sensed_only = [not c.has("pdf/quadrant_sensed") for c in ok]
    for ax, c, old in zip(axs[0], ok, sensed_only):
        ue, we, P = c.data["pdf/u_edges"], c.data["pdf/w_edges"], np.asarray(c.data["pdf/joint"], float)
        uc, wc = 0.5 * (ue[1:] + ue[:-1]), 0.5 * (we[1:] + we[:-1])
        pmax = np.nanmax(P) if np.nanmax(P) > 0 else 1.0
        levels = pmax * np.array([0.01, 0.03, 0.1, 0.3, 0.6, 1.0001])
        ax.contourf(uc, wc, P.T, levels=levels, cmap=_case_cmap(c.color), extend="neither")
        ax.contour(uc, wc, P.T, levels=levels[:-1], colors=[c.color], linewidths=0.4)
        ax.axhline(0, color="k", lw=0.4)
        ax.axvline(0, color="k", lw=0.4)
        if "pdf/occupation" in c.data:
            occ = c.data["pdf/occupation"]
            box = dict(boxstyle="round,pad=0.2", fc="white", ec=c.color, lw=0.6)
            for q, (x, y, ha, va) in enumerate(((0.97, 0.97, "right", "top"), (0.03, 0.97, "left", "top"),
                                                (0.03, 0.03, "left", "bottom"), (0.97, 0.03, "right", "bottom"))):
                ax.text(x, y, f"Q{q + 1}: {100 * occ[q]:.0f}%", transform=ax.transAxes, ha=ha, va=va,
                        fontsize=5, bbox=box)
        ax.set_title(c.label + (" †" if old else ""), color=c.color, fontsize=8)
        ax.set_xlabel("$u'^+$")
        ax.set_xlim(ue[0], ue[-1])
        ax.set_ylim(we[0], we[-1])
    axs[0, 0].set_ylabel("$w'^+$")
    fig.suptitle("joint PDF at $z_d$ (wall units of each case's own $u_\\tau$); boxes: the fraction of the "
                 "time spent in each quadrant" + ("; †: of the sensing instants only" if any(sensed_only) else ""),
                 fontsize=7)
    w.figure(fig, "quadrant")


def fig_spectra_1d(cases, cfg, w: Writer):
    done = 0
    for comp, sym in (("uu", "u"), ("ww", "w")):
        ok = [c for c in cases.values() if c.has("spectra/kx", "spectra/ky", f"spectra/E{comp}_x", f"spectra/E{comp}_y")]
        if not ok:
            continue
        fig, (ax, ay) = plt.subplots(1, 2, figsize=(COL, 1.9), sharey=True, constrained_layout=True)
        for c in ok:
            s = c.u_tau**2
            k, pm = premultiplied_1d(c.data["spectra/kx"], c.data[f"spectra/E{comp}_x"])
            ax.semilogx(wavelength_plus(k, c.u_tau, c.nu), pm / s, color=c.color, ls=c.ls, label=c.label)
            k, pm = premultiplied_1d(c.data["spectra/ky"], c.data[f"spectra/E{comp}_y"])
            ay.semilogx(wavelength_plus(k, c.u_tau, c.nu), pm / s, color=c.color, ls=c.ls)
        ax.set_xlabel(r"$\lambda_x^+$")
        ay.set_xlabel(r"$\lambda_y^+$")
        _log_ticks(ax)
        _log_ticks(ay)
        ax.set_ylabel(rf"$k\,\phi_{{{sym}{sym}}}/u_\tau^2$")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=6)
        fig.suptitle(plane_text(ok, sym) or f"${sym}'$ at the detection plane", fontsize=7)
        w.figure(fig, f"spectra_{comp}")
        done += 1
    if not done:
        return "no 1-D spectra"


def fig_spectra_2d(cases, cfg, w: Writer):
    comps = [comp for comp in ("uu", "ww")
             if any(c.has("spectra/kx", "spectra/ky", f"spectra/E{comp}_2d") for c in cases.values())]
    if not comps:
        return "no 2-D spectra"
    fig, axs = plt.subplots(1, len(comps), figsize=(COL * len(comps) / 1.4 + 1.0, 2.3),
                            constrained_layout=True, squeeze=False)
    for ax, comp in zip(axs[0], comps):
        ok = [c for c in cases.values() if c.has("spectra/kx", "spectra/ky", f"spectra/E{comp}_2d")]
        maps = {}
        for c in ok:
            kx, ky, pm = premultiplied_2d(c.data["spectra/kx"], c.data["spectra/ky"], c.data[f"spectra/E{comp}_2d"])
            maps[c.name] = (wavelength_plus(kx, c.u_tau, c.nu), wavelength_plus(ky, c.u_tau, c.nu), pm / c.u_tau**2)
        ref = maps.get(cfg.baseline_case, next(iter(maps.values())))
        levels = np.nanmax(ref[2]) * np.array([0.2, 0.5, 0.8])
        for c in ok:
            lx, ly, pm = maps[c.name]
            if pm.shape[0] > 1 and pm.shape[1] > 1:
                ax.contour(lx, ly, pm, levels=levels, colors=[c.color], linestyles=c.ls, linewidths=0.9)
            if ax is axs[0, 0]:
                ax.plot([], [], color=c.color, ls=c.ls, label=c.label)  # legend proxies, once
        ax.set_xscale("log")
        ax.set_yscale("log")
        _log_ticks(ax, "x")
        _log_ticks(ax, "y")
        ax.set_xlabel(r"$\lambda_x^+$")
        ax.set_ylabel(r"$\lambda_y^+$")
        sym = comp[0]
        where = plane_text(ok, sym, sep="\n") or f"${sym}'$ at the detection plane"
        ax.set_title(rf"$k_x k_y \phi_{{{sym}{sym}}}/u_\tau^2$" + "\n" + where, fontsize=7)
    ref_label = cases[cfg.baseline_case].label if cfg.baseline_case in cases else "first case"
    fig.legend(loc="outside right upper", fontsize=6,
               title=f"levels 0.2, 0.5, 0.8\nof the {ref_label} max", title_fontsize=6)
    w.figure(fig, "spectra_2d")


def fig_smooth_actions(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if c.has("actions/hist_edges", "actions/hist_counts")]
    if not ok:
        return "no actions group (learnt controllers only)"
    fig, ax = plt.subplots(figsize=(COL, 2.2), constrained_layout=True)
    for c in ok:
        e, n = np.asarray(c.data["actions/hist_edges"], float), np.asarray(c.data["actions/hist_counts"], float)
        dens = n / (n.sum() * np.diff(e))
        ax.stairs(dens, e, color=c.color, label=c.label, lw=1.2)
        mean = c.group_attr("actions", "mean", "hist_counts")
        if not np.isfinite(mean):
            mean = float(np.sum(n * 0.5 * (e[1:] + e[:-1])) / n.sum())
        ax.axvline(mean, color=c.color, ls="--", lw=0.9)
    for b in (-1.0, 1.0):
        ax.axvline(b, color="k", ls=":", lw=0.9)
    ax.set_xlabel("raw per-patch decision $a$")
    ax.set_ylabel("probability density")
    ax.set_xlim(-1.08, 1.08)
    ax.set_ylim(bottom=0)
    ax.legend()
    w.figure(fig, "smooth_actions")


# ----------------------------------------------------------------------------- tables
def tab_dr(cases, cfg, w: Writer):
    rows = [[_label_cell(c), c_pct(float(c.a("dr")), zero_as_0=(c.name == cfg.baseline_case)),
             c_num(c.u_tau, ".4f"), c_num(float(c.a("re_tau_eff", c.u_tau / c.nu)), ".1f")] for c in cases.values()]
    Table("tab_dr", "tab:dr", "Drag reduction, friction velocity and effective friction Reynolds number. "
          "DR is measured against the non-actuated pressure gradient.",
          ["Case", "DR", "u_τ", "Re_τ,eff"],
          ["Case", r"$\mathrm{DR}$", r"$u_\tau$", r"$\mathit{Re}_\tau^{\mathrm{eff}}$"],
          ["case", "dr", "u_tau", "re_tau_eff"], rows,
          r"Drag reduction, friction velocity and effective friction Reynolds number. Drag reduction "
          r"is measured against the non-actuated pressure gradient.").write(w)
    rows = []
    for c in cases.values():
        rows.append([_label_cell(c), c_pct(float(c.a("dr")), zero_as_0=(c.name == cfg.baseline_case)),
                     c_pct(float(c.a("dr_se")), 2), c_num(c.u_tau, ".4f"),
                     c_num(float(c.a("re_tau_eff", c.u_tau / c.nu)), ".1f"),
                     c_pct(float(c.a("net_saving")), 1), c_sci(float(c.a("wall_power")), 1),
                     c_sci(float(c.a("pumping_power")), 2), c_pct(float(c.a("momentum_residual")), 1),
                     c_num(float(c.a("actuation_rms")), ".4f"), c_num(float(c.a("saturated_fraction")), ".4f"),
                     c_num(float(c.a("t_window")), ".0f")])
    Table("tab_dr_extended", "tab:dr-extended",
          "Drag reduction with its block standard error, net saving (E0 - E)/E0, wall power W_w, pumping "
          "power P_p, streamwise momentum residual, actuation rms and saturated fraction, and the averaging window.",
          ["Case", "DR", "DR s.e.", "u_τ", "Re_τ,eff", "net saving", "W_w", "P_p", "mom. residual",
           "w_w rms", "saturated", "window (t.u.)"],
          ["Case", r"$\mathrm{DR}$", "s.e.", r"$u_\tau$", r"$\mathit{Re}_\tau^{\mathrm{eff}}$",
           r"$(\mathcal{E}_0-\mathcal{E})/\mathcal{E}_0$", r"$\mathcal{W}_w$", r"$\mathcal{P}_p$",
           "mom.\\ res.", r"$w_w^{\mathrm{rms}}$", "sat.", "window"],
          ["case", "dr", "dr_se", "u_tau", "re_tau_eff", "net_saving", "wall_power", "pumping_power",
           "momentum_residual", "actuation_rms", "saturated_fraction", "t_window"], rows,
          r"Drag reduction with its block standard error, net saving $(\mathcal{E}_0-\mathcal{E})/\mathcal{E}_0$, "
          r"wall power $\mathcal{W}_w$, pumping power $\mathcal{P}_p$, streamwise momentum residual, "
          r"actuation r.m.s.\ and saturated fraction, and the averaging window in time units.").write(w)


def _profile_ok(c):
    return c.has("profiles/U", "profiles/uw")


def _bulk(c):
    """U_b of a case: from its Re_b where recorded, else the bulk of its mean profile."""
    return float(c.a("re_b")) * c.nu if np.isfinite(c.a("re_b")) else bulk_velocity(c.data["grid/zc"],
                                                                                     c.data["profiles/U"])


def tab_decomp(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if _profile_ok(c)]
    if not ok:
        return "no profiles/U and profiles/uw"
    ut0 = baseline_u_tau(cases, cfg)
    scaling = cfg.decomp_scaling
    rows, rows_chk = [], []
    for c in ok:
        zc, U, uw = c.data["grid/zc"], c.data["profiles/U"], c.data["profiles/uw"]
        rows.append([_label_cell(c)] + [c_num(x, ".3f") for x in
                                        decomp_values(c, c.u_tau if scaling == "own" else ut0)])
        rd = renard_deck(zc, U, uw, c.nu)
        u_b = _bulk(c)
        fk = fik(zc, uw, c.nu, u_b)
        cf = 2.0 * c.u_tau**2 / u_b**2
        cf0 = 2.0 * ut0**2 / u_b**2
        rows_chk.append([_label_cell(c), c_sci(cf, 3), c_sci(cf_from_wall_shear(zc, U, c.nu, u_b), 3),
                         c_sci(fk["cf_lam"], 3), c_sci(fk["cf_turb"], 3), c_num(fk["cf"] / cf, ".3f"),
                         c_num((rd["cf_visc"] + rd["cf_turb"]) / cf, ".3f"),
                         c_pct((cf0 - fk["cf"]) / cf0, 1), c_pct(float(c.a("dr")), 1)])
    which = "its own u_τ" if scaling == "own" else "the non-actuated u_τ"
    Table("tab_decomp", "tab:decomp",
          "Fraction of the weighted Reynolds-stress integral of the FIK identity carried by the viscous "
          f"sublayer (z+ < 5), the buffer layer (5 <= z+ < 30) and the region above (z+ >= 30), z+ from "
          f"{which} in each case; and the turbulent fraction of the mean-energy budget in the decomposition "
          "of Renard and Deck, int(-<u'w'>) dU/dz dz / (tau_w U_b).",
          ["case", "viscous", "buffer", "log+", "turb. frac. (RD)"],
          ["case", "viscous", "buffer", r"log$+$", r"turb.\ frac.\ (RD)"],
          ["case", "viscous", "buffer", "log_plus", "rd_turb_fraction"], rows,
          r"Fraction of the weighted Reynolds-stress integral of the FIK identity carried by the viscous "
          r"sublayer ($z^+<5$), the buffer layer ($5\le z^+<30$) and the region above it ($z^+\ge30$), "
          + ("with $z^+$ from each case's own $u_\\tau$" if scaling == "own" else
             "with $z^+$ from the non-actuated $u_\\tau$ for every case")
          + r"; and the turbulent fraction of the mean-energy budget in the decomposition of Renard and "
          r"Deck, $\int(-\langle u'w'\rangle)\,\partial_z U\,\mathrm{d}z/(\tau_w U_b)$.").write(w)
    Table("tab_fik_check", "tab:fik-check",
          "Closure of the friction identities: C_f = 2 u_τ^2/U_b^2 from the stats attrs, from the wall "
          "shear of the mean profile, the FIK laminar 6/Re_b and turbulent parts (half channel, Re_b on H), "
          "their sum and the RD sum over C_f, and the DR the FIK integral implies against the non-actuated "
          "u_τ compared with the pressure-gradient DR.",
          ["case", "C_f", "C_f (wall shear)", "C_f,lam", "C_f,turb FIK", "FIK/C_f", "RD/C_f", "DR (FIK)", "DR"],
          ["case", r"$C_f$", r"$C_f^{\partial_z U}$", r"$C_f^{\mathrm{lam}}$", r"$C_f^{\mathrm{FIK,t}}$",
           "FIK$/C_f$", "RD$/C_f$", r"$\mathrm{DR}_{\mathrm{FIK}}$", r"$\mathrm{DR}$"],
          ["case", "cf", "cf_wall_shear", "cf_lam", "cf_turb_fik", "fik_closure", "rd_closure", "dr_fik", "dr"],
          rows_chk,
          r"Closure of the friction identities: $C_f=2u_\tau^2/U_b^2$ from the run's $u_\tau$ and from the "
          r"wall shear of the mean profile; the FIK laminar part $6/\mathit{Re}_b$ ($\mathit{Re}_b$ on the "
          r"half height) and turbulent part; the FIK and Renard--Deck reconstructions over $C_f$; and the "
          r"drag reduction the FIK integral implies against the non-actuated $u_\tau$, beside the "
          r"pressure-gradient value.").write(w)


# The paper's numbers (evaluation domain 256 x 256 x 100): tab:dr, tab:decomp, tab:quadrant, the ES
# controller's W_w and P_p (its text), the population means of its ES curve.
PAPER = {
    "tab:dr": dict(quantities=("dr", "u_tau", "re_tau_eff"),
                   noctrl=(0.0, 0.0640, 183.8), opposition=(0.225, 0.0564, 161.7),
                   gru_marl=(0.190, 0.0576, 165.3), es=(0.257, 0.0552, 158.3)),
    "tab:decomp": dict(quantities=("viscous", "buffer", "log_plus", "rd_turb_fraction"),
                       noctrl=(0.002, 0.259, 0.720, 0.411), opposition=(0.011, 0.249, 0.720, 0.348),
                       gru_marl=(0.006, 0.250, 0.725, 0.339), es=(0.017, 0.254, 0.708, 0.353)),
    "tab:quadrant": dict(quantities=("q1", "q2", "q3", "q4", "uw_plus"),
                         noctrl=(0.055, -0.323, 0.042, -0.336, -0.562),
                         opposition=(0.028, -0.153, 0.020, -0.218, -0.322),
                         gru_marl=(0.027, -0.202, 0.027, -0.222, -0.371),
                         es=(0.026, -0.101, 0.021, -0.175, -0.229)),
    # the paper's W_w = 6.9e-6 is the work its actuation delivers to the fluid (it charges it); by the
    # solver's energy budget that work is -W_w here (policy.expenditure), so the two are compared as such
    "energy": dict(quantities=("wall_work_on_fluid", "pumping_power"), es=(6.9e-6, 3.0e-3)),
    "escurve": dict(mean_dr_gen1=0.032, mean_dr_gen6=0.217, mean_penalty_gen1=0.116, mean_penalty_last=0.076),
}


def decomp_values(c, u_tau):
    """(viscous, buffer, log+, RD turbulent fraction) of tab:decomp, z+ from u_tau."""
    zc, U, uw = c.data["grid/zc"], c.data["profiles/U"], c.data["profiles/uw"]
    return (*layer_fractions(zc, uw, c.nu / u_tau), renard_deck(zc, U, uw, c.nu)["turb_fraction"])


def tab_vs_paper(cases, es, cfg, w: Writer):
    """vs_paper: every number of the paper's tables (and of its ES curve) beside ours, one row each,
    with the difference; DR with our block standard error. Rows whose inputs are absent are left out."""
    rows = []
    fmt = {"dr": (c_pct, 1), "u_tau": (c_num, ".4f"), "re_tau_eff": (c_num, ".1f"),
           "wall_work_on_fluid": (c_sci, 1), "pumping_power": (c_sci, 2)}

    def row(table, case, q, paper, ours, se=float("nan"), kind=None):
        f, arg = fmt.get(kind or q, (c_num, "+.3f" if table == "tab:quadrant" else ".3f"))
        pct = f is c_pct
        signed = arg if f is not c_num or arg.startswith("+") else "+" + arg
        rows.append([cell(table), case, cell(q), f(paper, arg), f(ours, arg),
                     c_pct(se, 2) if pct else cell("", "", ""),
                     (c_pct(ours - paper, 1) if pct else f(ours - paper, signed)) if np.isfinite(ours) else
                     cell("–", "--", "")])

    ours = {"tab:dr": lambda c: (float(c.a("dr")), c.u_tau, float(c.a("re_tau_eff", c.u_tau / c.nu))),
            "tab:decomp": lambda c: decomp_values(c, c.u_tau) if _profile_ok(c) else None,
            "tab:quadrant": lambda c: (lambda q: (*q, float(q.sum())))(np.asarray(c.data["pdf/quadrant"], float))
            if c.has("pdf/quadrant") else None,
            "energy": lambda c: (-float(c.a("wall_power")), float(c.a("pumping_power")))}
    for c in cases.values():
        for table, get in ours.items():
            ref = PAPER[table].get(c.name)
            vals = get(c) if ref is not None else None
            if vals is None:
                continue
            for q, p, o in zip(PAPER[table]["quantities"], ref, vals):
                if q == "dr" and c.name == cfg.baseline_case:
                    continue   # 0 by definition
                row(table, _label_cell(c), q, p, float(o), float(c.a("dr_se")) if q == "dr" else float("nan"))
    gd = _es_generations(*es)
    if gd is not None:
        gens, _, mdr, mpen = ([int(g) for g in gd[0]], *(list(x) for x in gd[1:4]))
        at = lambda arr, g: float(arr[gens.index(g)]) if g in gens else float("nan")  # noqa: E731
        P, pop = PAPER["escurve"], cell("ES population", "ES population", "es_population")
        for what, paper, v in (("mean DR, generation 1", P["mean_dr_gen1"], at(mdr, 1)),
                               ("mean DR, generation 6", P["mean_dr_gen6"], at(mdr, 6)),
                               ("mean penalty, generation 1", P["mean_penalty_gen1"], at(mpen, 1)),
                               (f"mean penalty, generation {gens[-1]}", P["mean_penalty_last"], float(mpen[-1]))):
            row("escurve", pop, what, paper, v, kind="dr" if "DR" in what else None)
    if not rows:
        return "no case or ES run the paper reports"
    Table("vs_paper", "tab:vs-paper",
          "Every number of the paper's tables beside ours: tab:dr, tab:decomp, tab:quadrant, the ES "
          "controller's pumping power and the work its wall does on the fluid (the paper's W_w; -W_w here, "
          "by the solver's energy budget), and the population means of the ES curve; DR with its block "
          "standard error. The paper's values are for the 256 x 256 x 100 evaluation domain.",
          ["table", "case", "quantity", "paper", "ours", "ours s.e.", "ours - paper"],
          ["table", "case", "quantity", "paper", "ours", "s.e.", "ours $-$ paper"],
          ["table", "case", "quantity", "paper", "ours", "ours_se", "difference"], rows).write(w)


def tab_quadrant(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if c.has("pdf/quadrant")]
    if not ok:
        return "no pdf/quadrant"
    rows, old = [], False
    for c in ok:
        q = np.asarray(c.data["pdf/quadrant"], float)
        qs = np.asarray(c.data["pdf/quadrant_sensed"], float).sum() if c.has("pdf/quadrant_sensed") else np.nan
        label = _label_cell(c)
        if not c.has("pdf/quadrant_sensed"):   # an older file: its quadrants are those at the sensing instants
            old, label = True, cell(c.label + " †", _tex_escape(c.label) + r" $\dagger$", c.name)
        rows.append([label] + [c_num(x, "+.3f") for x in q]
                    + [c_num(float(q.sum()), "+.3f"), c_num(float(qs), "+.3f")])
    dag = (" † marks a file from before the phase-averaged sampling: its quadrants are at the sensing instants."
           if old else "")
    zd = [c.a("z_det") * c.u_tau / c.nu for c in ok]
    zd_s = f"{np.nanmean(zd):.1f}" if np.any(np.isfinite(zd)) else "?"
    Table("tab_quadrant", "tab:quadrant",
          f"Quadrant contributions to the inner-scaled Reynolds shear stress at the detection plane "
          f"(z_d+ ~ {zd_s}), each case scaled by its own friction velocity. Q2 are ejections and Q4 sweeps. "
          "The last column is <u'w'>+ at the instants the controllers sense (– where not recorded); the "
          "others average every phase of the actuation hold." + dag,
          ["case", "Q1", "Q2 (ej.)", "Q3", "Q4 (sw.)", "<u'w'>+", "<u'w'>+ sensed"],
          ["case", "Q1", "Q2 (ej.)", "Q3", "Q4 (sw.)", r"$\langle u'w'\rangle^+$", r"sensed"],
          ["case", "q1", "q2", "q3", "q4", "uw_plus", "uw_plus_sensed"], rows,
          r"Quadrant contributions to the inner-scaled Reynolds shear stress at the detection plane "
          rf"$z_d^+\simeq{zd_s}$, each case scaled by its own friction velocity. Q2 are ejections and Q4 "
          r"sweeps. The last column is $\langle u'w'\rangle^+$ at the instants the controllers sense."
          + dag.replace("†", r"$\dagger$")).write(w)


def tab_policy(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if c.has("policy_map/mean_action")]
    if not ok:
        return "no policy_map group"
    rows = []
    for c in ok:
        cu = float(c.group_attr("policy_map", "corr_u", "mean_action"))
        cw = float(c.group_attr("policy_map", "corr_w", "mean_action"))
        cnt = c.data.get("policy_map/count", np.ones_like(c.data["policy_map/mean_action"]))
        not_w, not_u = policy_map_shares(c.data["policy_map/mean_action"], cnt)
        rows.append([_label_cell(c), c_num(cu, "+.3f"), c_num(cw, "+.3f"),
                     c_num(abs(cu / cw) if cw else float("nan"), ".2f"), c_num(not_w, ".3f"), c_num(not_u, ".3f")])
    Table("tab_policy", "tab:policy",
          "Coupling of the actuation to the sensed fluctuations at z_d: correlation of w_w with u' and w', "
          "their ratio, and the share of the conditional map's variance not explained by w' alone (0 for "
          "opposition control) and by u' alone.",
          ["case", "corr(w_w,u')", "corr(w_w,w')", "|ratio|", "not explained by w'", "not explained by u'"],
          ["case", r"$r_{u}$", r"$r_{w}$", r"$|r_u/r_w|$", r"resid.\ $w'$", r"resid.\ $u'$"],
          ["case", "corr_u", "corr_w", "ratio", "resid_w_only", "resid_u_only"], rows,
          r"Coupling of the actuation to the sensed fluctuations at $z_d$: correlation of $w_w$ with $u'$ "
          r"and $w'$, their ratio, and the share of the variance of the conditional map of "
          r"Fig.~\ref{fig:policymap} not explained by $w'$ alone (zero for opposition control) and by "
          r"$u'$ alone.").write(w)


def _es_score(log, summary):
    """Score of the selected candidate in the search window: the deployed fitness, else the best."""
    gd = _es_generations(log, summary)
    dep = _deployed(log, summary, gd[4] if gd else 0)
    if dep and dep[1] is not None:
        return dep[1]
    return float(np.nanmax(gd[1])) if gd else float("nan")


def _profile_shear_excess(c):
    """C_f from the mean profile's wall gradient over C_f = 2 u_tau^2 / U_b^2 from the pressure gradient,
    minus 1, as tab_fik_check's two C_f columns (NaN without profiles)."""
    if not _profile_ok(c):
        return float("nan")
    u_b = _bulk(c)
    return cf_from_wall_shear(c.data["grid/zc"], c.data["profiles/U"], c.nu, u_b) / (2.0 * c.u_tau**2 / u_b**2) - 1.0


BOX_WAVE_MIN = 0.02   # below this share of the variance the box wave's phase is noise: no phase speed


def lag1(f):
    """Lag-1 correlation over the intervals of a pattern series f (n, ...), each pattern about its own mean:
    +1 a pattern that persists, -1 one that changes sign every interval."""
    f = np.asarray(f, float).reshape(len(f), -1)
    f = f - f.mean(-1, keepdims=True)
    a, b = f[1:], f[:-1]
    den = np.sqrt((a**2).sum() * (b**2).sum())
    return float((a * b).sum() / den) if len(f) > 1 and den > 0 else float("nan")


def box_mode(y_mean):
    """The box-length Fourier coefficient (k_x = 1) of each y-averaged wall field y_mean (n, Nx), about its
    mean; 2 |c_1|^2 is the variance the wave k_x = +-1 carries."""
    ym = np.asarray(y_mean, float)
    return np.fft.fft(ym - ym.mean(-1, keepdims=True), axis=-1)[:, 1] / ym.shape[-1]


def actuation_scale(c):
    """Measures of how much of case c's wall actuation is a pattern set by the box, from actuation/*
    (every interval) or else from the wall snapshots (shares only); None without either.
    Shares are of the wall field's variance, summed over the intervals: kx0 its x-average (k_x = 0), ky0 its
    y-average (k_y = 0), box the box-length wave (k_y = 0, k_x = +-1), also over each half of the window.
    r1_kx0, r1_ky0: lag-1 correlations of the x- and y-averages over the intervals (-1: the pattern flips sign
    every interval). box_step: the box wave's median phase step per interval (rad, in (-pi, pi]). The
    *_standing fractions are |time mean|^2 / time mean of |.|^2 (1: a fixed pattern; ~0: one that moves,
    flips or comes and goes). box_flips: |box_step| > pi/2, the wave changes sign from one interval to the
    next (the wall field is held over each interval, so that is what the wall does, not an alias). c_box:
    the speed (code units, U_b = 1; > 0 downstream) of the wave, or where it flips of its envelope
    (-1)^n w_w, from a line through the unwrapped phase; given only where box >= BOX_WAVE_MIN."""
    nan = float("nan")
    lx = float(c.a("Lx", nan))
    t = None
    if "actuation/y_mean" in c.data:
        ym, xm = np.asarray(c.data["actuation/y_mean"], float), np.asarray(c.data["actuation/x_mean"], float)
        var, t = np.asarray(c.data["actuation/var"], float), np.asarray(c.data["actuation/t"], float)
        source = f"{len(t)} intervals"
    elif "snapshots/ww" in c.data:
        ww = np.asarray(c.data["snapshots/ww"], float)
        ww = ww[None] if ww.ndim == 2 else ww
        ym, xm, var = ww.mean(-2), ww.mean(-1), ww.var(axis=(-2, -1))
        source = f"{len(var)} snapshots"
    else:
        return None
    if not var.sum() > 0:
        return None
    ym = ym - ym.mean(-1, keepdims=True)
    xm = xm - xm.mean(-1, keepdims=True)
    c1 = box_mode(ym)
    box_t = 2.0 * np.abs(c1) ** 2
    h = len(var) // 2
    share = lambda sl: float(box_t[sl].sum() / var[sl].sum()) if var[sl].sum() > 0 else nan  # noqa: E731
    m = dict(source=source, rms=float(np.sqrt(var.mean())), kx0=float((xm**2).mean(-1).sum() / var.sum()),
             ky0=float((ym**2).mean(-1).sum() / var.sum()), box=share(slice(None)),
             box_first=share(slice(0, h)) if h else nan, box_second=share(slice(h, None)),
             r1_kx0=nan, r1_ky0=nan, box_step=nan, box_flips=None, c_box=nan, kx0_standing=nan, box_standing=nan,
             t=t, box_t=box_t / np.where(var > 0, var, np.nan))
    if t is None:   # snapshots far apart: shares only
        return m
    m.update(r1_kx0=lag1(xm), r1_ky0=lag1(ym),
             kx0_standing=float((xm.mean(0) ** 2).mean() / max((xm**2).mean(), 1e-300)),
             box_standing=float(np.abs(c1.mean()) ** 2 / max(np.mean(np.abs(c1) ** 2), 1e-300)))
    if len(t) > 2:
        m["box_step"] = float(np.median(np.angle(c1[1:] * np.conj(c1[:-1]))))
        m["box_flips"] = bool(abs(m["box_step"]) > np.pi / 2)
        if m["box"] >= BOX_WAVE_MIN and np.isfinite(lx):
            env = c1 * (-1.0) ** np.arange(len(c1)) if m["box_flips"] else c1
            slope = np.polyfit(t, np.unwrap(np.angle(env)), 1)[0]
            m["c_box"] = float(-slope / (2.0 * np.pi / lx))   # exp(i k x) of cos(k (x - c t)) turns at -k c
    return m


def tab_actuation(cases, cfg, w: Writer):
    ok = [(c, m) for c in cases.values() if c.name != "noctrl" for m in [actuation_scale(c)] if m]
    if not ok:
        return "no actuation or snapshots/ww in a controlled case"
    rows = [[_label_cell(c), cell(m["source"]), c_num(m["rms"], ".4f"),
             c_pct(m["kx0"]), c_num(m["r1_kx0"], "+.2f"), c_num(m["kx0_standing"], ".2f"),
             c_pct(m["ky0"]), c_num(m["r1_ky0"], "+.2f"),
             c_pct(m["box"]), c_pct(m["box_first"]), c_pct(m["box_second"]),
             c_num(m["box_step"], "+.2f"),
             cell("–", "--", "") if m["box_flips"] is None else cell(*(("yes", "yes", True) if m["box_flips"]
                                                                     else ("no", "no", False))),
             c_num(m["c_box"], "+.2f"), c_num(m["box_standing"], ".2f")] for c, m in ok]
    Table("tab_actuation", "tab:actuation",
          "Whether the wall actuation locks into a pattern set by the box. For its average over x (k_x = 0) and "
          "over y (k_y = 0): the share of the actuation's variance and the lag-1 correlation over the intervals "
          "(-1: the pattern flips sign every interval). For the box-length wave (k_y = 0, k_x = +-1): its share "
          "over the window and its two halves, its median phase step per interval (rad), whether it flips "
          "sign from one interval to the next (step over pi/2), and the speed c/U_b (> 0 downstream) of the "
          "wave or, where it flips, of its envelope (-1)^n w_w (only where it holds >= "
          f"{100 * BOX_WAVE_MIN:.0f} % of the variance). Standing: |<f>_t|^2 / <|f|^2>_t (1: a fixed "
          "pattern). All but the shares need every interval (actuation/*); from snapshots only the shares.",
          ["case", "from", "w_w rms", "x-average", "lag-1", "standing", "y-average", "lag-1", "box wave",
           "1st half", "2nd half", "step", "flips", "c/U_b", "standing"],
          ["case", "from", r"$w_w$ rms", r"$k_x=0$", "lag-1", "standing", r"$k_y=0$", "lag-1", "box wave",
           r"1st half", r"2nd half", "step", "flips", r"$c/U_b$", "standing"],
          ["case", "source", "rms", "kx0_share", "kx0_lag1", "kx0_standing", "ky0_share", "ky0_lag1",
           "box_share", "box_share_first", "box_share_second", "box_step", "box_flips", "c_box", "box_standing"],
          rows).write(w)


def actuation_xt(c, m):
    """The x-t field figures/actuation_xt draws for case c (actuation/y_mean, one row an interval) and whether
    it is the envelope: where the box wave flips sign every interval (m = actuation_scale(c)), row n times
    (-1)^n; drawn raw, a thousand rows of alternating sign alias into stripes that are not there."""
    ym = np.asarray(c.data["actuation/y_mean"], float)
    flips = bool(m and m["box_flips"])
    return (ym * (-1.0) ** np.arange(len(ym))[:, None] if flips else ym), flips


def fig_actuation_xt(cases, cfg, w: Writer):
    ok = [c for c in cases.values() if c.name != "noctrl" and "actuation/y_mean" in c.data]
    if not ok:
        return "no actuation group (evaluate.py records it for every interval)"
    fig = plt.figure(figsize=(2.4 * len(ok) + 0.6, 5.6), constrained_layout=True)
    gs = fig.add_gridspec(2, len(ok), height_ratios=(3.0, 1.2))
    lim = max(np.percentile(np.abs(c.data["actuation/y_mean"]), 99.5) for c in ok) or 1.0
    im = None
    scale = {c.name: actuation_scale(c) for c in ok}
    for i, c in enumerate(ok):
        ax = fig.add_subplot(gs[0, i])
        t = np.asarray(c.data["actuation/t"], float)
        ym, flips = actuation_xt(c, scale[c.name])
        im = ax.imshow(ym, origin="lower", aspect="auto",
                       extent=(0, float(c.a("Lx", 1.0)), t[0], t[-1]), cmap="RdBu_r", vmin=-lim, vmax=lim,
                       interpolation="nearest")
        ax.set_title(c.label + (r" $\times(-1)^n$" if flips else ""), fontsize=8, color=c.color)
        ax.set_xlabel("$x/H$")
        if i == 0:
            ax.set_ylabel("$t$ (convective units)")
    fig.colorbar(im, ax=fig.axes, orientation="vertical", shrink=0.6, label=r"$\langle w_w\rangle_y$ (code units)")
    ax = fig.add_subplot(gs[1, :])
    for c in ok:
        m = scale[c.name]
        ax.plot(m["t"], m["box_t"], color=c.color, ls=c.ls, lw=0.8, label=c.label)
    ax.set_xlabel("$t$")
    ax.set_ylabel("box-length wave\nshare of the variance", fontsize=7)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=6, frameon=False, ncol=len(ok))
    w.figure(fig, "actuation_xt")


def tab_unreg(cases, es, cfg, w: Writer):
    sub = Path(cfg.unreg) if cfg.unreg else Path(cfg.run_dir) / "unreg"
    if not sub.is_dir():
        return f"no unregularised run ({sub})"
    reg = cases.get("es")
    if reg is None:
        return "no stats_es.h5 for the regularised run"
    cand = sub / "stats_es.h5"
    if not cand.is_file():
        found = sorted(sub.glob("stats_*.h5"))
        if len(found) != 1:
            return f"{sub}: no stats_es.h5"
        cand = found[0]
    unr = load_stats(cand, "es")
    es_u = read_es_run(sub)
    runs = ((reg, es), (unr, es_u))
    score = [cell("–", "--", "") if not (e[0] or e[1]) else c_num(_es_score(*e), ".3f") for _, e in runs]
    win = [float(c.a("t_window")) for c, _ in runs]
    rows = [
        [cell("score in the search window")] + score,
        [cell("DR", r"$\mathrm{DR}$")] + [c_pct(float(c.a("dr"))) for c, _ in runs],
        [cell("(E0 - E)/E0", r"$(\mathcal{E}_0-\mathcal{E})/\mathcal{E}_0$")] + [c_pct(float(c.a("net_saving"))) for c, _ in runs],
        [cell("W_w", r"$\mathcal{W}_w$")] + [c_sci(float(c.a("wall_power")), 1) for c, _ in runs],
        # what the paper's tab:unreg reports as W_w: the work the wall delivers to the fluid
        [cell("work on the fluid (-W_w)", r"work on the fluid ($-\mathcal{W}_w$)")]
        + [c_sci(-float(c.a("wall_power")), 1) for c, _ in runs],
        [cell("P_p", r"$\mathcal{P}_p$")] + [c_sci(float(c.a("pumping_power")), 2) for c, _ in runs],
        [cell("momentum residual")] + [c_pct(float(c.a("momentum_residual")), 2) for c, _ in runs],
        # the paper does not define its residual: the mean profile's wall shear against the momentum
        # balance (2 u_tau^2, from dp/dx) is the other reading, the one tab_fik_check gives
        [cell("mean-profile wall shear / balance - 1")] + [c_pct(_profile_shear_excess(c), 1) for c, _ in runs],
    ]
    # the pattern set by the box that the paper's Appendix A reports for the unregularised search
    scale = [actuation_scale(c) or dict(ky0=float("nan"), box=float("nan"), source=None) for c, _ in runs]
    rows += [
        [cell("w_w variance in k_y = 0 waves", r"$w_w$ variance in $k_y=0$ waves")] + [c_pct(m["ky0"]) for m in scale],
        [cell("w_w variance in the box-length wave (k_y = 0, k_x = ±1)",
              r"$w_w$ variance in the box-length wave ($k_y=0$, $k_x=\pm1$)")] + [c_pct(m["box"]) for m in scale],
    ]
    src = " and ".join(dict.fromkeys(m["source"] for m in scale if m["source"]))
    snap = f"; the w_w shares from {src}" if src else ""
    wtxt = " and ".join(f"{x:.0f}" for x in dict.fromkeys(win) if np.isfinite(x)) or "?"
    Table("tab_unreg", "tab:unreg",
          f"The selected candidate of each search, evaluated over {wtxt} time units on the same domain "
          f"(regularised: {Path(cfg.run_dir) / 'stats_es.h5'}; unregularised: {cand}{snap}).",
          ["", "regularised", "unregularised"], ["", "regularised", "unregularised"],
          ["quantity", "regularised", "unregularised"], rows,
          rf"The selected candidate of each search, evaluated over {wtxt} time units on the same domain. "
          r"The score is the candidate's fitness in the search window (for the unregularised search, "
          r"its net saving).").write(w)


# ----------------------------------------------------------------------------- main
def discover_cases(cfg):
    run = Path(cfg.run_dir)
    if cfg.cases:
        return [c.strip() for c in cfg.cases.split(",") if c.strip()]
    others = sorted(p.stem[len("stats_"):] for p in run.glob("stats_*.h5") if p.stem[len("stats_"):] not in KNOWN_CASES)
    return list(KNOWN_CASES) + others


def main(argv=None) -> int:
    cfg = parse_args(argv)
    if h5py is None:
        print("error: h5py is not installed (pip install h5py)", file=sys.stderr)
        return 2
    run = Path(cfg.run_dir)
    if not run.is_dir():
        print(f"error: {run}: no such results folder", file=sys.stderr)
        return 2
    if cfg.decomp_scaling not in ("own", "baseline"):
        print(f"error: --decomp-scaling must be 'own' or 'baseline', not {cfg.decomp_scaling!r}", file=sys.stderr)
        return 2

    # set-up: read every input once; unreadable ones are reported in one line each
    cases, missing, n_other = {}, [], 0
    for name in discover_cases(cfg):
        path = run / f"stats_{name}.h5"
        if not path.exists():
            missing.append(name)
            continue
        try:
            cases[name] = load_stats(path, name, n_other)
        except InputError as e:
            print(f"error: {e}", file=sys.stderr)
        n_other += name not in STYLE
    if missing:
        print(f"missing: {', '.join(f'stats_{m}.h5' for m in missing)} in {run}; "
              "writing everything else without " + ("it" if len(missing) == 1 else "them"))
    try:
        es = read_es_run(run)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        es = (None, None)
    if not cases and es == (None, None):
        print(f"error: nothing to analyse in {run} (no readable stats_*.h5, es_log.jsonl or es_summary.json)",
              file=sys.stderr)
        return 2

    # the loop: every figure and table, each skipped with a note if its inputs are absent
    w = Writer(cfg)
    w.note = run_note(cases, es)
    if w.note:
        print(f"note: every figure is subtitled '{w.note}'")
    jobs = [("figure escurve", lambda: fig_escurve(cases, es, cfg, w)),
            ("figure fik", lambda: fig_fik(cases, cfg, w)),
            ("figure stresses", lambda: fig_stresses(cases, cfg, w)),
            ("figure aniso", lambda: fig_aniso(cases, cfg, w)),
            ("figure policymap", lambda: fig_policymap(cases, cfg, w)),
            ("figure structure", lambda: fig_structure(cases, cfg, w)),
            ("figure quadrant", lambda: fig_quadrant(cases, cfg, w)),
            ("figure spectra", lambda: fig_spectra_1d(cases, cfg, w)),
            ("figure spectra_2d", lambda: fig_spectra_2d(cases, cfg, w)),
            ("figure smooth_actions", lambda: fig_smooth_actions(cases, cfg, w)),
            ("figure actuation_xt", lambda: fig_actuation_xt(cases, cfg, w)),
            ("table tab_dr", lambda: tab_dr(cases, cfg, w) if cases else "no stats files"),
            ("table tab_decomp", lambda: tab_decomp(cases, cfg, w)),
            ("table tab_quadrant", lambda: tab_quadrant(cases, cfg, w)),
            ("table tab_policy", lambda: tab_policy(cases, cfg, w)),
            ("table tab_actuation", lambda: tab_actuation(cases, cfg, w)),
            ("table tab_unreg", lambda: tab_unreg(cases, es, cfg, w)),
            ("table vs_paper", lambda: tab_vs_paper(cases, es, cfg, w))]
    for what, job in jobs:
        try:
            why = job()
        except InputError as e:
            why = str(e)
        except Exception as e:  # one bad dataset must not cost the other outputs
            if cfg.strict:
                raise
            why = f"{type(e).__name__}: {e}"
        if why:
            print(f"skipped {what}: {why}")
        plt.close("all")
    if not w.written:
        print(f"error: no figure or table could be made from {run}", file=sys.stderr)
        return 2
    n_fig = sum(p.parent == w.fig_dir for p in w.written)
    print(f"wrote {n_fig} figure files to {w.fig_dir} and {len(w.written) - n_fig} table files to {w.tab_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
