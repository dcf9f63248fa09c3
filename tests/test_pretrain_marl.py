"""Tests for pretrain_marl.py: the sequence windows and buffer, the
recurrent unroll against the deployed controller, the critic and actor updates, resume equal to
an uninterrupted run, and one-line errors. CPU, tiny grids, well under a minute."""
import argparse
import json
import os
import subprocess
import sys

import pytest
import numpy as np
import torch

import policy as P
import pretrain_marl as pm
import warm_runs
from side_by_side import side_by_side

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrain_marl.py")
TINY = ["--preset", "demo", "--solver", "nx=16,ny=16,nz=24,det_index=6", "--device", "cpu",
        "--envs", "2", "--episode-actuations", "4", "--steps-per-actuation", "3", "--seq-len", "2",
        "--burn-in", "1", "--batch-size", "2", "--learning-starts", "1", "--spinup-time", "1",
        "--baseline-actuations", "2", "--critic-channels", "8,8,8", "--critic-mlp", "32,16"]


def small_args(**kw):
    base = dict(preset="demo", burn_in=2, seq_len=3, batch_size=4, critic_channels="8,8,8", critic_mlp="32,16")
    return pm.Args(**{**base, **kw})


def fake_episode(E=7, B=3, K=2, L=3, grid=(16, 16), seed=0, dtype=torch.float32):
    """A recorder filled with random data; returns (recorder, all its windows concatenated)."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=g, dtype=dtype)
    rec = pm.EpisodeRecorder(E, K, L, 0.1 * rnd(B, 2, *grid))
    py, px = grid[0] // 4, grid[1] // 4
    for t in range(E):
        rec.record(t, 0.5 * rnd(B, py * px, 64), (rnd(B, py, px)).clamp(-1, 1), rnd(B), 0.1 * rnd(B, 2, *grid))
    wins = rec.ready(E)
    return rec, {k: torch.cat([w[k] for w in wins]) for k in wins[0]}


# --- windows and the buffer ------------------------------------------------------------------------
def test_windows_hold_what_was_recorded():
    E, B, K, L, W = 7, 2, 2, 3, 5
    uw0 = torch.zeros(B, 2, 8, 8)
    rec = pm.EpisodeRecorder(E, K, L, uw0)
    assert rec.starts == [-2, 1, 4]
    H = {}
    for t in range(E):
        h = torch.full((B, 4, 64), 10.0 * t + 1)
        H[t] = h
        a = torch.full((B, 2, 2), 0.01 * t) + torch.arange(B).view(B, 1, 1) * 0.001
        uw = torch.full((B, 2, 8, 8), t + 1.0)
        rec.record(t, h, a, torch.full((B,), 100.0 + t), uw)
        ready = rec.ready(t + 1)
        # window s is complete once observation row min(s + W, E) exists
        expect = [s for s in rec.starts if min(s + W, E) == t + 1]
        assert [int(w["t0"][0]) for w in ready] == expect
        for w in ready:
            s = int(w["t0"][0])
            tt = torch.arange(s, s + W + 1)
            rows = (tt >= 0) & (tt <= E)
            assert torch.equal(w["rows_ok"][0], rows)
            assert torch.equal(w["steps_ok"][0], rows[:W] & (tt[:W] < E))
            for j, tj in enumerate(tt.tolist()):
                want_obs = float(tj) if rows[j] else 0.0              # obs row t holds value t
                assert torch.all(w["obs"][:, j] == want_obs)
                if j < W:
                    ok = 0 <= tj < E
                    assert torch.all(w["rew"][:, j] == (100.0 + tj if ok else 0.0))
                    if ok:
                        torch.testing.assert_close(w["act"][1, j], torch.full((2, 2), 0.01 * tj + 0.001))
            torch.testing.assert_close(w["h0"], H[s] if s >= 0 else torch.zeros(B, 4, 64))
            prev0 = torch.full((2, 2), 0.01 * (s - 1)) if s >= 1 else torch.zeros(2, 2)
            torch.testing.assert_close(w["prev0"][0], prev0)


def test_dead_flow_is_masked():
    rec, _ = fake_episode(E=7, B=2, K=1, L=3)
    assert rec.starts == [-1, 2, 5]
    rec.dead_at[1] = 2                     # flow 1 blew up during actuation 2
    w = rec.window(-1)                     # rows t = -1..3, losses on t = 0..2
    assert w["rows_ok"][1].tolist() == [False, True, True, True, False]
    assert w["steps_ok"][1].tolist() == [False, True, True, False]
    assert torch.all(w["obs"][1, [0, 4]] == 0) and torch.all(w["act"][1, [0, 3]] == 0)
    assert w["rows_ok"][0, 1:].all() and w["steps_ok"][0, 1:].all()
    assert len(rec.window(2)["t0"]) == 1   # nothing valid left for flow 1 there: dropped


def test_buffer_ring_and_sampling():
    _, batch = fake_episode(E=7, B=3)
    n = len(batch["t0"])
    buf = pm.SequenceBuffer(capacity=n + 2)
    buf.push(batch)
    buf.push({k: v[:3] for k, v in batch.items()})          # wraps: 2 at the end, 1 at the front
    assert buf.size == n + 2 and buf.ptr == 1
    for k in batch:   # slots 1..n-1 from the first push; n, n+1, 0 from the second
        assert torch.equal(buf.data[k][1:n], batch[k][1:n])
        assert torch.equal(buf.data[k][[n, n + 1, 0]], batch[k][:3])
    torch.manual_seed(0)
    s = buf.sample(16)
    for i in range(16):      # every sampled window is one that was stored, all of its parts together
        j = [m for m in range(buf.size) if torch.equal(buf.data["obs"][m], s["obs"][i])]
        assert j and all(torch.equal(buf.data[k][j[0]], s[k][i]) for k in s)
    state = buf.state_dict()
    buf2 = pm.SequenceBuffer(capacity=n + 2)
    buf2.load_state_dict(state, "cpu")
    assert all(torch.equal(buf.data[k], buf2.data[k]) for k in batch) and buf2.ptr == 1


def test_unroll_reproduces_the_deployed_controller():
    """Burn-in from the stored hidden state, the resets every K and the previous-action channel:
    the learner's unroll gives exactly the actions the controller took."""
    torch.manual_seed(3)
    net = P.PolicyNet().double()
    P.set_flat(net, P.get_flat(net) + 0.1 * torch.randn(48_833, dtype=torch.float64))
    E, B, K, L, grid = 11, 2, 2, 3, (16, 12)
    ctrl = P.GRUController(net, B, grid, reset_every=4)
    g = torch.Generator().manual_seed(1)
    uw = 0.1 * torch.randn(B, 2, *grid, generator=g, dtype=torch.float64)
    rec = pm.EpisodeRecorder(E, K, L, uw)
    wins = []
    for t in range(E):
        h = ctrl.hidden
        _, a = ctrl.act(uw[:, 0], uw[:, 1])
        uw = 0.1 * torch.randn(B, 2, *grid, generator=g, dtype=torch.float64)
        rec.record(t, h, a, torch.zeros(B), uw)
        wins += rec.ready(t + 1)
    assert len(wins) == 4
    for w in wins:
        for batched in (False, True):
            out = pm.unroll(pm.actor_views(net), w, K + L, reset_every=4, batched=batched)
            ok = w["steps_ok"]
            torch.testing.assert_close(out[ok], w["act"][ok], rtol=0, atol=1e-12)


