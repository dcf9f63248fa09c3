"""pretrain_marl.py: multi-agent pre-training of the GRU wall controller on the minimal flow unit.

Stage one of the paper's two-stage procedure ("Refinement by an evolution strategy", first
paragraph): policy.py's shared per-patch GRU network is trained by centralised training with
decentralised execution, MADDPG-style (Lowe et al. 2017), as in the companion work's reference
implementation (CaNS_GRU-MARL, drl/models_gru.py). refine_es.py then refines it on the big domain.

The algorithm as implemented:
  actors   one PolicyNet at every 4x4-cell patch (16x16 on mfu), run by policy.GRUController
           exactly as at evaluation (GRU hidden zeroed every --reset-every actuations).
  critic   Q(s, a) per flow, the reward being global. Input (M, 4, Ny, Nx) at CELL resolution:
           u'/0.064, w'/0.064 at the detection plane, the previous action and P(a) = a - mean(a),
           both tiled over their patch's cells (the reference's layout; pooling the velocities to
           patches would discard the sub-patch structure the actor sees). Three conv blocks with
           periodic padding (GroupNorm, ReLU, 2x2 max-pool), LayerNorm, MLP 256-128, one output.
           --critic-pool mean averages over the wall instead of flattening: exact shift invariance.
           --twin-q: TD3 clipped double Q (two critics, min in the target). Off by default, as in
           the reference. Target networks follow by Polyak averaging (--tau).
  buffer   windows of W = K + L actuations of all flows (K = --burn-in, L = --seq-len), started
           every L actuations at -K, L-K, ... so every actuation is trained on once per episode,
           with the GRU hidden state stored at the window start (R2D2, Kapturowski et al. 2019).
           Rows before the episode start or after its end are masked. Both actor and target actor
           are unrolled from the stored state; the first K rows only refresh it (no loss, no
           gradient), the L rows after carry the losses with backpropagation through time.
           With the defaults (--reset-every 16 = L) windows align with the resets, so loss rows
           start from a zeroed state anyway and the burn-in only feeds the first temporal pair;
           the stored state matters for other --reset-every (0 = pure R2D2, no resets).
  critic loss  masked MSE to y_t = r_t + gamma Q'(s_t+1, P(pi'(s_t+1))). Episodes end by time
           limit, not by a terminal state, so the last step bootstraps too (Pardo et al. 2018; the
           reference instead marks it done).
  actor loss   -Q(s, P(pi(s))) + lambda_t <(Delta_t a')^2> + lambda_s <(Delta_x a')^2 + (Delta_y a')^2>
           + lambda_0 <abar^2> + lambda_e <a'^2>, the penalties of Eq. (fitness) as the reference's
           actor loss takes them: on the zero-mean decisions a' = a - abar, the mean term on the
           raw a; temporal over consecutive actions of the unrolled sequence, spatial with periodic
           neighbours on the patch grid.
  reward   r = c (1 - <dp/dx>_interval / dpdx_0) per actuation interval (the interval mean, as the
           reference's solver accumulates it; --reward-at end reads the last step's); --reward
           net_saving charges the work the wall does on the fluid too (-W_w, policy.expenditure):
           r = c (1 - (P_p - W_w / H) / P_p0). dpdx_0 is measured at start-up from an uncontrolled
           run of every environment (--baseline-actuations) unless --dpdx0 is given.
  exploration  uniform random raw actions in [-1, 1] for the first --random-actuations env-
           actuations, then Gaussian noise on the raw actions, its std decaying exponentially from
           --noise-start to --noise-end over --noise-decay-actuations, clipped to [-1, 1]; the noisy
           action is fed back. Updates: --updates-per-env-actuation per actuation of each env, so
           B envs make B times as many per batch actuation (the reference's 2 every 20 actuations
           of its one env = 0.1), once the buffer holds --learning-starts env-actuations.
  chunks   --time-budget stops at an episode boundary with the checkpoint (a few MB, no buffer)
           written; the buffer goes to runs/NAME/buffer.pt. A resume that finds it continues
           exactly; one on a fresh machine refills the buffer, which the log records as a flush;
           --buffer-flush-every N makes that part of the schedule (chunks at multiples of N then
           equal the uninterrupted run).
  episodes all flows start together from a bank of turbulent fields: --bank, else the shipped
           compact bank of the preset (data/demo_field.h5, data/mfu_bank.h5: 7 independent mfu
           flows, u, v, w packed to int16, projected on load), else a spin-up of the run's own B flows from
           the laminar trip, whose first --bank-members are kept as runs/NAME/bank.h5. Members are
           drawn cyclically in random order, each rolled by a random whole number of cells in x and
           y (an exact symmetry of the periodic channel; rolls that are not multiples of the 4-cell
           patch also change what each patch sees). The bank's sha256 is kept in the checkpoint: a
           resume from another bank is refused.

Launch:
    python pretrain_marl.py                                       # no GPU: the tiny demo, ~15 s
    python pretrain_marl.py --preset mfu --run-name mfu_marl      # H100, from data/mfu_bank.h5
    python pretrain_marl.py --run-name mfu_marl --resume          # after an interruption
    python pretrain_marl.py --preset mfu --run-name mfu_marl --time-budget 470   # one chunk; then
    python pretrain_marl.py --run-name mfu_marl --resume --time-budget 470       # ... the next ones
    python pretrain_marl.py --run-name mfu_marl --resume --episodes 24           # extend
    python pretrain_marl.py --preset mfu --run-name mfu_k15 --det-index 15        # another detection plane
    python pretrain_marl.py --help                                              # every flag
    BUDGET=470 bash benchmarks/device_pretrain.sh                 # a chunk on a short GPU lease
Outputs in runs/NAME/: log.jsonl, training_curve.png, checkpoint.pt, buffer.pt, summary.json,
policy.pt (the actor when the invocation ended, policy.load_policy format; meta 'final' says
whether training was complete), policy_best.pt (best noise-free evaluation episode).
"""
import contextlib
import copy
import dataclasses
import json
import math
import os
import random
import sys
import time
import typing
from dataclasses import asdict, dataclass
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import policy as P
import solver as S

FORMAT = "pretrain-marl-v2"
T_START = time.perf_counter()
DEMO_BANK = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "demo_field.h5")


arg = S.option   # a field of Args and its command-line option: the help is written once, here


