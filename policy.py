"""The closed-loop wall controller: a patch-wise recurrent network and its action pipeline.

One shared network acts at every 4x4-cell patch of the wall (paper, "The closed-loop
controller"). A patch sees its 3x3 neighbourhood of patches (12x12 cells, periodic wrap) in
three channels, u'/0.064, w'/0.064 at the detection plane and its previous raw action, and
emits one scalar a in (-1, 1). The wall velocity is Eq. (policy),

    w_w = s * P[G_b * a],   smoothing width b = 1.5 cells, s = 0.8 * 0.064, P: a -> a - mean(a),

G_b the Gaussian of standard deviation b (PolicyConfig.smoothing_width; not the ES's sigma).

Layout (shared with solver.py): wall-plane fields are (B, Ny, Nx), axis -2 = y (spanwise),
axis -1 = x (streamwise); patch fields are (B, Py, Px) with Py = Ny // 4, Px = Nx // 4, and
per-patch rows are ordered (flow, py, px). The reference implementation stores images as
(span, stream) too, so its weights load without any transpose.

The network (48,833 parameters): Conv 3->16, GroupNorm(4), ReLU, MaxPool 2; Conv 16->32,
GroupNorm(4), ReLU, MaxPool 2; Linear 288->64; GRU cell 64->64; LayerNorm; Linear 64->1; tanh.
Its arithmetic is written once, in grouped form (`_grouped_forward`): G parameter sets, each
applied to its own N patches, as grouped convolutions and batched matmuls. G = 1 is the
ordinary module call `net(obs, h)`, and `encode`/`recur`/`head` (the same step in three parts,
which the MARL learner's unroll uses to encode all rows at once); G = B is the
evolution strategy's population, B candidates in one forward. Grouped ops beat
torch.vmap(functional_call) on CPU by 1.4-2x, 1 or 2 threads (vmap has no batch rule for
aten::gru_cell and loops over candidates there); the two agree to float round-off.

Flat parameter order (get_flat / set_flat / population params), i.e. net.named_parameters():
    conv.0.weight (16,3,3,3), conv.0.bias (16)          conv1
    conv.1.weight (16), conv.1.bias (16)                 GroupNorm 1
    conv.4.weight (32,16,3,3), conv.4.bias (32)          conv2
    conv.5.weight (32), conv.5.bias (32)                 GroupNorm 2
    feature_proj.weight (64,288), feature_proj.bias (64)
    gru.weight_ih (192,64), gru.weight_hh (192,64), gru.bias_ih (192), gru.bias_hh (192)
    gru_norm.weight (64), gru_norm.bias (64)             LayerNorm
    fc.weight (1,64), fc.bias (1)
GRU gates are stacked (r, z, n) as in torch.nn.GRUCell / nn.GRU.

The objectives of both learning stages are defined here too: the four action penalties of Eq.
(fitness) (penalty_terms, penalty), the drag reduction and the net power saving (drag_reduction,
expenditure, net_saving), used by pretrain_marl.py, refine_es.py and evaluate.py alike.

Launch:
    python policy.py                      # parameter count, layer by layer
    python policy.py --bench              # ms per forward / act, on CUDA if available
    python policy.py --bench --device cpu --dtype float64 --reps 3
"""
import functools
import hashlib
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.serialization import get_unsafe_globals_in_checkpoint

import solver as S

__all__ = [
    "PolicyConfig", "PolicyNet", "make_observation", "actions_to_wall", "get_flat", "set_flat",
    "param_breakdown", "GRUController", "Opposition", "ZeroController",
    "Mixed", "actuate", "save_policy", "load_policy", "read_checkpoint", "CheckpointError", "FORMAT",
    "zero_mean", "penalty_terms", "temporal_penalty", "penalty", "PENALTIES", "drag_reduction", "expenditure",
    "net_saving",
]

FORMAT = "gru-marl-policy-v1"


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and action pipeline. The defaults are the paper's (48,833 parameters)."""
    patch: int = 4
    """patch edge in grid cells; the observation window is 3x3 patches"""
    channels: tuple = (16, 32)
    """output channels of the two conv blocks"""
    norm_groups: int = 4
    """GroupNorm groups in each conv block"""
    features: int = 64
    """width of the linear projection fed to the GRU"""
    hidden: int = 64
    """GRU hidden size"""
    obs_scale: float = 0.064
    """omega_max: u' and w' are divided by it"""
    smoothing_width: float = 1.5
    """standard deviation of the Gaussian that smooths the wall field, grid cells (files written
    before it had this name call it 'sigma'; load_policy reads both)"""
    amplitude: float = 0.0512
    """s = 0.8 * omega_max, wall velocity per unit action (the solver's velocity units)"""