@pytest.mark.parametrize("grad_from", [0, 2, 5])
def test_batched_unroll_equals_the_stepwise_unroll_with_its_gradients(grad_from):
    """--learner-unroll batched encodes all rows at once and steps only the GRU row by row: the same actions
    and the same parameter gradients as the step-wise unroll, to fp64 round-off (the loss weighs
    the burn-in rows too, so a gradient leaking through them would show)."""
    torch.manual_seed(2)
    _, batch = fake_episode()
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in batch.items()}
    net = P.PolicyNet().double()
    P.set_flat(net, P.get_flat(net) + 0.1 * torch.randn(48_833, dtype=torch.float64))
    rows = batch["obs"].shape[1]
    wt = torch.randn(batch["prev0"].shape[0], rows, *batch["prev0"].shape[1:], dtype=torch.float64)
    grads = []
    for batched in (True, False):
        net.zero_grad(set_to_none=True)
        a = pm.unroll(pm.actor_views(net), batch, rows, 4, grad_from=grad_from, batched=batched)
        (a * wt).sum().backward()
        grads.append((a.detach(), [p.grad.clone() for p in net.parameters()]))
    (a0, g0), (a1, g1) = grads
    torch.testing.assert_close(a0, a1, rtol=0, atol=1e-13)
    for p, q in zip(g0, g1):
        torch.testing.assert_close(p, q, rtol=1e-10, atol=1e-13)


