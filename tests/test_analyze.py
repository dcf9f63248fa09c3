"""Tests of analyze.py: the friction identities and invariants on analytic cases, then the script
itself run as a subprocess on small synthetic results folders (tests/synthetic_results.py)."""
import csv
import os
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.integrate import quad

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import analyze as an  # noqa: E402
import synthetic_results as synth  # noqa: E402
import warm_runs  # noqa: E402

RE_B = 2870.0
NU = 1.0 / RE_B
FIGURES = ["escurve", "fik", "stresses_uu", "stresses_uw", "aniso", "policymap", "structure",
           "quadrant", "spectra_uu", "spectra_ww", "spectra_2d", "smooth_actions", "actuation_xt"]
TABLES = ["tab_dr", "tab_dr_extended", "tab_decomp", "tab_fik_check", "tab_quadrant", "tab_policy",
          "tab_actuation", "tab_unreg", "vs_paper"]


def grid(nz=64):
    zf = synth.stretched_faces(nz)
    return 0.5 * (zf[1:] + zf[:-1])


# ----------------------------------------------------------------------------- identities
def test_fik_laminar_profile_gives_laminar_cf():
    zc = grid()
    U = 3.0 * (zc - zc**2 / 2.0)  # half-channel Poiseuille, bulk velocity 1
    assert an.bulk_velocity(zc, U) == pytest.approx(1.0, rel=2e-3)
    cf_wall = an.cf_from_wall_shear(zc, U, NU)
    assert cf_wall == pytest.approx(6.0 / RE_B, rel=1e-10)  # tau_w = 3 nu, Re_b on the half height
    f = an.fik(zc, np.zeros_like(zc), NU)
    assert f["cf_lam"] == pytest.approx(6.0 / RE_B, rel=1e-12)
    assert f["cf_turb"] == 0.0
    assert f["cf"] == pytest.approx(cf_wall, rel=1e-10)


def test_renard_deck_laminar_has_no_turbulent_part():
    zc = grid()
    U = 3.0 * (zc - zc**2 / 2.0)
    rd = an.renard_deck(zc, U, np.zeros_like(zc), NU)
    assert rd["turb_fraction"] == 0.0
    assert rd["cf_turb"] == 0.0
    assert rd["cf_visc"] == pytest.approx(6.0 / RE_B, rel=2e-3)  # nu int U'^2 = 3 nu = tau_w U_b


def turbulent_like(zc, amp=0.003, b=0.05):
    """-<u'w'> = R(z) chosen analytically; U from nu dU/dz = tau_w (1 - z) - R with U_b = 1."""
    R = lambda z: amp * (1 - z) * z**2 / (z**2 + b**2)  # noqa: E731
    tau_w = 3 * NU + 3 * quad(lambda z: (1 - z) * R(z), 0, 1, epsabs=1e-14)[0]
    dU = lambda z: (tau_w * (1 - z) - R(z)) / NU  # noqa: E731
    U = np.array([quad(dU, 0, z, epsabs=1e-13)[0] for z in zc])
    assert quad(lambda z: quad(dU, 0, z)[0], 0, 1)[0] == pytest.approx(1.0, rel=1e-8)
    turb = quad(lambda z: R(z) * dU(z), 0, 1, epsabs=1e-14)[0]
    return U, -R(zc), tau_w, turb


def test_fik_identity_closes_on_turbulent_like_profile():
    zc = grid()
    U, uw, tau_w, _ = turbulent_like(zc)
    cf = 2.0 * tau_w
    f = an.fik(zc, uw, NU)
    assert f["cf_turb"] > 2 * f["cf_lam"]  # a genuinely turbulent-like case
    assert f["cf"] == pytest.approx(cf, rel=2e-3)
    assert an.cf_from_wall_shear(zc, U, NU) == pytest.approx(cf, rel=2e-3)


