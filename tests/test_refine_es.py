"""refine_es.py: ES mechanics on analytic objectives, and the real script on a tiny grid."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

import policy as P
import refine_es as R
import solver as S
import warm_runs
from side_by_side import side_by_side

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": ROOT, "MPLBACKEND": "Agg"}


def test_centred_ranks():
    v = R.centred_ranks(torch.tensor([3.0, -1.0, 10.0, 0.0]))
    assert torch.allclose(v, torch.tensor([1 / 6, -0.5, 0.5, -1 / 6], dtype=torch.float64))
    assert abs(float(v.sum())) < 1e-15
    # invariant to any monotone transform of the fitness
    x = torch.randn(24, dtype=torch.float64)
    assert torch.equal(R.centred_ranks(x), R.centred_ranks(torch.exp(3 * x) - 5))


def test_mirrored_noise_is_seeded_and_distinct():
    a, b = R.noise(0, 3, 1, 100), R.noise(0, 3, 1, 100)
    assert torch.equal(a, b)
    assert not torch.equal(a, R.noise(0, 3, 2, 100)) and not torch.equal(a, R.noise(0, 4, 1, 100))


def test_gradient_estimate_points_uphill_on_a_linear_objective():
    d, sigma, n = 50, 0.1, 200
    c = torch.randn(d, dtype=torch.float64)
    xis = [R.noise(1, 0, k, d) for k in range(n)]
    fit = torch.stack([torch.dot(c, s * sigma * xi) for xi in xis for s in (1, -1)])
    g = R.es_gradient(fit, xis, sigma)
    cos = torch.dot(g, c) / (g.norm() * c.norm())
    assert cos > 0.8, cos


def test_es_with_adam_climbs_a_quadratic():
    """The update used by main (centred ranks, mirrored pairs, Adam on -g) reaches the optimum."""
    d, sigma = 20, 0.05
    target = torch.linspace(-1, 1, d, dtype=torch.float64)
    m = torch.zeros(d, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([m], lr=0.05)
    start = float((m.detach() - target).norm())
    for gen in range(150):
        xis = [R.noise(2, gen, k, d) for k in range(12)]
        th = [m.detach() + s * sigma * xi for xi in xis for s in (1, -1)]
        fit = torch.stack([-((t - target) ** 2).sum() for t in th])
        opt.zero_grad()
        m.grad = -R.es_gradient(fit, xis, sigma)
        opt.step()
    assert float((m.detach() - target).norm()) < 0.1 * start


@pytest.fixture(scope="module")
def tiny_field(tmp_path_factory):
    d = tmp_path_factory.mktemp("es")
    cfg = S.Config.preset("demo", nx=16, ny=16, nz=12, det_index=5)
    f = S.Channel(cfg, dtype=torch.float32)
    f.init_laminar(noise=0.3, vortices=0.3, seed=3)
    f.advance(10)
    S.save_field(str(d / "tiny.h5"), f)
    return d


def es_cmd(d, name, *extra, gens=2):
    return [sys.executable, os.path.join(ROOT, "refine_es.py"), "--preset", "demo", "--nx", "16", "--ny", "16",
            "--nz", "12", "--init", str(d / "tiny.h5"), "--pairs", "2", "--generations", str(gens), "--settle", "1",
            "--score", "3", "--steps-per-actuation", "4", "--sigma", "0.1", "--device", "cpu",
            "--run-name", name, *extra]


def run(cmd, cwd, cold=False):
    """cmd in a warm child (tests/warm_runs.py); cold=True (an uninterrupted run that resumed ones are
    held against) or a torchrun launch: in a new interpreter."""
    r = warm_runs.run(cmd, cwd=cwd, env=ENV, timeout=600, cold=cold)
    # a worker's own words (an abort's one line) come before torchrun's long failure report
    said = [x for x in r.stderr.replace("\r", "\n").splitlines() if re.search(r"error|terminate|Fatal", x, re.I)]
    assert r.returncode == 0, "\n".join(said[:20]) + "\n...\n" + r.stderr[-1500:]
    return r


def final_mean(d, name):
    return torch.load(d / "runs" / name / "es_state.pt", weights_only=True)["mean"]


def test_outputs_and_resume_after_kill_equals_uninterrupted(tiny_field):
    d = tiny_field

    def killed():
        # kill during generation 2, then resume
        p = warm_runs.start(es_cmd(d, "killed", "--steps-per-actuation", "40", gens=3), cwd=d, env=ENV)
        state = d / "runs" / "killed" / "es_state.pt"
        t0 = time.time()
        while not state.is_file() and time.time() - t0 < 300:
            time.sleep(0.2)
        time.sleep(0.5)
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert torch.load(state, weights_only=True)["generation"] < 3
        run(es_cmd(d, "killed", "--steps-per-actuation", "40", "--resume", gens=3), d)

    def full_then_straight():
        run(es_cmd(d, "full", gens=3), d)
        run(es_cmd(d, "straight", "--steps-per-actuation", "40", gens=3), d, cold=True)

    side_by_side(killed, full_then_straight)
    out = d / "runs" / "full"
    for f in ("es_log.jsonl", "es_summary.json", "es_curve.png", "policy_mean.pt", "policy_deployed.pt",
              "policy_best.pt", "es_state.pt"):
        assert (out / f).is_file(), f
    lines = [json.loads(x) for x in open(out / "es_log.jsonl")]
    assert len(lines) == 12 and {"fitness", "dr", "pen_t", "pen_s", "pen_0", "pen_e", "penalty",
                                 "net_saving", "wall_power", "guard"} <= set(lines[0])
    assert torch.equal(final_mean(d, "killed"), final_mean(d, "straight"))
    a = [json.loads(x) for x in open(d / "runs" / "killed" / "es_log.jsonl")]
    b = [json.loads(x) for x in open(d / "runs" / "straight" / "es_log.jsonl")]
    assert a == b


def test_time_budget_stops_after_a_generation_and_resume_equals_uninterrupted(tiny_field):
    """--time-budget ends an invocation cleanly at a generation boundary (exit 0, state written);
    --resume then finishes the same schedule to the bit."""
    d = tiny_field
    r = run(es_cmd(d, "budget", "--time-budget", "0.001", gens=3), d)
    assert "stopped by --time-budget 0.001 s after generation 1 of 3" in r.stdout, r.stdout[-2000:]
    assert torch.load(d / "runs" / "budget" / "es_state.pt", weights_only=True)["generation"] == 1
    run(es_cmd(d, "budget", "--resume", gens=3), d)
    if not (d / "runs" / "full" / "es_state.pt").is_file():
        run(es_cmd(d, "full", gens=3), d)
    assert torch.equal(final_mean(d, "budget"), final_mean(d, "full"))
    a = [json.loads(x) for x in open(d / "runs" / "budget" / "es_log.jsonl")]
    b = [json.loads(x) for x in open(d / "runs" / "full" / "es_log.jsonl")]
    assert a == b


def test_two_process_gloo_equals_one_process(tiny_field):
    d = tiny_field
    # float64: a rank's batch of 2 and one batch of 4 then agree to round-off
    side_by_side(lambda: run(es_cmd(d, "one", "--dtype", "float64"), d),
                 lambda: run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                              "--master_port", "29577", *es_cmd(d, "two", "--dtype", "float64")[1:]], d))
    assert torch.allclose(final_mean(d, "one"), final_mean(d, "two"), atol=1e-9, rtol=0)
    f1 = [json.loads(x)["fitness"] for x in open(d / "runs" / "one" / "es_log.jsonl")]
    f2 = [json.loads(x)["fitness"] for x in open(d / "runs" / "two" / "es_log.jsonl")]
    assert max(abs(x - y) for x, y in zip(f1, f2)) < 1e-10


def test_time_budget_under_torchrun_stops_every_rank_after_the_same_generation(tiny_field):
    """Rank 0 decides for all: two gloo ranks stop together (no rank left waiting in a collective)."""
    d = tiny_field
    r = run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29578",
             *es_cmd(d, "two_budget", "--time-budget", "0.001")[1:]], d)
    assert "stopped by --time-budget 0.001 s after generation 1 of 2" in r.stdout, r.stdout[-2000:]
    assert torch.load(d / "runs" / "two_budget" / "es_state.pt", weights_only=True)["generation"] == 1


def test_bad_input_under_torchrun_is_one_line_error_and_nonzero_exit(tiny_field):
    """A rank says what is wrong in one line and the launch fails (no rank left in a collective).
    The inputs are checked before any process group forms, so no rank waits on another; torchrun
    stops the other ranks once the first exits, so how many ranks get to print is a race."""
    d = tiny_field
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29579",
           *es_cmd(d, "two_bad")[1:]]
    cmd[cmd.index("--init") + 1] = str(d / "missing.h5")
    r = subprocess.run(cmd, cwd=d, env=ENV, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    said = [x for x in (r.stdout + r.stderr).splitlines() if x.startswith("error: initial field not found")]
    assert 1 <= len(said) <= 2, r.stderr[-2000:]
    assert "ESError" not in r.stdout + r.stderr, r.stderr[-2000:]     # said, not a traceback of ours


def test_nan_candidate_gets_worst_rank_and_run_goes_on(tiny_field, monkeypatch, capsys):
    d = tiny_field
    monkeypatch.chdir(d)
    real = R.fitness_from_scores

    def poisoned(s, ref, a):
        out = real(s, ref, a)
        out["fitness"] = out["fitness"].clone()
        out["fitness"][0] = float("nan")
        return out

    monkeypatch.setattr(R, "fitness_from_scores", poisoned)
    assert R.main(es_cmd(d, "nan")[2:]) == 0
    assert "NaN or CFL blow-up" in capsys.readouterr().out
    s = strict(d / "runs" / "nan" / "es_summary.json")
    assert all(v is not None for v in s["best_fitness"])   # the NaN never wins
    assert strict(d / "runs" / "nan" / "es_log.jsonl")[0]["fitness"] is None


def strict(path):
    """Parse a JSON file refusing NaN / Infinity, as a strict reader does."""
    def bad(c):
        raise ValueError(f"{path}: {c} is not JSON")
    with open(path) as fh:
        text = fh.read()
    return [json.loads(x, parse_constant=bad) for x in text.splitlines()] if str(path).endswith(".jsonl") \
        else json.loads(text, parse_constant=bad)


def test_flow_blown_up_mid_episode_gets_worst_rank_and_run_goes_on(tiny_field, monkeypatch, capsys):
    """Candidate 0's wall field turns NaN at its second actuation: its flow blows up there, it is
    dated, ranked last and logged as null, and the others' episodes and the run go on."""
    import policy as P
    d = tiny_field
    monkeypatch.chdir(d)
    real = P.GRUController.act
    calls = []

    def act(self, u_d, w_d, *args, **kw):
        ww, a = real(self, u_d, w_d, *args, **kw)
        calls.append(1)
        if len(calls) == 2:                             # the second actuation of the population
            ww = ww.clone()
            ww[0] = float("nan")
        return ww, a

    monkeypatch.setattr(P.GRUController, "act", act)
    assert R.main(es_cmd(d, "blowup", gens=1)[2:]) == 0
    out = capsys.readouterr().out
    assert "candidate 0 of generation 1: NaN or CFL blow-up at t = 0.04" in out, out
    log = strict(d / "runs" / "blowup" / "es_log.jsonl")
    assert log[0]["bad_time"] == pytest.approx(5 * 0.0085)   # the first step of its second actuation
    assert not log[0]["healthy"] and log[0]["fitness"] is None and all(r["healthy"] for r in log[1:])
    s = strict(d / "runs" / "blowup" / "es_summary.json")
    assert s["deployed"]["index"] != 0 and s["deployed"]["generation"] == 1 and s["n_flagged"] == [1]