# --- the updates -----------------------------------------------------------------------------------
@pytest.mark.parametrize("twin", [False, True])
def test_critic_update_decreases_its_loss(twin):
    torch.manual_seed(0)
    _, batch = fake_episode()
    learner = pm.Learner(small_args(twin_q=twin, critic_lr=1e-3), (16, 16), "cpu", torch.float32)
    before = learner.critic_loss(batch)[0].item()
    for _ in range(40):
        learner.critic_step(batch)
    after = learner.critic_loss(batch)[0].item()
    assert after < 0.5 * before, (before, after)


def test_actor_update_decreases_its_loss():
    torch.manual_seed(0)
    _, batch = fake_episode()
    learner = pm.Learner(small_args(actor_lr=1e-3), (16, 16), "cpu", torch.float32)
    before, info = learner.actor_loss(batch)
    assert set(info) >= {"temporal", "spatial", "mean", "energy", "q_pi"}
    for _ in range(20):
        learner.actor_step(batch)
    after = learner.actor_loss(batch)[0].item()
    assert after < before.item() - 1e-3, (before.item(), after)
    assert all(p.grad is None for p in learner.critic.parameters())   # the critic was held fixed


def assert_same_networks(a, b):
    """Two learners hold the same four networks, to float32 round-off."""
    for net in ("actor", "critic", "actor_targ", "critic_targ"):
        for (n, p), (_, q) in zip(getattr(a, net).named_parameters(), getattr(b, net).named_parameters()):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-6, msg=f"{net}.{n}")


@pytest.mark.parametrize("option", [dict(learner_unroll="batched"), dict(critic_channels_last=True)])
def test_learner_layout_options_update_the_same_parameters(option):
    """--learner-unroll batched and --critic-channels-last reach the updates: two full updates move
    all four networks as the defaults do, to float32 round-off."""
    _, batch = fake_episode()
    learners = []
    for kw in ({}, option):
        torch.manual_seed(0)
        learner = pm.Learner(small_args(**kw), (16, 16), "cpu", torch.float32)
        for _ in range(2):
            learner.update(batch)
        learners.append(learner)
    assert_same_networks(*learners)


def test_penalties_match_their_definitions():
    """With a critic that returns 0, the actor loss is exactly the weighted Eq. (fitness) penalties."""
    torch.manual_seed(0)
    _, batch = fake_episode(K=1, L=3)
    args = small_args(burn_in=1, seq_len=3)
    learner = pm.Learner(args, (16, 16), "cpu", torch.float32)
    raw = pm.unroll(learner.actor_fns, batch, 4, args.reset_every).detach()
    a = raw - raw.mean((-2, -1), keepdim=True)          # the zero-mean decisions (the reference's terms)
    m = batch["steps_ok"][:, 1:].float()
    at = a[:, 1:]
    spatial = ((((at - at.roll(1, -1)) ** 2 + (at - at.roll(1, -2)) ** 2).mean((-2, -1))) * m).sum() / m.sum()
    _, info = learner.actor_loss(batch)
    assert float(info["spatial"]) == pytest.approx(float(spatial), rel=1e-5)
    assert float(info["energy"]) == pytest.approx(float(((at ** 2).mean((-2, -1)) * m).sum() / m.sum()), rel=1e-5)
    mean = ((raw[:, 1:].mean((-2, -1)) ** 2 * m).sum() / m.sum())
    assert float(info["mean"]) == pytest.approx(float(mean), rel=1e-5) and float(mean) > 0
    mt = (batch["steps_ok"][:, 1:4] & batch["rows_ok"][:, 0:3]).float()
    temporal = (((a[:, 1:] - a[:, :3]) ** 2).mean((-2, -1)) * mt).sum() / mt.sum()
    assert float(info["temporal"]) == pytest.approx(float(temporal), rel=1e-5)