@dataclass
class Args:
    # --- run -------------------------------------------------------------------------------------
    run_name: str = arg("", "run folder runs/NAME ('' = {preset}__marl__{seed}__{unix time})")
    runs_dir: str = arg("runs", "parent folder of the run folders")
    preset: str = arg("", "grid: demo (32x32x48, CPU-sized) or mfu (64x64x100, the paper's minimal "
                          "flow unit); '' = mfu with CUDA, demo without")
    solver: str = arg("", "solver.Config overrides 'key=value,...', e.g. 'nx=16,ny=16,nz=24,det_index=6'")
    det_index: int = arg(-1, "detection plane, CaNS 1-based index k (u at zc[k-1], w at zf[k]); -1 = the preset's "
                             "(or --solver's det_index)", type=S.number(int, lo=1, keep=-1))
    device: str = arg("auto", "cuda, cuda:N, cpu or auto (cuda when available)", type=S.device_name)
    dtype: str = arg("float32", "flow fields and networks: float32 or float64")
    threads: int = arg(1, S.THREADS_HELP)
    seed: int = arg(1, "seed of the networks, exploration noise, replay sampling and bank draws")
    resume: bool = arg(False, "continue runs/NAME/checkpoint.pt; its settings are kept except --episodes, "
                              "--time-budget, --device, --threads, --learner-compile, --compile-cache, "
                              "--overlap-updates")
    allow_pickle: bool = arg(False, "accept a checkpoint holding pickled Python objects (trusted files only)")
    time_budget: float = arg(0.0, "seconds this invocation may train (0 = no limit): it stops at the last episode "
                                  "boundary that fits, writes its checkpoint and exits 0; --resume goes on")
    save_every: typing.Optional[int] = arg(None, "episodes between checkpoints [demo 1, mfu 1]")
    save_buffer: bool = arg(True, "keep the replay buffer in runs/NAME/buffer.pt when an invocation ends (GBs on "
                                  "mfu, never committed): a resume that finds it continues exactly; one that "
                                  "does not refills the buffer (a flush, logged)")
    buffer_flush_every: int = arg(0, "empty the replay buffer every N episodes (0 = never); updates pause until it "
                                     "holds --learning-starts again. A run resumed at a flush boundary without "
                                     "buffer.pt equals an uninterrupted one")
    eval_every: typing.Optional[int] = arg(None, "episodes between noise-free evaluation episodes, 0 = only at "
                                                 "the end [demo 0, mfu 6]")
    # --- environments ----------------------------------------------------------------------------
    bank: str = arg("", "HDF5 of turbulent fields (solver.py's, or save_bank's compact int16) that episodes start "
                        "from; '' = data/demo_field.h5 (demo), data/mfu_bank.h5 (mfu) if present and --solver leaves the "
                        "grid and physics alone, else a spin-up from the laminar trip kept as runs/NAME/bank.h5")
    spinup_time: typing.Optional[float] = arg(None, "time units of the fallback spin-up [demo 20 (still "
                                                    "transitional), mfu 300]")
    bank_members: typing.Optional[int] = arg(None, "members kept in the fallback bank [demo 1, mfu 8]")
    envs: typing.Optional[int] = arg(None, "flows advanced together in the solver's batch [demo 2, mfu 32]")
    episodes: typing.Optional[int] = arg(None, "training episodes [demo 2, mfu 18: 18 x 32 x 350 = 201,600 env-"
                                               "actuations, the reference's ~194k of its deployed checkpoint]")
    episode_actuations: typing.Optional[int] = arg(None, "actuations per episode [demo 6, mfu 350 = 149 time "
                                                         "units; the reference ran 1,800 on one flow: every "
                                                         "episode restarts all flows from the bank, and longer "
                                                         "ones keep the share of just-reset flows small]")
    steps_per_actuation: typing.Optional[int] = arg(None, "solver steps per actuation [demo 10, mfu 50 "
                                                          "(the paper's dt+ ~ 5)]")
    reward: str = arg("drag", "drag: c(1 - dpdx/dpdx0); net_saving: c(1 - E/P_p0), E = P_p - W_w/H charging the "
                              "work the wall does on the fluid (policy.expenditure)")
    reward_at: str = arg("mean", "mean: dp/dx (and W_w) averaged over the interval, as the reference's solver "
                                 "accumulates them for its reward (its main.f90 adds dpdl/n_act_interval every "
                                 "step); end: those of the interval's last step")
    reward_scale: float = arg(10.0, "c, the reward scale (reference: 10)")
    dpdx0: float = arg(0.0, "non-actuated mean dp/dx (negative); 0 = measure it at start-up (the reference "
                            "fixes -0.0038)")
    baseline_actuations: typing.Optional[int] = arg(None, "actuation intervals of the uncontrolled run of all "
                                                          "envs that measures dpdx0 [demo 4, mfu 40]")
    reset_every: int = arg(16, "zero the GRU hidden state every K actuations, as at evaluation (0 = never)")
    # --- learning (defaults: the reference's drl/config_gru_refined.yaml) ---------------------------
    gamma: float = arg(0.98, "discount per actuation")
    tau: float = arg(0.002, "Polyak rate of the target networks")
    actor_lr: float = arg(3e-5, "Adam step size of the actor")
    critic_lr: float = arg(5e-4, "Adam step size of the critic(s)")
    grad_clip: float = arg(0.5, "gradient-norm clip of actor and critic")
    batch_size: typing.Optional[int] = arg(None, "windows per gradient step [demo 4, mfu 32; the reference's 128 cost "
                                                 "0.41 s an update on an H200, 2.3 h for the schedule's 20,160 "
                                                 "updates; each window carries all 256 patches' sequences]")
    seq_len: typing.Optional[int] = arg(None, "L, actuations per window that carry losses [demo 4, mfu 16]")
    burn_in: typing.Optional[int] = arg(None, "K, actuations that only refresh the stored GRU state [demo 2, mfu 4]")
    updates_per_env_actuation: typing.Optional[float] = arg(
        None, "gradient steps per actuation of one env; B envs earn B times as many per batch actuation "
              "(fractions accumulate) [demo 0.5, mfu 0.1 = the reference's 2 every 20 actuations]")
    learning_starts: typing.Optional[int] = arg(None, "env-actuations of loss rows in the buffer before updates "
                                                      "begin, and again after a flush [demo 8, mfu 1800]")
    random_actuations: typing.Optional[int] = arg(None, "env-actuations of uniform random actions at the start "
                                                        "(whole batch actuations) [demo 4, mfu 1800]")
    buffer_size: typing.Optional[int] = arg(None, "replay capacity in windows [demo 2000, mfu 1688 = 15 reference "
                                                  "episodes of 1,800 actuations / L; ~1.2 GB on mfu]")
    twin_q: bool = arg(False, "TD3 clipped double Q (two critics)")
    target_noise: float = arg(0.0, "TD3 target-policy smoothing std (0 = off)")
    critic_channels: str = arg("32,64,32", "critic conv channels (multiples of 4)")
    critic_mlp: str = arg("256,128", "critic MLP widths")
    critic_pool: str = arg("flatten", "flatten (reference) or mean (shift-invariant)")
    learner_precision: str = arg("tf32", "learner matmuls: fp32 (exact) or tf32 (CUDA only, the solver untouched: "
                                         "switched on around the updates alone); CPU runs are fp32")
    compile_cache: str = arg("", S.COMPILE_CACHE_HELP + "; per invocation")
    overlap_updates: str = arg("off", "off: each batch actuation's gradient steps run after it, before the next "
                                      "(the reference's order); lag: the environments act with a copy of the actor "
                                      "taken before the previous actuation's steps (a lag of one actuation), which "
                                      "lets streams run those steps on a second CUDA stream beside the next "
                                      "actuation (on the CPU streams = lag); per invocation")
    learner_compile: bool = arg(True, "torch.compile the actors' per-actuation step and the critics inside the "
                                      "updates (CUDA only): it fuses the CNNs' norm, ReLU and pooling, which bound "
                                      "the update; equal to eager to round-off; set per invocation on --resume")
    learner_unroll: str = arg("step", "how the updates unroll the actor over a window: step runs the whole "
                                      "network row by row, as the controller does; batched encodes all rows' "
                                      "patches in one pass and steps only the GRU row by row (equal to round-off; "
                                      "on a 2-core CPU 1.7x slower an update, its big tensors out of cache); per "
                                      "invocation")
    critic_channels_last: bool = arg(False, "the critics' weights in channels-last layout, so that their "
                                            "convolutions run as NHWC (equal to round-off; on a 2-core CPU no "
                                            "faster); per invocation")
    noise_start: float = arg(0.15, "exploration std on the raw action at the start")
    noise_end: float = arg(0.01, "exploration std at the end of the decay")
    noise_decay_actuations: typing.Optional[int] = arg(
        None, "env-actuations of the exponential decay start -> end [demo: the whole run, mfu 270000 = the "
              "reference's 150 episodes of 1,800]")
    lambda_t: float = arg(0.3, "weight of the temporal penalty <(Delta_t a)^2> (reference 0.3; not the ES weights)")
    lambda_s: float = arg(0.25, "weight of the spatial penalty <(Delta_x a)^2 + (Delta_y a)^2> (reference 0.25)")
    lambda_0: float = arg(2.0, "weight of the mean penalty <abar^2> (reference 2.0)")
    lambda_e: float = arg(0.3, "weight of the energy penalty <a^2> (reference 0.3)")
    # --- optional warm start (an extra, not the paper's procedure) ---------------------------------
    imitate_opposition: int = arg(0, "extra, not the paper's: before the multi-agent training, fit the actor to "
                                     "opposition control in its own action space, a = clip(-<w'_d>_patch / s, -1, 1), "
                                     "over this many env-actuations (half rolled in by the expert, half by the actor "
                                     "being fitted, DAgger-style); 0 = off, the paper's random start. With "
                                     "--episodes 0 the run ends with the imitation actor evaluated",
                                  type=S.number(int, lo=0))
    imitate_steps: int = arg(400, "Adam steps of each of the two imitation rounds (lr 1e-3)",
                             type=S.number(int, lo=1))
    imitate_batch: int = arg(1024, "patch sequences of --reset-every actuations per imitation step (from up to 16 "
                                   "windows, random patches of each)", type=S.number(int, lo=1))


PRESET_DEFAULTS = {
    "demo": dict(envs=2, episodes=2, episode_actuations=6, steps_per_actuation=10, seq_len=4, burn_in=2,
                 batch_size=4, updates_per_env_actuation=0.5, learning_starts=8, random_actuations=4,
                 buffer_size=2000, spinup_time=20.0, bank_members=1, baseline_actuations=4, eval_every=0,
                 save_every=1),
    "mfu": dict(envs=32, episodes=18, episode_actuations=350, steps_per_actuation=50, seq_len=16, burn_in=4,
                batch_size=32, updates_per_env_actuation=0.1, learning_starts=1800, random_actuations=1800,
                buffer_size=1688, noise_decay_actuations=270000, spinup_time=300.0, bank_members=8,
                baseline_actuations=40, eval_every=6, save_every=1),
}
MFU_BANK = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "mfu_bank.h5")


class ConfigError(ValueError):
    """A bad argument or input file: reported as one line, exit status 2."""


def parse_cli(argv=None):
    return S.parse_config(Args, argv, __doc__)[0]


def solver_config(args):
    types = {f.name: f.type for f in dataclasses.fields(S.Config)}
    over = {}
    for item in filter(None, args.solver.split(",")):
        key, _, val = item.partition("=")
        key = key.strip()
        if key not in types or not val:
            raise ConfigError(f"--solver {item!r}: expected key=value with key one of {', '.join(types)}")
        typ = str(types[key])
        try:
            over[key] = (val.lower() in ("1", "true") if "bool" in typ else int(val) if "int" in typ
                         else float(val) if "float" in typ else val)
        except ValueError:
            raise ConfigError(f"--solver {item!r}: {val!r} is not a valid {typ}") from None
    det = over.pop("det_index", -1)
    if args.det_index != -1:
        if det != -1 and det != args.det_index:
            raise ConfigError(f"--det-index {args.det_index} and --solver det_index={det} disagree")
        det = args.det_index
    return S.grid_config(args.preset, det_index=det, **over)


def resolve(args, device):
    """Fill the preset-dependent defaults (None) and check every setting; returns the solver Config."""
    if not args.preset:
        args.preset = "mfu" if device.type == "cuda" else "demo"
        why = "CUDA is available" if device.type == "cuda" else "no GPU"
        print(f"no --preset given: {why}, so the {args.preset} preset runs"
              + (" (the paper-like set-up)" if args.preset == "mfu" else " (a tiny CPU training)"))
    if args.preset not in PRESET_DEFAULTS:
        raise ConfigError(f"--preset {args.preset!r}: pre-training runs on 'demo' or 'mfu'")
    for k, v in PRESET_DEFAULTS[args.preset].items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.noise_decay_actuations is None:
        args.noise_decay_actuations = args.episodes * args.envs * args.episode_actuations
    if not args.run_name:
        args.run_name = f"{args.preset}__marl__{args.seed}__{int(time.time())}"
    if args.episodes == 0 and not args.imitate_opposition:
        raise ConfigError("--episodes 0 trains nothing: it is only for an --imitate-opposition run")
    positive = ("actor_lr", "critic_lr", "tau", "grad_clip", "envs", "episode_actuations",
                "steps_per_actuation", "batch_size", "seq_len", "buffer_size", "reward_scale", "bank_members",
                "baseline_actuations", "save_every", "updates_per_env_actuation")
    for k in positive:
        if not getattr(args, k) > 0:
            raise ConfigError(f"--{k.replace('_', '-')} must be positive (got {getattr(args, k)})")
    if args.imitate_opposition and not args.reset_every:
        raise ConfigError("--imitate-opposition fits windows of --reset-every actuations: it needs --reset-every > 0")
    for k in ("episodes", "burn_in", "reset_every", "learning_starts", "eval_every", "noise_start", "noise_end",
              "target_noise", "lambda_t", "lambda_s", "lambda_0", "lambda_e", "spinup_time", "noise_decay_actuations",
              "random_actuations", "time_budget", "buffer_flush_every"):
        if getattr(args, k) < 0:
            raise ConfigError(f"--{k.replace('_', '-')} must be >= 0 (got {getattr(args, k)})")
    if not (0 <= args.gamma < 1 and args.tau <= 1):
        raise ConfigError(f"need 0 <= gamma < 1 and 0 < tau <= 1 (got {args.gamma}, {args.tau})")
    for k, options in dict(reward=("drag", "net_saving"), dtype=("float32", "float64"), reward_at=("end", "mean"),
                           overlap_updates=("off", "lag", "streams"), learner_unroll=("step", "batched"),
                           critic_pool=("flatten", "mean"), learner_precision=("fp32", "tf32")).items():
        if getattr(args, k) not in options:
            raise ConfigError(f"--{k.replace('_', '-')} {getattr(args, k)!r}: choose {' or '.join(options)}")
    if args.dpdx0 > 0:
        raise ConfigError(f"--dpdx0 {args.dpdx0}: the mean pressure gradient of a forced channel is negative")
    chans = int_list(args.critic_channels, "critic-channels")
    int_list(args.critic_mlp, "critic-mlp")
    if any(c % 4 for c in chans):
        raise ConfigError(f"--critic-channels {args.critic_channels}: GroupNorm(4) needs multiples of 4")
    if args.buffer_size < args.envs:
        raise ConfigError(f"--buffer-size {args.buffer_size} must hold at least one window per env ({args.envs})")
    cfg = solver_config(args)
    patch = P.PolicyConfig().patch
    if cfg.ny % patch or cfg.nx % patch:
        raise ConfigError(f"grid {cfg.ny}x{cfg.nx} (y x x) is not a multiple of the {patch}-cell patch")
    f = 2 ** len(chans)
    if args.critic_pool == "flatten" and (cfg.ny % f or cfg.nx % f):
        raise ConfigError(f"grid {cfg.ny}x{cfg.nx} is not divisible by {f}, as {len(chans)} critic poolings "
                          "with --critic-pool flatten need")
    if args.bank and not os.path.isfile(args.bank):
        raise ConfigError(f"bank file not found: {args.bank}")
    return cfg