# ---------------------------------------------------------------------------------------------
# Observation: the 3x3-patch neighbourhood of every patch, gathered with tensor ops
# ---------------------------------------------------------------------------------------------
def make_observation(u_d, w_d, prev_a, patch=4, obs_scale=0.064):
    """Per-patch windows (B*Py*Px, 3, 3*patch, 3*patch), rows ordered (flow, py, px).

    u_d, w_d: (B, Ny, Nx) detection-plane fluctuations; prev_a: (B, Py, Px) previous raw action.
    Channel order: u'/obs_scale, w'/obs_scale, prev_a tiled over each patch's cells.
    """
    B, ny, nx = u_d.shape
    if ny % patch or nx % patch or prev_a.shape != (B, ny // patch, nx // patch):
        raise ValueError(f"grid {ny}x{nx} and action {tuple(prev_a.shape)} do not tile into "
                         f"{patch}x{patch} patches")
    a = prev_a.to(u_d.dtype).repeat_interleave(patch, -2).repeat_interleave(patch, -1)
    x = torch.stack((u_d / obs_scale, w_d / obs_scale, a), 1)      # (B, 3, Ny, Nx)
    x = F.pad(x, (patch,) * 4, mode="circular")                     # one-patch periodic halo
    win = x.unfold(2, 3 * patch, patch).unfold(3, 3 * patch, patch)  # (B, 3, Py, Px, w, w)
    return win.permute(0, 2, 3, 1, 4, 5).reshape(-1, 3, 3 * patch, 3 * patch)


# ---------------------------------------------------------------------------------------------
# Action pipeline: raw per-patch scalars -> smooth, mean-free wall velocity (Eq. policy)
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _gaussian_spectrum(n, width, device, dtype):
    """DFT of the sampled Gaussian summed over all its periodic images, normalised to unit sum.

    The image sum makes the kernel exactly periodic (no truncation); images farther than
    10 widths weigh < exp(-50) and are dropped. The kernel is even, so its DFT is real.
    """
    images = math.ceil(10 * width / n) + 1
    offset = torch.arange(n, dtype=torch.float64) + n * torch.arange(
        -images, images + 1, dtype=torch.float64)[:, None]
    k = torch.exp(-0.5 * (offset / width) ** 2).sum(0)
    return torch.fft.fft(k / k.sum()).real.to(device, dtype)


def zero_mean(a):
    """P: a -> a - mean(a) over the last two axes (a wall plane, or the patch grid). Linear, so
    exactly differentiable."""
    return a - a.mean((-2, -1), keepdim=True)


def actions_to_wall(a, patch=4, width=1.5, scale=0.0512):
    """w_w = scale * P[G_width * repeat(a)]: (B, Py, Px) -> (B, Py*patch, Px*patch), G_width the
    Gaussian of standard deviation `width` cells (the smoothing width). Differentiable.

    The smoothing is an FFT convolution with the exactly periodic Gaussian (see
    _gaussian_spectrum); the 2-D kernel is the product of the y and x kernels. The kernel has
    unit sum, so smoothing keeps the mean of a, which P then removes (to round-off).
    """
    field = a.repeat_interleave(patch, -2).repeat_interleave(patch, -1)
    ny, nx = field.shape[-2:]
    gy = _gaussian_spectrum(ny, width, field.device, field.dtype)
    gx = _gaussian_spectrum(nx, width, field.device, field.dtype)[: nx // 2 + 1]
    smooth = torch.fft.irfft2(torch.fft.rfft2(field) * (gy[:, None] * gx), s=(ny, nx))
    return scale * zero_mean(smooth)


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------
def _grouped_encode(p, obs, norm_groups):
    """The part of the step that does not see h: G parameter sets on G groups of N patches,
    obs (G, N, 3, w, w) -> the GRU's input gates (G, N, 3H). Candidate g's channels are
    contiguous, so one grouped conv / GroupNorm with G*groups groups normalises each on its own."""
    G, N = obs.shape[:2]
    x = obs.transpose(0, 1).reshape(N, -1, *obs.shape[-2:])         # (N, G*3, w, w)
    for conv, norm in (("conv.0", "conv.1"), ("conv.4", "conv.5")):
        w = p[conv + ".weight"]
        x = F.conv2d(x, w.reshape(-1, *w.shape[2:]), p[conv + ".bias"].reshape(-1),
                     padding=1, groups=G)
        x = F.group_norm(x, G * norm_groups, p[norm + ".weight"].reshape(-1),
                         p[norm + ".bias"].reshape(-1))
        x = F.max_pool2d(F.relu(x), 2)
    x = x.reshape(N, G, -1).transpose(0, 1)                          # (G, N, 288)
    x = _linear(x, p["feature_proj.weight"], p["feature_proj.bias"])
    return _linear(x, p["gru.weight_ih"], p["gru.bias_ih"])


def _grouped_gru(p, gi, h):
    """The recurrence: input gates gi (G, N, 3H), h (G, N, H) -> h_new. The torch.nn.GRUCell
    equations, gates stacked (r, z, n)."""
    ir, iz, in_ = gi.chunk(3, -1)
    hr, hz, hn = _linear(h, p["gru.weight_hh"], p["gru.bias_hh"]).chunk(3, -1)
    r, z = torch.sigmoid(ir + hr), torch.sigmoid(iz + hz)
    return (1 - z) * torch.tanh(in_ + r * hn) + z * h


def _grouped_head(p, h):
    """h (G, N, H) -> raw action in (-1, 1), (G, N)."""
    y = F.layer_norm(h, h.shape[-1:]) * p["gru_norm.weight"].unsqueeze(1) + p["gru_norm.bias"].unsqueeze(1)
    return torch.tanh(_linear(y, p["fc.weight"], p["fc.bias"])).squeeze(-1)


def _grouped_forward(p, obs, h, norm_groups):
    """One step: p[name] (G, *shape), obs (G, N, 3, w, w), h (G, N, H) -> a (G, N), h_new (G, N, H)."""
    h = _grouped_gru(p, _grouped_encode(p, obs, norm_groups), h)
    return _grouped_head(p, h), h


def _linear(x, w, b):
    """Per-candidate x @ w^T + b: x (G, N, in), w (G, out, in), b (G, out)."""
    return torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))


