"""Build a small, schema-valid results folder for testing analyze.py.

    python tests/synthetic_results.py /tmp/synth          # four cases + ES log + unreg/
    python tests/synthetic_results.py /tmp/synth --cases noctrl,es --no-es-log

The numbers are synthetic, not DNS. The mean profiles come from a van Driest mixing-length
model whose damping constant A+ stands in for the controller (a larger A+ carries less
Reynolds shear stress, so less drag); they satisfy the mean momentum balance
nu dU/dz - <u'w'> = tau_w (1 - z) exactly at the grid points and have bulk velocity 1, so the
FIK and Renard-Deck identities close on them. The detection-plane fields are filtered Gaussian
noise with streak-like spectra, and every derived dataset (spectra, PDFs, quadrants, policy
maps, action histograms) is computed from those fields the way evaluate.py is meant to, so the
file obeys the same Parseval and normalisation rules as real output.
"""
from __future__ import annotations

import argparse
import json
import os

import h5py
import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.optimize import brentq

RE_B = 2870.0
NU = 1.0 / RE_B
LX, LY = 10.68, 3.2
NX, NY, NZ = 32, 16, 32
N_SNAP = 2
NB, NH = 24, 41

# case -> (label, van Driest A+, actuation rms, how the wall velocity couples to (u', w'))
CASES = {
    "noctrl": ("non-actuated", 26.0, 0.0, None),
    "opposition": ("opposition", 42.5, 0.6, (0.0, -1.0)),  # DR ~ 22.5%
    "gru_marl": ("GRU-MARL", 40.0, 0.6, (0.3, -0.5)),  # DR ~ 20%
    "es": ("ES", 45.5, 0.6, (0.8, -0.3)),  # DR ~ 25%
}


def stretched_faces(nz: int = NZ, gamma: float = 1.8) -> np.ndarray:
    """Faces clustered at the wall z=0, ending at the symmetry plane z=1 (CaNS-like tanh)."""
    s = np.linspace(0.0, 1.0, nz + 1)
    return 1.0 + np.tanh(gamma * (s - 1.0)) / np.tanh(gamma)


def mixing_length_profile(zc: np.ndarray, a_plus: float, nu: float = NU, kappa: float = 0.41):
    """Mean U and <u'w'> at zc from a van Driest model, with bulk velocity exactly 1.

    In wall units tau+ = 1 - z = dU+/dz+ + l+^2 (dU+/dz+)^2, with l+ = kappa z+ (1 - e^{-z+/A+}).
    u_tau is found so that the bulk velocity of the resulting profile is 1.
    """
    z = np.linspace(0.0, 1.0, 4001)

    def profile(u_tau):
        zp = z * u_tau / nu
        lp = kappa * zp * (1.0 - np.exp(-zp / a_plus))
        tau = 1.0 - z
        dudzp = 2.0 * tau / (1.0 + np.sqrt(1.0 + 4.0 * lp**2 * tau))
        up = cumulative_trapezoid(dudzp, zp, initial=0.0)
        return up * u_tau, -(tau - dudzp) * u_tau**2

    u_tau = brentq(lambda ut: np.trapezoid(profile(ut)[0], z) - 1.0, 0.02, 0.2)
    U, uw = profile(u_tau)
    return np.interp(zc, z, U), np.interp(zc, z, uw), u_tau


def random_field(rng, lam_x: float, lam_y: float, corr=None, rho: float = 0.0) -> np.ndarray:
    """(N_SNAP, NY, NX) Gaussian field with energy near wavelengths (lam_x, lam_y) in code units,
    unit variance; optionally correlated with `corr` by coefficient ~rho."""
    kx = 2 * np.pi * np.fft.fftfreq(NX, LX / NX)
    ky = 2 * np.pi * np.fft.fftfreq(NY, LY / NY)
    KY, KX = np.meshgrid(ky, kx, indexing="ij")
    k0x, k0y = 2 * np.pi / lam_x, 2 * np.pi / lam_y
    amp = np.exp(-((np.abs(KX) - k0x) / k0x) ** 2 - ((np.abs(KY) - k0y) / k0y) ** 2)
    noise = rng.standard_normal((N_SNAP, NY, NX))
    f = np.real(np.fft.ifft2(np.fft.fft2(noise) * amp))
    f -= f.mean(axis=(-2, -1), keepdims=True)
    f /= f.std()
    if corr is not None:
        f = rho * corr + np.sqrt(1.0 - rho**2) * f
        f -= f.mean(axis=(-2, -1), keepdims=True)
        f /= f.std()
    return f