# Config fields that change the flow a bank member is a state of (numerics such as compile do not)
BANK_KEYS = ("lx", "ly", "lz", "nx", "ny", "nz", "gr", "zf", "grid_file", "re_b", "forcing", "implicit_z")


def bank_path(args, cfg):
    """The bank this run starts its episodes from: --bank; else the shipped bank of the preset's own
    grid (kept out of args so a checkpoint resumes on a machine with another checkout path) unless
    cfg differs from the preset's in the grid or the physics (BANK_KEYS); else the fallback
    spin-up's runs/NAME/bank.h5."""
    if args.bank:
        return args.bank
    shipped = dict(demo=DEMO_BANK, mfu=MFU_BANK)[args.preset]
    preset = S.grid_config(args.preset)
    if all(getattr(cfg, k) == getattr(preset, k) for k in BANK_KEYS) and os.path.isfile(shipped):
        return shipped
    return os.path.join(args.runs_dir, args.run_name, "bank.h5")


def int_list(s, name):
    try:
        out = [int(x) for x in s.split(",")]
    except ValueError:
        raise ConfigError(f"--{name} {s!r}: expected comma-separated integers") from None
    if not out or min(out) < 1:
        raise ConfigError(f"--{name} {s!r}: expected positive integers")
    return out


# -------------------------------------------------------------------------------------------------
# Networks: the centralised critic (the actor is policy.PolicyNet; P(a) is policy.zero_mean)
# -------------------------------------------------------------------------------------------------
def tile(a, patch):
    return a.repeat_interleave(patch, -2).repeat_interleave(patch, -1)


class Critic(nn.Module):
    """Q per flow from the whole wall: uw (M, 2, Ny, Nx) raw u', w'; prev, a (M, Py, Px) raw actions.
    Returns (n_q, M). The critic sees P(a), what the wall receives up to the smoothing."""

    def __init__(self, grid, channels=(32, 64, 32), mlp=(256, 128), pool="flatten", n_q=1,
                 patch=4, obs_scale=0.064):
        super().__init__()
        self.patch, self.obs_scale = patch, obs_scale
        self.q = nn.ModuleList(self._head(grid, channels, mlp, pool) for _ in range(n_q))

    @staticmethod
    def _head(grid, channels, mlp, pool):
        layers, c_in = [], 4
        for c in channels:   # periodic padding: the wall is periodic in x and y
            layers += [nn.Conv2d(c_in, c, 3, padding=1, padding_mode="circular"), nn.GroupNorm(4, c),
                       nn.ReLU(), nn.MaxPool2d(2)]
            c_in = c
        if pool == "mean":
            layers.append(nn.AdaptiveAvgPool2d(1))
            n = c_in
        else:
            n = c_in * (grid[0] >> len(channels)) * (grid[1] >> len(channels))
        layers += [nn.Flatten(), nn.LayerNorm(n)]
        for h in mlp:
            layers += [nn.Linear(n, h), nn.LayerNorm(h), nn.ReLU()]
            n = h
        layers.append(nn.Linear(n, 1))
        return nn.Sequential(*layers)

    def forward(self, uw, prev, a):
        x = torch.cat([uw / self.obs_scale, tile(prev, self.patch)[:, None],
                       tile(P.zero_mean(a), self.patch)[:, None]], 1)
        return torch.stack([q(x).squeeze(-1) for q in self.q])


# -------------------------------------------------------------------------------------------------
# Sequence replay: an episode cut into burn-in windows, and a ring buffer of windows
# -------------------------------------------------------------------------------------------------
class EpisodeRecorder:
    """One episode of B flows. Window s covers episode steps s..s+W (W = K + L actuations, W + 1
    observations, the last one to bootstrap); windows start at s = -K, L-K, 2L-K, ... so that the
    L loss-carrying rows of consecutive windows tile the episode. dead_at[b]: the actuation at
    which flow b blew up (E if it did not); its later rows are masked."""

    def __init__(self, E, K, L, uw0):
        self.E, self.K, self.W = E, K, K + L
        self.obs = uw0.new_zeros((E + 1, *uw0.shape))
        self.obs[0] = uw0
        self.act = self.rew = None
        self.hidden = {}
        self.starts = list(range(-K, E - K, L))
        self.dead_at = torch.full((uw0.shape[0],), E, dtype=torch.long, device=uw0.device)
        self.pushed = 0

    def record(self, t, hidden, a, r, uw_next):
        """Actuation t: hidden state before it, action taken, reward, observation after it."""
        if self.act is None:
            self.act = a.new_zeros((self.E, *a.shape))
            self.rew = a.new_zeros((self.E, a.shape[0]))
        if t in self.starts:
            self.hidden[t] = hidden
        self.act[t], self.rew[t], self.obs[t + 1] = a, r.to(a.dtype), uw_next

    def ready(self, done):
        """Windows complete once `done` actuations are recorded, each a dict of (B', ...) tensors."""
        out = []
        while self.pushed < len(self.starts) and min(self.starts[self.pushed] + self.W, self.E) <= done:
            out.append(self.window(self.starts[self.pushed]))
            self.pushed += 1
        return [w for w in out if len(w["t0"])]

    def window(self, s):
        E, W, dev = self.E, self.W, self.obs.device
        t = s + torch.arange(W + 1, device=dev)
        rows_ok = (t >= 0) & (t[None] <= self.dead_at[:, None])                     # (B, W+1)
        steps_ok = rows_ok[:, :W] & (t[None, :W] < self.dead_at[:, None])            # (B, W)
        obs = self.obs[t.clamp(0, E)].transpose(0, 1)
        act = self.act[t[:W].clamp(0, E - 1)].transpose(0, 1)
        rew = self.rew[t[:W].clamp(0, E - 1)].transpose(0, 1)
        B = obs.shape[0]
        win = dict(
            obs=torch.where(rows_ok[..., None, None, None], obs, 0),
            act=torch.where(steps_ok[..., None, None], act, 0),
            rew=torch.where(steps_ok, rew, 0),
            prev0=self.act[s - 1] if s >= 1 else torch.zeros_like(self.act[0]),
            h0=torch.nan_to_num(self.hidden[s]) if s >= 0 else
            self.act.new_zeros((B, self.act[0, 0].numel(), P.PolicyConfig().hidden)),
            t0=torch.full((B,), s, dtype=torch.long, device=dev),
            rows_ok=rows_ok, steps_ok=steps_ok)
        keep = steps_ok[:, self.K:].any(1)
        return {k: v[keep] for k, v in win.items()}


class SequenceBuffer:
    """Ring buffer of windows on the training device; sampled uniformly with replacement."""

    def __init__(self, capacity):
        self.capacity, self.ptr, self.size, self.data = capacity, 0, 0, None

    def clear(self):
        """Empty, as a new buffer (the schedule's flush)."""
        self.ptr, self.size, self.data = 0, 0, None

    def push(self, win):
        n = len(win["t0"])
        if self.data is None:
            self.data = {k: v.new_zeros((self.capacity, *v.shape[1:])) for k, v in win.items()}
        idx = (self.ptr + torch.arange(n)) % self.capacity
        for k, v in win.items():
            self.data[k][idx.to(v.device)] = v
        self.ptr, self.size = (self.ptr + n) % self.capacity, min(self.size + n, self.capacity)

    def sample(self, n):
        idx = torch.randint(self.size, (n,))         # CPU generator: part of the saved RNG state
        return {k: v[idx.to(v.device)] for k, v in self.data.items()}

    def state_dict(self):
        data = None if self.data is None else {k: v[:self.size].cpu().clone() for k, v in self.data.items()}
        return dict(ptr=self.ptr, size=self.size, data=data)

    def load_state_dict(self, s, device):
        self.ptr, self.size = int(s["ptr"]), int(s["size"])
        if s["data"] is not None:
            self.data = {k: torch.zeros((self.capacity, *v.shape[1:]), dtype=v.dtype, device=device)
                         for k, v in s["data"].items()}
            for k, v in s["data"].items():
                self.data[k][:self.size] = v.to(device)


def prev_actions(batch):
    """The previous raw action of every row: prev0, then the actions taken (N, W+1, Py, Px)."""
    return torch.cat([batch["prev0"][:, None], batch["act"]], 1)