class PolicyNet(nn.Module):
    """f_theta: (observation, hidden) -> (raw action, new hidden), one row per patch.

    The submodules only hold the parameters, under the reference implementation's names;
    forward and population_forward both run them through _grouped_forward, so the MARL path
    (G = 1, differentiable) and the ES population path (G = B) are the same arithmetic.
    Initialisation: Xavier-uniform matrices (gain 0.01 on the output layer, so a starts near
    0), zero biases, unit norm weights.
    """

    def __init__(self, cfg=PolicyConfig()):
        super().__init__()
        self.cfg = cfg
        c1, c2 = cfg.channels
        # keys are the reference nn.Sequential's indices; ReLU (2, 6) and MaxPool (3, 7) hold no
        # parameters and are applied in _grouped_forward
        self.conv = nn.ModuleDict({
            "0": nn.Conv2d(3, c1, 3, padding=1), "1": nn.GroupNorm(cfg.norm_groups, c1),
            "4": nn.Conv2d(c1, c2, 3, padding=1), "5": nn.GroupNorm(cfg.norm_groups, c2)})
        self.feature_proj = nn.Linear(c2 * (3 * cfg.patch // 4) ** 2, cfg.features)
        self.gru = nn.GRUCell(cfg.features, cfg.hidden)
        self.gru_norm = nn.LayerNorm(cfg.hidden)
        self.fc = nn.Linear(cfg.hidden, 1)
        for name, p in self.named_parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p, gain=0.01 if name == "fc.weight" else 1.0)
            elif "bias" in name:
                nn.init.zeros_(p)

    def forward(self, obs, h):
        """obs (N, 3, w, w), h (N, H) -> a (N,), h_new (N, H)."""
        a, h = _grouped_forward(self._p(), obs.unsqueeze(0), h.unsqueeze(0), self.cfg.norm_groups)
        return a[0], h[0]

    # the step in three parts, for a learner that knows every row's observation before it
    # unrolls: encode all rows in one batch, then only the GRU recurrence runs row by row
    def encode(self, obs):
        """obs (N, 3, w, w) -> the GRU's input gates (N, 3H)."""
        return _grouped_encode(self._p(), obs.unsqueeze(0), self.cfg.norm_groups)[0]

    def recur(self, gi, h):
        """Input gates (N, 3H), h (N, H) -> h_new (N, H)."""
        return _grouped_gru(self._p(), gi.unsqueeze(0), h.unsqueeze(0))[0]

    def head(self, h):
        """h (N, H) -> raw action (N,)."""
        return _grouped_head(self._p(), h.unsqueeze(0))[0]

    def _p(self):
        return {k: v.unsqueeze(0) for k, v in self.named_parameters()}

    def population_forward(self, params, obs, h):
        """G candidates in one forward: params (G, d) flat rows, obs (G, N, 3, w, w),
        h (G, N, H) -> a (G, N), h_new (G, N, H). The module's own weights are not used."""
        return _grouped_forward(self.unflatten(params), obs, h, self.cfg.norm_groups)

    def unflatten(self, params):
        """Flat vectors (..., d) -> {name: (..., *shape)} views, in named_parameters() order."""
        shapes = {n: p.shape for n, p in self.named_parameters()}
        sizes = [s.numel() for s in shapes.values()]
        if params.shape[-1] != sum(sizes):
            raise ValueError(f"flat parameters have length {params.shape[-1]}, expected {sum(sizes)}")
        return {n: c.unflatten(-1, s) for (n, s), c in zip(shapes.items(), params.split(sizes, -1))}


def get_flat(net):
    """All parameters as one detached 1-D tensor (module docstring gives the order)."""
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()])