# --- the script: resume, errors --------------------------------------------------------------------
def run(tmp_path, *extra, cold=False):
    """The script in a warm child (tests/warm_runs.py); cold=True: in a new interpreter, as for the
    uninterrupted runs that the chunked ones are held against (the two sides then share nothing of an
    interpreter's start)."""
    return warm_runs.run([sys.executable, SCRIPT, "--runs-dir", str(tmp_path), *TINY, *extra], cwd=tmp_path,
                         timeout=300, cold=cold)


def log_entries(path):
    drop = {"wall_s", "env_s", "update_s", "env_steps_per_s", "actuations_per_s", "ms_per_update"}
    with open(path) as f:
        return [{k: v for k, v in json.loads(line).items() if k not in drop} for line in f]


def resume(tmp_path, name, *extra):
    return warm_runs.run([sys.executable, SCRIPT, "--runs-dir", str(tmp_path), "--run-name", name, "--resume",
                          "--device", "cpu", *extra], cwd=tmp_path, timeout=300)


COMMON = ("--save-every", "1", "--eval-every", "2", "--noise-decay-actuations", "24", "--random-actuations", "2")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The uninterrupted 3-episode run with COMMON, started in the background (a new interpreter: the
    chunked runs held against it are warm children) when a test first asks for it; calling the
    fixture's value waits for it and gives (its runs folder, its CompletedProcess).
    Nothing before the end of an episode depends on --episodes (the noise decays over a fixed
    --noise-decay-actuations), so its first two episodes are also the 2-episode run's."""
    d = tmp_path_factory.mktemp("uninterrupted")
    cmd = [sys.executable, SCRIPT, "--runs-dir", str(d), *TINY, "--run-name", "a", "--episodes", "3", *COMMON]
    with open(d / "stdout", "w") as out, open(d / "stderr", "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, cwd=d)
    done = []

    def result():
        if not done:
            proc.wait(timeout=300)
            done.append(subprocess.CompletedProcess(cmd, proc.returncode, (d / "stdout").read_text(),
                                                    (d / "stderr").read_text()))
        return d, done[0]

    yield result
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_resume_equals_uninterrupted(tmp_path, uninterrupted):
    """Chunks cut by --time-budget (a budget too small for anything: one episode per invocation)
    continue the replay buffer from buffer.pt and give the uninterrupted run's log and policy."""
    b = run(tmp_path, "--run-name", "b", "--episodes", "3", "--time-budget", "0.001", *COMMON)
    assert b.returncode == 0 and "stopped by --time-budget" in b.stdout, b.stdout[-2000:] + b.stderr[-2000:]
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["complete"] is False
    for _ in range(2):
        r = resume(tmp_path, "b", "--time-budget", "0.001")
        assert r.returncode == 0 and "its replay buffer from" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert "done: eval DR" in r.stdout
    base, a = uninterrupted()
    assert a.returncode == 0, a.stderr[-2000:]
    la, lb = log_entries(base / "a" / "log.jsonl"), log_entries(tmp_path / "b" / "log.jsonl")
    assert [e["kind"] for e in la] == ["train", "train", "eval", "train", "eval"]
    assert la[0]["random_actuations"] == 2 and la[1]["random_actuations"] == 0
    assert la[-2]["updates"] > 0 and "critic_loss" in la[-2]
    assert la == lb
    pa, _ = P.load_policy(base / "a" / "policy.pt")
    pb, meta = P.load_policy(tmp_path / "b" / "policy.pt")
    assert all(torch.equal(x, y) for x, y in zip(pa.state_dict().values(), pb.state_dict().values()))
    assert meta["episodes"] == 3 and meta["grid"] == [16, 16] and "git_commit" in meta and meta["final"]
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["episodes"] == 3 and summary["env_actuations"] == 3 * 2 * 4 and summary["complete"]
    assert (tmp_path / "b" / "training_curve.png").stat().st_size > 0


def test_overlapped_updates_lag_the_actor_and_resume_exactly(tmp_path, uninterrupted):
    """--overlap-updates streams (on the CPU its lag algorithm on one stream): the gradient steps of
    off, each actuation's run at the next one while the environments act with the actor as it was
    before them, so the trajectory differs; cut into invocations it equals the uninterrupted run.
    (off: the first two episodes of the uninterrupted 3-episode run, the 2-episode run's.)"""
    lag = ("--episodes", "2", "--overlap-updates", "streams", *COMMON)
    chunked = lambda: (run(tmp_path, "--run-name", "b", "--time-budget", "0.001", *lag),   # noqa: E731
                       resume(tmp_path, "b", "--overlap-updates", "streams"))
    a, (b, r) = side_by_side(lambda: run(tmp_path, "--run-name", "a", *lag, cold=True), chunked)
    base, off = uninterrupted()
    for p in (a, b, r, off):
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    la, lb, lo = (log_entries(d / n / "log.jsonl") for d, n in ((tmp_path, "a"), (tmp_path, "b"), (base, "a")))
    assert [e["kind"] for e in la] == ["train", "train", "eval"] and len(lo) > len(la)
    assert la == lb and la[0]["overlap_updates"] == "streams" and lo[0]["overlap_updates"] == "off"
    train = [(x, y) for x, y in zip(la, lo) if x["kind"] == "train"]
    assert [x["updates"] for x, _ in train] == [y["updates"] for _, y in train] and train[-1][0]["updates"] > 0
    assert train[-1][0]["critic_loss"] != train[-1][1]["critic_loss"]   # not the same algorithm
    pa, _ = P.load_policy(tmp_path / "a" / "policy.pt")
    pb, _ = P.load_policy(tmp_path / "b" / "policy.pt")
    assert all(torch.equal(x, y) for x, y in zip(pa.state_dict().values(), pb.state_dict().values()))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="a check of the CUDA streams: run it on a GPU")