def test_generation_without_a_valid_candidate_is_an_error(tiny_field, monkeypatch, capsys):
    d = tiny_field
    monkeypatch.chdir(d)
    real = R.fitness_from_scores

    def poisoned(s, ref, a):
        out = real(s, ref, a)
        out["fitness"] = out["fitness"] * float("nan")
        return out

    monkeypatch.setattr(R, "fitness_from_scores", poisoned)
    assert R.main(es_cmd(d, "none_valid", gens=1)[2:]) == 2
    err = [x for x in capsys.readouterr().err.replace("\r", "\n").splitlines() if x.startswith("error")]
    assert len(err) == 1 and err[0].startswith("error: generation 1: no valid candidate"), err
    assert not (d / "runs" / "none_valid").exists()      # no deployed policy, no summary, no folder


def test_one_numbering_of_generations_and_strict_json(tiny_field):
    d = tiny_field
    r = run(es_cmd(d, "numbering", gens=2), d)
    s = strict(d / "runs" / "numbering" / "es_summary.json")
    log = strict(d / "runs" / "numbering" / "es_log.jsonl")
    assert sorted({x["generation"] for x in log}) == [1, 2]
    dep = s["deployed"]
    assert f"deployed: generation {dep['generation']}, candidate {dep['index']}," in r.stdout
    assert "es_curve.png" in r.stdout and "es_summary.json" in r.stdout
    nxt = [ln for ln in r.stdout.splitlines() if ln.startswith("next: python")]
    assert len(nxt) == 1 and "evaluate.py --preset demo" in nxt[0] and "--nx 16 --ny 16 --nz 12" in nxt[0]
    assert "runs/numbering/policy_deployed.pt" in nxt[0]
    # the deployed policy is the logged candidate it names
    _, meta = __import__("policy").load_policy(str(d / "runs" / "numbering" / "policy_deployed.pt"))
    assert meta["generation"] == dep["generation"] and meta["fitness"] == dep["fitness"]