def set_flat(net, vec):
    """Copy a 1-D vector from get_flat's layout into the network's parameters."""
    if vec.dim() != 1:
        raise ValueError(f"set_flat takes one 1-D vector, got shape {tuple(vec.shape)}")
    with torch.no_grad():
        for p, v in zip(net.parameters(), net.unflatten(vec).values()):
            p.copy_(v)


def weights_sha256(net):
    """The controller's identity whatever file holds it: sha256 of the network's config and of every
    state-dict tensor (name, dtype, shape, bytes), so two files that differ only in their metadata
    (a policy saved again after a generation that kept it) give the same value."""
    h = hashlib.sha256(json.dumps(asdict(net.cfg), sort_keys=True, default=list).encode())
    for k, v in sorted(net.state_dict().items()):
        v = v.detach().cpu().contiguous()
        h.update(f"{k}:{v.dtype}:{tuple(v.shape)}".encode())
        h.update(v.view(torch.uint8).numpy().tobytes() if v.numel() else b"")
    return h.hexdigest()


def param_breakdown(net):
    """{layer name: parameter count}, e.g. {'conv.0': 448, ..., 'fc': 65}."""
    counts = {}
    for name, p in net.named_parameters():
        layer = name.rsplit(".", 1)[0]
        counts[layer] = counts.get(layer, 0) + p.numel()
    return counts


