"""Tests of evaluate.py: the statistics helpers on synthetic data with known answers, then the
script itself on a tiny CPU channel (16x16x16, 10 steps per actuation, 2-3 actuations per case)
in-process, and its error paths as subprocesses."""
import dataclasses
import json
import math
import os
import sys

import h5py
import numpy as np
import pytest
import torch
from scipy.signal import lfilter

import analyze as an
import evaluate as E
import policy as P
import solver as S
import warm_runs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRID = dict(lx=2.67, ly=0.8, nx=16, ny=16, nz=16, gr=1.5, re_b=2870.0, det_index=5)
STEPS = 10
T_ACT = STEPS * 0.0085
FIGURES = ["escurve", "fik", "stresses_uu", "stresses_uw", "aniso", "policymap", "structure", "quadrant",
           "spectra_uu", "spectra_ww", "spectra_2d", "smooth_actions", "actuation_xt"]
TABLES = ["tab_dr", "tab_dr_extended", "tab_decomp", "tab_fik_check", "tab_quadrant", "tab_policy",
          "tab_actuation"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A small initial field and two random-init policies (gru_marl near zero output, es not)."""
    d = tmp_path_factory.mktemp("inputs")
    flow = S.Channel(S.Config(**GRID), batch=1, dtype=torch.float64)
    flow.init_laminar(noise=0.3, vortices=0.3, seed=1)
    flow.advance(20)
    S.save_field(str(d / "init.h5"), flow)
    torch.manual_seed(0)
    P.save_policy(d / "gru_marl.pt", P.PolicyNet(), {"note": "random init"})
    net = P.PolicyNet()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    P.save_policy(d / "es.pt", net, {"note": "random init, perturbed"})
    # refine_es.py's log beside its policy: evaluate.py copies it for analyze.py's refinement curve
    with open(d / "es_log.jsonl", "w") as f:
        for g in range(2):
            for i in range(2):
                f.write(json.dumps(dict(generation=g, index=i, fitness=0.1 * g + 0.01 * i, dr=0.1 * g,
                                        penalty=0.05, guard=False)) + "\n")
    (d / "es_summary.json").write_text(json.dumps(dict(deployed=dict(generation=1, index=1, fitness=0.11))))
    return d


def argv(inputs, out, *extra):
    return ["--preset", "demo", "--nx", "16", "--ny", "16", "--nz", "16", "--det-index", "5",
            "--device", "cpu", "--dtype", "float64", "--init", str(inputs / "init.h5"),
            "--gru-marl", str(inputs / "gru_marl.pt"), "--es", str(inputs / "es.pt"),
            "--steps-per-actuation", str(STEPS), "--settle", str(T_ACT), "--window-baseline", str(2 * T_ACT),
            "--window-learnt", str(3 * T_ACT), "--block-min", str(T_ACT), "--snapshots", "2",
            "--no-progress", *run_flags(out), *extra]


def run_flags(out):
    """--runs-dir and --run-name of the run folder `out`."""
    return ["--runs-dir", str(out.parent), "--run-name", out.name]


@pytest.fixture(scope="module")
def run_dir(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    assert E.main(argv(inputs, out)) == 0
    return out


def summary(path):
    with open(os.path.join(path, "summary.json")) as f:
        return json.load(f)


# ----------------------------------------------------------------------------- statistics
def test_block_se_matches_ar1_analytic():
    phi, n = 0.9, 2**18
    x = lfilter([1.0], [1.0, -phi], np.random.default_rng(1).standard_normal(n + 5000))[5000:]
    se_an = math.sqrt(1.0 / (1 - phi**2) * (1 + phi) / (1 - phi) / n)  # unit innovations
    r = E.block_se(x, dt=1.0, min_block_time=1.0)
    assert r["plateau"] and r["n_blocks"] >= 100
    assert abs(r["se"] / se_an - 1) < 0.12, (r, se_an)  # ~4% statistical error at 256 blocks
    assert x.std() / math.sqrt(n) < 0.3 * se_an  # the naive estimate would fail the check above
    # the minimum block length (one eddy turnover) is honoured, in time units
    r = E.block_se(x, dt=0.5, min_block_time=1000.0)
    assert r["block_samples"] == 2000 and r["n_blocks"] == n // 2000 and r["block_time"] == 1000.0
    assert math.isnan(E.block_se(x[:3000], dt=1.0, min_block_time=2000.0)["se"])  # < 2 blocks


def synthetic_plane(B, ny, nx, seed):
    """Correlated (u', w') with u' skewed, plane means removed, as the solver senses them."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(B, ny, nx, generator=g, dtype=torch.float64)
    u = 0.06 * (u + 0.4 * u**2)
    w = -0.3 * u + 0.02 * torch.randn(B, ny, nx, generator=g, dtype=torch.float64)
    return u - u.mean((-2, -1), keepdim=True), w - w.mean((-2, -1), keepdim=True)


def accumulators(ny, nx, **kw):
    bins = dict(pdf_bins=30, map_bins=12, action_bins=20, pdf_u=0.4, pdf_w=0.1, map_u=0.3, map_w=0.08)
    bins.update(kw)
    return E.Accumulators(2, 1, 4, ny, nx, 0, bins, "cpu", torch.float64)


def add_flow_plane(acc, rows, mask, u, w):
    """One sample of the flow's own plane statistics, as PlaneStatistics takes it and add_interval masks it."""
    acc.add_flow_plane(rows, mask, E.flow_plane_sums(u, w, acc.bins))


def test_quadrants_and_joint_pdf():
    ny, nx, u_tau = 12, 16, 0.05
    acc = accumulators(ny, nx)
    us, ws = [], []
    for seed in (1, 2):
        u, w = synthetic_plane(1, ny, nx, seed)
        add_flow_plane(acc, torch.tensor([1]), torch.tensor([True]), u, w)
        bad = torch.full_like(u, float("nan"))  # a diverged member, masked out: must not leak
        add_flow_plane(acc, torch.tensor([0]), torch.tensor([False]), bad, bad)
        acc.add_plane(torch.tensor([0]), torch.tensor([False]), bad, bad, bad)
        us.append((0.5 * (u + torch.roll(u, 1, -1))).numpy().ravel())  # co-located u'
        ws.append(w.numpy().ravel())
    # the sensing instants: only the second plane, so that the two sets differ
    acc.add_plane(torch.tensor([1]), torch.tensor([True]), u, w, -w)
    uc, w = np.concatenate(us), np.concatenate(ws)
    data, gattrs, _ = E.plane_results(acc, 1, u_tau, nx, ny, 2.0, 1.0, controlled=True, learnt=False)
    q = data["pdf/quadrant"]
    assert q.sum() == pytest.approx(np.mean(uc * w) / u_tau**2, rel=1e-12)
    assert gattrs["pdf"]["uw_plus"] == pytest.approx(np.mean(uc * w) / u_tau**2, rel=1e-12)
    for k, sel in enumerate(((uc >= 0) & (w >= 0), (uc < 0) & (w >= 0), (uc < 0) & (w < 0), (uc >= 0) & (w < 0))):
        assert q[k] == pytest.approx(np.sum(uc[sel] * w[sel]) / uc.size / u_tau**2, rel=1e-12)
        assert data["pdf/occupation"][k] == pytest.approx(sel.mean(), rel=1e-12)
    assert q[1] < 0 and q[3] < 0  # u' and w' anti-correlated: Q2 and Q4 carry the stress
    half = uc.size // 2                               # the sensed quadrants are of the second plane alone
    assert data["pdf/quadrant_sensed"].sum() == pytest.approx(np.mean(uc[half:] * w[half:]) / u_tau**2, rel=1e-12)
    assert gattrs["pdf"]["uw_plus_sensed"] == pytest.approx(data["pdf/quadrant_sensed"].sum(), rel=1e-12)
    # the joint PDF is np.histogram2d(u, w) order, in wall units, integrating to 1 over the bins
    ue, we = data["pdf/u_edges"], data["pdf/w_edges"]
    H, _, _ = np.histogram2d(uc, w, bins=[ue * u_tau, we * u_tau])
    du, dw = ue[1] - ue[0], we[1] - we[0]
    assert np.allclose(data["pdf/joint"] * H.sum() * du * dw, H, rtol=1e-10, atol=1e-9)
    assert (data["pdf/joint"] * du * dw).sum() == pytest.approx(1.0, rel=1e-12)
    outside = 1 - H.sum() / uc.size
    assert outside > 0 and gattrs["pdf"]["outside_fraction"] == pytest.approx(outside, rel=1e-12)
    assert not acc.t["pdf"][0].any() and not acc.t["mom"][0].any() and not acc.t["quad"][0].any()  # masked out


def test_plane_statistics_sample_every_phase_of_the_hold(inputs, tmp_path):
    """The flow's plane statistics (PDF, quadrants, spectra) are taken with the profiles, at every
    --stats-every step, so at every phase of the actuation hold; the sensed ones once per actuation.
    A held controller leaves the two apart."""
    out = tmp_path / "phase"
    assert E.main(argv(inputs, out, "--cases", "noctrl,es", "--stats-every", "1")) == 0
    with h5py.File(out / "stats_es.h5") as f:
        a = dict(f["pdf"].attrs)
        q, qs = f["pdf/quadrant"][()], f["pdf/quadrant_sensed"][()]
        prof_n = f["profiles"].attrs["samples"]
    n_win = 3                                                        # --window-learnt 3 intervals
    assert a["planes_sensed"] == n_win and a["planes"] == n_win * STEPS == prof_n
    assert q.sum() == pytest.approx(a["uw_plus"], rel=1e-12) and qs.sum() == pytest.approx(a["uw_plus_sensed"], rel=1e-12)
    assert abs(a["uw_plus"] - a["uw_plus_sensed"]) > 1e-3 * abs(a["uw_plus"])    # not the same samples
    assert E.phase_averaged(out) and not E.phase_averaged(tmp_path / "none")  # what the device scripts ask
    assert E.actuation_recorded(out) and not E.actuation_recorded(tmp_path / "none")


def test_spectra_satisfy_parseval():
    ny, nx, lx, ly = 12, 16, 2.0, 1.0
    acc = accumulators(ny, nx)
    u, w = synthetic_plane(1, ny, nx, 3)
    add_flow_plane(acc, torch.tensor([0]), torch.tensor([True]), u, w)
    data, _, _ = E.plane_results(acc, 0, 0.05, nx, ny, lx, ly, controlled=False, learnt=False)
    for comp, f in (("uu", u), ("ww", w)):
        var = float((f**2).mean())
        for k in ("2d", "x", "y"):
            assert data[f"spectra/E{comp}_{k}"].sum() == pytest.approx(var, rel=1e-12), (comp, k)
    assert data["spectra/Euu_2d"].shape == (ny // 2 + 1, nx // 2 + 1)
    assert np.allclose(data["spectra/kx"], 2 * np.pi / lx * np.arange(nx // 2 + 1))
    # single modes land where they belong: a streamwise cosine (axis -1), the x Nyquist, a spanwise sine
    x = torch.arange(nx, dtype=torch.float64)
    y = torch.arange(ny, dtype=torch.float64)
    acc = accumulators(ny, nx)
    u = (torch.cos(2 * np.pi * 3 * x / nx) + 0.5 * torch.cos(np.pi * x)).expand(1, ny, nx)
    w = 0.2 * torch.sin(2 * np.pi * 2 * y / ny)[:, None].expand(1, ny, nx)
    add_flow_plane(acc, torch.tensor([0]), torch.tensor([True]), u.contiguous(), w.contiguous())
    data, _, _ = E.plane_results(acc, 0, 0.05, nx, ny, lx, ly, controlled=False, learnt=False)
    ex = np.zeros(nx // 2 + 1)
    ex[3], ex[nx // 2] = 0.5, 0.25
    assert np.allclose(data["spectra/Euu_x"], ex, atol=1e-14)
    assert np.allclose(data["spectra/Euu_2d"][0], ex, atol=1e-14)
    ey = np.zeros(ny // 2 + 1)
    ey[2] = 0.02
    assert np.allclose(data["spectra/Eww_y"], ey, atol=1e-14)


def test_opposition_map_depends_on_w_alone(run_dir):
    with h5py.File(run_dir / "stats_opposition.h5") as f:
        M, cnt = f["policy_map/mean_action"][()], f["policy_map/count"][()]
        we = f["policy_map/w_edges"][()]
        corr_w = f["policy_map"].attrs["corr_w"]
    not_w, not_u = an.policy_map_shares(M, cnt)
    assert not_w < 0.02 and not_u > 0.2, (not_w, not_u)
    assert corr_w == pytest.approx(-1.0, abs=1e-9)  # w_w = -w' exactly, at the same cell centres
    # axis 1 is w': every filled bin's mean action is minus a w' inside that bin
    wc = np.broadcast_to(0.5 * (we[1:] + we[:-1]), M.shape)
    ok = cnt > 0
    assert ok.sum() > 10
    assert np.all(np.abs(M[ok] + wc[ok]) <= 0.5 * (we[1] - we[0]) * (1 + 1e-9))
    # and a map that follows u' instead is not mistaken for one that follows w'
    acc = accumulators(16, 16)
    u, w = synthetic_plane(1, 16, 16, 5)
    acc.add_plane(torch.tensor([0]), torch.tensor([True]), u, w, -0.5 * (u + torch.roll(u, 1, -1)))
    data, _, _ = E.plane_results(acc, 0, 0.05, 16, 16, 2.0, 1.0, controlled=True, learnt=False)
    assert an.policy_map_shares(data["policy_map/mean_action"], data["policy_map/count"])[0] > 0.3


# ----------------------------------------------------------------------------- the script
def replay(inputs, ctrl, n_act, n_settle):
    """The evaluation of one case redone by hand, step by step, from the fields themselves."""
    fld = S.load_field(str(inputs / "init.h5"))
    flow = S.Channel(S.Config(**GRID), batch=1, dtype=torch.float64)
    flow.load_state({**{k: fld[k][0] for k in "uvwp"}, "ww": np.zeros((16, 16))}, 0.0, 0)
    flow.project()
    s = dict(pumping=0.0, wall=0.0, ke=0.0, tau=0.0, dpdx=0.0, pressure=0.0)
    n = 0
    for it in range(n_act):
        u, w = flow.detection_plane()
        flow.set_wall_velocity(ctrl.act(u, w)[0])
        for _ in range(STEPS):
            flow.advance(1)
            if it < n_settle:
                continue
            dpdx = float(flow.scalars()["dpdx"][0])
            s["pumping"] += -dpdx * float(flow.bulk_velocity()[0])
            s["wall"] += -float((flow.ww * flow.wall_pressure()).mean())
            s["ke"] += 0.5 * float((flow.ww**3).mean())
            s["tau"] += float(flow.wall_shear().mean())
            s["dpdx"] += dpdx
            s["pressure"] += float(flow.energy_rates()["pressure"][0])
            n += 1
    return {k: v / n for k, v in s.items()}


def test_energy_terms_match_direct_computation(inputs, tmp_path):
    out = tmp_path / "budget"
    # held opposition (--opposition-every 0), the cadence replay() redoes by hand
    assert E.main(argv(inputs, out, "--cases", "noctrl,opposition", "--opposition-every", "0")) == 0
    ref = replay(inputs, P.ZeroController(), 3, 1)
    d = replay(inputs, P.Opposition(1.0), 3, 1)
    with h5py.File(out / "stats_opposition.h5") as f:
        a = dict(f.attrs)
    assert abs(a["wall_power"]) > 1e-7 and a["ke_flux"] != 0
    for key, val in (("pumping_power", d["pumping"]), ("wall_power", d["wall"]), ("ke_flux", d["ke"]),
                     ("dpdx_mean", d["dpdx"]), ("u_tau", math.sqrt(d["tau"]))):
        assert a[key] == pytest.approx(val, rel=1e-9), key
    # W_w is minus the pressure work of the solver's semi-discrete KE budget (per unit volume, H = 1)
    assert a["wall_power"] == pytest.approx(-d["pressure"], rel=1e-8)
    assert a["momentum_residual"] == pytest.approx(abs(d["tau"] + d["dpdx"]) / -d["dpdx"], rel=1e-6)
    assert a["dr"] == pytest.approx(1 - d["dpdx"] / ref["dpdx"], rel=1e-9)
    # E charges the work the wall does on the fluid, the KE budget's pressure work (= -W_w)
    e0, e = ref["pumping"] + ref["pressure"], d["pumping"] + d["pressure"]
    assert a["net_saving"] == pytest.approx((e0 - e) / e0, rel=1e-9)
    s = summary(out)["cases"]
    assert s["noctrl"]["wall_power"] == 0.0 and set(s) == {"noctrl", "opposition"}


def test_end_to_end_then_analyze(inputs, run_dir, tmp_path):
    s = summary(run_dir)
    assert list(s["cases"]) == ["noctrl", "opposition", "gru_marl", "es"]
    for name, r in s["cases"].items():
        assert r["status"] == "ok", name
        for key in ("dr", "dr_se", "u_tau", "re_tau_eff", "pumping_power", "wall_power", "ke_flux",
                    "net_saving", "momentum_residual", "actuation_rms"):
            assert r[key] is not None and math.isfinite(r[key]), (name, key)
        assert r["re_tau_eff"] == pytest.approx(r["u_tau"] / (1 / 2870.0), rel=1e-12)
    assert s["cases"]["noctrl"]["dr"] == 0.0 and s["cases"]["gru_marl"]["t_window"] == pytest.approx(3 * T_ACT)
    assert s["cases"]["es"]["saturated_fraction"] is not None
    for name in ("gru_marl", "es"):   # each learnt case names the weights it ran, whatever file held them
        assert s["cases"][name]["policy_weights_sha256"] == P.weights_sha256(P.load_policy(inputs / f"{name}.pt")[0])
    assert s["cases"]["gru_marl"]["policy_weights_sha256"] != s["cases"]["es"]["policy_weights_sha256"]
    assert s["cases"]["noctrl"]["policy_weights_sha256"] is None
    assert os.path.isfile(run_dir / "tab_dr.md") and "| ES |" in (run_dir / "tab_dr.md").read_text()
    assert not os.path.exists(run_dir / "checkpoint.pt")
    assert (run_dir / "es_log.jsonl").read_text() == (inputs / "es_log.jsonl").read_text()
    with h5py.File(run_dir / "stats_es.h5") as f:
        assert f.attrs["n_samples"] == 3 and f["timeseries/dpdx"].shape == (3,)
        assert f["profiles/uw"].shape == (16,) and f["grid/zf"].shape == (17,)
        assert f["snapshots/ww"].shape == (2, 16, 16) and f["actions/hist_counts"][()].sum() == 3 * 16
        # every interval's wall field, averaged over y and over x: at the snapshot intervals it is the snapshot's
        ym, xm, var = f["actuation/y_mean"][()], f["actuation/x_mean"][()], f["actuation/var"][()]
        assert ym.shape == (3, 16) and xm.shape == (3, 16) and var.shape == (3,)
        assert np.array_equal(f["actuation/t"][()], f["timeseries/t"][()])
        snap, ts = f["snapshots/ww"][()], f["snapshots/t"][()]
        for k, t in enumerate(ts):
            i = int(np.argmin(np.abs(f["actuation/t"][()] - t)))
            assert np.allclose(ym[i], snap[k].mean(0), atol=1e-7) and np.allclose(xm[i], snap[k].mean(1), atol=1e-7)
            assert var[i] == pytest.approx(snap[k].var(), rel=1e-9) and var[i] > 0
        assert f.attrs["dr"] == pytest.approx(s["cases"]["es"]["dr"], rel=1e-15)
    with h5py.File(run_dir / "stats_noctrl.h5") as f:
        assert "policy_map" not in f and "actions" not in f
        # statistics cover the window only: 2 actuations x 10 steps, a profile sample every 10 steps
        assert f["profiles"].attrs["samples"] == 2
        joint, ue, we = f["pdf/joint"][()], f["pdf/u_edges"][()], f["pdf/w_edges"][()]
        n_in = 2 * 16 * 16 * (1 - f["pdf"].attrs["outside_fraction"])
        counts = joint * n_in * (ue[1] - ue[0]) * (we[1] - we[0])
        assert np.allclose(counts, np.round(counts), atol=1e-6) and counts.sum() == pytest.approx(n_in)
    with h5py.File(run_dir / "stats_opposition.h5") as f:
        assert "policy_map" in f and "actions" not in f and f["actuation/var"][()].min() > 0
    with h5py.File(run_dir / "stats_noctrl.h5") as f:
        assert "actuation" not in f
    # analyze.py consumes the folder; --strict raises on any figure or table it cannot make
    out = tmp_path / "analysis"
    assert an.main([str(run_dir), "--out", str(out), "--formats", "png", "--strict"]) == 0
    for name in FIGURES:
        assert (out / "figures" / f"{name}.png").is_file(), name
    for name in TABLES:
        assert (out / "tables" / f"{name}.md").is_file(), name


def flat_numbers(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_numbers(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[prefix + k] = v
    return out


def test_resume_equals_uninterrupted(inputs, run_dir, tmp_path):
    out = tmp_path / "resumed"
    assert E.main(argv(inputs, out, "--stop-after", "2")) == 0
    assert os.path.isfile(out / "checkpoint.pt") and not os.path.exists(out / "summary.json")
    assert E.main(argv(inputs, out)) == 2  # refuses to overwrite an unfinished run
    assert E.main([*run_flags(out), "--resume", "--no-progress"]) == 0
    assert summary(out)["init_sha256"] == summary(run_dir)["init_sha256"]   # kept in the checkpoint
    a, b = flat_numbers(summary(run_dir)["cases"]), flat_numbers(summary(out)["cases"])
    assert a.keys() == b.keys() and len(a) > 80
    for k in a:
        assert a[k] == b[k] or abs(a[k] - b[k]) <= 1e-12 * abs(a[k]), (k, a[k], b[k])
    for name in ("noctrl", "opposition", "gru_marl", "es"):
        with h5py.File(run_dir / f"stats_{name}.h5") as f, h5py.File(out / f"stats_{name}.h5") as g:
            keys = []
            f.visit(lambda k: keys.append(k) if isinstance(f[k], h5py.Dataset) else None)
            for k in keys:
                assert np.array_equal(f[k][()], g[k][()], equal_nan=True), (name, k)


def test_dropping_finished_members_changes_nothing(inputs, run_dir, tmp_path):
    out = tmp_path / "nodrop"
    assert E.main(argv(inputs, out, "--no-drop-finished")) == 0
    a, b = flat_numbers(summary(run_dir)["cases"]), flat_numbers(summary(out)["cases"])
    for k in a:  # batch size changes only the round-off
        assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-15), k


class _Diverging:
    """Wraps a controller; from actuation `at` on its wall field is NaN (a blown-up member)."""

    def __init__(self, inner, at):
        self.inner, self.at, self.n = inner, at, 0

    def act(self, u, w):
        self.n += 1
        ww, a = self.inner.act(u, w)
        return (ww * float("nan") if self.n >= self.at else ww), a

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_diverged_case_is_flagged_and_others_go_on(inputs, run_dir, tmp_path, monkeypatch, capsys):
    make = E.make_controller
    monkeypatch.setattr(E, "make_controller", lambda case, *a: _Diverging(make(case, *a), 2)
                        if case.name == "es" else make(case, *a))
    out = tmp_path / "nan"
    assert E.main(argv(inputs, out)) == 0
    assert "case es diverged" in capsys.readouterr().out
    s = summary(out)["cases"]
    assert s["es"]["status"].startswith("diverged") and not os.path.exists(out / "stats_es.h5")
    ref = summary(run_dir)["cases"]
    for name in ("noctrl", "opposition", "gru_marl"):
        assert s[name]["dr"] == pytest.approx(ref[name]["dr"], rel=1e-9, abs=1e-15), name
    # the reference itself failing is fatal
    monkeypatch.setattr(E, "make_controller", lambda case, *a: _Diverging(make(case, *a), 1)
                        if case.name == "noctrl" else make(case, *a))
    assert E.main(argv(inputs, tmp_path / "nan0")) == 2
    assert "non-actuated reference diverged" in capsys.readouterr().err


def test_bad_inputs_give_one_line_errors(inputs, tmp_path):
    ck = torch.load(inputs / "es.pt", weights_only=True)
    ck["state_dict"]["fc.weight"] = torch.zeros(2, 64)
    torch.save(ck, tmp_path / "wrong.pt")
    (tmp_path / "garbage.h5").write_bytes(b"not an hdf5 file")
    cases = {
        "policy checkpoint not found": ["--es", str(tmp_path / "missing.pt")],
        "wrong shapes": ["--es", str(tmp_path / "wrong.pt")],
        "corrupt or incomplete field file": ["--init", str(tmp_path / "garbage.h5")],
        "not a multiple of the policy's 4-cell patch": ["--nx", "18"],
        "shares a factor with --steps-per-actuation": ["--stats-every", "4"],
    }
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = {msg: warm_runs.start([sys.executable, os.path.join(ROOT, "evaluate.py"),
                                   *argv(inputs, tmp_path / "bad"), *extra], env=env)
             for msg, extra in cases.items()}
    for msg, p in procs.items():
        _, err = p.communicate(timeout=120)
        assert p.returncode == 2, (msg, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (msg, err)
    assert not os.path.exists(tmp_path / "bad" / "stats_noctrl.h5")


def _strings(x):
    if isinstance(x, dict):
        return [s for v in x.values() for s in _strings(v)]
    if isinstance(x, list):
        return [s for v in x for s in _strings(v)]
    return [x] if isinstance(x, str) else []


def test_a_finished_run_is_refused_unless_overwritten(inputs, tmp_path, capsys):
    out = tmp_path / "again"
    args = argv(inputs, out, "--cases", "noctrl,gru_marl")
    assert E.main(args) == 0
    first = (out / "summary.json").read_text()
    assert E.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "holds a previous run" in err and "--overwrite" in err, err
    assert "--resume" not in err                         # a finished run has nothing to continue
    assert (out / "summary.json").read_text() == first
    (out / "stats_es.h5").write_text("an earlier run's case")
    assert E.main(args + ["--overwrite"]) == 0
    assert not (out / "stats_es.h5").exists() and (out / "stats_gru_marl.h5").is_file()
    # results name files relative to the project or by name, never by a machine's absolute path
    s = summary(out)
    assert not [x for x in _strings(s) if os.path.isabs(x)], [x for x in _strings(s) if os.path.isabs(x)]
    assert s["config"]["init"] == "init.h5" and s["cases"]["gru_marl"]["policy"] == "gru_marl.pt"
    with h5py.File(out / "stats_gru_marl.h5") as f:
        assert f.attrs["policy"] == "gru_marl.pt"


def test_checkpoint_errors_name_no_foreign_flags(tmp_path, capsys):
    out = tmp_path / "ck"
    out.mkdir()
    import argparse
    torch.save({"config": {}, "x": argparse.Namespace(a=1)}, out / "checkpoint.pt")
    assert E.main([*run_flags(out), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pickled Python objects" in err, err
    assert "allow_pickle" not in err and "weights_only" not in err and "\x1b" not in err
    torch.save({"config": {}}, out / "checkpoint.pt")
    assert E.main([*run_flags(out), "--resume", "--no-progress"]) == 2
    assert "not an evaluate.py checkpoint: missing it" in capsys.readouterr().err


def test_resume_reads_a_checkpoint_made_before_the_flags_were_renamed(inputs, tmp_path):
    """A checkpoint whose settings carry the earlier names (domain, steps_per_action, spinup,
    checkpoint_every, out, det_index 0 = the preset's) resumes under the new ones."""
    out = tmp_path / "old"
    args = argv(inputs, out, "--cases", "noctrl", "--det-index", "-1", "--stop-after", "1")
    assert E.main(args) == 0
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    c = ck["config"]
    for new, old in (("preset", "domain"), ("steps_per_actuation", "steps_per_action"), ("spinup_time", "spinup"),
                     ("save_every", "checkpoint_every")):
        c[old] = c.pop(new)
    c["det_index"], c["out"] = 0, str(out)
    del c["run_name"], c["runs_dir"]
    torch.save(ck, out / "checkpoint.pt")
    assert E.main([*run_flags(out), "--resume", "--no-progress"]) == 0
    s = summary(out)
    assert s["preset"] == "demo" and s["det_index"] == 10 and s["config"]["steps_per_actuation"] == STEPS


def test_resume_from_a_checkpoint_without_the_actuation_record(inputs, tmp_path):
    """A checkpoint made before the per-interval actuation record resumes; that run writes no actuation/*
    (its earlier intervals are unknown) and everything else as before."""
    out = tmp_path / "noact"
    assert E.main(argv(inputs, out, "--cases", "noctrl,opposition", "--stop-after", "2")) == 0
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    for k in E.Accumulators.ACTUATION:
        del ck["acc"][k]
    torch.save(ck, out / "checkpoint.pt")
    assert E.main([*run_flags(out), "--resume", "--no-progress"]) == 0
    assert summary(out)["cases"]["opposition"]["status"] == "ok"
    with h5py.File(out / "stats_opposition.h5") as f:
        assert "actuation" not in f and "policy_map" in f


def test_help_documents_every_flag():
    r = warm_runs.run([sys.executable, os.path.join(ROOT, "evaluate.py"), "--help"])
    assert r.returncode == 0
    for f in dataclasses.fields(E.Config):
        assert "--" + f.name.replace("_", "-") in r.stdout, f.name


def test_opposition_every_step_resenses_inside_the_interval(inputs, run_dir, tmp_path):
    """The default (--opposition-every 1) re-senses w' each step: against the held law
    (--opposition-every 0) the opposition case changes, the non-actuated reference does not,
    and a cadence that does not divide the interval is refused."""
    out = tmp_path / "opp0"
    assert E.main(argv(inputs, out, "--opposition-every", "0", "--cases", "noctrl,opposition")) == 0
    a, b = summary(run_dir)["cases"], summary(out)["cases"]
    # the same per-step values; only the batch-shaped time means may round differently (1 ulp)
    assert a["noctrl"]["dpdx_mean"] == pytest.approx(b["noctrl"]["dpdx_mean"], rel=1e-13, abs=0)
    assert abs(a["opposition"]["dpdx_mean"] / b["opposition"]["dpdx_mean"] - 1) > 1e-6
    assert E.main(argv(inputs, tmp_path / "bad", "--opposition-every", "3")) == 2   # does not divide


def test_pool_members_reads_each_start_against_its_own_reference(tmp_path):
    """benchmarks/pool_members.py: per-start DR against that start's uncontrolled flow, their mean and
    spread; the DR of the pooled means; the same start twice or a missing reference is a one-line error."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    import pool_members

    def summary(member, ref, case):
        c = lambda d: dict(status="ok", t_window=100.0, dpdx_mean=d, dr=1 - d / ref, dr_se=0.04,  # noqa: E731
                           net_saving=1 - d / ref)
        return dict(run=f"m{member}", config=dict(init_member=member), cases=dict(noctrl=c(ref), gru_marl=c(case)))

    rows, pooled = pool_members.pool([summary(0, -0.004, -0.003), summary(1, -0.0036, -0.003)], against="gru_marl")
    g = pooled["gru_marl"]
    assert g["dr_minus_gru_marl"] == 0 and pooled["noctrl"]["dr_minus_gru_marl"] == pytest.approx(-g["dr_mean"])
    assert g["dr_per_start"] == pytest.approx([0.25, 1 / 6])
    assert g["dr_mean"] == pytest.approx((0.25 + 1 / 6) / 2)
    assert g["dr_se_over_starts"] == pytest.approx(abs(0.25 - 1 / 6) / 2)   # s.d. (ddof 1) / sqrt(2)
    assert g["dr_of_pooled_means"] == pytest.approx(1 - 0.003 / 0.0038)
    assert pooled["noctrl"]["dr_mean"] == 0 and [r["member"] for r in rows] == [0, 1]
    # member 0 of two --init files (two fields made from one bank member) is two starts; the pooled DR's
    # block s.e. adds the relative errors of the case and the reference means in quadrature; the net
    # saving is read from P_p and W_w, charging the work the wall does on the fluid (-W_w)
    a, b = summary(0, -0.004, -0.003), summary(0, -0.0036, -0.003)
    for s_, sha in ((a, "f1"), (b, "f2")):
        s_["init_sha256"] = sha
        for c_ in s_["cases"].values():
            c_.update(dpdx_se=4e-5, pumping_power=-c_["dpdx_mean"], wall_power=0.0)
    a["cases"]["gru_marl"]["wall_power"] = -3e-5
    _, pooled2 = pool_members.pool([a, b])
    g2 = pooled2["gru_marl"]
    rel = lambda m: math.sqrt(2) * 4e-5 / 2 / m  # noqa: E731
    assert g2["dr_of_pooled_means_se"] == pytest.approx(0.003 / 0.0038 * math.hypot(rel(0.003), rel(0.0038)))
    assert pooled2["noctrl"]["dr_of_pooled_means_se"] == pytest.approx(rel(0.0038))
    assert g2["net_saving_mean"] == pytest.approx(((0.004 - 0.00303) / 0.004 + 1 / 6) / 2)
    paths = []
    for i, s in enumerate((summary(0, -0.004, -0.003), summary(0, -0.0036, -0.003))):
        paths.append(tmp_path / f"s{i}.json")
        paths[-1].write_text(json.dumps(s))
    p = warm_runs.run([sys.executable, str(root / "benchmarks" / "pool_members.py"), *map(str, paths)])
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "the same start twice" in p.stderr
    out = tmp_path / "pooled.json"
    bad = summary(1, -0.0036, -0.003)
    bad["cases"]["noctrl"]["status"] = "diverged"
    paths[1].write_text(json.dumps(bad))
    p = warm_runs.run([sys.executable, str(root / "benchmarks" / "pool_members.py"), *map(str, paths), "--out",
                       str(out)])
    assert p.returncode != 0 and "no uncontrolled case" in p.stderr and not out.exists()
    # a case borrowed from another run of the same start, only if its uncontrolled flow is the same one
    donor = summary(0, -0.004, -0.0032)
    donor["cases"]["opposition"] = donor["cases"].pop("gru_marl")
    mine = pool_members.borrow([summary(0, -0.004, -0.003)], [donor])
    assert mine[0]["cases"]["opposition"]["borrowed_from"] == "m0"
    assert mine[0]["cases"]["gru_marl"]["dpdx_mean"] == -0.003          # its own cases are kept
    with pytest.raises(ValueError, match="not the same trajectory"):
        pool_members.borrow([summary(0, -0.0041, -0.003)], [donor])
    with pytest.raises(ValueError, match="no summary of start"):
        pool_members.borrow([summary(1, -0.004, -0.003)], [donor])


def test_pool_tables_means_each_number_over_the_starts(tmp_path):
    """benchmarks/pool_tables.py: analyze.py's per-case CSV tables averaged over starts with their
    standard error; a start whose cases differ is a one-line error and nothing is written."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    dirs = []
    for m, q2 in enumerate((-0.30, -0.32, -0.28)):
        d = tmp_path / f"m{m}"
        d.mkdir()
        (d / "tab_quadrant.csv").write_text(f"case,q1,q2\nnoctrl,0.05,{q2}\ngru_marl,0.03,{q2 / 2}\n")
        dirs.append(d)
    out = tmp_path / "pooled.json"
    cmd = [sys.executable, str(root / "benchmarks" / "pool_tables.py"), *map(str, dirs), "--tables", "tab_quadrant"]
    p = warm_runs.run(cmd + ["--out", str(out)])
    assert p.returncode == 0, p.stderr
    t = json.loads(out.read_text())["tables"]["tab_quadrant"]
    assert t["noctrl"]["q2"]["mean"] == pytest.approx(-0.30) and t["noctrl"]["q2"]["se"] == pytest.approx(0.02 / 3 ** 0.5)
    assert t["gru_marl"]["q1"]["se"] == pytest.approx(0, abs=1e-12) and "| gru_marl | +0.030 ± 0.000" in p.stdout
    (dirs[2] / "tab_quadrant.csv").write_text("case,q1,q2\nnoctrl,0.05,-0.3\n")
    out.unlink()
    p = warm_runs.run(cmd + ["--out", str(out)])
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "cases" in p.stderr and not out.exists()


def test_evaluation_in_parts_merges_to_the_four_case_run(inputs, run_dir, tmp_path):
    """The paper-domain evaluation runs as two parts from one field (each fits a short GPU call):
    merged, they give the four-case run's numbers and stats files, each case against its own part's
    non-actuated run, which is the same flow."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import merge_eval as M
    a, b, out = tmp_path / "part_es", tmp_path / "part_gru", tmp_path / "merged"
    assert E.main(argv(inputs, a, "--cases", "noctrl,opposition,es")) == 0
    assert E.main(argv(inputs, b, "--cases", "noctrl,gru_marl")) == 0
    sha = S.field_sha256(S.load_field(str(inputs / "init.h5")))
    assert summary(a)["init_sha256"] == summary(b)["init_sha256"] == summary(run_dir)["init_sha256"] == sha
    assert M.main([str(a), str(b), "--out", str(out)]) == 0
    m, one = summary(out), summary(run_dir)
    assert list(m["cases"]) == ["noctrl", "opposition", "gru_marl", "es"]
    assert [p["cases"] for p in m["parts"]] == [["noctrl", "opposition", "es"], ["noctrl", "gru_marl"]]
    assert all(p["noctrl_dpdx_rel_diff"] < 1e-12 for p in m["parts"])
    x, y = flat_numbers(one["cases"]), flat_numbers(m["cases"])
    assert x.keys() == y.keys()
    for k in x:  # batch size changes only the round-off
        assert y[k] == pytest.approx(x[k], rel=1e-9, abs=1e-15), k
    for name in ("noctrl", "opposition", "gru_marl", "es"):
        with h5py.File(run_dir / f"stats_{name}.h5") as f, h5py.File(out / f"stats_{name}.h5") as g:
            assert g.attrs["dr"] == pytest.approx(f.attrs["dr"], rel=1e-9, abs=1e-15), name
    assert (out / "es_log.jsonl").read_text() == (inputs / "es_log.jsonl").read_text()
    assert "| ES |" in (out / "tab_dr.md").read_text()
    assert an.main([str(out), "--out", str(tmp_path / "analysis"), "--formats", "png", "--strict"]) == 0
    # parts that do not belong together are refused, with one line
    assert M.main([str(a), str(a), "--out", str(tmp_path / "bad")]) == 2            # es twice
    c = tmp_path / "part_other"
    assert E.main(argv(inputs, c, "--cases", "noctrl,gru_marl", "--opposition-alpha", "0.5")) == 0
    assert M.main([str(a), str(c), "--out", str(tmp_path / "bad")]) == 2            # other settings
    other = tmp_path / "other.h5"                                                   # a field made again
    flow = S.Channel(S.Config(**GRID), batch=1, dtype=torch.float64)
    flow.init_laminar(noise=0.3, vortices=0.3, seed=2)
    flow.advance(20)
    S.save_field(str(other), flow)
    d = tmp_path / "part_gru_other"
    assert E.main(argv(inputs, d, "--cases", "noctrl,gru_marl", "--init", str(other))) == 0   # the last --init
    assert M.main([str(a), str(d), "--out", str(tmp_path / "bad")]) == 2
    assert M.main([str(a), str(d), "--out", str(tmp_path / "ok"), "--allow-other-fields"]) == 0
    assert summary(tmp_path / "ok")["same_field"] is False and m["same_field"] is True


def test_window_dr_compares_the_first_window_with_the_whole(tmp_path):
    """benchmarks/window_dr.py: DR over the first W t.u. against the non-actuated run over the same
    times, and over the whole window against its whole window; a run shorter than W is a one-line error."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    t = 3.6 + 0.425 * np.arange(100)
    case = np.where(t <= t[0] + 10 + 1e-9, -0.0035, -0.003)        # DR 12.5 % early, 25 % after
    dirs = []
    for m in range(2):
        d = tmp_path / f"m{m}"
        d.mkdir()
        for name, p in (("noctrl", np.full_like(t, -0.004)), ("es", case * (1 + 0.01 * m))):
            with h5py.File(d / f"stats_{name}.h5", "w") as f:
                f["timeseries/t"], f["timeseries/dpdx"] = t, p
        dirs.append(str(d))
    out = tmp_path / "w.json"
    cmd = [sys.executable, str(root / "benchmarks" / "window_dr.py"), *dirs, "--window", "10"]
    p = warm_runs.run(cmd + ["--out", str(out)])
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["starts"][0]["dr_window"] == pytest.approx(0.125)
    n_early = int((t <= t[0] + 10 + 1e-9).sum())
    assert r["starts"][0]["dr_whole"] == pytest.approx(1 - (n_early * 0.0035 + (100 - n_early) * 0.003) / 100 / 0.004)
    assert r["pooled"]["dr_window"]["mean"] == pytest.approx(1 - 0.0035 * 1.005 / 0.004)
    p = warm_runs.run(cmd[:-1] + ["100"])
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "shorter than the window" in p.stderr
    # the same window started later reads the settled drag; the run cut into pieces, each against the
    # non-actuated whole window
    p = warm_runs.run(cmd + ["--offsets", "10.5,20", "--blocks", "10.1", "--out", str(out)])
    assert p.returncode == 0, p.stderr
    r0 = json.loads(out.read_text())["starts"][0]
    assert r0["dr_window_from"] == pytest.approx({"10.5": 0.25, "20": 0.25})
    assert r0["dr_blocks"] == pytest.approx({"0-10.1": 0.125, "10.1-end": 0.25})
    for bad in (["--offsets", "-1"], ["--offsets", "x"], ["--blocks", "20,10"], ["--offsets", "35"]):
        p = warm_runs.run(cmd + bad)
        assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "error" in p.stderr, bad


def test_repack_stats_keeps_every_value_and_compresses(tmp_path):
    """benchmarks/repack_stats.py: a stats file written before the compression is rewritten as
    evaluate.py writes it now (shuffle + gzip), every attribute, group attribute and array unchanged
    (NaNs included); a missing file is a one-line error."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    f = tmp_path / "stats_x.h5"
    rng = np.random.default_rng(0)
    snap = rng.standard_normal((2, 32, 32))
    with h5py.File(f, "w") as h:
        h.attrs["dr"], h.attrs["saturated_fraction"] = 0.25, np.nan
        h["snapshots/u"], h["timeseries/t"] = snap, np.arange(5.0)
        h["policy_map/mean_action"], h["pdf/joint"] = np.full((3, 3), np.nan), np.ones((4, 4))
        h["pdf"].attrs["note"] = "density"
    cmd = [sys.executable, str(root / "benchmarks" / "repack_stats.py")]
    p = warm_runs.run(cmd + [str(f)])
    assert p.returncode == 0, p.stderr
    with h5py.File(f, "r") as h:
        assert np.array_equal(h["snapshots/u"][()], snap) and h["snapshots/u"].compression == "gzip"
        assert h["timeseries/t"].compression is None                    # small arrays stay plain
        assert h.attrs["dr"] == 0.25 and np.isnan(h.attrs["saturated_fraction"])
        assert np.isnan(h["policy_map/mean_action"][()]).all() and h["pdf"].attrs["note"] == "density"
    p = warm_runs.run(cmd + [str(tmp_path / "none.h5")])
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "no file" in p.stderr


def test_frozen_flow_actions_measures_the_controller_alone(inputs, tmp_path):
    """benchmarks/frozen_flow_actions.py: a controller fed one sensed plane again and again; its lag-1
    correlation is +1 for a pattern that persists and -1 for one that flips; a missing snapshot is a
    one-line error."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    import frozen_flow_actions as F
    x = np.cos(np.linspace(0, 2 * np.pi, 16, endpoint=False))
    assert F.lag1(np.stack([x] * 5)) == pytest.approx(1.0)
    assert F.lag1(np.stack([(-1) ** n * x for n in range(5)])) == pytest.approx(-1.0)
    rng = np.random.default_rng(0)
    stats = tmp_path / "stats_es.h5"
    with h5py.File(stats, "w") as f:
        f["snapshots/u"], f["snapshots/w"] = 0.1 * rng.standard_normal((2, 16, 16)), 0.05 * rng.standard_normal((2, 16, 16))
    out = tmp_path / "frozen.json"
    assert F.main([str(stats), str(inputs / "es.pt"), "--calls", "6", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["snapshot"] for r in rows] == [0, 1] and all(-1 <= r["lag1_actions"] <= 1 for r in rows)
    assert F.main([str(stats), str(inputs / "es.pt"), "--snapshot", "5"]) == 2


def test_actuation_vs_drag_correlates_the_drag_with_the_box_wave(tmp_path):
    """benchmarks/actuation_vs_drag.py: a run whose drag falls as its box-length wave grows, and whose other
    actuation stays level, gives corr(DR, wave variance) = +1 and the DR of the high-share intervals; a case
    without actuation/* is a one-line error."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    import actuation_vs_drag as AV
    n, nx = 120, 16
    amp = 0.02 * (1 + np.sin(np.linspace(0, 3 * np.pi, n)))          # the wave's amplitude over the run
    x = 2 * np.pi * np.arange(nx) / nx
    ym = amp[:, None] * np.cos(x)[None]
    var = amp**2 / 2 + 1e-4                                          # the wave plus a level rest
    dp = -0.004 * (1 - 0.1 - 200 * amp**2 / 2)                        # DR rises with the wave's variance
    for name, p in (("noctrl", np.full(n, -0.004)), ("es", dp)):
        with h5py.File(tmp_path / f"stats_{name}.h5", "w") as f:
            f["timeseries/dpdx"] = p
            if name == "es":
                f["actuation/y_mean"], f["actuation/var"] = ym, var
    r = AV.run_row(str(tmp_path), "es", 1, 0)
    assert r["corr_box"] == pytest.approx(1.0) and r["corr_share"] > 0.8
    share = amp**2 / 2 / var
    assert r["dr_share_above_0p3"] == pytest.approx(float((1 - dp / -0.004)[share > 0.3].mean()))
    skipped = AV.run_row(str(tmp_path), "es", 1, 30)   # the start-up is out of the conditioned DR too
    assert skipped["dr_share_above_0p3"] == pytest.approx(float((1 - dp / -0.004)[30:][share[30:] > 0.3].mean()))
    assert skipped["n_above"] == int((share[30:] > 0.3).sum()) < r["n_above"]
    assert AV.main([str(tmp_path), "--case", "noctrl"]) == 2