def one_sided_spectrum_2d(f: np.ndarray) -> np.ndarray:
    """(NY//2+1, NX//2+1) one-sided 2-D spectrum whose entries sum to the variance of f."""
    F = np.fft.fft2(f - f.mean(axis=(-2, -1), keepdims=True)) / (NX * NY)
    P = np.mean(np.abs(F) ** 2, axis=0)  # average over snapshots, (NY, NX) two-sided
    E = np.zeros((NY // 2 + 1, NX // 2 + 1))
    for j in range(NY):
        for i in range(NX):
            E[min(j, NY - j), min(i, NX - i)] += P[j, i]
    return E


# case -> (share of the actuation's variance in the box-length wave, its phase speed, w_w rms, its sign from
# one interval to the next): the per-interval actuation record (a travelling wave for ES, a standing one
# that flips sign every interval for GRU-MARL; opposition keeps only its snapshots)
ACTUATION = {"gru_marl": (0.5, 0.0, 0.03, -1.0), "es": (0.1, 0.6, 0.02, 1.0)}


def write_stats(path: str, case: str, seed: int = 0, tau_ref: float | None = None) -> dict:
    label, a_plus, act_rms, coupling = CASES[case]
    rng = np.random.default_rng(seed + sum(map(ord, case)))
    zf = stretched_faces()
    zc = 0.5 * (zf[1:] + zf[:-1])
    U, uw, u_tau = mixing_length_profile(zc, a_plus)
    tau_w = u_tau**2
    tau_ref = tau_w if tau_ref is None else tau_ref
    zp = zc * u_tau / NU
    ut2 = u_tau**2
    # normal stresses with the right near-wall powers (uu, vv ~ z^2; ww ~ z^4)
    x = zp / 15.0
    uu = ut2 * (14.0 * x**2 / (1.0 + x**4) + 0.8 * (1.0 - np.exp(-zp / 10.0)))
    s = zp / 20.0
    vv = ut2 * (1.1 * s**2 / (1.0 + s**2) * (1.0 - 0.4 * zc) + 0.05 * s**2 / (1 + s**2))
    s = zp / 25.0
    ww = ut2 * 0.75 * s**4 / (1.0 + s**4) * (1.0 - 0.5 * zc) + (act_rms * u_tau) ** 2 * np.exp(-zp / 4.0)
    uv = np.zeros_like(zc)
    vw = np.zeros_like(zc)

    det_index = int(np.argmin(np.abs(zp - 14.0))) + 1  # CaNS 1-based
    z_det = float(zc[det_index - 1])
    i = det_index - 1
    u = random_field(rng, 700 * NU / u_tau, 100 * NU / u_tau) * np.sqrt(uu[i])
    w = random_field(rng, 200 * NU / u_tau, 100 * NU / u_tau, corr=-u / np.sqrt(uu[i]), rho=0.45)
    w *= np.sqrt(ww[i])
    if coupling is None:
        a = None
        w_wall = np.zeros_like(u)
    elif case == "opposition":
        a = None
        w_wall = -w
    else:
        cu, cw = coupling
        a = np.tanh(1.2 * (cu * u / u.std() + cw * w / w.std()) + 0.1 * rng.standard_normal(u.shape))
        w_wall = 0.0512 * (a - a.mean(axis=(-2, -1), keepdims=True))

    dr = 1.0 - tau_w / tau_ref
    t = np.linspace(0.0, 100.0, 201)
    n = t.size
    dpdx_ts = -tau_w * (1.0 + 0.03 * rng.standard_normal(n))
    wall_power = float(np.mean(w_wall**2) * 2e-3)
    ke_flux = 0.04 * wall_power
    pumping = tau_w * 1.0
    net_saving = (tau_ref - (pumping + wall_power)) / tau_ref
    root = dict(
        case=case, label=label, nu=NU, re_b=RE_B, Lx=LX, Ly=LY, Nx=NX, Ny=NY, Nz=NZ, gr=1.8,
        det_index=det_index, z_det=z_det, t_window=100.0, n_samples=n, dpdx_mean=-tau_w,
        dpdx_ref=-tau_ref, dr=dr, dr_se=0.004 if case != "noctrl" else 0.0, u_tau=u_tau,
        re_tau_eff=u_tau / NU, pumping_power=pumping, wall_power=wall_power, ke_flux=ke_flux,
        net_saving=net_saving, momentum_residual=0.015, actuation_rms=float(w_wall.std()),
        saturated_fraction=0.0 if a is None else float(np.mean(np.abs(a) > 0.99)),
    )
    with h5py.File(path, "w") as f:
        f.attrs.update(root)
        f["grid/zc"] = zc
        f["grid/zf"] = zf
        for k, v in dict(U=U, uu=uu, vv=vv, ww=ww, uv=uv, uw=uw, vw=vw).items():
            f[f"profiles/{k}"] = v
        f["timeseries/t"] = t
        f["timeseries/dpdx"] = dpdx_ts
        f["timeseries/wall_power"] = np.full(n, wall_power)
        f["timeseries/ke_flux"] = np.full(n, ke_flux)
        f["timeseries/pumping_power"] = -dpdx_ts
        f["timeseries/tau_w"] = -dpdx_ts
        # spectra at the detection plane (angular wavenumbers; entries sum to the variance)
        f["spectra/kx"] = 2 * np.pi / LX * np.arange(NX // 2 + 1)
        f["spectra/ky"] = 2 * np.pi / LY * np.arange(NY // 2 + 1)
        for name, fld in (("uu", u), ("ww", w)):
            E = one_sided_spectrum_2d(fld)
            f[f"spectra/E{name}_2d"] = E
            f[f"spectra/E{name}_x"] = E.sum(axis=0)
            f[f"spectra/E{name}_y"] = E.sum(axis=1)
        # joint PDF and quadrants in the case's own wall units; axis 0 = u'+, axis 1 = w'+
        up, wp = (u / u_tau).ravel(), (w / u_tau).ravel()
        ue = np.linspace(-8, 8, NB + 1)
        we = np.linspace(-3, 3, NB + 1)
        joint, _, _ = np.histogram2d(up, wp, bins=(ue, we), density=True)
        quads = [(up > 0) & (wp > 0), (up < 0) & (wp > 0), (up < 0) & (wp < 0), (up > 0) & (wp < 0)]
        f["pdf/u_edges"], f["pdf/w_edges"], f["pdf/joint"] = ue, we, joint
        f["pdf/quadrant"] = np.array([np.sum(up * wp * q) / up.size for q in quads])
        f["pdf/occupation"] = np.array([q.mean() for q in quads])
        if coupling is not None:
            uc, wc, ac = u.ravel(), w.ravel(), w_wall.ravel()
            ue = np.linspace(-4, 4, NB + 1) * u.std()
            we = np.linspace(-4, 4, NB + 1) * w.std()
            cnt, _, _ = np.histogram2d(uc, wc, bins=(ue, we))
            tot, _, _ = np.histogram2d(uc, wc, bins=(ue, we), weights=ac)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean_action = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
            g = f.create_group("policy_map")
            g["u_edges"], g["w_edges"], g["mean_action"], g["count"] = ue, we, mean_action, cnt
            g.attrs["corr_u"] = float(np.corrcoef(ac, uc)[0, 1])
            g.attrs["corr_w"] = float(np.corrcoef(ac, wc)[0, 1])
        if a is not None:
            edges = np.linspace(-1.0, 1.0, NH + 1)
            counts, _ = np.histogram(a.ravel(), bins=edges)
            g = f.create_group("actions")
            g["hist_edges"], g["hist_counts"] = edges, counts
            g.attrs["mean"] = float(a.mean())
        f["snapshots/ww"] = w_wall
        f["snapshots/u"] = u
        f["snapshots/w"] = w
        if case in ACTUATION:   # every interval's wall field: a box-length wave of known share and speed
            share, speed, rms, flip = ACTUATION[case]
            xs = LX * np.arange(NX) / NX
            ys = LY * np.arange(NY) / NY
            amp = np.sqrt(2.0 * share) * rms                       # 2 |c_1|^2 = amp^2 / 2 = share rms^2
            f["actuation/t"] = t
            sign = flip ** np.arange(n)[:, None]
            f["actuation/y_mean"] = sign * amp * np.cos(2 * np.pi / LX * (xs[None] - speed * t[:, None]))
            f["actuation/x_mean"] = np.broadcast_to(0.3 * rms * np.cos(2 * np.pi / LY * 2 * ys), (n, NY)).copy()
            f["actuation/var"] = np.full(n, rms**2)
    return root


def write_es_log(folder: str, dr_final: float, unregularised: bool = False, seed: int = 0):
    rng = np.random.default_rng(seed + (7 if unregularised else 3))
    rows = []
    n_gen, n_pop = 4, 8
    best, mean_dr, mean_pen = [], [], []
    for g in range(n_gen):
        frac = 1.0 - np.exp(-1.5 * (g + 1))
        drs = dr_final * frac + 0.02 * rng.standard_normal(n_pop)
        pen = (0.116 - 0.01 * g) * (1 + 0.1 * rng.standard_normal(n_pop))
        if unregularised:
            pen = np.zeros(n_pop)
        fit = drs - pen
        for k in range(n_pop):
            ws = 7e-6 * (3 if unregularised else 1)
            rows.append(dict(generation=g, index=k, fitness=float(fit[k]), dr=float(drs[k]),
                             pen_t=float(pen[k] / 4), pen_s=float(pen[k] / 4), pen_0=float(pen[k] / 4),
                             pen_e=float(pen[k] / 4), penalty=float(pen[k]),
                             net_saving=float(drs[k] - 0.002), wall_power=ws,
                             guard=bool(g == 0 and k == 0)))
        ok = [r for r in rows[-n_pop:] if not r["guard"]]
        best.append(max(r["fitness"] for r in ok))
        mean_dr.append(float(np.mean([r["dr"] for r in ok])))
        mean_pen.append(float(np.mean([r["penalty"] for r in ok])))
    last = max((r for r in rows if r["generation"] == n_gen - 1), key=lambda r: r["fitness"])
    with open(os.path.join(folder, "es_log.jsonl"), "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    summary = dict(best_fitness=best, mean_dr=mean_dr, mean_penalty=mean_pen,
                   deployed=dict(generation=last["generation"], index=last["index"],
                                 fitness=last["fitness"]))
    with open(os.path.join(folder, "es_summary.json"), "w") as f:
        json.dump(summary, f, indent=1)


def build(folder: str, cases=tuple(CASES), es_log: bool = True, unreg: bool = True,
          seed: int = 0) -> str:
    """Write stats_<case>.h5 for each case (+ es_log.jsonl, es_summary.json, unreg/)."""
    os.makedirs(folder, exist_ok=True)
    tau_ref = mixing_length_profile(np.array([0.5]), CASES["noctrl"][1])[2] ** 2
    roots = {c: write_stats(os.path.join(folder, f"stats_{c}.h5"), c, seed, tau_ref) for c in cases}
    if es_log:
        write_es_log(folder, roots.get("es", {}).get("dr", 0.25), seed=seed)
    if unreg:
        sub = os.path.join(folder, "unreg")
        os.makedirs(sub, exist_ok=True)
        write_stats(os.path.join(sub, "stats_es.h5"), "es", seed + 1, tau_ref)
        with h5py.File(os.path.join(sub, "stats_es.h5"), "r+") as f:
            f.attrs["wall_power"] = 3 * f.attrs["wall_power"]
            f.attrs["momentum_residual"] = 0.039
        write_es_log(sub, 0.26, unregularised=True, seed=seed)
    return folder


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", help="output folder (created)")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated cases to write")
    p.add_argument("--no-es-log", action="store_true", help="omit es_log.jsonl / es_summary.json")
    p.add_argument("--no-unreg", action="store_true", help="omit the unreg/ sub-folder")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    a = p.parse_args()
    build(a.folder, tuple(c for c in a.cases.split(",") if c), not a.no_es_log, not a.no_unreg, a.seed)
    print(f"wrote synthetic results under {a.folder}")