def test_renard_deck_closes_on_turbulent_like_profile():
    zc = grid()
    U, uw, tau_w, turb = turbulent_like(zc)
    rd = an.renard_deck(zc, U, uw, NU)
    assert rd["cf_visc"] + rd["cf_turb"] == pytest.approx(2.0 * tau_w, rel=1e-2)
    assert rd["turb_fraction"] == pytest.approx(turb / tau_w, abs=5e-3)
    assert 0.2 < rd["turb_fraction"] < 0.8


def mkm():
    """The Moser-Kim-Mansour files shipped in data/mkm_chan180 (the ones analyze.py overlays)."""
    assert an.MKM_DIR == ROOT / "data" / "mkm_chan180"
    return np.loadtxt(an.MKM_DIR / "chan180.means"), np.loadtxt(an.MKM_DIR / "chan180.reystress")


def test_fik_and_rd_on_mkm_reference():
    means, rs = mkm()
    y, up, uv = means[1:, 0], means[1:, 2], rs[1:, 5]
    ret = 178.12
    ubp = np.trapezoid(means[:, 2], means[:, 0])
    nu = 1.0 / (ret * ubp)  # code units: U_b = 1, H = 1
    U, uw = up / ubp, uv / ubp**2
    cf = 2.0 / ubp**2
    assert an.fik(y, uw, nu)["cf"] == pytest.approx(cf, rel=3e-3)
    assert an.cf_from_wall_shear(y, U, nu) == pytest.approx(cf, rel=3e-3)
    rd = an.renard_deck(y, U, uw, nu)
    assert rd["cf_visc"] + rd["cf_turb"] == pytest.approx(cf, rel=5e-3)
    assert 0.38 < rd["turb_fraction"] < 0.42  # paper: 0.411 at Re_tau 184
    v, b, l = an.layer_fractions(y, uw, 1.0 / ret)
    assert v + b + l == pytest.approx(1.0)
    assert v < 0.01 and 0.2 < b < 0.32 and 0.65 < l < 0.78  # paper: 0.002 / 0.259 / 0.720


def test_layer_fractions_analytic_stress():
    zc = grid(400)
    uw = -zc * (1 - zc)  # weighted integrand z (1 - z)^2, which integrates to 1/12
    frac = lambda z0: 12 * (z0**2 / 2 - 2 * z0**3 / 3 + z0**4 / 4)  # noqa: E731
    v, b, l = an.layer_fractions(zc, uw, 0.002)  # z+ = 5, 30 at z = 0.01, 0.06
    assert v == pytest.approx(frac(0.01), rel=1e-2)
    assert v + b == pytest.approx(frac(0.06), rel=1e-3)
    assert v + b + l == pytest.approx(1.0, abs=1e-12)


# ----------------------------------------------------------------------------- invariants
def test_anisotropy_isotropic_is_origin():
    xi, eta = an.anisotropy_invariants(*(np.array([v]) for v in (2.0, 2.0, 2.0, 0.0, 0.0, 0.0)))
    assert xi[0] == pytest.approx(0.0, abs=1e-12) and eta[0] == pytest.approx(0.0, abs=1e-12)