def actor_views(m, c=lambda f: f):
    """What unroll calls on actor m: the whole step, and the step in three parts; c wraps each
    (torch.compile for the compiled learner, lazily: only the views used are built)."""
    return SimpleNamespace(step=c(m), encode=c(m.encode), recur=c(m.recur), head=c(m.head))


def unroll(net, batch, rows, reset_every, grad_from=0, cfg=P.PolicyConfig(), batched=False):
    """Raw actions of actor_views `net` on the first `rows` rows of the windows (N, rows, Py, Px),
    its GRU started from the stored state h0 and reset where the controller resets it. Rows before
    grad_from run without gradient (the burn-in); masked rows leave the hidden state alone.

    Every row's observation is known beforehand (stored u', w' and the actions taken), so with
    `batched` the CNN encoder runs once on all rows' patches of a part (burn-in, then the rest) and
    only the GRU recurrence goes row by row; without it the whole step runs row by row, as the
    controller runs it. The two agree to round-off."""
    obs, prev, h, t0, ok = batch["obs"], prev_actions(batch), batch["h0"], batch["t0"], batch["rows_ok"]
    N, Py, Px = batch["prev0"].shape
    H = h.shape[-1]
    grad, g0 = torch.is_grad_enabled(), min(grad_from, rows)

    def part(lo, hi):   # rows lo .. hi-1 -> their raw actions (N, hi - lo, Py, Px)
        nonlocal h
        if batched:
            o = P.make_observation(obs[:, lo:hi, 0].flatten(0, 1), obs[:, lo:hi, 1].flatten(0, 1),
                                   prev[:, lo:hi].flatten(0, 1), cfg.patch, cfg.obs_scale)
            gi = net.encode(o).view(N, hi - lo, Py * Px, -1)
        acts, hs = [], []
        for j in range(lo, hi):
            if reset_every:
                h = torch.where(((t0 + j) % reset_every == 0)[:, None, None], 0, h)
            if batched:
                h_new = net.recur(gi[:, j - lo].reshape(-1, gi.shape[-1]), h.reshape(-1, H))
                hs.append(h_new)
            else:
                o = P.make_observation(obs[:, j, 0], obs[:, j, 1], prev[:, j], cfg.patch, cfg.obs_scale)
                a, h_new = net.step(o, h.reshape(-1, H))
                acts.append(a.view(N, Py, Px))
            h = torch.where(ok[:, j, None, None], h_new.view_as(h), h)
        if batched:
            return net.head(torch.stack(hs).reshape(-1, H)).view(hi - lo, N, Py, Px).transpose(0, 1)
        return torch.stack(acts, 1)

    out = []
    if g0 > 0:
        with torch.set_grad_enabled(False):
            out.append(part(0, g0))
    if rows > g0:
        with torch.set_grad_enabled(grad):
            out.append(part(g0, rows))
    return torch.cat(out, 1)


class Learner:
    """Actor, critic(s), their targets and optimisers, and the MADDPG update on sampled windows."""

    def __init__(self, args, grid, device, dtype):
        self.args = args
        self.actor = P.PolicyNet().to(device, dtype)
        self.critic = Critic(grid, int_list(args.critic_channels, ""), int_list(args.critic_mlp, ""),
                             args.critic_pool, 2 if args.twin_q else 1).to(device, dtype)
        self.actor_targ, self.critic_targ = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        for p in (*self.actor_targ.parameters(), *self.critic_targ.parameters()):
            p.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=args.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=args.critic_lr)
        # the unrolls step the actors 2(K + L) + 1 times an update on (N * Py * Px) patches, the critics
        # run 3 times on N * L walls: compiled views share the modules' parameters (the state dict is
        # the eager modules')
        if args.critic_channels_last:   # in place, before the optimiser and the views are used
            for m in (self.critic, self.critic_targ):
                m.to(memory_format=torch.channels_last)
        compile_ = args.learner_compile and torch.device(device).type == "cuda"
        self.compile_views(torch.compile if compile_ else None)

    def compile_views(self, compile_fn=None):
        """The functions the updates call: the modules themselves, or compile_fn's views of them."""
        c = (lambda f: compile_fn(f, dynamic=False)) if compile_fn else (lambda f: f)
        self.actor_fns, self.actor_targ_fns = actor_views(self.actor, c), actor_views(self.actor_targ, c)
        self.critic_fn, self.critic_targ_fn = c(self.critic), c(self.critic_targ)

    def _rows(self, batch, x, lo, hi):
        return x[:, lo:hi].reshape(-1, *x.shape[2:])

    def critic_loss(self, batch):
        a, K = self.args, self.args.burn_in
        W = K + a.seq_len
        prev, obs = prev_actions(batch), batch["obs"]
        m = batch["steps_ok"][:, K:].to(obs.dtype)                                # (N, L)
        with torch.no_grad():
            a2 = unroll(self.actor_targ_fns, batch, W + 1, a.reset_every, batched=a.learner_unroll == "batched")[:, K + 1:]
            if a.target_noise > 0:
                a2 = (a2 + (a.target_noise * torch.randn_like(a2)).clamp(-0.5, 0.5)).clamp(-1, 1)
            q2 = self.critic_targ_fn(self._rows(batch, obs, K + 1, W + 1), self._rows(batch, prev, K + 1, W + 1),
                                     a2.reshape(-1, *a2.shape[2:])).amin(0).view_as(m)
            y = batch["rew"][:, K:] + a.gamma * q2
        q = self.critic_fn(self._rows(batch, obs, K, W), self._rows(batch, prev, K, W),
                           self._rows(batch, batch["act"], K, W)).view(-1, *m.shape)
        n = m.sum().clamp(min=1)
        loss = (((q - y) ** 2) * m).sum() / n
        return loss, dict(critic_loss=loss.detach(), q=(q[0].detach() * m).sum() / n)

    def actor_loss(self, batch):
        a, K = self.args, self.args.burn_in
        W = K + a.seq_len
        act = unroll(self.actor_fns, batch, W, a.reset_every, grad_from=K,
                     batched=a.learner_unroll == "batched")                       # (N, W, Py, Px) raw
        at, prev, obs = act[:, K:], prev_actions(batch), batch["obs"]
        m = batch["steps_ok"][:, K:].to(obs.dtype)
        n = m.sum().clamp(min=1)
        avg = lambda x: (x * m).sum() / n
        q = self.critic_fn(self._rows(batch, obs, K, W), self._rows(batch, prev, K, W),
                           at.reshape(-1, *at.shape[2:]))[0].view_as(m)
        # the penalties of Eq. (fitness) as the reference's actor loss takes them (its
        # differentiable_zero_mean): temporal, spatial and energy of the zero-mean decisions a - abar
        # (the wall sees only those), the mean term of the raw a; temporal pairs (j-1, j) need both
        # rows in the episode, and the burn-in row K-1 enters without gradient
        j0 = max(K, 1)
        az = P.zero_mean(act)
        mt = (batch["steps_ok"][:, j0:W] & batch["rows_ok"][:, j0 - 1:W - 1]).to(obs.dtype)
        zm, raw = P.penalty_terms(az[:, K:]), P.penalty_terms(at)
        terms = dict(temporal=P.temporal_penalty(az[:, j0:], az[:, j0 - 1:W - 1]).mul(mt).sum() / mt.sum().clamp(min=1),
                     spatial=avg(zm["spatial"]), mean=avg(raw["mean"]), energy=avg(zm["energy"]))
        q_pi = avg(q)
        loss = P.penalty(terms, a.lambda_t, a.lambda_s, a.lambda_0, a.lambda_e, start=-q_pi)
        # 0-d tensors, read once per episode: no host-device sync per gradient step
        return loss, dict(actor_loss=loss.detach(), q_pi=q_pi.detach(), **{k: v.detach() for k, v in terms.items()})

    def _step(self, loss, net, opt):
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), self.args.grad_clip)
        opt.step()

    def critic_step(self, batch):
        loss, info = self.critic_loss(batch)
        self._step(loss, self.critic, self.critic_opt)
        return info

    def actor_step(self, batch):
        for p in self.critic.parameters():   # the critic is a fixed landscape for this step
            p.requires_grad_(False)
        try:
            loss, info = self.actor_loss(batch)
            self._step(loss, self.actor, self.actor_opt)
        finally:
            for p in self.critic.parameters():
                p.requires_grad_(True)
        return info

    @torch.no_grad()
    def soft_update(self):
        for targ, src in ((self.actor_targ, self.actor), (self.critic_targ, self.critic)):
            torch._foreach_lerp_(list(targ.parameters()), list(src.parameters()), self.args.tau)

    def precision(self):
        """TF32 matmuls for the updates alone (--learner-precision tf32, CUDA): the flag is global,
        so it is switched back before the solver runs again (its GEMMs stay full fp32)."""
        import contextlib
        if self.args.learner_precision != "tf32" or next(self.actor.parameters()).device.type != "cuda":
            return contextlib.nullcontext()

        @contextlib.contextmanager
        def tf32():
            old = torch.backends.cuda.matmul.allow_tf32
            torch.backends.cuda.matmul.allow_tf32 = True
            try:
                yield
            finally:
                torch.backends.cuda.matmul.allow_tf32 = old
        return tf32()

    def update(self, batch):
        info = self.critic_step(batch)
        info.update(self.actor_step(batch))
        self.soft_update()
        return info

    def state_dict(self):
        return {k: getattr(self, k).state_dict() for k in
                ("actor", "critic", "actor_targ", "critic_targ", "actor_opt", "critic_opt")}

    def load_state_dict(self, s):
        for k, v in s.items():
            getattr(self, k).load_state_dict(v)


# -------------------------------------------------------------------------------------------------
# Environments: the bank of initial fields, resets, rewards
# -------------------------------------------------------------------------------------------------
def spin_up_bank(flow, args, path):
    """The fallback bank: the run's own B flows (no second compilation on a GPU) spun up from the
    laminar trip; the first --bank-members are kept, compact, at `path`."""
    from tqdm import tqdm
    cfg = flow.cfg
    flow.init_laminar(noise=0.3, vortices=0.3, seed=args.seed)
    flow.record = False
    n = int(round(args.spinup_time / cfg.dt))
    print(f"no bank: spinning up {flow.B} flow(s) from the laminar trip for {args.spinup_time:g} time units "
          f"({n} steps); {min(args.bank_members, flow.B)} kept as {path}")
    cfl_max, cfg.cfl_max = cfg.cfl_max, max(cfg.cfl_max, S.TRIP_CFL_MAX)   # the transition's overshoot
    for done in tqdm(range(0, n, 500), desc="spin-up", unit="x500 steps"):
        flow.advance(min(500, n - done))
    cfg.cfl_max = cfl_max
    flow.record = True
    if not bool(flow.healthy.all()):
        raise ConfigError("the bank spin-up became unstable (NaN or CFL); try a longer or finer grid")
    keep = list(range(min(args.bank_members, flow.B)))
    save_bank(path, {k: getattr(flow, k)[keep] for k in "uvw"}, cfg, dict(time=flow.t, seed=args.seed))


