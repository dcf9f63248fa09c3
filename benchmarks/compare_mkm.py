"""Compare solver.py statistics (profiles.npz + summary.json of an uncontrolled run) with the
Moser-Kim-Mansour Re_tau=180 DNS: Re_tau, U+, rms and -<u'w'>+ profiles, the mean momentum
balance. Writes a PNG, a JSON of the numbers and a CSV of the profiles (write_csv).

    python benchmarks/compare_mkm.py runs/validate/mfu --out results/validation/mfu
"""
import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REF = os.path.join(ROOT, "data", "mkm_chan180")
sys.path.insert(0, ROOT)
from solver import project_path, strict_json  # noqa: E402  (the run as results name it: never a machine path)


def load_mkm(ref):
    m = np.loadtxt(os.path.join(ref, "chan180.means"), comments="#")
    r = np.loadtxt(os.path.join(ref, "chan180.reystress"), comments="#")
    # MKM y is our z (wall-normal); R_vv is our <w'w'>, R_ww our <v'v'>, R_uv our <u'w'>
    return dict(zp=m[:, 1], U=m[:, 2], uu=r[:, 2], ww=r[:, 3], vv=r[:, 4], uw=r[:, 5])


CSV_COLUMNS = ("member", "z_plus", "U_plus", "u_rms_plus", "v_rms_plus", "w_rms_plus", "minus_uw_plus")


def write_csv(path, curves, run, summary):
    """The profiles in wall units, one row per cell centre and member: z+, U+, u_rms+, v_rms+
    (spanwise), w_rms+ (wall-normal), -<u'w'>+; '#' lines first: the run, its grid, u_tau and the
    statistics window (the last stats_time time units of the run)."""
    t_end, t_len = summary.get("sim_time"), summary.get("stats_time")
    window = (f"t = {t_end - t_len:.3f} .. {t_end:.3f} of the run ({t_len:.3f} time units H/U_b)"
              if t_end is not None and t_len is not None else "not recorded")
    head = [f"profiles of {run}, grid {summary.get('grid')}, {summary.get('dtype', '?')}",
            f"statistics window: {window}, {summary.get('stats_samples', '?')} samples",
            "u_tau per member: " + ", ".join(f"{u:.8g}" for u in summary.get("u_tau", [])),
            "wall units with each member's u_tau; v spanwise, w wall-normal, profiles at the cell centres"]
    rows = [np.column_stack([np.full(len(c["zp"]), b), c["zp"], c["U"], c["uu"], c["vv"], c["ww"], -c["uw"]])
            for b, c in enumerate(curves)]
    with open(path, "w") as fh:
        fh.write("".join(f"# {line}\n" for line in head) + ",".join(CSV_COLUMNS) + "\n")
        np.savetxt(fh, np.concatenate(rows), delimiter=",", fmt=["%d"] + ["%.8e"] * (len(CSV_COLUMNS) - 1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", help="folder with profiles.npz and summary.json from solver.py")
    ap.add_argument("--out", required=True, help="output prefix (PNG + JSON)")
    ap.add_argument("--ref", default=REF, help="folder with the MKM chan180.* files")
    a = ap.parse_args()
    p = np.load(os.path.join(a.run, "profiles.npz"))
    s = json.load(open(os.path.join(a.run, "summary.json")))
    mk = load_mkm(a.ref)
    nu = float(p["nu"])
    zc = p["zc"]
    res = dict(run=project_path(a.run), grid=s["grid"], stats_time=s.get("stats_time"), members=len(s["u_tau"]))
    rows = []
    for b in range(p["U"].shape[0]):
        ut = float(p["u_tau"][b])
        zp = zc * ut / nu
        U = p["U"][b] / ut
        rms = {k: np.sqrt(np.maximum(p[k][b], 0)) / ut for k in ("uu", "vv", "ww")}
        uw = p["uw"][b] / ut ** 2
        # compare where both exist, interpolating MKM to our points (z+ from 1 to 150)
        sel = (zp > 1) & (zp < 150)
        Ui = np.interp(zp[sel], mk["zp"], mk["U"])
        urm = np.interp(zp[sel], mk["zp"], np.sqrt(mk["uu"]))
        k = np.argmax(rms["uu"])
        # mean momentum balance: nu dU/dz - <u'w'> = u_tau^2 (1 - z); residual in u_tau^2
        dU = np.gradient(p["U"][b], zc)
        mmb = (nu * dU - p["uw"][b]) / ut ** 2 - (1 - zc)
        rows.append(dict(member=b, u_tau=ut, re_tau=ut / nu,
                         U_plus_max_rel_err=float(np.max(np.abs(U[sel] - Ui) / Ui)),
                         u_rms_max_rel_err_zp_5_100=float(np.max(np.abs(rms["uu"][sel] - urm)[(zp[sel] > 5) & (zp[sel] < 100)]
                                                               / urm[(zp[sel] > 5) & (zp[sel] < 100)])),
                         u_rms_peak=float(rms["uu"][k]), u_rms_peak_zp=float(zp[k]),
                         uw_plus_min=float(uw.min()), mmb_max_abs=float(np.max(np.abs(mmb[zc < 0.9]))),
                         U_c_plus=float(U[-1])))
        res.setdefault("curves", []).append(dict(zp=zp, U=U, uw=uw, **rms))
    res["members_stats"] = rows
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for c in res["curves"]:
        ax[0].semilogx(c["zp"], c["U"], "-", color="#CC3311", lw=1.2)
        for k, col in (("uu", "#0077BB"), ("vv", "#009988"), ("ww", "#EE7733")):
            ax[1].plot(c["zp"], c[k], "-", color=col, lw=1.2)
        ax[1].plot(c["zp"], -c["uw"], "-", color="k", lw=1.2)
    ax[0].semilogx(mk["zp"], mk["U"], "k--", lw=1, label="MKM 1999")
    ax[0].set(xlabel="$z^+$", ylabel="$U^+$", xlim=(0.5, 200))
    ax[0].legend(frameon=False)
    for k, col, lab in (("uu", "#0077BB", "$u'_{rms}$"), ("vv", "#009988", "$v'_{rms}$ (span)"),
                        ("ww", "#EE7733", "$w'_{rms}$ (wall-normal)")):
        ax[1].plot(mk["zp"], np.sqrt(mk[k]), "--", color=col, lw=1, label=lab)
    ax[1].plot(mk["zp"], -mk["uw"], "k--", lw=1, label="$-\\langle u'w'\\rangle^+$")
    ax[1].set(xlabel="$z^+$", xlim=(0, 180))
    ax[1].legend(frameon=False, fontsize=8)
    ax[1].set_title("solid: solver.py, dashed: MKM", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    fig.savefig(a.out + ".png", dpi=110)
    write_csv(a.out + ".csv", res["curves"], a.run, s)
    res.pop("curves")
    res = strict_json(res)
    with open(a.out + ".json", "w") as fh:
        json.dump(res, fh, indent=1, allow_nan=False)
    print(json.dumps(res, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