@pytest.mark.parametrize("extra,msg", [(["--population", "5"], "must be even"),
                                       (["--sigma", "0"], "must be > 0"),
                                       (["--warm-start", "nope.pt"], "not found")])
def test_bad_arguments(tiny_field, extra, msg):
    r = warm_runs.run(es_cmd(tiny_field, "bad", *extra), cwd=tiny_field, env=ENV, timeout=300)
    assert r.returncode != 0 and msg in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_warm_start_from_a_policy_file_with_metadata(tiny_field):
    """A pretrained checkpoint's metadata (it has its own 'command') is kept, prefixed."""
    import policy as P
    d = tiny_field
    P.save_policy(str(d / "pre.pt"), P.PolicyNet(), {"command": "pretrain_marl.py", "episodes": 3})
    run(es_cmd(d, "warm", "--warm-start", str(d / "pre.pt"), gens=1), d)
    _, meta = P.load_policy(str(d / "runs" / "warm" / "policy_deployed.pt"))
    assert meta["warm_command"] == "pretrain_marl.py" and meta["warm_episodes"] == 3
    assert meta["stage"] == "refine_es"


def test_newcomer_command_runs_the_demo_and_the_fitness_rises(request):
    """`python refine_es.py` with no arguments on a CPU: the README's main command (started by
    conftest.py when the session began, in a folder of its own)."""
    d, proc = request.config.newcomer
    rc = proc.wait(timeout=900)
    out, err = (open(os.path.join(d, f)).read() for f in ("stdout", "stderr"))
    assert rc == 0, err[-2000:]
    assert "the CPU demo" in out
    s = json.load(open(os.path.join(d, "runs", "es_demo_dr_seed0", "es_summary.json")))
    assert len(s["best_fitness"]) == 3 and s["best_fitness"][-1] > s["best_fitness"][0]