def save_bank(path, fields, cfg, attrs=None):
    """A compact bank: u, v, w (B0, Nz, Ny, Nx) packed by solver.pack_compact (int16, exact to
    1.25e-4), gzip with byte shuffle, and the grid; no pressure. load_bank projects it back to a
    divergence-free float64 state."""
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w") as h:
            for k in "uvw":
                a = S.pack_compact(fields[k].detach().cpu().numpy())
                ds = h.create_dataset(k, data=a, compression="gzip", compression_opts=9, shuffle=True,
                                      chunks=(1, *a.shape[1:]))
                ds.attrs["quantum"] = S.BANK_QUANTUM
            g = S.Grid(cfg)                      # the grid as solver.save_field writes it
            for k in ("zf", "zc", "dzf"):
                h.create_dataset("grid/" + k, data=getattr(g, k))
            h.attrs["config"] = json.dumps(dataclasses.asdict(cfg))
            h.attrs["layout"] = ("compact bank: u, v, w (B0, Nz, Ny, Nx) as int16 y-differences of "
                                 "round(a / quantum) (solver.pack_compact); no p")
            for k, v in (attrs or {}).items():
                h.attrs[k] = v
    S.atomic_write(path, write)


def load_bank(path, cfg, device, dtype):
    """Bank members {u, v, w, p} (B0, Nz, Ny, Nx) on `device`. A compact bank (no p) is projected
    on the CPU in float64 first: its rounding leaves a divergence of ~1e-4/dx, which the projection
    removes; p starts at zero (the first substep's projection then carries the whole pressure, as
    in a non-incremental step)."""
    import h5py
    try:
        with h5py.File(path, "r") as h:
            compact = "p" not in h
    except OSError as e:
        raise ConfigError(f"cannot read bank {path}: {e}") from None
    f = S.load_field(path)                   # a compact bank's p: zeros
    conf = f["config"]
    want = (cfg.nz, cfg.ny, cfg.nx)
    if f["u"].shape[1:] != want:
        raise ConfigError(f"bank {path} holds (nz, ny, nx) = {f['u'].shape[1:]} fields; this run's grid is {want}")
    for k in ("lx", "ly", "gr", "re_b"):
        if k in conf and not math.isclose(conf[k], getattr(cfg, k), rel_tol=1e-6):
            raise ConfigError(f"bank {path} has {k}={conf[k]}, this run {getattr(cfg, k)}")
    if compact:
        B0 = f["u"].shape[0]
        cpu = S.Channel(dataclasses.replace(cfg, compile=False), batch=B0, device="cpu", dtype=torch.float64)
        cpu.load_state({k: f[k] for k in "uvwp"})
        cpu.project()
        f = {k: getattr(cpu, k) for k in "uvwp"}
    return {k: torch.as_tensor(f[k]).to(device, dtype) for k in "uvwp"}


def reset_envs(flow, bank, rng, which=None):
    """Start flows from bank members, drawn cyclically in random order, each rolled by a random
    whole number of cells in y and x (an exact symmetry of the periodic channel)."""
    which = list(range(flow.B)) if which is None else list(which)
    B0 = bank["u"].shape[0]
    members = np.resize(rng.permutation(B0), len(which))
    shifts = rng.integers(0, [flow.cfg.ny, flow.cfg.nx], size=(len(which), 2))
    for b, m, (sy, sx) in zip(which, members, shifts):
        for k in "uvwp":   # in place: under CUDA graphs the solver's fields are static buffers
            getattr(flow, k)[b].copy_(torch.roll(bank[k][m], (int(sy), int(sx)), (-2, -1)))
        flow.ww[b].zero_()
        flow.healthy[b] = True
    flow.refresh()   # the solver caches U_b of its state: re-measure it after the direct writes


def interval_metrics(log, dpdx0, lz, at="mean"):
    """Drag reduction and net saving per flow (B,) of one actuation interval: the mean over its
    solver steps (at='mean') or its last step's values (at='end', the reference's reward)."""
    if at == "end":
        log = {k: v[-1:] for k, v in log.items()}
    pump = -(log["dpdx"] * log["u_bulk"]).mean(0)
    dr = P.drag_reduction(log["dpdx"].mean(0), dpdx0)
    # the reward's 1 - E / P_p0 (P_p0 = -dpdx0 U_b, U_b = 1): policy.net_saving's (E0 - E) / E0 in exact
    # arithmetic, kept in this form so that the rewards of a checkpointed run stay the same to the bit
    ns = 1 - P.expenditure(pump, log["wall_power"].mean(0), lz) / (-dpdx0)
    return dr, ns


def measure_dpdx0(flow, bank, rng, args):
    reset_envs(flow, bank, rng)
    flow.set_wall_velocity(torch.zeros_like(flow.ww))
    flow.pop_log()
    flow.advance(args.baseline_actuations * args.steps_per_actuation)
    dpdx0 = float(flow.pop_log()["dpdx"].mean())
    re_tau = math.sqrt(max(-dpdx0 * flow.cfg.lz, 0)) / flow.cfg.nu
    print(f"dpdx0 = {dpdx0:.6f} (Re_tau = {re_tau:.1f}) from {args.envs} uncontrolled flows over "
          f"{args.baseline_actuations * args.steps_per_actuation * flow.cfg.dt:.2f} time units")
    if re_tau < 120:
        print(f"warning: Re_tau {re_tau:.0f} is far below 180: the bank looks laminar or transitional")
    if not dpdx0 < 0:
        raise ConfigError(f"measured dpdx0 = {dpdx0}: not a forced turbulent channel")
    return dpdx0


def earned_updates(learner, buffer, state, args, infos, side=None, ev=None):
    """--overlap-updates lag/streams: the gradient steps earned so far (state['credit']), their
    windows sampled from the buffer first, then the steps. With a side CUDA stream they run there,
    after ev['ready'] (the acting copy, which follows the last push), beside what the main stream
    does next; ev['sampled'] says when the buffer may be written again, ev['done'] when the actor
    is final."""
    with torch.cuda.stream(side) if side is not None else contextlib.nullcontext():
        if side is not None and ev.get("ready") is not None:
            side.wait_event(ev["ready"])
        batches = []
        while state["credit"] >= 1:
            batches.append(buffer.sample(args.batch_size))
            state["credit"] -= 1
            state["updates"] += 1
        if side is not None:
            ev["sampled"] = side.record_event()
        with learner.precision():
            infos.extend(learner.update(b) for b in batches)
        if side is not None:
            ev["done"] = side.record_event()


def run_episode(flow, ctrl, bank, rng, args, dpdx0, noise_std=None, learner=None, buffer=None, state=None,
                bar=None):
    """One episode of every flow. With a learner: exploration (uniform random actions for the first
    --random-actuations env-actuations of the run, then Gaussian noise), windows into the buffer and
    --updates-per-env-actuation x B gradient steps per batch actuation once the buffer holds
    --learning-starts. Returns per-episode metrics; the DR logged is the interval mean, whatever
    the reward reads."""
    E, B = args.episode_actuations, flow.B
    reset_envs(flow, bank, rng)
    ctrl.reset()
    uw = torch.stack(flow.detection_plane(), 1)
    rec = EpisodeRecorder(E, args.burn_in, args.seq_len, uw) if learner else None
    alive = torch.ones(B, dtype=torch.bool)
    dr_sum, ns_sum, ret, n_ok, infos = torch.zeros(B), torch.zeros(B), torch.zeros(B), torch.zeros(B), []
    t_env = t_upd = 0.0
    n_random = 0
    lag = learner is not None and args.overlap_updates != "off"
    side = torch.cuda.Stream(uw.device) if lag and args.overlap_updates == "streams" and uw.is_cuda else None
    main, ev = (torch.cuda.current_stream(uw.device) if side is not None else None), {}
    if lag:   # the environments act with their own copy of the actor, refreshed every actuation
        ctrl.net = acting = copy.deepcopy(learner.actor).requires_grad_(False)
    for t in range(E):
        t0 = time.perf_counter()
        if lag:
            if ev.get("done") is not None:
                main.wait_event(ev["done"])
            with torch.no_grad():
                for p, q in zip(acting.parameters(), learner.actor.parameters()):
                    p.copy_(q)
            if side is not None:   # the side stream's next steps start after the copy (and the last push)
                ev["ready"] = main.record_event()
        hidden = ctrl.hidden
        noise = override = None
        if learner is not None:
            shape, kw = ctrl.prev_action.shape, dict(device=uw.device, dtype=ctrl.prev_action.dtype)
            if state["env_actuations"] < args.random_actuations:
                override = 2 * torch.rand(shape, **kw) - 1
                n_random += B
            else:
                noise = noise_std * torch.randn(shape, **kw)
        u_d, w_d = flow.detection_plane()
        ww, a = ctrl.act(u_d, w_d, noise=noise, override=override)
        flow.set_wall_velocity(ww)
        flow.advance(args.steps_per_actuation)
        if lag:   # the previous actuation's steps: beside this one with a side stream
            t1 = time.perf_counter()
            earned_updates(learner, buffer, state, args, infos, side, ev)
            dt = time.perf_counter() - t1
            t_upd, t0 = t_upd + dt, t0 + dt   # not the environments' time
        log = flow.pop_log()
        dr, ns = (x.cpu().float() for x in interval_metrics(log, dpdx0, flow.cfg.lz))
        if args.reward_at == "end":
            dr_r, ns_r = (x.cpu().float() for x in interval_metrics(log, dpdx0, flow.cfg.lz, "end"))
        else:
            dr_r, ns_r = dr, ns
        r = args.reward_scale * (dr_r if args.reward == "drag" else ns_r)
        bad = ~flow.healthy.cpu() & alive
        ok = alive & ~bad
        dr_sum += torch.where(ok, dr, 0)
        ns_sum += torch.where(ok, ns, 0)
        ret += torch.where(ok, r, 0)
        n_ok += ok.float()
        if bad.any():   # blown-up flows: masked for the rest of the episode, refilled to stay finite
            print(f"warning: flow(s) {bad.nonzero().flatten().tolist()} unstable at actuation {t}: masked")
            if rec:
                rec.dead_at[bad.to(rec.dead_at.device)] = t
            reset_envs(flow, bank, rng, bad.nonzero().flatten().tolist())
            alive &= ~bad
        uw = torch.stack(flow.detection_plane(), 1)
        t_env += time.perf_counter() - t0
        if learner:
            t0 = time.perf_counter()
            state["env_actuations"] += B
            rec.record(t, hidden, a, r.to(uw.device), uw)
            if ev.get("sampled") is not None:
                main.wait_event(ev["sampled"])   # the side stream has read the slots a push overwrites
            for win in rec.ready(t + 1):
                buffer.push(win)
            if buffer.size * args.seq_len >= args.learning_starts:
                state["credit"] += args.updates_per_env_actuation * B
                if not lag:   # (lag: at the next actuation, earned_updates)
                    with learner.precision():
                        while state["credit"] >= 1:
                            infos.append(learner.update(buffer.sample(args.batch_size)))
                            state["credit"] -= 1
                            state["updates"] += 1
            t_upd += time.perf_counter() - t0
        if bar is not None:
            bar.update(1)
    if lag:   # the last actuation's steps: the episode ends with the actor they make
        t0 = time.perf_counter()
        if side is not None:
            ev["ready"] = main.record_event()   # after the last push
        earned_updates(learner, buffer, state, args, infos, side, ev)
        if side is not None:
            torch.cuda.synchronize(uw.device)
        t_upd += time.perf_counter() - t0
        ctrl.net = learner.actor
    n = n_ok.clamp(min=1)
    live = n_ok > 0
    out = dict(ret=float(ret[live].mean()) if live.any() else float("nan"),
               dr=float((dr_sum / n)[live].mean()) if live.any() else float("nan"),
               net_saving=float((ns_sum / n)[live].mean()) if live.any() else float("nan"),
               unstable=int((~alive).sum()), t_env=t_env, t_upd=t_upd, n_updates=len(infos), random=n_random)
    for k in (infos[0] if infos else {}):
        out[k] = torch.stack([i[k] for i in infos]).double().mean().item()
    return out