def test_streams_equal_lag_on_cuda(tmp_path):
    """On a GPU: the side stream changes when the steps run, not what they compute. The lag algorithm
    on one stream and on two (compiled solver and learner, as in production) give the same log to
    round-off: a missing wait between the streams would show as a difference here. The learner options
    are the production run's; the second run reads the compile cache the first one wrote."""
    cuda = [a if a != "cpu" else "cuda" for a in TINY] + ["--episodes", "2", "--episode-actuations", "8", *COMMON,
                                                          "--learner-unroll", "batched", "--critic-channels-last",
                                                          "--compile-cache", str(tmp_path / "compile_cache.bin")]
    logs = {}
    for mode in ("lag", "streams"):
        p = subprocess.run([sys.executable, SCRIPT, "--runs-dir", str(tmp_path), *cuda, "--run-name", mode,
                            "--overlap-updates", mode], capture_output=True, text=True, cwd=tmp_path, timeout=600)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        logs[mode] = log_entries(tmp_path / mode / "log.jsonl")
    assert len(logs["lag"]) == len(logs["streams"]) and logs["lag"][-2]["updates"] > 0
    for x, y in zip(logs["lag"], logs["streams"]):
        for k, v in x.items():
            if isinstance(v, float):
                assert y[k] == pytest.approx(v, rel=1e-4, abs=1e-6), (k, x, y)
            elif k != "overlap_updates":
                assert y[k] == v, (k, x, y)