# ---------------------------------------------------------------------------------------------
# Controllers: same interface for the learned policy and the baselines
# ---------------------------------------------------------------------------------------------
class GRUController:
    """Runs the policy on B flows, carrying the recurrent state between actuations.

    policy: a PolicyNet (all flows share it), a flat vector (d,) (shared), or flat vectors
        (B, d), one candidate per flow (population mode, the ES; one batched forward).
    batch: B, number of flows.  grid: (Ny, Nx) wall cells, multiples of config.patch.
    reset_every: zero the GRU hidden state every K actuations (before actuations K, 2K, ...)
        as the reference implementation does with K = 16; 0 = only at reset(). The previous
        action is kept across these resets.
    config: architecture when policy is flat; ignored for a PolicyNet (uses net.cfg).
    The network runs in its parameters' device and dtype; ww comes back in u_d's dtype.
    """

    def __init__(self, policy, batch, grid, reset_every=16, config=None):
        if isinstance(policy, PolicyNet):
            self.net, self.params = policy, None
        else:
            self.net = PolicyNet(config or PolicyConfig()).to(policy.device, policy.dtype)
            if policy.dim() == 1:
                set_flat(self.net, policy)
                self.params = None
            elif policy.shape[0] == batch:
                self.params = policy
            else:
                raise ValueError(f"population params {tuple(policy.shape)} need one row per flow ({batch})")
        cfg = self.net.cfg
        if grid[0] % cfg.patch or grid[1] % cfg.patch:
            raise ValueError(f"grid {grid} is not a multiple of the {cfg.patch}-cell patch")
        self.batch, self.grid, self.reset_every = batch, tuple(grid), reset_every
        self.patches = (grid[0] // cfg.patch, grid[1] // cfg.patch)
        self.reset()

    def reset(self):
        """Episode start: zero hidden state and previous action."""
        w = next(self.net.parameters())
        B, (py, px) = self.batch, self.patches
        self.hidden = w.new_zeros(B, py * px, self.net.cfg.hidden)
        self.prev_action = w.new_zeros(B, py, px)
        self.step = 0

    def act(self, u_d, w_d, noise=None, grad=False, override=None):
        """One actuation: (u_d, w_d) (B, Ny, Nx) -> ww (B, Ny, Nx) zero-mean, a (B, Py, Px).

        noise (B, Py, Px), optional exploration: a <- clip(a + noise, -1, 1) before smoothing;
        the noisy a is returned and fed back as the next previous action.
        override (B, Py, Px), optional: taken as a instead of the network's output (the network
        still runs, so the hidden state advances as it would have).
        grad: keep the autograd graph (default off; MARL trains through net() instead).
        """
        if u_d.shape != (self.batch, *self.grid) or w_d.shape != u_d.shape:
            raise ValueError(f"u_d {tuple(u_d.shape)}, w_d {tuple(w_d.shape)}: expected "
                             f"{(self.batch, *self.grid)}")
        cfg, B = self.net.cfg, self.batch
        with torch.set_grad_enabled(grad):
            if self.reset_every and self.step % self.reset_every == 0:
                self.hidden = torch.zeros_like(self.hidden)
            dtype = self.prev_action.dtype
            obs = make_observation(u_d.to(dtype), w_d.to(dtype), self.prev_action, cfg.patch, cfg.obs_scale)
            if self.params is None:
                a, h = self.net(obs, self.hidden.reshape(-1, cfg.hidden))
            else:
                a, h = self.net.population_forward(self.params, obs.unflatten(0, (B, -1)), self.hidden)
            a = a.reshape(B, *self.patches)
            if override is not None:
                a = override.to(a)
            if noise is not None:
                a = (a + noise).clamp(-1.0, 1.0)
            self.hidden, self.prev_action = h.reshape(self.hidden.shape), a
            self.step += 1
            ww = actions_to_wall(a.to(u_d.dtype), cfg.patch, cfg.smoothing_width, cfg.amplitude)
        return ww, a

    def state_dict(self):
        """Runtime state (not the weights), enough to resume a run exactly."""
        return {"hidden": self.hidden.clone(), "prev_action": self.prev_action.clone(), "step": self.step}

    def load_state_dict(self, state):
        for key in ("hidden", "prev_action"):
            if state[key].shape != getattr(self, key).shape:
                raise ValueError(f"{key} has shape {tuple(state[key].shape)}, "
                                 f"expected {tuple(getattr(self, key).shape)}")
            setattr(self, key, state[key].to(getattr(self, key)))
        self.step = int(state["step"])


class _Stateless:
    """Baselines carry no state; these keep the GRUController interface."""

    def reset(self):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


class Opposition(_Stateless):
    """Opposition control (Choi et al. 1994): ww = -alpha * (w_d - mean(w_d)), per flow."""

    def __init__(self, alpha=1.0):
        self.alpha = alpha

    def act(self, u_d, w_d, noise=None):
        if noise is not None:
            raise ValueError("opposition control is deterministic; it takes no noise")
        return -self.alpha * zero_mean(w_d), None


class ZeroController(_Stateless):
    """The uncontrolled reference: ww = 0."""

    def act(self, u_d, w_d, noise=None):
        if noise is not None:
            raise ValueError("the zero controller is deterministic; it takes no noise")
        return torch.zeros_like(w_d), None


class Mixed:
    """Different controllers side by side in one batch of flows: `parts` is a list of
    (controller, n_flows) in batch order (e.g. the four cases of the evaluation).
    Returns ww for the whole batch and a (B, Py, Px) raw decisions, NaN where a member's
    controller has none (the baselines)."""

    def __init__(self, parts):
        self.parts = parts

    def reset(self):
        for c, _ in self.parts:
            c.reset()

    def act(self, u_d, w_d, noise=None):
        ww, acts, i = [], [], 0
        for c, n in self.parts:
            sl = slice(i, i + n)
            w, a = c.act(u_d[sl], w_d[sl]) if noise is None else c.act(u_d[sl], w_d[sl], noise=noise[sl])
            ww.append(w)
            acts.append(a)
            i += n
        a_all = None
        if any(a is not None for a in acts):
            ref = next(a for a in acts if a is not None)
            a_all = torch.cat([a.to(ref) if a is not None else
                               ref.new_full((n, *ref.shape[1:]), float("nan"))
                               for a, (_, n) in zip(acts, self.parts)])
        return torch.cat(ww), a_all

    def state_dict(self):
        return {str(k): c.state_dict() for k, (c, _) in enumerate(self.parts)}

    def load_state_dict(self, state):
        for k, (c, _) in enumerate(self.parts):
            c.load_state_dict(state[str(k)])


def actuate(flow, ctrl, steps, noise=None, check=True):
    """One actuation interval of the closed loop: sense (u', w') at the flow's detection
    plane, act, hold the wall field for `steps` solver steps. Works with any solver object
    exposing detection_plane / set_wall_velocity / advance / pop_log (solver.Channel).
    Returns (ww, a, log): the wall field, the raw decisions (or None) and the per-step
    scalars of those steps (dict of (steps, B) float64 tensors)."""
    u_d, w_d = flow.detection_plane()
    ww, a = ctrl.act(u_d, w_d) if noise is None else ctrl.act(u_d, w_d, noise=noise)
    flow.set_wall_velocity(ww, check=check)
    flow.advance(steps)
    return ww, a, flow.pop_log()


# ---------------------------------------------------------------------------------------------
# Objectives: the action penalties of Eq. (fitness), drag reduction and net power saving
# ---------------------------------------------------------------------------------------------
PENALTIES = ("temporal", "spatial", "mean", "energy")


def temporal_penalty(a, prev):
    """<(Delta_t a)^2>: the mean square change of the raw decisions a (..., Py, Px) from the
    previous actuation's prev (same shape), per action field (...)."""
    return ((a - prev) ** 2).mean((-2, -1))


def penalty_terms(a, prev=None):
    """The penalty terms of Eq. (fitness) of raw decisions a (..., Py, Px), each per action field
    (...): temporal <(Delta_t a)^2> (only when the previous actuation's prev is given), spatial
    <(Delta_x a)^2 + (Delta_y a)^2> with periodic neighbours on the patch grid, mean <abar^2>
    (the square of the field's mean) and energy <a^2>."""
    out = {} if prev is None else dict(temporal=temporal_penalty(a, prev))
    out.update(spatial=((a - a.roll(1, -1)) ** 2 + (a - a.roll(1, -2)) ** 2).mean((-2, -1)),
               mean=a.mean((-2, -1)) ** 2, energy=(a ** 2).mean((-2, -1)))
    return out


def penalty(terms, lambda_t, lambda_s, lambda_0, lambda_e, start=None):
    """lambda_t temporal + lambda_s spatial + lambda_0 mean + lambda_e energy of penalty_terms'
    dict (or of their window averages), added in that order onto `start` when given (the actor's
    -Q of pretrain_marl.py): one sum, so both stages weigh the terms alike."""
    total = start
    for w, k in zip((lambda_t, lambda_s, lambda_0, lambda_e), PENALTIES):
        x = w * terms[k]
        total = x if total is None else total + x
    return total


def drag_reduction(dpdx, dpdx0):
    """DR = 1 - <dp/dx> / <dp/dx>_0, against the uncontrolled mean pressure gradient (the flow
    rate is held, so the drag is the pressure gradient)."""
    return 1.0 - dpdx / dpdx0


def expenditure(pumping_power, wall_power, H=1.0):
    """E = P_p + (the work the actuation does on the fluid) / H, of a half channel of height H: the
    pumping power P_p = -<dp/dx U_b>, and wall_power the solver's W_w = -<w_w p_wall>, the formula of
    the paper's Eq. powers. The paper names W_w 'the work the actuation does on the fluid' and
    charges it (its tab:unreg: net saving under DR where W_w > 0); by the solver's discrete
    kinetic-energy budget (tests/test_solver.py) that work is +<w_w p_wall> = -W_w. So E charges
    -W_w: the actuation pays for the power it puts into the flow and is not paid for it."""
    return pumping_power - wall_power / H


def net_saving(E, E0):
    """(E_0 - E) / E_0: the share of the uncontrolled expenditure E_0 that control saves, its wall
    power charged (Appendix A)."""
    return (E0 - E) / E0


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------
class CheckpointError(ValueError):
    """A policy file that is missing, unreadable, or does not fit the network."""


# nn.GRU (reference) -> nn.GRUCell (ours): same tensors, the layer suffix dropped
_REFERENCE_RENAME = {f"gru.{k}_l0": f"gru.{k}" for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")}
_REFERENCE_NESTING = ("actor_state_dict", "actor", "state_dict")


def _renamed_config(config):
    """A checkpoint's config with the names of earlier files updated (sigma -> smoothing_width)."""
    config = dict(config)
    if "sigma" in config and "smoothing_width" not in config:
        config["smoothing_width"] = config.pop("sigma")
    return config


def save_policy(path, net, meta):
    """Write {format, state_dict, config, meta} atomically (solver.atomic_write, with fsync).

    meta: free-form, plain Python values only (str, int, float, bool, None, list, tuple,
    dict, tensors) so that the file loads with weights_only=True; 'saved_at' (UTC) and
    'torch' (version) are added unless given.
    """
    path = os.fspath(path)
    meta = {"saved_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "torch": str(torch.__version__), **meta}
    ckpt = {"format": FORMAT, "config": asdict(net.cfg), "meta": meta,
            "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()}}

    def write(tmp):
        torch.save(ckpt, tmp)
        unsafe = get_unsafe_globals_in_checkpoint(tmp)
        if unsafe:
            raise TypeError(f"meta holds objects that weights_only loading refuses ({', '.join(unsafe)}); "
                            "convert them to str/int/float/list/dict")
    S.atomic_write(path, write, fsync=True)


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _first_line(e) -> str:
    """The first non-empty line of an exception's message, without terminal escape codes."""
    lines = [s.strip() for s in _ANSI.sub("", str(e)).splitlines() if s.strip()]
    return lines[0] if lines else type(e).__name__


def read_checkpoint(path, what="checkpoint", allow_pickle=False, pickle_hint="if you trust its source, load it "
                    "with allow_pickle=True"):
    """torch.load a file weights-only (map_location cpu), with one-line CheckpointErrors.

    A missing file, a corrupt one and one that holds pickled Python objects are told apart.
    The last is read only with allow_pickle (arbitrary code can run: trusted files only);
    pickle_hint ends its message and names the way to allow it (a command line passes its
    own flag; None: no way offered). torch's own advice is not repeated."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        error = e
    try:  # the weights-only reader refuses both corrupt files and pickled objects: tell which
        unsafe = get_unsafe_globals_in_checkpoint(path)
    except Exception:
        unsafe = []
    if not unsafe:
        raise CheckpointError(f"cannot read {what} {path}: corrupt or not a torch file "
                              f"({type(error).__name__})") from None
    if not allow_pickle:
        raise CheckpointError(f"{path} contains pickled Python objects ({', '.join(unsafe)})"
                              + (f"; {pickle_hint}" if pickle_hint else "; only weights-only files are read"))
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise CheckpointError(f"cannot read {what} {path}: {type(e).__name__}: {_first_line(e)}") from None


def _reference_actor(ckpt):
    """The reference actor state dict: the checkpoint itself or nested under a known key."""
    for d in [ckpt] + [ckpt.get(k) for k in _REFERENCE_NESTING]:
        if isinstance(d, dict) and "gru.weight_ih_l0" in d:
            return d
    return None


def load_policy(path, allow_pickle=False, pickle_hint="if you trust its source, load it with allow_pickle=True"):
    """Load a policy -> (PolicyNet on CPU, meta dict).

    Reads this module's format (gru-marl-policy-v1) and the reference implementation's
    actor state dict (conv.0/1/4/5, feature_proj, gru.*_l0 of a one-layer nn.GRU, gru_norm,
    fc; bare or under 'actor_state_dict' / 'actor' / 'state_dict'). Its images are
    (span, stream) like ours, so weights are taken as they are. Reference keys that the
    network does not use are skipped and listed in meta['ignored_keys'].
    allow_pickle: permit arbitrary pickled objects (unsafe for untrusted files); pickle_hint:
    how the refusal says to permit them (read_checkpoint).
    Raises CheckpointError (a ValueError) with a one-line message when the file is missing,
    unreadable, of unknown layout, or its keys or shapes do not fit the network.
    """
    ckpt = read_checkpoint(path, "policy checkpoint", allow_pickle, pickle_hint)
    path = os.fspath(path)
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict, found {type(ckpt).__name__}")
    if "format" in ckpt:
        if ckpt["format"] != FORMAT:
            raise CheckpointError(f"{path}: unsupported format {ckpt['format']!r}, expected {FORMAT!r}")
        try:
            cfg = PolicyConfig(**_renamed_config(ckpt["config"]))
            state, meta = ckpt["state_dict"], ckpt["meta"]
        except (KeyError, TypeError) as e:
            raise CheckpointError(f"{path}: malformed {FORMAT} checkpoint ({type(e).__name__}: {e})") from e
    elif (actor := _reference_actor(ckpt)) is not None:
        cfg = PolicyConfig()
        state = {_REFERENCE_RENAME.get(k, k): v for k, v in actor.items()}
        meta = {"source": "reference checkpoint", "path": path}
    else:
        raise CheckpointError(f"{path}: neither a {FORMAT} checkpoint nor a reference actor state dict "
                              f"(top-level keys: {sorted(map(str, ckpt))[:8]})")
    net = PolicyNet(cfg)
    expected = net.state_dict()
    if "format" not in ckpt:  # reference: skip what the deterministic actor does not use
        meta["ignored_keys"] = sorted(set(state) - set(expected))
        state = {k: v for k, v in state.items() if k in expected}
    missing, unexpected = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: missing keys {missing}, unexpected keys {unexpected}")
    wrong = [f"{k} {tuple(v.shape) if torch.is_tensor(v) else type(v).__name__} (expected "
             f"{tuple(expected[k].shape)})" for k, v in state.items()
             if not torch.is_tensor(v) or v.shape != expected[k].shape]
    if wrong:
        raise CheckpointError(f"{path}: wrong shapes: {'; '.join(wrong)}")
    net.load_state_dict(state)
    return net, meta


# ---------------------------------------------------------------------------------------------
# CLI: parameter breakdown and a throughput benchmark
# ---------------------------------------------------------------------------------------------
def _time_ms(fn, reps, device):
    """Mean ms per call after one warm-up call (cuDNN autotuning, allocator)."""
    fn()
    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        torch.cuda.synchronize()
        start.record()
        for _ in range(reps):
            fn()
        end.record()
        torch.cuda.synchronize()
        return start.elapsed_time(end) / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) * 1e3 / reps


@dataclass
class BenchArgs:
    bench: bool = S.option(False, "time the population forward and act() for 24 candidates x 64x64 patches (ES) "
                           "and 128 envs x 16x16 patches (MARL)")
    device: str = S.option("auto", "torch device for --bench: cuda, cuda:N, cpu or auto (cuda when available)",
                           type=S.device_name)
    dtype: str = S.option("float32", "dtype of the network and the fields in --bench",
                          choices=("float32", "float64"))
    reps: int = S.option(3, "timed calls per case, after one warm-up", type=S.number(int, lo=1))


def main(argv=None):
    args, _ = S.parse_config(BenchArgs, argv, __doc__, description="policy.py: print the policy network's "
                             "parameters per layer; with --bench, time it.")
    net = PolicyNet()
    for layer, n in param_breakdown(net).items():
        print(f"{layer:14s}{n:8,d}")
    print(f"{'total':14s}{sum(p.numel() for p in net.parameters()):8,d}")
    if not args.bench:
        return 0

    device = S.pick_device(args.device)
    dtype = getattr(torch, args.dtype)
    net = net.to(device, dtype)
    print(f"device {device}, {dtype}, torch {torch.__version__}")
    flat = get_flat(net)
    for B, ny, nx in ((24, 256, 256), (128, 64, 64)):
        params = flat + 0.02 * torch.randn(B, flat.numel(), device=device, dtype=dtype)  # an ES population
        u, w = 0.1 * torch.randn(2, B, ny, nx, device=device, dtype=dtype)
        population = GRUController(params, batch=B, grid=(ny, nx))
        shared = GRUController(net, batch=B, grid=(ny, nx))
        obs = make_observation(u, w, population.prev_action).unflatten(0, (B, -1))
        with torch.no_grad():
            fwd = _time_ms(lambda: net.population_forward(params, obs, population.hidden), args.reps, device)
        act = _time_ms(lambda: population.act(u, w), args.reps, device)
        act_shared = _time_ms(lambda: shared.act(u, w), args.reps, device)
        print(f"{B:4d} flows x {ny // 4}x{nx // 4} patches: population forward {fwd:8.1f} ms, "
              f"population act {act:8.1f} ms, shared-parameter act {act_shared:8.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(S.report_errors(main))