def test_resume_reads_a_state_made_before_the_flags_were_renamed(tiny_field):
    """An es_state.pt whose settings carry the earlier names (lam_t, steps_per_action, grid 'NX,NY,NZ',
    name) resumes; one whose settings differ from the command line is refused, in the new flag names."""
    d = tiny_field
    run(es_cmd(d, "old", gens=1), d)
    path = d / "runs" / "old" / "es_state.pt"
    st = torch.load(path, weights_only=True)
    args = st["args"]
    for new, old in (("lambda_t", "lam_t"), ("lambda_s", "lam_s"), ("lambda_0", "lam_0"), ("lambda_e", "lam_e"),
                     ("steps_per_actuation", "steps_per_action"), ("run_name", "name")):
        args[old] = args.pop(new)
    args["grid"] = ",".join(str(args.pop(k)) for k in ("nx", "ny", "nz"))
    del args["det_index"], args["runs_dir"]
    torch.save(st, path)
    r = warm_runs.run(es_cmd(d, "old", "--resume", "--lambda-e", "0.3", gens=2), cwd=d, env=ENV, timeout=300)
    assert r.returncode == 2 and "--lambda-e 0.1 (given 0.3)" in r.stderr, r.stderr
    run(es_cmd(d, "old", "--resume", gens=2), d)
    assert torch.load(path, weights_only=True)["generation"] == 2