def test_flush_schedule_makes_a_fresh_machine_resume_exact(tmp_path):
    """--buffer-flush-every 2: a run resumed at episode 2 without buffer.pt (a fresh machine) equals
    the uninterrupted run with the same flushes; resumed off the schedule, the refill is logged."""
    flush = ("--buffer-flush-every", "2", "--episodes", "4", *COMMON)

    def on_schedule():     # resumed at episode 2 (a flush boundary) on a fresh machine
        b = run(tmp_path, "--run-name", "b", "--time-budget", "0.001", *flush)
        assert b.returncode == 0, b.stderr[-2000:]
        r = resume(tmp_path, "b", "--time-budget", "0.001")    # episode 2, buffer kept
        assert r.returncode == 0, r.stderr[-2000:]
        os.remove(tmp_path / "b" / "buffer.pt")                  # a fresh machine
        return resume(tmp_path, "b")

    def off_schedule():    # resumed at episode 1 on a fresh machine
        c = run(tmp_path, "--run-name", "c", "--time-budget", "0.001", *flush)
        assert c.returncode == 0, c.stderr[-2000:]
        os.remove(tmp_path / "c" / "buffer.pt")
        return resume(tmp_path, "c", "--time-budget", "0.001")

    a, rb, rc = side_by_side(lambda: run(tmp_path, "--run-name", "a", *flush, cold=True), on_schedule, off_schedule)
    assert a.returncode == 0, a.stderr[-2000:]
    la = log_entries(tmp_path / "a" / "log.jsonl")
    assert [e["kind"] for e in la] == ["train", "train", "eval", "flush", "train", "train", "eval"]  # the final eval stands for the 4th
    after = next(e for e in la if e["kind"] == "train" and e["episode"] == 3)
    assert after["buffer"] < la[1]["buffer"] + 2   # emptied, then one episode's windows
    assert rb.returncode == 0 and "at a flush boundary" in rb.stdout, rb.stdout[-2000:] + rb.stderr[-2000:]
    assert log_entries(tmp_path / "b" / "log.jsonl") == la
    assert rc.returncode == 0 and "refilled from here" in rc.stdout, rc.stdout[-2000:] + rc.stderr[-2000:]
    lc = log_entries(tmp_path / "c" / "log.jsonl")
    assert lc[1] == dict(kind="flush", episode=1, reason="resumed without buffer", env_actuations=8)
    assert lc[2]["buffer"] < la[1]["buffer"]


def test_compact_bank_round_trip(tmp_path):
    """save_bank packs u, v, w to int16 (solver.pack_compact); load_bank projects them back to a
    divergence-free field."""
    import solver as S
    cfg = S.Config.preset("demo", nx=16, ny=16, nz=24, det_index=6)
    flow = S.Channel(cfg, batch=2, device="cpu", dtype=torch.float64)
    flow.init_laminar(noise=0.3, vortices=0.3, seed=3)
    flow.advance(20)
    path = str(tmp_path / "bank.h5")
    pm.save_bank(path, {k: getattr(flow, k) for k in "uvw"}, cfg)
    bank = pm.load_bank(path, cfg, torch.device("cpu"), torch.float64)
    for k in "uvw":
        assert bank[k].shape == flow.u.shape
        assert (bank[k] - getattr(flow, k)).abs().max() < 2e-3 * flow.u.abs().max()
    chk = S.Channel(cfg, batch=2, device="cpu", dtype=torch.float64)
    chk.load_state(bank)
    div = S.divergence(chk.u, chk.v, chk.w, chk.ww, chk.c).abs().max()
    assert div < 1e-10, div
    with pytest.raises(pm.ConfigError, match="grid is"):
        pm.load_bank(path, S.Config.preset("demo"), torch.device("cpu"), torch.float64)
    # the other stages read a bank as a field (solver.py/evaluate.py --init, make_paper_field.py): with its
    # grid, also when the file carries only its config (the grid is then the config's)
    f = S.load_field(path)
    assert f["u"].dtype == np.float64 and f["p"].shape == f["u"].shape and not f["p"].any()
    assert np.array_equal(f["grid"]["zf"], S.Grid(cfg).zf) and np.array_equal(f["grid"]["dzf"], S.Grid(cfg).dzf)
    import h5py
    with h5py.File(path, "a") as h:
        del h["grid"]
    g = S.load_field(path)["grid"]
    assert np.array_equal(g["zf"], S.Grid(cfg).zf) and np.array_equal(g["zc"], S.Grid(cfg).zc)