# -------------------------------------------------------------------------------------------------
# Optional warm start (not the paper's procedure): the actor fitted to opposition control
# -------------------------------------------------------------------------------------------------
SEGMENT_WINDOWS = 4   # an imitation roll-in restarts from the bank every 4 windows (64 actuations, 27 t.u. on mfu)


def opposition_decisions(w_d, cfg=P.PolicyConfig()):
    """Opposition control (policy.Opposition, Choi et al. 1994) in the actor's action space: the
    patch mean of its wall field over s, the wall velocity per unit action, clipped to [-1, 1]."""
    ww, _ = P.Opposition().act(None, w_d)
    return (F.avg_pool2d(ww[:, None], cfg.patch)[:, 0] / cfg.amplitude).clamp(-1.0, 1.0)


def imitation_rollin(flow, ctrl, bank, rng, args, dpdx0, n_act, expert, bar=None):
    """Windows of --reset-every actuations of all flows, each segment of SEGMENT_WINDOWS windows
    restarted from the bank: the observations, the previous actions, the expert's decisions on
    the same planes and the rows' health. expert: the expert's decisions act (DAgger's first
    round); else the actor's own (noise-free) do, and the expert only labels."""
    L, B = args.reset_every, flow.B
    seg = SEGMENT_WINDOWS * L
    rec = dict(obs=[], prev=[], target=[], ok=[])
    drs = []
    for _ in range(max(1, math.ceil(n_act / (B * seg)))):
        reset_envs(flow, bank, rng)
        ctrl.reset()
        alive = torch.ones(B, dtype=torch.bool)
        for t in range(seg):
            u_d, w_d = flow.detection_plane()
            target = opposition_decisions(w_d.to(ctrl.prev_action.dtype), ctrl.net.cfg)
            rec["obs"].append(torch.stack((u_d, w_d), 1))
            rec["prev"].append(ctrl.prev_action)
            rec["target"].append(target)
            rec["ok"].append(alive.to(u_d.device, copy=True))   # a copy: alive is updated in place below
            ww, _ = ctrl.act(u_d, w_d, override=target if expert else None)
            flow.set_wall_velocity(ww)
            flow.advance(args.steps_per_actuation)
            dr, _ = interval_metrics(flow.pop_log(), dpdx0, flow.cfg.lz)
            alive &= flow.healthy.cpu()
            drs.append(torch.where(alive, dr.cpu().float(), torch.nan))
            if not flow.healthy.all():   # a blown-up flow: refilled to stay finite, its rows masked
                reset_envs(flow, bank, rng, (~flow.healthy).nonzero().flatten().tolist())
            if bar is not None:
                bar.update(B)
    # (seg * segments, B, ...) -> windows (segments * SEGMENT_WINDOWS * B, L, ...), time second
    win = {k: torch.stack(v).unflatten(0, (-1, L)).transpose(1, 2).flatten(0, 1) for k, v in rec.items()}
    dr = torch.stack(drs)
    return win, float(dr[torch.isfinite(dr)].mean()), int((~alive).sum())


