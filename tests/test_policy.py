"""Tests for policy.py: architecture, observation gather, action pipeline, ES population path,
controllers and checkpoints. CPU, a few seconds."""
import datetime
import os
import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import policy

D = 48_833


def perturbed_net(seed=0, dtype=torch.float64, scale=0.1):
    """A network away from its near-zero-output initialisation, so outputs are informative."""
    torch.manual_seed(seed)
    net = policy.PolicyNet().to(dtype)
    policy.set_flat(net, policy.get_flat(net) + scale * torch.randn(D, dtype=dtype))
    return net


def fields(B, ny, nx, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    u, w = 0.1 * torch.randn(2, B, ny, nx, generator=g, dtype=dtype)
    return u - u.mean((-2, -1), keepdim=True), w - w.mean((-2, -1), keepdim=True)


# --- architecture ------------------------------------------------------------------------------
def test_parameter_count_and_breakdown():
    net = policy.PolicyNet()
    assert sum(p.numel() for p in net.parameters()) == D
    assert policy.param_breakdown(net) == {
        "conv.0": 448, "conv.1": 32, "conv.4": 4640, "conv.5": 64,
        "feature_proj": 18496, "gru": 24960, "gru_norm": 128, "fc": 65}


def test_initialisation():
    net = policy.PolicyNet()
    for name, p in net.named_parameters():
        if "bias" in name:
            assert torch.all(p == 0), name
    bound = 0.01 * (6 / (64 + 1)) ** 0.5  # Xavier-uniform bound of fc with gain 0.01
    assert net.fc.weight.abs().max() <= bound and net.fc.weight.abs().max() > 0.5 * bound
    assert torch.all(net.gru_norm.weight == 1)


def test_forward_matches_torch_layers():
    """The grouped arithmetic equals the same network built from torch's own layers."""
    net = perturbed_net()
    obs = torch.randn(7, 3, 12, 12, dtype=torch.float64)
    h = 0.3 * torch.randn(7, 64, dtype=torch.float64)
    x = obs
    for conv, norm in ((net.conv["0"], net.conv["1"]), (net.conv["4"], net.conv["5"])):
        x = F.max_pool2d(F.relu(norm(conv(x))), 2)
    h_ref = net.gru(net.feature_proj(x.flatten(1)), h)
    a_ref = torch.tanh(net.fc(net.gru_norm(h_ref))).squeeze(-1)
    a, h_new = net(obs, h)
    torch.testing.assert_close(a, a_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(h_new, h_ref, rtol=0, atol=1e-12)


# --- observation -------------------------------------------------------------------------------
def test_observation_matches_naive_loop():
    B, py, px = 3, 8, 12
    u, w = fields(B, 4 * py, 4 * px)
    prev = torch.rand(B, py, px, dtype=torch.float64) * 2 - 1
    obs = policy.make_observation(u, w, prev).reshape(B, py, px, 3, 12, 12)
    chans = [u.numpy() / 0.064, w.numpy() / 0.064,
             np.kron(prev.numpy(), np.ones((1, 4, 4)))]
    for b, i, j in itertools.product(range(B), range(py), range(px)):
        rows = [(4 * i - 4 + r) % (4 * py) for r in range(12)]
        cols = [(4 * j - 4 + c) % (4 * px) for c in range(12)]
        for c in range(3):
            np.testing.assert_array_equal(obs[b, i, j, c].numpy(), chans[c][b][np.ix_(rows, cols)])


# --- action pipeline ---------------------------------------------------------------------------
def direct_periodic_smoothing(field, sigma):
    """Direct periodic convolution with the Gaussian summed over all images, unit sum."""
    ny, nx = field.shape
    out = np.zeros_like(field)
    m = np.arange(-4, 5)

    def g(d, n):
        return np.exp(-0.5 * ((d + n * m) / sigma) ** 2).sum()

    total = sum(g(d, ny) for d in range(ny)) * sum(g(d, nx) for d in range(nx))
    for i, j in itertools.product(range(ny), range(nx)):
        for k, l in itertools.product(range(ny), range(nx)):
            out[i, j] += field[k, l] * g(i - k, ny) * g(j - l, nx)
    return out / total


def test_smoothing_matches_direct_periodic_convolution():
    a = torch.rand(2, 3, 5, dtype=torch.float64) * 2 - 1
    ww = policy.actions_to_wall(a)
    for b in range(2):
        field = np.kron(a[b].numpy(), np.ones((4, 4)))
        ref = direct_periodic_smoothing(field, 1.5)
        np.testing.assert_allclose(ww[b].numpy(), 0.0512 * (ref - ref.mean()), rtol=0, atol=1e-14)
    assert ww.mean((-2, -1)).abs().max() < 1e-12


def test_smoothing_is_periodic_and_mean_free():
    a = torch.zeros(1, 4, 6, dtype=torch.float64)
    a[0, 0, 0] = 1.0  # impulse at the corner: its smoothed bump must wrap to all four corners
    ww = policy.actions_to_wall(a)[0]
    assert ww[-1, -1] > 0 and ww[0, -1] > 0 and ww[-1, 0] > 0
    # the bump is centred at cell (1.5, 1.5): cell -1 (wrapped) and cell 4 are equally far
    torch.testing.assert_close(ww[-1, -1], ww[4, 4], rtol=0, atol=1e-15)
    rolled = policy.actions_to_wall(torch.roll(a, (1, 2), (-2, -1)))[0]
    torch.testing.assert_close(rolled, torch.roll(ww, (4, 8), (-2, -1)), rtol=0, atol=1e-15)
    big = torch.randn(3, 16, 16, dtype=torch.float64) * 100
    assert policy.actions_to_wall(big).mean((-2, -1)).abs().max() < 1e-12


def test_actions_to_wall_is_differentiable():
    a = (torch.rand(1, 3, 3, dtype=torch.float64) * 2 - 1).requires_grad_()
    assert torch.autograd.gradcheck(policy.actions_to_wall, (a,))


# --- controllers -------------------------------------------------------------------------------
def test_translation_equivariance():
    net = perturbed_net()
    B, ny, nx = 2, 20, 24
    ctrl, ctrl_rolled = (policy.GRUController(net, B, (ny, nx), reset_every=0) for _ in range(2))
    shift = (1, 2)  # patches in (y, x)
    for t in range(3):
        u, w = fields(B, ny, nx, seed=t)
        ww, a = ctrl.act(u, w)
        cells = (4 * shift[0], 4 * shift[1])
        ww_r, a_r = ctrl_rolled.act(torch.roll(u, cells, (-2, -1)), torch.roll(w, cells, (-2, -1)))
        assert a.std() > 0.05  # the test is not comparing near-constant outputs
        torch.testing.assert_close(a_r, torch.roll(a, shift, (-2, -1)), rtol=0, atol=1e-12)
        torch.testing.assert_close(ww_r, torch.roll(ww, cells, (-2, -1)), rtol=0, atol=1e-12)


def test_a_tiled_field_gets_the_tiled_actions():
    """The controller on a box 4 x 4 times larger (the mfu -> paper-domain transfer) sees a periodic
    tiling of the small box's inputs as the small box itself: every patch, its hidden state and the
    wall field repeat, over several actuations, in the population path too."""
    net = perturbed_net()
    ny, nx = 16, 20
    small, big = policy.GRUController(net, 1, (ny, nx)), policy.GRUController(net, 1, (4 * ny, 4 * nx))
    pop = policy.GRUController(torch.stack([policy.get_flat(net)] * 2), 2, (4 * ny, 4 * nx))
    for t in range(4):
        u, w = fields(1, ny, nx, seed=t)
        ww, a = small.act(u, w)
        ww_b, a_b = big.act(u.repeat(1, 4, 4), w.repeat(1, 4, 4))
        ww_p, a_p = pop.act(u.repeat(2, 4, 4), w.repeat(2, 4, 4))
        assert a.std() > 0.05
        torch.testing.assert_close(a_b, a.repeat(1, 4, 4), rtol=0, atol=1e-12)
        torch.testing.assert_close(ww_b, ww.repeat(1, 4, 4), rtol=0, atol=1e-12)
        torch.testing.assert_close(a_p, a.repeat(2, 4, 4), rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_population_matches_candidates_one_by_one(dtype, atol):
    B, ny, nx = 3, 16, 20
    params = torch.stack([policy.get_flat(perturbed_net(seed=s, dtype=dtype)) for s in range(B)])
    pop = policy.GRUController(params, B, (ny, nx), reset_every=2)
    alone = [policy.GRUController(params[b], 1, (ny, nx), reset_every=2) for b in range(B)]
    for t in range(4):
        u, w = fields(B, ny, nx, seed=t, dtype=dtype)
        noise = 0.3 * torch.randn(B, ny // 4, nx // 4, dtype=dtype) if t == 1 else None
        ww, a = pop.act(u, w, noise=noise)
        for b, ctrl in enumerate(alone):
            ww_b, a_b = ctrl.act(u[b:b + 1], w[b:b + 1], None if noise is None else noise[b:b + 1])
            torch.testing.assert_close(a[b:b + 1], a_b, rtol=0, atol=atol)
            torch.testing.assert_close(ww[b:b + 1], ww_b, rtol=0, atol=atol)
    assert (a[0] - a[1]).abs().max() > 0.05  # candidates really differ


def test_population_with_one_shared_vector_equals_plain_batching():
    net = perturbed_net()
    B, ny, nx = 4, 12, 16
    pop = policy.GRUController(policy.get_flat(net).expand(B, D), B, (ny, nx))
    plain = policy.GRUController(net, B, (ny, nx))
    for t in range(3):
        u, w = fields(B, ny, nx, seed=t)
        (ww_p, a_p), (ww, a) = pop.act(u, w), plain.act(u, w)
        torch.testing.assert_close(a_p, a, rtol=0, atol=1e-12)
        torch.testing.assert_close(ww_p, ww, rtol=0, atol=1e-12)


def test_wall_velocity_zero_mean_and_action_bounded_for_any_parameters():
    net = perturbed_net(scale=0.5)
    ctrl = policy.GRUController(net, 2, (16, 16))
    u, w = fields(2, 16, 16)
    ww, a = ctrl.act(3 * u, 3 * w)
    assert ww.mean((-2, -1)).abs().max() < 1e-12 and a.abs().max() <= 1 and ww.std() > 0
    assert ww.dtype == torch.float64 and a.shape == (2, 4, 4) and not a.requires_grad


def test_float64_fields_with_float32_network():
    ctrl = policy.GRUController(perturbed_net(dtype=torch.float32), 2, (16, 16))
    ww, a = ctrl.act(*fields(2, 16, 16))
    assert ww.dtype == torch.float64 and a.dtype == torch.float32
    assert ww.mean((-2, -1)).abs().max() < 1e-12


def test_flat_vector_round_trip():
    net = policy.PolicyNet().double()
    vec = torch.randn(D, dtype=torch.float64)
    policy.set_flat(net, vec)
    assert torch.equal(policy.get_flat(net), vec)
    assert torch.equal(net.conv["0"].weight.reshape(-1), vec[:432])  # first in the documented order
    assert torch.equal(net.fc.bias, vec[-1:])
    names = [n for n, _ in net.named_parameters()]
    assert names[:2] == ["conv.0.weight", "conv.0.bias"] and names[-2:] == ["fc.weight", "fc.bias"]
    with pytest.raises(ValueError):
        policy.set_flat(net, vec[:-1])


def test_opposition_and_zero_controller():
    u, w = fields(2, 8, 12)
    w = w + 0.5  # a non-zero plane mean must not leak into the wall
    ww, a = policy.Opposition().act(u, w)
    assert a is None
    torch.testing.assert_close(ww, -(w - 0.5), rtol=0, atol=1e-14)
    assert ww.mean((-2, -1)).abs().max() < 1e-14
    ww2, _ = policy.Opposition(alpha=0.5).act(u, w)
    torch.testing.assert_close(ww2, 0.5 * ww, rtol=0, atol=1e-15)
    ww0, a0 = policy.ZeroController().act(u, w)
    assert a0 is None and torch.equal(ww0, torch.zeros_like(w))


def test_noise_is_clipped_and_fed_back():
    ctrl = policy.GRUController(perturbed_net(), 2, (12, 16))
    noise = torch.full((2, 3, 4), 5.0, dtype=torch.float64)
    noise[1] = -5.0
    ww, a = ctrl.act(*fields(2, 12, 16), noise=noise)
    assert torch.all(a[0] == 1) and torch.all(a[1] == -1)
    assert torch.equal(ctrl.prev_action, a)
    assert ww.abs().max() < 1e-12  # a uniform action field is removed by the mean projection


def test_hidden_reset_every_k():
    net, K, ny, nx = perturbed_net(), 3, 12, 12
    inputs = [fields(2, ny, nx, seed=t) for t in range(K + 1)]

    def run(reset_every):
        ctrl = policy.GRUController(net, 2, (ny, nx), reset_every=reset_every)
        out = [ctrl.act(u, w)[1] for u, w in inputs]
        return out, ctrl

    out, ctrl = run(K)
    assert ctrl.step == K + 1 and ctrl.hidden.abs().max() > 0
    # at actuation K the hidden state starts from zero; only the previous action survives
    fresh = policy.GRUController(net, 2, (ny, nx), reset_every=K)
    fresh.load_state_dict({"hidden": torch.zeros_like(ctrl.hidden), "prev_action": out[K - 1], "step": 0})
    torch.testing.assert_close(fresh.act(*inputs[K])[1], out[K], rtol=0, atol=1e-12)
    never, _ = run(0)
    for t in range(K):
        torch.testing.assert_close(never[t], out[t], rtol=0, atol=0)
    assert (never[K] - out[K]).abs().max() > 1e-6
    ctrl.reset()
    assert ctrl.step == 0 and not ctrl.hidden.any() and not ctrl.prev_action.any()


def test_runtime_state_resume_is_exact():
    net, ny, nx = perturbed_net(), 12, 16
    inputs = [fields(2, ny, nx, seed=t) for t in range(6)]
    full = policy.GRUController(net, 2, (ny, nx), reset_every=4)
    ref = [full.act(u, w)[0] for u, w in inputs]
    first = policy.GRUController(net, 2, (ny, nx), reset_every=4)
    for u, w in inputs[:3]:
        first.act(u, w)
    resumed = policy.GRUController(net, 2, (ny, nx), reset_every=4)
    resumed.load_state_dict(first.state_dict())
    for t in range(3, 6):
        assert torch.equal(resumed.act(*inputs[t])[0], ref[t])


def test_marl_path_has_gradients():
    net = perturbed_net()
    u, w = fields(2, 12, 12)
    obs = policy.make_observation(u, w, torch.zeros(2, 3, 3, dtype=torch.float64))
    a, h = net(obs, 0.1 * torch.randn(obs.shape[0], 64, dtype=torch.float64))  # h = 0 kills dW_hh
    loss = policy.actions_to_wall(a.reshape(2, 3, 3)).pow(2).sum() + h.pow(2).sum()
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


# --- checkpoints -------------------------------------------------------------------------------
def test_checkpoint_round_trip(tmp_path):
    net = perturbed_net(dtype=torch.float32)
    path = tmp_path / "policy.pt"
    policy.save_policy(path, net, {"stage": "marl", "grid": [64, 64]})
    assert not (tmp_path / "policy.pt.tmp").exists()
    loaded, meta = policy.load_policy(path)
    assert torch.equal(policy.get_flat(loaded), policy.get_flat(net))
    assert loaded.cfg == net.cfg
    assert meta["stage"] == "marl" and meta["grid"] == [64, 64] and "saved_at" in meta


def test_reference_layout_loads(tmp_path):
    net = perturbed_net(dtype=torch.float32)
    rename = {f"gru.{k}": f"gru.{k}_l0" for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")}
    actor = {rename.get(k, k): v.clone() for k, v in net.state_dict().items()}
    assert "conv.4.weight" in actor and "gru.weight_hh_l0" in actor
    for layout in (actor, {"actor_state_dict": actor, "critic": {"x": torch.zeros(1)}}, {"actor": actor}):
        torch.save(layout, tmp_path / "ref.pt")
        loaded, meta = policy.load_policy(tmp_path / "ref.pt")
        assert torch.equal(policy.get_flat(loaded), policy.get_flat(net))
        assert meta["source"] == "reference checkpoint"


def test_checkpoint_errors(tmp_path):
    net = policy.PolicyNet()
    with pytest.raises(policy.CheckpointError, match="not found"):
        policy.load_policy(tmp_path / "missing.pt")

    good = tmp_path / "good.pt"
    policy.save_policy(good, net, {})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:1000])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    for bad in (truncated, garbage):
        with pytest.raises(policy.CheckpointError, match="corrupt"):
            policy.load_policy(bad)

    ckpt = torch.load(good, weights_only=True)
    ckpt["state_dict"]["conv.4.weight"] = torch.zeros(8, 16, 3, 3)
    torch.save(ckpt, tmp_path / "shape.pt")
    with pytest.raises(policy.CheckpointError, match=r"conv\.4\.weight \(8, 16, 3, 3\)"):
        policy.load_policy(tmp_path / "shape.pt")

    del ckpt["state_dict"]["fc.bias"]
    torch.save(ckpt, tmp_path / "keys.pt")
    with pytest.raises(policy.CheckpointError, match="missing keys"):
        policy.load_policy(tmp_path / "keys.pt")

    ckpt = torch.load(good, weights_only=True)
    ckpt["meta"]["when"] = datetime.datetime(2026, 1, 1)  # a pickled object: needs the explicit flag
    torch.save(ckpt, tmp_path / "pickled.pt")
    with pytest.raises(policy.CheckpointError, match="allow_pickle=True"):
        policy.load_policy(tmp_path / "pickled.pt")
    _, meta = policy.load_policy(tmp_path / "pickled.pt", allow_pickle=True)
    assert meta["when"].year == 2026

    with pytest.raises(TypeError):  # save_policy refuses meta that weights_only loading would refuse
        policy.save_policy(tmp_path / "bad_meta.pt", net, {"when": datetime.datetime(2026, 1, 1)})
    assert not (tmp_path / "bad_meta.pt").exists() and not (tmp_path / "bad_meta.pt.tmp").exists()
    assert issubclass(policy.CheckpointError, ValueError)


def test_checkpoint_written_with_the_old_smoothing_name_loads(tmp_path):
    """Files written before PolicyConfig.smoothing_width had that name store it as 'sigma'."""
    net = policy.PolicyNet()
    path = tmp_path / "old.pt"
    policy.save_policy(path, net, {})
    ck = torch.load(path, weights_only=True)
    ck["config"]["sigma"] = ck["config"].pop("smoothing_width")
    torch.save(ck, path)
    loaded, _ = policy.load_policy(path)
    assert loaded.cfg == net.cfg


def test_penalties_and_metrics_are_the_formulas_of_both_stages():
    """One definition of the four action penalties, their weighted sum, DR and net saving, to the bit."""
    g = torch.Generator().manual_seed(5)
    a, prev = (torch.rand(3, 4, 4, generator=g, dtype=torch.float64) * 2 - 1 for _ in range(2))
    t = policy.penalty_terms(a, prev)
    assert list(t) == list(policy.PENALTIES)
    assert torch.equal(t["temporal"], ((a - prev) ** 2).mean((-2, -1)))
    assert torch.equal(t["spatial"], ((a - a.roll(1, -1)) ** 2 + (a - a.roll(1, -2)) ** 2).mean((-2, -1)))
    assert torch.equal(t["mean"], a.mean((-2, -1)) ** 2) and torch.equal(t["energy"], (a ** 2).mean((-2, -1)))
    assert "temporal" not in policy.penalty_terms(a)        # an episode's first actuation
    lam = (0.025, 0.05, 2.0, 0.1)
    assert torch.equal(policy.penalty(t, *lam), lam[0] * t["temporal"] + lam[1] * t["spatial"]
                       + lam[2] * t["mean"] + lam[3] * t["energy"])
    q = torch.tensor(0.3, dtype=torch.float64)
    assert torch.equal(policy.penalty(t, *lam, start=-q), -q + lam[0] * t["temporal"] + lam[1] * t["spatial"]
                       + lam[2] * t["mean"] + lam[3] * t["energy"])
    assert policy.drag_reduction(-0.75, -1.0) == 0.25
    # W_w = -<w_w p> is minus the work on the fluid, which E charges: W_w = -0.1 costs 0.1
    assert policy.net_saving(policy.expenditure(0.7, -0.1, 1.0), 1.0) == (1.0 - (0.7 + 0.1 / 1.0)) / 1.0


def test_zero_mean_projection_exact_and_differentiable():
    a = torch.randn(3, 4, 5, dtype=torch.float64, requires_grad=True)
    out = policy.zero_mean(a)
    assert out.mean((-2, -1)).abs().max() < 1e-15
    assert torch.autograd.gradcheck(policy.zero_mean, (a,))
    # Jacobian of one flow's map is I - 11^T / n, and flows do not mix
    J = torch.autograd.functional.jacobian(policy.zero_mean, a).reshape(60, 60)
    n = 20
    blk = torch.eye(n, dtype=torch.float64) - 1.0 / n
    torch.testing.assert_close(J, torch.block_diag(blk, blk, blk), rtol=0, atol=1e-15)


def test_ship_policy_adds_the_evaluation_of_that_file_and_refuses_another(tmp_path):
    """benchmarks/ship_policy.py: the shipped file is the same network, its training metadata kept and
    the evaluate.py numbers added; a summary whose learnt case ran the same weights from another file is
    this policy's, and one whose case ran other weights is refused (exit 2)."""
    import json
    import sys
    import solver as S
    import warm_runs
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    torch.manual_seed(0)
    net = policy.PolicyNet()
    src, other = tmp_path / "policy.pt", tmp_path / "other.pt"
    policy.save_policy(src, net, {"stage": "marl-pretrain", "env_actuations": 1234, "command": "x"})
    policy.save_policy(other, policy.PolicyNet(), {})

    def summary(name, pol, case_name="gru_marl"):
        case = dict(status="ok", dr=0.25, dr_se=0.01, net_saving=0.24, t_window=100.0, n_blocks=8,
                    policy=str(pol), policy_sha256=S.file_sha256(pol),
                    policy_weights_sha256=policy.weights_sha256(policy.load_policy(pol)[0]))
        p = tmp_path / name
        p.write_text(json.dumps(dict(preset="mfu", grid=[64, 64, 100], git_commit="abc", config=dict(init="b.h5"),
                                     cases={case_name: case, "opposition": dict(status="ok", dr=0.2)})))
        return p
    out = tmp_path / "ship" / "gru_marl_mfu.pt"
    cmd = [sys.executable, os.path.join(root, "benchmarks", "ship_policy.py"), "--policy", str(src), "--out", str(out)]
    r = warm_runs.run(cmd + ["--eval", f"mfu={summary('good.json', src)}"])
    assert r.returncode == 0, r.stderr
    shipped, meta = policy.load_policy(out)
    for k, v in net.state_dict().items():
        assert torch.equal(v, shipped.state_dict()[k])
    assert meta["env_actuations"] == 1234 and meta["stage"] == "marl-pretrain"
    assert meta["shipped_dr"]["mfu"]["dr"] == 0.25 and meta["shipped_dr"]["mfu"]["opposition_dr"] == 0.2
    assert meta["shipped_from_sha256"] == S.file_sha256(src)
    assert json.load(open(out.with_suffix(".json")))["shipped_dr"]["mfu"]["dr_se"] == 0.01
    # an evaluate.py --policy NAME=PATH case is found by the file's sha256
    r = warm_runs.run(cmd + ["--eval", f"long={summary('named.json', src, 'mine')}"])
    assert r.returncode == 0, r.stderr
    assert policy.load_policy(out)[1]["shipped_dr"]["long"]["case"] == "mine"
    # a summary of the shipped copy counts as the source's when shipping again
    copy = tmp_path / "copy.pt"
    copy.write_bytes(out.read_bytes())
    r = warm_runs.run(cmd + ["--eval", f"mfu={summary('good.json', src)}", "--eval",
                             f"paper={summary('copy.json', copy, 'mine')}"])
    assert r.returncode == 0, r.stderr
    assert set(policy.load_policy(out)[1]["shipped_dr"]) == {"mfu", "paper"}
    # the same weights saved again with other metadata (a later ES generation that kept its deployed
    # candidate): another file, the same controller, so its evaluation is this policy's
    resaved = tmp_path / "resaved.pt"
    policy.save_policy(resaved, net, {"generations": 8})
    assert S.file_sha256(resaved) != S.file_sha256(src)
    assert policy.weights_sha256(policy.load_policy(resaved)[0]) == policy.weights_sha256(net)
    r = warm_runs.run(cmd + ["--eval", f"resaved={summary('resaved.json', resaved, 'es')}"])
    assert r.returncode == 0, r.stderr
    assert policy.load_policy(out)[1]["shipped_dr"]["resaved"]["case"] == "es"
    before = out.read_bytes()
    r = warm_runs.run(cmd + ["--eval", f"mfu={summary('bad.json', other)}"])
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1 and "not " in r.stderr, r.stderr
    assert out.read_bytes() == before