def test_resume_on_a_regenerated_field_re_measures_the_reference(tiny_field):
    """The state records the initial field's checksum. Resumed on the same field, nothing changes;
    on another one (a field regenerated on another machine), the uncontrolled reference is measured
    again and best/deployed are chosen only among candidates scored on the current field."""
    d = tiny_field
    other = d / "tiny_other.h5"
    if not other.is_file():
        f = S.Channel(S.Config.preset("demo", nx=16, ny=16, nz=12, det_index=5), dtype=torch.float32)
        f.init_laminar(noise=0.3, vortices=0.3, seed=4)
        f.advance(10)
        S.save_field(str(other), f)
    run(es_cmd(d, "regen", gens=1), d)
    path = d / "runs" / "regen" / "es_state.pt"
    st1 = torch.load(path, weights_only=True)
    assert len(st1["fields"]) == 1 and st1["fields"][0]["sha256"] == S.field_sha256(S.load_field(str(d / "tiny.h5")))
    r = run(es_cmd(d, "regen", "--resume", gens=2), d)                       # same field: same reference
    assert "differs" not in r.stdout
    st2 = torch.load(path, weights_only=True)
    assert len(st2["fields"]) == 1 and st2["ref"] == st1["ref"]
    cmd = es_cmd(d, "regen", "--resume", gens=3)
    cmd[cmd.index("--init") + 1] = str(other)
    r = run(cmd, d)
    assert "differs from the one generations 1..2 were scored on" in r.stdout, r.stdout
    st3 = torch.load(path, weights_only=True)
    assert [f["first_generation"] for f in st3["fields"]] == [1, 3]
    assert st3["ref"] != st1["ref"] and st3["fields"][0]["reference"] == st1["ref"]
    tags = {rec["generation"]: rec["field"] for rec in st3["records"]}
    assert tags[1] == tags[2] != tags[3] == st3["fields"][1]["sha256"][:12]
    s = json.load(open(d / "runs" / "regen" / "es_summary.json"))
    assert s["deployed"]["generation"] == 3 and s["best"]["generation"] == 3
    assert s["field_sha256"] == st3["fields"][1]["sha256"]