def fit_imitation(actor, data, args, steps, bar=None):
    """Adam on the mean square gap between the actor's decisions and the expert's: each step
    --imitate-batch patch sequences, up to 16 windows of --reset-every actuations and a random
    set of patches in each, the GRU started from zero as the controller's resets start it; the
    previous action fed is the one the roll-in applied. Returns the loss of the first and last
    steps."""
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    cfg, (N, L), n_patch = actor.cfg, data["ok"].shape[:2], data["target"][0, 0].numel()
    n = min(16, N)
    k = min(n_patch, max(1, args.imitate_batch // n))
    losses = []
    for _ in range(steps):
        idx = torch.randint(N, (n,))
        b = {key: v[idx.to(v.device)] for key, v in data.items()}
        dev = b["ok"].device
        rows = torch.arange(n, device=dev)[:, None]
        sel = torch.rand(n, n_patch).argsort(1)[:, :k].to(dev)                    # (n, k) patches
        h = b["prev"].new_zeros((n * k, cfg.hidden))
        err = 0
        for j in range(L):
            o = P.make_observation(b["obs"][:, j, 0], b["obs"][:, j, 1], b["prev"][:, j], cfg.patch, cfg.obs_scale)
            a, h = actor(o.view(n, n_patch, *o.shape[1:])[rows, sel].flatten(0, 1), h)
            gap = a.view(n, k) - b["target"][:, j].flatten(1)[rows, sel]
            err = err + (gap ** 2 * b["ok"][:, j, None].to(a.dtype)).sum()
        loss = err / (b["ok"].sum() * k).clamp(min=1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), args.grad_clip)
        opt.step()
        losses.append(loss.detach())
        if bar is not None:
            bar.update(1)
    return float(losses[0]), float(losses[-1])


def imitate_opposition(flow, ctrl, bank, rng, args, learner, state, log_path):
    """The optional warm start: two rounds of DAgger (Ross et al. 2011) with opposition control
    as the expert, the first rolled in by the expert, the second by the fitted actor, each
    followed by --imitate-steps of regression on all the data so far; the target actor is then
    set to the actor. Logged as 'imitation' lines, the roll-ins' DR included."""
    from tqdm import tqdm
    data = None
    for rnd, expert in enumerate((True, False), 1):
        t0 = time.perf_counter()
        with tqdm(desc=f"imitation {rnd}: roll-in", unit="act") as bar:
            new, dr, unstable = imitation_rollin(flow, ctrl, bank, rng, args, state["dpdx0"],
                                                 args.imitate_opposition // 2, expert, bar)
        data = new if data is None else {k: torch.cat([data[k], new[k]]) for k in data}
        with tqdm(total=args.imitate_steps, desc=f"imitation {rnd}: fit", unit="step") as bar:
            first, last = fit_imitation(learner.actor, data, args, args.imitate_steps, bar)
        n = int(new["ok"].numel())
        state["imitation_actuations"] = state.get("imitation_actuations", 0) + n
        log_entry(state, log_path, dict(kind="imitation", round=rnd, rolled_in_by="opposition" if expert else "actor",
                                        env_actuations=state["env_actuations"], imitation_actuations=n,
                                        rollin_dr=dr, unstable=unstable, loss_first=first, loss_last=last,
                                        wall_s=time.perf_counter() - t0))
        print(f"imitation round {rnd} (rolled in by {'opposition' if expert else 'the actor'}): {n:,} env-"
              f"actuations, roll-in DR {dr:.4f}, {unstable} unstable; loss {first:.4f} -> {last:.4f}")
    learner.actor_targ.load_state_dict(learner.actor.state_dict())
    ctrl.reset()


# -------------------------------------------------------------------------------------------------
# Checkpoints: one dict, written atomically, read with weights_only=True
# -------------------------------------------------------------------------------------------------
def rng_state(rng):
    return dict(torch=torch.get_rng_state(),
                cuda=torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
                numpy=rng.bit_generator.state, python=random.getstate())


def set_rng_state(s, rng):
    torch.set_rng_state(s["torch"])
    if s["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])
    rng.bit_generator.state = s["numpy"]
    random.setstate((s["python"][0], tuple(s["python"][1]), s["python"][2]))


def _atomic_save(obj, path):
    S.atomic_write(path, lambda tmp: torch.save(obj, tmp), fsync=True)


def save_checkpoint(path, args, state, learner, rng):
    """Everything but the replay buffer (a few MB on mfu: small enough to commit)."""
    _atomic_save(dict(format=FORMAT, args=asdict(args), state=state, learner=learner.state_dict(),
                      rng=rng_state(rng)), path)


def buffer_stamp(args, state):
    return dict(run=args.run_name, episode=state["episode"], updates=state["updates"],
                env_actuations=state["env_actuations"])


def save_buffer(path, buffer, stamp):
    _atomic_save(dict(format=FORMAT + "-buffer", stamp=stamp, buffer=buffer.state_dict()), path)


def load_buffer(path, buffer, stamp, device):
    """Fill `buffer` from `path` if it was written at exactly this point of this run; else False."""
    if not os.path.isfile(path):
        return False
    try:
        b = P.read_checkpoint(path, "replay buffer")
    except P.CheckpointError:
        print(f"note: {path} is unreadable; the buffer refills")
        return False
    if not isinstance(b, dict) or b.get("format") != FORMAT + "-buffer" or b.get("stamp") != stamp:
        print(f"note: {path} was written at another point ({b.get('stamp') if isinstance(b, dict) else '?'}); "
              "the buffer refills")
        return False
    buffer.load_state_dict(b["buffer"], device)
    return True


def flush_due(args, episode):
    return bool(args.buffer_flush_every) and episode % args.buffer_flush_every == 0


def load_checkpoint(path, allow_pickle=False):
    if not os.path.isfile(path):
        raise ConfigError(f"no checkpoint to resume at {path}")
    ckpt = P.read_checkpoint(path, "checkpoint", allow_pickle, pickle_hint="pass --allow-pickle if you trust it")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ConfigError(f"{path} is not a {FORMAT} checkpoint")
    return ckpt


def plot_curve(history, path):
    """DR (training episodes with their exploration noise, and noise-free evaluations), return,
    critic loss and Q, and the actor's penalty terms against env-actuations of experience."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr, ev, fl = ([h for h in history if h["kind"] == k] for k in ("train", "eval", "flush"))
    col = lambda rows, k: np.array([h.get(k, np.nan) if h.get(k) is not None else np.nan for h in rows], float)
    x = lambda rows: col(rows, "env_actuations") / 1e3
    fig, ax = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    ax[0, 0].plot(x(tr), 100 * col(tr, "dr"), ".-", label="training episodes (with noise)")
    ax[0, 0].plot(x(ev), 100 * col(ev, "dr"), "o", label="evaluation episodes (no noise)")
    ax[0, 0].axhline(0, color="0.6", lw=0.8)
    ax[0, 1].plot(x(tr), col(tr, "return"), ".-", label="return (sum of rewards, mean over envs)")
    for k in ("critic_loss", "q", "q_pi"):
        ax[1, 0].plot(x(tr), col(tr, k), ".-", label=k)
    for k in ("temporal", "spatial", "mean", "energy", "noise"):
        ax[1, 1].semilogy(x(tr), col(tr, k), "k--" if k == "noise" else ".-",
                          label="exploration std" if k == "noise" else k)
    for a, y in zip(ax.flat, ("drag reduction (%)", "return", "critic", "actor penalty terms (raw a)")):
        for h in fl:
            a.axvline(h["env_actuations"] / 1e3, color="0.8", lw=0.8, ls=":")
        a.set(xlabel="env-actuations (thousands)", ylabel=y)
        a.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -------------------------------------------------------------------------------------------------
# Training
# -------------------------------------------------------------------------------------------------
def setup(argv):
    cli = parse_cli(argv)
    device = S.pick_device(cli.device)
    ckpt = None
    if cli.resume:
        if not cli.run_name:
            raise ConfigError("--resume needs the --run-name of the run to continue")
        ckpt = load_checkpoint(os.path.join(cli.runs_dir, cli.run_name, "checkpoint.pt"), cli.allow_pickle)
        try:
            args = Args(**ckpt["args"])
        except TypeError as e:
            raise ConfigError(f"checkpoint settings do not fit this version of pretrain_marl.py ({e})") from None
        args.resume, args.device, args.threads, args.runs_dir = True, cli.device, cli.threads, cli.runs_dir
        args.learner_compile, args.compile_cache = cli.learner_compile, cli.compile_cache
        args.overlap_updates, args.learner_unroll = cli.overlap_updates, cli.learner_unroll
        args.critic_channels_last = cli.critic_channels_last
        args.time_budget = cli.time_budget
        args.run_name = cli.run_name   # a run folder copied under another name writes where it now is
        if cli.episodes is not None:
            if cli.episodes < ckpt["state"]["episode"]:
                raise ConfigError(f"--episodes {cli.episodes} < {ckpt['state']['episode']} already done")
            args.episodes = cli.episodes
    else:
        args = cli
    cfg = resolve(args, device)
    path = os.path.join(args.runs_dir, args.run_name, "checkpoint.pt")
    if not args.resume and os.path.exists(path):
        raise ConfigError(f"{path} exists: pass --resume to continue it or choose another --run-name")
    return args, cfg, device, ckpt


def set_up_envs(args, cfg, device, dtype):
    """(flow, bank, bank path, compile seconds): B flows in one batch, compiled and captured on CUDA
    (timed), and the bank of initial fields (spun up first when there is none)."""
    flow = S.Channel(cfg, batch=args.envs, device=device, dtype=dtype)
    compile_s = None
    if device.type == "cuda":   # compile and capture now, timed (every use of the flow starts with a reset)
        t0 = time.perf_counter()
        flow.advance(1)
        flow.pop_log()
        torch.cuda.synchronize()
        compile_s = time.perf_counter() - t0
        print(f"solver compile + graph capture + first step: {compile_s:.1f} s")
    bpath = bank_path(args, cfg)
    if not os.path.isfile(bpath):
        spin_up_bank(flow, args, bpath)
    bank = load_bank(bpath, cfg, device, dtype)
    print(f"bank {bpath}: {bank['u'].shape[0]} member(s) for {args.envs} envs, each episode start rolled by a random "
          "whole number of cells in x and y")
    return flow, bank, bpath, compile_s


def restore(args, ckpt, learner, buffer, rng, sha, bpath, buf_path, device) -> dict:
    """The run's state from a checkpoint: learner, RNG, counters, and the replay buffer where this
    machine still has it (else the refill, logged as a flush)."""
    learner.load_state_dict(ckpt["learner"])
    state = ckpt["state"]
    set_rng_state(ckpt["rng"], rng)
    if state["bank_sha256"] != sha:
        raise ConfigError(f"bank {bpath} is not the one this run started from (sha256 {sha[:12]} != "
                          f"{state['bank_sha256'][:12]})")
    stamp = buffer_stamp(args, state)
    if load_buffer(buf_path, buffer, stamp, device):
        how = f"its replay buffer from {buf_path} ({buffer.size} windows)"
    elif flush_due(args, state["episode"]):
        how = "at a flush boundary of its schedule (empty buffer)"
    else:   # a fresh machine: the refill is the flush that the uninterrupted run did not make
        how = "without its replay buffer: refilled from here (logged as a flush)"
        state["history"].append(dict(kind="flush", episode=state["episode"], reason="resumed without buffer",
                                     env_actuations=state["env_actuations"]))
    print(f"resumed at episode {state['episode']} ({state['updates']} updates, "
          f"{state['env_actuations']:,} env-actuations) {how}")
    return state


def write_summary(args, cfg, device, state, ev, stopped, dpdx0, bpath, sha, train_wall, setup_s, compile_s,
                  run_dir) -> dict:
    """summary.json: what the run has done over all its invocations, and this invocation's times."""
    B, E, tu = args.envs, args.episode_actuations, args.steps_per_actuation * cfg.dt
    tr = [h for h in state["history"] if h["kind"] == "train"]
    tot = lambda k: sum(h[k] for h in tr)
    summary = dict(
        run=args.run_name, preset=args.preset, device=str(device),
        device_name=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        torch=torch.__version__, grid=[cfg.nx, cfg.ny, cfg.nz], patches=[cfg.ny // 4, cfg.nx // 4], envs=B,
        episodes=state["episode"], episodes_planned=args.episodes, complete=not stopped,
        env_actuations=state["env_actuations"], time_units=state["env_actuations"] * tu, updates=state["updates"],
        dpdx0=dpdx0, bank=os.path.basename(bpath), bank_sha256=sha,
        final_eval_dr=ev["dr"] if ev else None, final_eval_net_saving=ev["net_saving"] if ev else None,
        best_eval_dr=state["best_eval_dr"] if math.isfinite(state["best_eval_dr"]) else None,
        last_train_dr=tr[-1]["dr"] if tr else None, wall_s_this_invocation=train_wall,
        setup_s_this_invocation=setup_s, compile_s_this_invocation=compile_s,
        wall_s_all_invocations=tot("wall_s") + sum(h["wall_s"] for h in state["history"] if h["kind"] == "eval"),
        env_steps_per_s=tot("wall_s") and B * E * args.steps_per_actuation * len(tr) / tot("wall_s"),
        actuations_per_s=tot("wall_s") and B * E * len(tr) / tot("wall_s"),
        env_only_steps_per_s=tot("env_s") and B * E * args.steps_per_actuation * len(tr) / tot("env_s"),
        ms_per_update=1e3 * tot("update_s") / max(1, state["updates"]), args=asdict(args))
    S.write_json(os.path.join(run_dir, "summary.json"), summary)
    return summary


def experience_line(args, cfg) -> str:
    """The run's planned experience and replay ratio, in one line."""
    B, E = args.envs, args.episode_actuations
    n_act = args.episodes * B * E
    tu = args.steps_per_actuation * cfg.dt
    return (f"experience: {args.episodes} episodes x {B} envs x {E} actuations = {n_act:,} env-actuations = "
            f"{n_act * tu:,.0f} time units ({E * tu:.1f} per episode, {n_act * args.steps_per_actuation:,} "
            f"env solver steps); {args.updates_per_env_actuation * B:g} updates per batch actuation, each of "
            f"{args.batch_size} x {args.seq_len} rows: replay ratio "
            f"{args.updates_per_env_actuation * args.batch_size * args.seq_len:.1f}")


def train_entry(args, ep, state, m, noise, buffer, wall) -> dict:
    """The log line of a training episode: its return, DR, losses, counters and speeds."""
    B, E = args.envs, args.episode_actuations
    return dict(kind="train", episode=ep + 1, env_actuations=state["env_actuations"],
                **{"return": m["ret"]}, dr=m["dr"], net_saving=m["net_saving"], noise=noise,
                random_actuations=m["random"], updates=state["updates"], buffer=buffer.size,
                overlap_updates=args.overlap_updates,
                unstable=m["unstable"],
                **{k: m[k] for k in ("critic_loss", "q", "actor_loss", "q_pi", "temporal", "spatial",
                                     "mean", "energy") if k in m},
                wall_s=wall, env_s=m["t_env"], update_s=m["t_upd"],
                env_steps_per_s=B * E * args.steps_per_actuation / wall, actuations_per_s=B * E / wall,
                ms_per_update=1e3 * m["t_upd"] / max(1, m["n_updates"]))


def save_actor(path, learner, args, cfg, state, dr, ns, final, stage="marl-pretrain"):
    """The actor in policy.py's format, with what it was trained on and how it measured."""
    P.save_policy(path, learner.actor, dict(
        command=" ".join(sys.argv), git_commit=S.git_commit(), stage=stage, run=args.run_name,
        imitation_actuations=state.get("imitation_actuations", 0),
        preset=args.preset, episodes=state["episode"], grid=[cfg.ny, cfg.nx], patches=[cfg.ny // 4, cfg.nx // 4],
        measured_dr=dr, measured_net_saving=ns, measured_on="one noise-free training-length episode",
        final=final, dpdx0=state["dpdx0"], env_actuations=state["env_actuations"], updates=state["updates"],
        reset_every=args.reset_every, steps_per_actuation=args.steps_per_actuation, bank_sha256=state["bank_sha256"]))


def log_entry(state, log_path, entry):
    """One line of the history: in the checkpoint's state and appended to log.jsonl."""
    state["history"].append(entry)
    with open(log_path, "a") as f:
        f.write(json.dumps(entry) + "\n")


def evaluate_actor(flow, ctrl, bank, rng, args, state, log_path) -> dict:
    """One noise-free training-length episode of all the envs, logged as an eval line."""
    t0 = time.perf_counter()
    m = run_episode(flow, ctrl, bank, rng, args, state["dpdx0"])
    entry = dict(kind="eval", episode=state["episode"], env_actuations=state["env_actuations"], dr=m["dr"],
                 net_saving=m["net_saving"], **{"return": m["ret"]}, unstable=m["unstable"],
                 wall_s=time.perf_counter() - t0)
    log_entry(state, log_path, entry)
    return entry


def exploration_noise(args, state) -> float:
    """The Gaussian exploration sigma: noise_start -> noise_end, exponential in env-actuations."""
    prog = min(1.0, state["env_actuations"] / max(1, args.noise_decay_actuations))
    return args.noise_start * (args.noise_end / args.noise_start) ** prog if args.noise_start > 0 else 0.0


def keep_best(ev, learner, args, cfg, state, run_dir, final=False):
    """policy_best.pt: the actor of the best noise-free evaluation so far."""
    if ev["dr"] > state["best_eval_dr"]:
        state["best_eval_dr"] = ev["dr"]
        save_actor(os.path.join(run_dir, "policy_best.pt"), learner, args, cfg, state, ev["dr"], ev["net_saving"],
                   final)


def train_episodes(args, cfg, flow, ctrl, bank, rng, learner, buffer, state, run_dir) -> bool:
    """The training loop of this invocation: episodes until the schedule or --time-budget ends
    (at an episode boundary); True when stopped by the budget."""
    from tqdm import tqdm
    E = args.episode_actuations
    log_path, ckpt_path = os.path.join(run_dir, "log.jsonl"), os.path.join(run_dir, "checkpoint.pt")
    bar = tqdm(total=args.episodes * E, initial=state["episode"] * E, unit="act", desc="marl")
    est, est_eval, stopped, done_here = None, None, False, 0
    while state["episode"] < args.episodes:
        ep = state["episode"]
        last = ep + 1 == args.episodes       # the final evaluation (train) stands for this one's
        eval_due = bool(args.eval_every) and (ep + 1) % args.eval_every == 0 and not last
        if args.time_budget and done_here:   # every invocation trains at least one episode
            # the episode, an evaluation (a noise-free episode: the environments' part alone), the writes
            need = 1.15 * (est + est_eval * (eval_due or last)) + 15
            if time.perf_counter() - T_START + need > args.time_budget:
                stopped = True
                break
        if flush_due(args, ep) and ep > 0:
            buffer.clear()
            log_entry(state, log_path, dict(kind="flush", episode=ep, reason="schedule",
                                            env_actuations=state["env_actuations"]))
        noise = exploration_noise(args, state)
        t0 = time.perf_counter()
        m = run_episode(flow, ctrl, bank, rng, args, state["dpdx0"], noise, learner, buffer, state, bar)
        wall = time.perf_counter() - t0
        est, est_eval, done_here = wall, m["t_env"], done_here + 1
        state["episode"] = ep + 1
        entry = train_entry(args, ep, state, m, noise, buffer, wall)
        log_entry(state, log_path, entry)
        bar.set_postfix(ep=ep + 1, dr=f"{m['dr']:.3f}", noise=f"{noise:.3f}",
                        sps=f"{entry['env_steps_per_s']:.0f}", upd=state["updates"])
        if eval_due:
            keep_best(evaluate_actor(flow, ctrl, bank, rng, args, state, log_path), learner, args, cfg, state,
                      run_dir)
        if (ep + 1) % args.save_every == 0 and ep + 1 < args.episodes:
            save_checkpoint(ckpt_path, args, state, learner, rng)
            plot_curve(state["history"], os.path.join(run_dir, "training_curve.png"))
    bar.close()
    return stopped


def train(args, cfg, device, ckpt):
    S.set_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    run_dir = os.path.join(args.runs_dir, args.run_name)
    os.makedirs(run_dir, exist_ok=True)
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    grid, B = (cfg.ny, cfg.nx), args.envs
    print(f"run {run_dir}: preset {args.preset}, grid {cfg.nx}x{cfg.ny}x{cfg.nz}, {cfg.ny // 4}x{cfg.nx // 4} "
          f"patches, {B} envs, device {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))

    flow, bank, bpath, compile_s = set_up_envs(args, cfg, device, dtype)

    # --- learner, buffer, controller; state that a checkpoint carries ---
    learner = Learner(args, grid, device, dtype)
    buffer = SequenceBuffer(args.buffer_size)
    ctrl = P.GRUController(learner.actor, B, grid, reset_every=args.reset_every)
    ckpt_path, buf_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "buffer.pt")
    sha = S.file_sha256(bpath)
    state = dict(episode=0, updates=0, credit=0.0, env_actuations=0, dpdx0=args.dpdx0, best_eval_dr=-math.inf,
                 bank_sha256=sha, history=[])
    if ckpt:
        state = restore(args, ckpt, learner, buffer, rng, sha, bpath, buf_path, device)
    elif state["dpdx0"] == 0:
        state["dpdx0"] = measure_dpdx0(flow, bank, rng, args)
    log_path = os.path.join(run_dir, "log.jsonl")
    with open(log_path, "w") as f:   # the log is the checkpoint's history: a killed run's tail goes
        f.writelines(json.dumps(h) + "\n" for h in state["history"])
    if args.imitate_opposition and not ckpt:
        imitate_opposition(flow, ctrl, bank, rng, args, learner, state, log_path)
        if args.episodes:   # (with --episodes 0 the final evaluation below measures it)
            ev = evaluate_actor(flow, ctrl, bank, rng, args, state, log_path)
            save_actor(os.path.join(run_dir, "policy_imitation.pt"), learner, args, cfg, state, ev["dr"],
                       ev["net_saving"], True, stage="opposition-imitation")
            print(f"imitation actor: noise-free episode DR {ev['dr']:.4f} -> {run_dir}/policy_imitation.pt")
    print(experience_line(args, cfg))

    t_start = time.perf_counter()
    setup_s = t_start - T_START
    stopped = train_episodes(args, cfg, flow, ctrl, bank, rng, learner, buffer, state, run_dir)
    train_wall = time.perf_counter() - t_start

    # --- the end of this invocation: a final noise-free evaluation once all episodes are done ---
    save_checkpoint(ckpt_path, args, state, learner, rng)   # before the final evaluation, whose draws
    if args.save_buffer:                                     # a resumed run must not see
        save_buffer(buf_path, buffer, buffer_stamp(args, state))
    ev = None
    if not stopped:
        ev = evaluate_actor(flow, ctrl, bank, rng, args, state, log_path)
        keep_best(ev, learner, args, cfg, state, run_dir, final=True)
    plot_curve(state["history"], os.path.join(run_dir, "training_curve.png"))   # once, with the final evaluation
    stage = "marl-pretrain" if args.episodes else "opposition-imitation"
    if args.episodes and args.imitate_opposition:
        stage += ", warm-started by opposition imitation"
    save_actor(os.path.join(run_dir, "policy.pt"), learner, args, cfg, state, ev["dr"] if ev else None,
               ev["net_saving"] if ev else None, not stopped, stage)
    summary = write_summary(args, cfg, device, state, ev, stopped, state["dpdx0"], bpath, sha, train_wall,
                            setup_s, compile_s, run_dir)
    speed = (f"{summary['env_steps_per_s']:.0f} env-steps/s = {summary['actuations_per_s']:.1f} env-actuations/s "
             f"overall ({summary['env_only_steps_per_s']:.0f} env-steps/s in the solver + policy alone), "
             f"{summary['ms_per_update']:.1f} ms per update")
    if stopped:
        print(f"stopped by --time-budget {args.time_budget:g} s at episode {state['episode']} of {args.episodes} "
              f"({state['env_actuations']:,} env-actuations); {speed}; continue with --run-name {args.run_name} "
              "--resume")
    else:
        print(f"done: eval DR {ev['dr']:.4f}, net saving {ev['net_saving']:.4f}; {speed}; policy in "
              f"{run_dir}/policy.pt")
    return 0


def main(argv=None):
    global T_START
    T_START = time.perf_counter()   # --time-budget counts the whole invocation: set-up and compilation too

    def run():
        args, cfg, device, ckpt = setup(argv)
        S.load_compile_cache(args.compile_cache)
        try:
            return train(args, cfg, device, ckpt)
        finally:   # after an interrupt too: what was compiled is kept
            S.save_compile_cache(args.compile_cache)
    return S.report_errors(run, ConfigError, P.CheckpointError,
                           interrupted="interrupted: the last checkpoint.pt in the run folder (saved at an episode's "
                                       "end) continues with --resume")


if __name__ == "__main__":
    sys.exit(main())