def test_anisotropy_one_component_is_triangle_corner():
    xi, eta = an.anisotropy_invariants(*(np.array([v]) for v in (3.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    assert xi[0] == pytest.approx(1 / 3) and eta[0] == pytest.approx(1 / 3)
    # the same state rotated: u'u' = w'w' = u'w' = 1.5 (all energy along (1, 0, 1)/sqrt 2)
    xi, eta = an.anisotropy_invariants(*(np.array([v]) for v in (1.5, 0.0, 1.5, 0.0, 1.5, 0.0)))
    assert xi[0] == pytest.approx(1 / 3) and eta[0] == pytest.approx(1 / 3)


def test_anisotropy_two_component_states_on_triangle_boundary():
    xi, eta = an.anisotropy_invariants(*(np.array([v]) for v in (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)))
    assert xi[0] == pytest.approx(-1 / 6) and eta[0] == pytest.approx(1 / 6)
    xi, eta = an.anisotropy_invariants(*(np.array([v]) for v in (1.0, 0.3, 0.0, 0.0, 0.0, 0.0)))
    assert eta[0] == pytest.approx(np.sqrt(1 / 27 + 2 * xi[0] ** 3))
    (lx, ly), (tx, ty) = an.lumley_triangle()
    assert ty[0] == pytest.approx(1 / 6) and ty[-1] == pytest.approx(1 / 3)


def test_policy_map_shares_detect_w_only_map():
    u = np.linspace(-1, 1, 8)[:, None]
    w = np.linspace(-1, 1, 10)[None, :]
    count = np.ones((8, 10)) * 5
    not_w, not_u = an.policy_map_shares(-w + 0 * u, count)  # opposition-like: w' only
    assert not_w == pytest.approx(0.0, abs=1e-12) and not_u == pytest.approx(1.0)
    not_w, not_u = an.policy_map_shares(u + 0 * w, count)
    assert not_u == pytest.approx(0.0, abs=1e-12) and not_w == pytest.approx(1.0)


def test_premultiplied_spectrum_and_wavelength():
    k = 2 * np.pi / 4.0 * np.arange(5)
    E = np.array([0.0, 1.0, 2.0, 0.0, 0.0])
    kk, pm = an.premultiplied_1d(k, E)
    assert kk[0] == k[1] and pm[0] == pytest.approx(1.0) and pm[1] == pytest.approx(4.0)
    assert an.wavelength_plus(k[1], 0.05, 1e-3)[()] == pytest.approx(4.0 * 50)


def test_actuation_shares_of_known_patterns_from_snapshots():
    """A spanwise-uniform box-length wave is all k_y = 0 and all k_x = +-1; a spanwise pattern has none; an
    equal mix of the two halves both shares; a plane mean is left out; no actuation gives None."""
    ny, nx = 16, 32
    x = 2 * np.pi * np.arange(nx) / nx
    y = 2 * np.pi * np.arange(ny) / ny
    X, Y = np.meshgrid(x, y)   # (Ny, Nx)

    def shares(ww):
        m = an.actuation_scale(an.Case("es", "ES", "k", "-", {}, {"snapshots/ww": ww}, {}))
        return None if m is None else (m["ky0"], m["box"])
    wave = np.cos(X + 0.3)[None] + 0.7   # a wave snapshot with an offset
    assert shares(wave) == pytest.approx((1.0, 1.0))
    span = np.cos(3 * Y)[None]
    assert shares(span) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert shares(np.stack([wave[0], span[0]])) == pytest.approx((0.5, 0.5))
    assert shares(np.cos(4 * X)[None]) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert shares(np.zeros((2, ny, nx))) is None


def test_es_log_tolerates_unfinished_last_line(tmp_path, capsys):
    rows = [dict(generation=g, index=k, fitness=0.1 * g + 0.01 * k, dr=0.2, penalty=0.1, guard=False)
            for g in range(2) for k in range(3)]
    text = "".join(an.json.dumps(r) + "\n" for r in rows)
    (tmp_path / "es_log.jsonl").write_text(text + '{"generation": 2, "fitn')
    log, summary = an.read_es_run(tmp_path)
    assert len(log) == 6 and summary is None
    gens, best, mdr, mpen, offset, nguard = an._es_generations(log, None)
    assert list(gens) == [1, 2] and best == pytest.approx([0.02, 0.12])
    (tmp_path / "es_log.jsonl").write_text('{"generation": 0, "fitn\n' + text)
    with pytest.raises(an.InputError):
        an.read_es_run(tmp_path)


def test_es_curve_reads_refine_es_numbering_and_blown_up_candidates():
    """refine_es.py's files: generations from 1, a blown-up candidate with null numbers."""
    log = [dict(generation=g, index=k, fitness=0.1 * g + 0.01 * k, dr=0.2, penalty=0.1, guard=False, healthy=True)
           for g in (1, 2) for k in range(2)]
    log.append(dict(generation=2, index=2, fitness=None, dr=None, penalty=None, guard=False, healthy=False))
    summary = dict(generation_numbering="from 1", best_fitness=[0.11, 0.21],
                   deployed=dict(generation=2, index=1, fitness=0.21))
    gens, best, mdr, mpen, offset, nguard = an._es_generations(log, summary)
    assert list(gens) == [1, 2] and best == pytest.approx([0.11, 0.21]) and mdr == pytest.approx([0.2, 0.2])
    assert an._deployed(log, summary, offset) == (2, pytest.approx(0.21))
    gens, best, *_ , offset, _ = an._es_generations(None, summary)        # the summary alone
    assert list(gens) == [1, 2] and an._deployed(None, summary, offset)[0] == 2


def test_help_lists_every_flag(capsys):
    with pytest.raises(SystemExit):
        an.parse_args(["--help"])
    text = capsys.readouterr().out
    for f in an.fields(an.Config):
        if f.name != "run_dir":
            assert "--" + f.name.replace("_", "-") in text


# ----------------------------------------------------------------------------- the script
def run(*args, cold=False):
    """analyze.py in a warm child (tests/warm_runs.py); cold=True: in a new interpreter."""
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1")
    return warm_runs.run([sys.executable, str(ROOT / "analyze.py"), *map(str, args)], env=env, timeout=300,
                         cold=cold)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    folder = synth.build(str(tmp_path_factory.mktemp("full") / "run"))
    r = run(folder, "--strict")
    return Path(folder), r


def test_full_folder_writes_every_figure_and_table(full):
    folder, r = full
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "skipped" not in r.stdout
    for name in FIGURES:
        for fmt in ("png", "pdf"):
            p = folder / "figures" / f"{name}.{fmt}"
            assert p.is_file() and p.stat().st_size > 1000, p
    for name in TABLES:
        for ext in ("md", "tex", "csv"):
            p = folder / "tables" / f"{name}.{ext}"
            assert p.is_file() and p.stat().st_size > 0, p
        assert f"**{name}**" in r.stdout  # printed as Markdown
    assert not list(folder.rglob("*.tmp")), "temporary files left behind"
    tex = (folder / "tables" / "tab_dr.tex").read_text()
    assert r"\toprule" in tex and r"\midrule" in tex and r"\bottomrule" in tex


def test_full_folder_numbers(full):
    folder, _ = full
    rows = {r["case"]: r for r in read_csv(folder / "tables" / "tab_dr.csv")}
    assert list(rows) == ["noctrl", "opposition", "gru_marl", "es"]
    with h5py.File(folder / "stats_es.h5", "r") as f:
        assert float(rows["es"]["dr"]) == pytest.approx(f.attrs["dr"])
        assert float(rows["es"]["u_tau"]) == pytest.approx(f.attrs["u_tau"])
    # the synthetic profiles satisfy the momentum balance, so FIK must reproduce the DR
    for r in read_csv(folder / "tables" / "tab_fik_check.csv"):
        assert float(r["fik_closure"]) == pytest.approx(1.0, abs=5e-3)
        assert float(r["dr_fik"]) == pytest.approx(float(r["dr"]), abs=5e-3)
    for r in read_csv(folder / "tables" / "tab_decomp.csv"):
        assert float(r["viscous"]) + float(r["buffer"]) + float(r["log_plus"]) == pytest.approx(1.0)
    pol = {r["case"]: r for r in read_csv(folder / "tables" / "tab_policy.csv")}
    assert set(pol) == {"opposition", "gru_marl", "es"}
    assert float(pol["opposition"]["resid_w_only"]) < 0.02  # opposition depends on w' alone
    q = {r["case"]: r for r in read_csv(folder / "tables" / "tab_quadrant.csv")}
    s = sum(float(q["noctrl"][k]) for k in ("q1", "q2", "q3", "q4"))
    assert float(q["noctrl"]["uw_plus"]) == pytest.approx(s, abs=2e-3)


def test_vs_paper_sets_every_paper_number_beside_ours(full):
    """vs_paper.csv: the paper's values as analyze.PAPER holds them, ours equal to the other tables'."""
    folder, _ = full
    rows = read_csv(folder / "tables" / "vs_paper.csv")
    got = {(r["table"], r["case"], r["quantity"]): r for r in rows}
    dr = {r["case"]: r for r in read_csv(folder / "tables" / "tab_dr.csv")}
    dec = {r["case"]: r for r in read_csv(folder / "tables" / "tab_decomp.csv")}
    quad = {r["case"]: r for r in read_csv(folder / "tables" / "tab_quadrant.csv")}
    for case in ("noctrl", "opposition", "gru_marl", "es"):
        for table, mine in (("tab:dr", dr), ("tab:decomp", dec), ("tab:quadrant", quad)):
            for q, p in zip(an.PAPER[table]["quantities"], an.PAPER[table][case]):
                if table == "tab:dr" and q == "dr" and case == "noctrl":
                    assert (table, case, q) not in got
                    continue
                r = got[(table, case, q)]
                assert float(r["paper"]) == pytest.approx(p)
                assert float(r["ours"]) == pytest.approx(float(mine[case][q]), abs=1e-3)
                assert float(r["difference"]) == pytest.approx(float(r["ours"]) - p, abs=1e-3)
    assert float(got[("tab:dr", "es", "dr")]["ours_se"]) > 0
    assert ("escurve", "es_population", "mean DR, generation 1") in got
    # the paper's W_w is the work its wall delivers to the fluid: compared with -W_w here
    e = got[("energy", "es", "wall_work_on_fluid")]
    assert float(e["paper"]) == pytest.approx(6.9e-6)
    ext = {r["case"]: r for r in read_csv(folder / "tables" / "tab_dr_extended.csv")}
    assert float(ext["es"]["wall_power"]) != 0
    assert float(e["ours"]) == pytest.approx(-float(ext["es"]["wall_power"]), rel=1e-9)


def _actuation_case(y_mean, x_mean, var, t, lx=2 * np.pi):
    data = {"actuation/y_mean": y_mean, "actuation/x_mean": x_mean, "actuation/var": var, "actuation/t": t}
    return an.Case("es", "ES", "k", "-", dict(Lx=lx), data, {})


def test_actuation_scale_tells_standing_travelling_and_flipping_waves():
    """A box-length wave of known share: standing, travelling at c = 0.3 (sampled every 0.5), and flipping
    sign every interval while its envelope drifts upstream at 0.2 (phase step pi - 0.1)."""
    n, nx, ny, rms = 40, 32, 8, 0.02
    t = 0.5 * np.arange(n) + 0.25
    x = 2 * np.pi * np.arange(nx) / nx
    amp = np.sqrt(2 * 0.25) * rms                       # 25 % of the variance
    xm = np.tile(0.1 * rms * np.cos(2 * np.pi * np.arange(ny) / ny), (n, 1))
    var = np.full(n, rms**2)
    standing = an.actuation_scale(_actuation_case(np.tile(amp * np.cos(x), (n, 1)), xm, var, t))
    assert standing["box"] == pytest.approx(0.25) and standing["box_standing"] == pytest.approx(1.0)
    assert standing["c_box"] == pytest.approx(0.0, abs=1e-12) and standing["r1_ky0"] == pytest.approx(1.0)
    assert standing["kx0"] == pytest.approx(0.01 / 2) and standing["kx0_standing"] == pytest.approx(1.0)
    moving = an.actuation_scale(_actuation_case(amp * np.cos(x[None] - 0.3 * t[:, None]), xm, var, t))
    assert moving["c_box"] == pytest.approx(0.3, rel=1e-9) and moving["box_standing"] < 0.05
    assert moving["box_step"] == pytest.approx(-0.15, rel=1e-9)   # -k c dt with k = 1
    flip = (-1.0) ** np.arange(n)[:, None] * amp * np.cos(x[None] + 0.2 * t[:, None])   # envelope at c = -0.2
    flipping = an.actuation_scale(_actuation_case(flip, xm, var, t))
    assert flipping["box"] == pytest.approx(0.25) and flipping["box_flips"] and not moving["box_flips"]
    assert flipping["c_box"] == pytest.approx(-0.2, rel=1e-9)
    assert abs(flipping["box_step"]) == pytest.approx(np.pi - 0.1) and flipping["r1_ky0"] == pytest.approx(-np.cos(0.1))
    assert flipping["box_standing"] < 0.01
    # the x-t figure draws the flipping wave as its envelope, the travelling one as it is
    drawn, env = an.actuation_xt(_actuation_case(flip, xm, var, t), flipping)
    assert env and np.allclose(drawn, amp * np.cos(x[None] + 0.2 * t[:, None]), rtol=0, atol=1e-15)
    drawn, env = an.actuation_xt(_actuation_case(amp * np.cos(x[None] - 0.3 * t[:, None]), xm, var, t), moving)
    assert not env and np.allclose(drawn, amp * np.cos(x[None] - 0.3 * t[:, None]), rtol=0, atol=0)
    # from snapshots only the shares
    snaps = an.Case("es", "ES", "k", "-", {}, {"snapshots/ww": np.stack([amp * np.cos(x)[None].repeat(ny, 0)] * 2)}, {})
    m = an.actuation_scale(snaps)
    assert m["source"] == "2 snapshots" and m["box"] == pytest.approx(1.0) and m["box_flips"] is None
    assert np.isnan(m["c_box"]) and np.isnan(m["r1_ky0"])


def test_tab_actuation_rows_are_actuation_scale_of_each_case(full):
    """tab_actuation.csv: the synthetic ES wave travels at 0.6 U_b with 10 % of the variance; the GRU-MARL one
    flips sign every interval in place; opposition has only its snapshots."""
    folder, _ = full
    rows = {r["case"]: r for r in read_csv(folder / "tables" / "tab_actuation.csv")}
    es, gru, opp = rows["es"], rows["gru_marl"], rows["opposition"]
    assert float(es["box_share"]) == pytest.approx(0.1, rel=1e-9)
    assert float(es["c_box"]) == pytest.approx(0.6, rel=1e-9) and float(es["box_standing"]) < 0.05
    assert float(gru["box_share"]) == pytest.approx(0.5, rel=1e-9) and gru["box_flips"] == "True"
    assert float(gru["c_box"]) == pytest.approx(0.0, abs=1e-9) and es["box_flips"] == "False"
    assert float(gru["ky0_lag1"]) < -0.9 and float(gru["kx0_lag1"]) == pytest.approx(1.0)
    assert float(gru["kx0_share"]) == pytest.approx(0.3**2 / 2, rel=1e-9)
    assert opp["source"].endswith("snapshots") and opp["c_box"] == "" and float(opp["box_share"]) >= 0
    assert "noctrl" not in rows


def test_tab_unreg_sets_both_searches_side_by_side(full):
    """tab_unreg.csv: each search's selected candidate with its own DR, net saving, W_w and the work its
    wall does on the fluid (-W_w: what the paper's tab:unreg reports as W_w)."""
    folder, _ = full
    rows = {r["quantity"]: r for r in read_csv(folder / "tables" / "tab_unreg.csv")}
    with h5py.File(folder / "stats_es.h5", "r") as f:
        reg = dict(f.attrs)
    with h5py.File(folder / "unreg" / "stats_es.h5", "r") as f:
        unr = dict(f.attrs)
    for col, a in (("regularised", reg), ("unregularised", unr)):
        assert float(rows["DR"][col]) == pytest.approx(float(a["dr"]))
        assert float(rows["(E0 - E)/E0"][col]) == pytest.approx(float(a["net_saving"]))
        assert float(rows["W_w"][col]) == pytest.approx(float(a["wall_power"]))
        assert float(rows["work on the fluid (-W_w)"][col]) == pytest.approx(-float(a["wall_power"]))
    # the mean-profile reading of the momentum residual is tab_fik_check's wall-shear C_f over C_f
    chk = {r["case"]: r for r in read_csv(folder / "tables" / "tab_fik_check.csv")}
    ratio = float(chk["es"]["cf_wall_shear"]) / float(chk["es"]["cf"])
    assert float(rows["mean-profile wall shear / balance - 1"]["regularised"]) == pytest.approx(ratio - 1, abs=1e-9)
    # the wall actuation's large-scale share, from each case's wall snapshots
    m = an.actuation_scale(an.load_stats(folder / "unreg" / "stats_es.h5", "es"))
    ky0, box = m["ky0"], m["box"]
    assert float(rows["w_w variance in k_y = 0 waves"]["unregularised"]) == pytest.approx(ky0)
    box_row = rows["w_w variance in the box-length wave (k_y = 0, k_x = ±1)"]
    assert float(box_row["unregularised"]) == pytest.approx(box)
    assert 0 <= box <= ky0 <= 1


def test_missing_case_and_unknown_case(tmp_path):
    folder = synth.build(str(tmp_path / "run"), cases=("noctrl", "gru_marl", "es"), unreg=False)
    with h5py.File(Path(folder) / "stats_es.h5", "r") as src, h5py.File(Path(folder) / "stats_mine.h5", "w") as dst:
        for k in src:
            src.copy(k, dst)
        dst.attrs.update(dict(src.attrs))
        dst.attrs["case"], dst.attrs["label"] = "mine", "My controller"
    r = run(folder, "--formats", "png")
    assert r.returncode == 0, r.stderr
    missing = [ln for ln in r.stdout.splitlines() if ln.startswith("missing:")]
    assert len(missing) == 1 and "stats_opposition.h5" in missing[0], r.stdout
    assert "Traceback" not in r.stderr
    for name in FIGURES:
        assert (Path(folder) / "figures" / f"{name}.png").is_file(), name
    rows = read_csv(Path(folder) / "tables" / "tab_dr.csv")
    assert [x["case"] for x in rows] == ["noctrl", "gru_marl", "es", "mine"]
    assert "My controller" in (Path(folder) / "tables" / "tab_dr.md").read_text()
    assert not (Path(folder) / "tables" / "tab_unreg.md").exists()


def test_corrupt_file_only_gives_one_line_error(tmp_path):
    (tmp_path / "stats_es.h5").write_bytes(b"this is not an HDF5 file\n" * 10)
    r = run(tmp_path)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert any("stats_es.h5" in ln and ln.startswith("error:") for ln in lines), r.stderr
    assert len(lines) == 2  # the file, then "nothing to analyse"
    assert not (tmp_path / "figures").exists() or not any((tmp_path / "figures").iterdir())


def test_truncated_file_beside_good_ones(tmp_path):
    folder = Path(synth.build(str(tmp_path / "run"), cases=("noctrl", "es"), es_log=False, unreg=False))
    data = (folder / "stats_es.h5").read_bytes()
    (folder / "stats_es.h5").write_bytes(data[: len(data) // 3])
    r = run(folder, "--formats", "png", "--cases", "noctrl,es")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error:") and "stats_es.h5" in err[0], r.stderr
    assert (folder / "figures" / "fik.png").is_file()
    assert [x["case"] for x in read_csv(folder / "tables" / "tab_dr.csv")] == ["noctrl"]


def test_missing_folder_is_an_error(tmp_path):
    r = run(tmp_path / "nope", cold=True)    # what a user sees, import-time output included
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("error:") and len(r.stderr.strip().splitlines()) == 1


def test_compare_mkm_profile_csv(tmp_path):
    """benchmarks/compare_mkm.write_csv: the window in '#' lines, then z+, U+, the rms and
    -<u'w'>+ per member, readable by the csv module."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import compare_mkm
    zp = np.array([1.0, 5.0, 30.0])
    curves = [dict(zp=zp * (1 + b), U=zp, uu=zp / 10, vv=zp / 20, ww=zp / 30, uw=-zp / 40) for b in range(2)]
    summary = dict(grid=[64, 64, 100], dtype="float32", sim_time=250.0, stats_time=200.0, stats_samples=2353,
                   u_tau=[0.063, 0.0625])
    path = tmp_path / "mfu.csv"
    compare_mkm.write_csv(str(path), curves, "runs/v/mfu", summary)
    lines = path.read_text().splitlines()
    head = [x for x in lines if x.startswith("#")]
    assert any("t = 50.000 .. 250.000" in x and "200.000 time units" in x for x in head)
    rows = list(csv.DictReader(x for x in lines if not x.startswith("#")))
    assert list(rows[0]) == list(compare_mkm.CSV_COLUMNS) and len(rows) == 6
    assert float(rows[4]["z_plus"]) == 10.0 and rows[4]["member"] == "1"
    assert float(rows[2]["minus_uw_plus"]) == 0.75


def _cases(folder, **attrs):
    """The synthetic folder's cases as analyze.py reads them, with root attrs replaced."""
    cases = {n: an.load_stats(Path(folder) / f"stats_{n}.h5", n) for n in an.KNOWN_CASES}
    for c in cases.values():
        c.attrs.update(attrs)
    return cases


def test_run_note_labels_demo_and_short_runs(tmp_path):
    folder = synth.build(str(tmp_path / "run"), es_log=False, unreg=False)
    note = an.run_note(_cases(folder, preset="demo", t_window=20.0), (None, None))
    assert note == "demo grid, short run (20 t.u. windows): not the paper's statistics"
    paper = _cases(folder, preset="paper")
    for c in paper.values():                                  # the paper's windows: 100 and 500 t.u.
        c.attrs["t_window"] = 100.0 if c.name in ("noctrl", "opposition") else 499.8
    search = dict(preset="paper", args=dict(generations=8, score=70))
    assert an.run_note(paper, (None, search)) == ""
    assert an.run_note(paper, (None, dict(preset="demo"))) == "demo grid: not the paper's statistics"
    assert an.run_note(paper, (None, dict(args=dict(generations=3, score=6)))) == \
        "short run: not the paper's statistics"
    assert an.run_note(_cases(folder, preset="mfu"), (None, None)).startswith("short run (100 t.u. windows)")


def test_figures_of_a_demo_run_say_so_and_spectra_name_their_plane(tmp_path):
    folder = synth.build(str(tmp_path / "run"), es_log=False, unreg=False)
    cases = _cases(folder, preset="demo", t_window=20.0)
    cfg = an.parse_args([folder, "--formats", "png"])
    w = an.Writer(cfg)
    w.note = an.run_note(cases, (None, None))
    titles, save = {}, w.figure

    def keep(fig, name):
        save(fig, name)
        titles[name] = fig.get_suptitle()
    w.figure = keep
    for fig in (an.fig_quadrant, an.fig_policymap, an.fig_spectra_1d, an.fig_fik):
        fig(cases, cfg, w)
    assert set(titles) == {"quadrant", "policymap", "spectra_uu", "spectra_ww", "fik"}
    for name, title in titles.items():
        assert title.endswith("demo grid, short run (20 t.u. windows): not the paper's statistics"), name
    assert "$z^+$ = " in titles["spectra_uu"] and "$z/H$ = " in titles["spectra_ww"]
    assert "time" in titles["quadrant"] and "wall units" in titles["quadrant"] and "wall units" in titles["policymap"]
    # and the script says it once on stdout
    for n in an.KNOWN_CASES:
        with h5py.File(Path(folder) / f"stats_{n}.h5", "r+") as f:
            f.attrs["preset"], f.attrs["t_window"] = "demo", 20.0
    r = run(folder, "--formats", "png")
    assert r.returncode == 0, r.stderr
    assert "note: every figure is subtitled 'demo grid, short run (20 t.u. windows)" in r.stdout