def test_ctrl_c_is_one_line_and_status_130(tiny_field):
    d = tiny_field
    # more generations than it can finish before the signal: the first one logged, it is mid-run
    # (a warm child raises KeyboardInterrupt on SIGINT, as Python started with SIGINT at its default does,
    # also when the test run was started in the background with SIGINT ignored)
    p = warm_runs.start(es_cmd(d, "ctrlc", "--steps-per-actuation", "40", gens=500), cwd=d, env=ENV)
    t0 = time.time()
    while not (d / "runs" / "ctrlc" / "es_log.jsonl").is_file() and time.time() - t0 < 120:
        time.sleep(0.1)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("gen ")]
    assert lines[-1].startswith("interrupted: es_state.pt") and "Traceback" not in err, err[-2000:]


def test_relaminarisation_guard_flags_an_emptied_channel_not_a_quiet_wall(tiny_field):
    """A working controller quiets the wall region (the shipped actor halves u' rms at the sensing
    plane on the mfu without relaminarising), so the guard reads the outer layer. Three members from
    one field, uncontrolled: as it is (the reference), its fluctuations x0.2 everywhere (heading for
    laminar: flagged), and x0.2 only below --guard-z, where the sensing plane lies (not flagged)."""
    a = R.parse_args(["--preset", "demo", "--nx", "16", "--ny", "16", "--nz", "12", "--init", "x.h5",
                      "--settle", "1", "--score", "2", "--steps-per-actuation", "2", "--device", "cpu"])
    cfg = S.Config.preset("demo", nx=16, ny=16, nz=12, det_index=5)
    fld, _ = R.load_init(str(tiny_field / "tiny.h5"), cfg, a)
    zc = torch.as_tensor(S.Channel(cfg, dtype=torch.float32).grid.zc)
    k_out = int((zc < a.guard_z).sum())
    assert cfg.det_index - 1 < k_out                    # the sensing plane is inside the quieted region
    wall = torch.where(torch.arange(cfg.nz) < k_out, 0.2, 1.0).view(-1, 1, 1)
    members = {k: [] for k in ("u", "v", "w", "p")}
    for damp in (torch.ones(cfg.nz, 1, 1), torch.full((cfg.nz, 1, 1), 0.2), wall):
        for k in ("u", "v", "w"):
            mean = fld[k].mean(dim=(-2, -1), keepdim=True)
            members[k].append(mean + damp * (fld[k] - mean))
        members["p"].append(fld["p"])
    ev = R.Evaluator(cfg, {k: torch.stack(v) for k, v in members.items()}, 3, a, torch.device("cpu"), torch.float32)
    sc = ev.episode(P.ZeroController())
    u_det = ev.flow.detection_plane()[0].pow(2).mean((-2, -1)).sqrt()
    ref = dict(dpdx=float(sc["dpdx"][0]), dpdx_last=float(sc["dpdx_last"][0]), uout_last=float(sc["uout_last"][0]))
    out = R.fitness_from_scores(sc, {k: torch.tensor(v, dtype=torch.float64) for k, v in ref.items()}, a)
    assert out["guard"].tolist() == [False, True, False]
    assert out["uout_ratio"][0] == pytest.approx(1.0) and out["uout_ratio"][1] < 0.3 < 0.8 < out["uout_ratio"][2]
    assert u_det[2] / u_det[0] < a.guard_rms                # what the sensing-plane guard would have flagged


def test_resume_refuses_a_state_of_the_sensing_plane_guard(tiny_field):
    d = tiny_field
    run(es_cmd(d, "oldguard", gens=1), d)
    path = d / "runs" / "oldguard" / "es_state.pt"
    st = torch.load(path, weights_only=True)
    st["ref"]["urms_last"] = st["ref"].pop("uout_last")
    torch.save(st, path)
    r = warm_runs.run(es_cmd(d, "oldguard", "--resume", gens=2), cwd=d, env=ENV, timeout=300)
    assert r.returncode == 2 and "sensing-plane relaminarisation guard" in r.stderr, r.stderr