@pytest.mark.parametrize("argv, message", [
    (["--actor-lr", "-1"], "--actor-lr must be positive"),
    (["--solver", "nx=18"], "not a multiple of the 4-cell patch"),
    (["--bank", "missing.h5"], "bank file not found"),
    (["--resume", "--run-name", "nothere"], "no checkpoint to resume"),
    (["--preset", "paper"], "pre-training runs on"),
    (["--critic-channels", "6,8"], "multiples of 4"),
    (["--preset", "demo", "--det-index", "48"], "--det-index 48 does not fit nz = 48"),
    (["--preset", "demo", "--det-index", "5", "--solver", "nx=16,ny=16,nz=24,det_index=6"], "disagree"),
    (["--preset", "demo", "--solver", "nx=16,ny=16,nz=8"], "--det-index 10 (the demo preset's) does not fit nz = 8"),
    (["--episodes", "0"], "only for an --imitate-opposition run"),
    (["--imitate-opposition", "8", "--reset-every", "0"], "needs --reset-every > 0"),
])
def test_bad_arguments_fail_with_one_line(tmp_path, capsys, argv, message):
    code = pm.main(["--runs-dir", str(tmp_path), "--device", "cpu", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and message in err[0], err


def test_bad_argument_exit_status_from_the_command_line(tmp_path):
    r = warm_runs.run([sys.executable, SCRIPT, "--runs-dir", str(tmp_path), "--gamma", "1.5"], cwd=tmp_path,
                      timeout=120)
    assert r.returncode == 2 and r.stderr.strip().startswith("error:") and len(r.stderr.strip().splitlines()) == 1


def test_pickled_checkpoint_is_refused(tmp_path):
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": pm.FORMAT, "evil": argparse.Namespace(x=1)}, path)
    with pytest.raises(P.CheckpointError, match="pass --allow-pickle if you trust it"):
        pm.load_checkpoint(str(path))
    assert pm.load_checkpoint(str(path), allow_pickle=True)["format"] == pm.FORMAT


def test_resume_of_a_copied_run_folder_writes_there(tmp_path):
    """A checkpoint brought to a fresh machine under another run name continues in that folder."""
    import shutil
    a = run(tmp_path, "--run-name", "orig", "--episodes", "2", "--time-budget", "0.001", *COMMON)
    assert a.returncode == 0, a.stderr[-2000:]
    (tmp_path / "copy").mkdir()
    shutil.copy(tmp_path / "orig" / "checkpoint.pt", tmp_path / "copy" / "checkpoint.pt")
    before = (tmp_path / "orig" / "log.jsonl").read_text()
    r = resume(tmp_path, "copy")
    assert r.returncode == 0 and "refilled from here" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    assert (tmp_path / "orig" / "log.jsonl").read_text() == before
    assert json.loads((tmp_path / "copy" / "summary.json").read_text())["episodes"] == 2


def test_the_shipped_bank_is_kept_unless_the_solver_overrides_change_the_flow():
    a = pm.Args(preset="mfu", run_name="r", runs_dir="runs")
    assert pm.bank_path(a, pm.solver_config(a)) == pm.MFU_BANK
    a.solver = "compile=true,cn_solve=dense"         # numerics only: the same flows
    assert pm.bank_path(a, pm.solver_config(a)) == pm.MFU_BANK
    a.solver = "compile=true,nz=48"                  # another grid: a bank of its own
    assert pm.bank_path(a, pm.solver_config(a)) == os.path.join("runs", "r", "bank.h5")
    a.solver, a.bank = "re_b=3000", "mine.h5"        # --bank always wins
    assert pm.bank_path(a, pm.solver_config(a)) == "mine.h5"


def test_opposition_decisions_are_the_patch_mean_of_minus_w_over_s():
    """The expert of the imitation warm start: a = clip(-<w' - mean w'>_patch / s, -1, 1)."""
    cfg = P.PolicyConfig()
    w = 0.02 * torch.randn(2, 16, 16, dtype=torch.float64) + 0.3   # a plane mean, removed first
    w[0, :4, :4] = 0.3 - 1.0                                         # one patch saturated
    a = pm.opposition_decisions(w, cfg)
    wz = w - w.mean((-2, -1), keepdim=True)
    ref = -wz.reshape(2, 4, 4, 4, 4).mean((2, 4)) / cfg.amplitude
    assert a.shape == (2, 4, 4) and torch.allclose(a, ref.clamp(-1, 1))
    assert a[0, 0, 0] == 1.0 and a.abs().max() <= 1


def test_imitation_fits_the_actor_to_opposition_control(tmp_path):
    """--imitate-opposition with --episodes 0: two DAgger rounds logged, the regression loss
    falling in each, the actor saved as the run's policy, labelled as the imitation; a resume
    with more episodes goes on into the multi-agent training without imitating again."""
    extra = ("--run-name", "im", "--episodes", "0", "--imitate-opposition", "16", "--imitate-steps", "25",
             "--reset-every", "2", "--episode-actuations", "4")
    r = run(tmp_path, *extra)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    log = log_entries(tmp_path / "im" / "log.jsonl")
    im = [e for e in log if e["kind"] == "imitation"]
    assert [e["round"] for e in im] == [1, 2] and [e["rolled_in_by"] for e in im] == ["opposition", "actor"]
    # one segment of 4 windows x 2 actuations x 2 envs per round (the minimum)
    assert all(e["imitation_actuations"] == 16 for e in im)
    assert all(e["loss_last"] < e["loss_first"] for e in im), im
    assert [e["kind"] for e in log] == ["imitation", "imitation", "eval"]
    _, meta = P.load_policy(tmp_path / "im" / "policy.pt")
    assert meta["stage"] == "opposition-imitation" and meta["imitation_actuations"] == 32 and meta["episodes"] == 0
    r = resume(tmp_path, "im", "--episodes", "1")
    assert r.returncode == 0 and "imitation round" not in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    _, meta = P.load_policy(tmp_path / "im" / "policy.pt")
    assert meta["stage"] == "marl-pretrain, warm-started by opposition imitation" and meta["episodes"] == 1


def test_compiled_learner_updates_the_same_parameters():
    """--learner-compile (the CUDA default) runs the actors and critics through torch.compile views:
    the same update to round-off, written into the eager modules' parameters. The aot_eager backend
    runs the graphs (guards, autograd through them, the shared parameters) without inductor's kernel
    build, which would take 5x longer; learner_bench's eager and +compile rows start from the same
    seed and batch, so their critic losses compare inductor's CUDA kernels."""
    BACKEND = "aot_eager"
    _, batch = fake_episode()
    learners = []
    for compiled in (False, True):
        torch.manual_seed(0)
        learner = pm.Learner(small_args(), (16, 16), "cpu", torch.float32)
        start = [p.detach().clone() for p in learner.actor.parameters()]
        if compiled:   # the CUDA gate forced open: the compiled views over the same modules
            learner.compile_views(lambda f, **kw: torch.compile(f, backend=BACKEND, **kw))
        for _ in range(2):
            learner.update(batch)
        learners.append(learner)
    assert_same_networks(*learners)
    assert any((p != q).any() for p, q in zip(learners[1].actor.parameters(), start))   # it moved them
