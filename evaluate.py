"""evaluate.py: the paper's four-case comparison on the evaluation domain (Table tab:dr).

It also gathers the statistics behind every figure of the Results section, for analyze.py.

All controllers start from one turbulent field and run side by side in the solver's batch
dimension: noctrl (w_w = 0), opposition (w_w = -w'(z_d), Choi et al. 1994, re-sensed every solver
step), gru_marl (the policy trained on the minimal flow unit, applied unchanged, acting once per
50-step interval) and es (the same policy after refinement), plus any --policy NAME=PATH. Each
case is averaged over its own window after a common settling period: 500 t.u. for the learnt
controllers, 100 t.u. for the baselines, as in the paper.

Launch:
    # GPU, the paper's evaluation domain (256x256x100) from a developed field on that grid (README,
    # step 1); gru_marl and es default to policies/gru_marl_mfu.pt and policies/gru_marl_es_paper.pt
    python evaluate.py --preset paper --init runs/fields/paper_field.h5 \
        --es runs/es_paper_dr_seed0/policy_deployed.pt --run-name eval_paper
    python analyze.py runs/eval_paper                                            # figures, tables
    # the transfer gap: the same cases on the minimal flow unit the policy was trained on
    python evaluate.py --preset mfu --init runs/fields/mfu_field.h5 --run-name eval_mfu
    # a run cut short (wall-clock limit, --stop-after) continues to the same numbers
    python evaluate.py --run-name eval_paper --resume
    # a run folder holding a previous run (finished or not) is refused; --overwrite starts it afresh
    # tiny CPU demo from the shipped turbulent demo-grid field (32x32x48)
    python evaluate.py --preset demo --device cpu --init data/demo_field.h5 --window-learnt 4.25 \
        --window-baseline 2.125 --block-min 0.5 --run-name eval_demo     # 48 s on 2 cores (noctrl and
        # opposition: the learnt cases are skipped while no policies are shipped)
    # without --init a laminar trip is spun up first (--spinup-time, default 300 t.u.): the slow fallback
    python evaluate.py --help                                                    # every flag

Outputs (RUNS_DIR/NAME/, runs/NAME by default; every file written atomically, temp then os.replace):
    summary.json          settings, schedule, timing, the initial field's content checksum
                          (init_sha256, as refine_es.py records it), and per case: DR with its block
                          standard error, u_tau, Re_tau_eff, P_p, W_w, KE flux, E, net saving,
                          momentum residual, actuation rms, saturated fraction, status; a learnt
                          case also its policy file's sha256 and its weights' (policy.weights_sha256)
    tab_dr.md             Table tab:dr as in the paper (DR, u_tau, Re_tau_eff) + an extended table
    stats_<case>.h5       the input schema of analyze.py (its module docstring), one per case
    init_field.h5         the spun-up initial field (only when a spin-up ran; reuse with --init)
    es_log.jsonl, es_summary.json   copied from beside the es checkpoint when refine_es.py left them
                          there, so that analyze.py can draw the refinement curve
    checkpoint.pt         every --save-every actuations and on --stop-after; removed once
                          the run is complete
    final_fields.h5       the last state of the cases still in the batch (--save-fields)

Definitions (code units: H = U_b = rho = 1; <.> = plane and window average):
    DR = 1 - <dpdx>/<dpdx>_0; u_tau = sqrt(<tau_w>) from each flow's own mean wall shear;
    Re_tau_eff = u_tau/nu; P_p = -<dpdx U_b>; W_w = -<w_w p_wall> (the solver's wall_power, the
    formula of the paper's Eq. powers); KE flux <w_w^3>/2 (reported, not part of E); E = P_p - W_w/H,
    the work the actuation does on the fluid (+<w_w p_wall> = -W_w by the solver's KE budget)
    charged, as the paper means it (policy.expenditure); net saving (E_0 - E)/E_0; momentum
    residual |<tau_w> + <dpdx> H| / (-<dpdx> H).
    Scalars are per-step values from the solver averaged over each actuation interval (50 steps);
    those interval means are the time series and the samples of the standard error.
    Block standard error: non-overlapping blocks of L samples, L = max(--block-min (default one
    eddy turnover h/u_tau ~ 15.6 t.u.), L_opt), L_opt the first blocking level (L = 2^k samples)
    where the block estimate has reached its plateau by the criterion of Lee et al. (2011, PRE
    83, 066706; the 'pyblock' rule) L^3 > 2 n (SE_L / SE_1)^4, i.e. where the bias of blocks too
    short (~ tau_int / L) drops below the statistical error of the estimate (~ sqrt(L / n)).
    The noctrl uncertainty is propagated into every DR s.e., treating the two windows as
    independent (they share only the initial field, forgotten after the settling period):
    se(DR)^2 = (se/<dpdx>_0)^2 + (<dpdx> se_0 / <dpdx>_0^2)^2. The noctrl row reports se_0/|<dpdx>_0|.
Detection-plane statistics of the flow (joint PDF, quadrants, spectra) are sampled with the mean
profiles, every --stats-every solver steps. That number must be 1 or coprime with
--steps-per-actuation, so that the samples fall evenly on every phase of the actuation hold: a
controller that holds its wall field for 50 steps leaves the flow at the instant it senses unlike
its time average (the GRU-MARL actor's <u'w'>+ at the plane is ~2x the time average there). What the
controllers do with what they sense (policy map, correlations of w_w with u' and w', the actions, the
snapshots, and w_w's averages over y and over x with its variance, kept for every interval) is sampled once
per actuation, at the moment they sense (u', w') and set w_w (then held
for the interval); so are the quadrants of pdf/quadrant_sensed. Co-location: u' is sensed on x faces,
w' and w_w at cell centres in x and y; for every joint statistic (PDF, quadrants, policy map,
correlations) u' is averaged to the cell centre, u'_c = (u'_i + u'_{i-1})/2, as the solver's
Statistics does; spectra and snapshots use u' as sensed. (u' and w' sit half a cell apart in z
as well, zc[k-1] and zf[k], which is the solver's and the paper's detection plane; z_det = zf[k].)
Accumulators live on the device in float64; the loop synchronises with the host once per
actuation (health, progress).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

import policy as P
import solver as S

HERE = os.path.dirname(os.path.abspath(__file__))


# ----------------------------------------------------------------------------- configuration
num = S.number


@dataclass
class Config:
    # --- run -------------------------------------------------------------------------------------
    preset: str = S.option("paper", "solver preset of the evaluation domain: paper (256x256x100), mfu (64x64x100), "
                           "demo (32x32x48)", choices=tuple(S.PRESETS))
    run_name: str = S.option("", "run folder RUNS_DIR/NAME (default: eval__PRESET__TIME); with --resume, the run "
                             "to continue")
    runs_dir: str = S.option("runs", "parent folder of the run folders")
    init: str = S.option("", "initial field, an HDF5 written by solver.py (member --init-member is used); a field on "
                         "a coarser wall-parallel grid that divides this one is tiled (and spun up). Empty: laminar "
                         "trip spun up for --spinup-time time units, a slow fallback")
    init_member: int = S.option(0, "batch member of the --init file to start from")
    spinup_time: float = S.option(-1.0, "uncontrolled time units run before the evaluation starts; -1 = auto: 0 for "
                                  "an --init field on this grid, 300 for a laminar trip or a tiled field")
    seed: int = S.option(0, "seed of the laminar trip and of the tiling noise")
    device: str = S.option("auto", "cuda, cuda:N, cpu or auto (cuda when available)", type=S.device_name)
    dtype: str = S.option("auto", "float32, float64 or auto (float32 on CUDA, float64 on CPU); the networks run in "
                          "float32", choices=("auto", "float32", "float64"))
    threads: int = S.option(1, S.THREADS_HELP, type=num(int, lo=0))
    eager: bool = S.option(False, "no torch.compile / CUDA graphs (debugging; much slower on GPU)")
    compile_cache: str = S.option("", S.COMPILE_CACHE_HELP)
    compile: bool = S.option(False, "torch.compile the solver on the CPU as well (on CUDA it is on unless --eager): "
                             "mfu float32, 2 threads, 17.5 ms a flow-step against 101 eager (BENCHMARKS.md, CPU), after ~40 s of "
                             "compiling")
    resume: bool = S.option(False, "continue RUNS_DIR/NAME/checkpoint.pt with its saved settings (only --run-name, "
                            "--runs-dir, --save-every, --stop-after, --save-fields, --compile-cache, --progress, --device and "
                            "--threads are taken from the command line)")
    overwrite: bool = S.option(False, "start afresh in a run folder that holds a previous run (finished or not), "
                               "removing its files")
    save_every: int = S.option(200, "write RUNS_DIR/NAME/checkpoint.pt every this many actuations (0: only when "
                               "stopping early)")
    stop_after: int = S.option(0, "stop after this many actuations of this invocation, checkpointing, to continue "
                               "with --resume (0: run to the end; SIGTERM also stops, after the current interval)")
    save_fields: bool = S.option(False, "write final_fields.h5 at the end")
    progress: bool = S.option(True, "tqdm progress bar over actuations")
    drop_finished: bool = S.option(True, "restart the batch without members whose window has ended (or that "
                                   "diverged), so they cost nothing (one recompile on GPU)")
    # --- grid (0 / -1 keep the preset's) ---------------------------------------------------------
    nx: int = S.option(0, "override the preset's streamwise cells (0 keeps it)")
    ny: int = S.option(0, "override the preset's spanwise cells (0 keeps it)")
    nz: int = S.option(0, "override the preset's wall-normal cells (0 keeps it)")
    det_index: int = S.option(-1, "detection plane, CaNS 1-based index k (u at zc[k-1], w at zf[k]); -1 keeps the "
                              "preset's, which must then fit --nz")
    # --- the cases -------------------------------------------------------------------------------
    gru_marl: str = S.option("", "policy of the gru_marl case (default: policies/gru_marl_mfu.pt, skipped with a "
                             "note if absent; an explicit path must exist)")
    es: str = S.option("", "policy of the es case (default: policies/gru_marl_es_paper.pt, skipped with a note if "
                       "absent; an explicit path must exist)")
    policy: list = S.option([], "extra learnt case NAME=PATH (repeatable); evaluated over --window-learnt",
                            action="append", metavar="NAME=PATH")
    cases: str = S.option("", "comma-separated cases to run, noctrl required (default: noctrl,opposition,gru_marl,es "
                          "and every --policy; a named case whose checkpoint is missing is an error)")
    opposition_alpha: float = S.option(1.0, "opposition gain: w_w = -alpha w'(z_d)")
    opposition_every: int = S.option(1, "re-sense and re-set the opposition wall field every N solver steps inside "
                                     "each actuation interval (1 = continuous, as in Choi et al. 1994; 0 = once per "
                                     "interval, held like the learnt controllers: held, the law bursts after ~45 "
                                     "t.u. on both the mfu and the paper z-grid and diverged on the paper domain, "
                                     "see VALIDATION.md). It must divide --steps-per-actuation")
    reset_every: int = S.option(16, "zero the GRU hidden state every K actuations, as in training (0 = never)")
    # --- windows and statistics ------------------------------------------------------------------
    steps_per_actuation: int = S.option(50, "solver steps per actuation interval (50 x dt 0.0085 = 0.425 t.u., "
                                        "dt+ ~ 5)")
    settle: float = S.option(-1.0, "settling time units after the start, not averaged; -1 = 8 actuation intervals, "
                             "as in the ES")
    window_learnt: float = S.option(500.0, "averaging window of the learnt controllers, time units after settling")
    window_baseline: float = S.option(100.0, "averaging window of noctrl and opposition, time units after settling")
    stats_every: int = S.option(11, "solver steps between samples of the mean profiles and of the detection plane's "
                                "PDF, quadrants and spectra; 1 or coprime with --steps-per-actuation, so that every "
                                "phase of the actuation hold is sampled alike")
    block_min: float = S.option(15.6, "shortest block of the DR standard error, time units (one eddy turnover "
                                "h/u_tau)")
    pdf_bins: int = S.option(80, "bins per axis of the joint PDF of (u', w')")
    pdf_range_u: float = S.option(8.0, "joint-PDF bins span |u'| <= this many u_tau of the initial field (fixed in "
                                  "code units)")
    pdf_range_w: float = S.option(5.0, "the same for |w'|")
    map_bins: int = S.option(24, "bins per axis of the conditional policy map")
    map_range_u: float = S.option(6.0, "policy-map bins span |u'| <= this many u_tau")
    map_range_w: float = S.option(3.0, "policy-map bins span |w'| <= this many u_tau")
    action_bins: int = S.option(50, "histogram bins of the raw decisions on [-1, 1]")
    snapshots: int = S.option(4, "instantaneous (w_w, u', w') planes stored per case, evenly spaced over its window")


RESUME_OVERRIDES = ("run_name", "runs_dir", "resume", "overwrite", "save_every", "stop_after", "save_fields", "compile_cache",
                    "progress", "device", "threads")
# settings of checkpoints written before the flags were renamed: old name -> new name
OLD_NAMES = dict(domain="preset", steps_per_action="steps_per_actuation", checkpoint_every="save_every",
                 spinup="spinup_time")
# what a run leaves in its folder (a folder holding any of them is a previous run's); checkpoint.pt resumes
RUN_OUTPUTS = ("summary.json", "tab_dr.md", "stats_*.h5", "checkpoint.pt", "init_field.h5", "final_fields.h5",
               "es_log.jsonl", "es_summary.json")
CHECKPOINT_KEYS = ("config", "it", "t", "nstep", "rows", "u_tau_ref", "died", "elapsed", "cases", "fields", "alive",
                   "acc", "rng", "controllers")


def parse_args(argv=None) -> Config:
    return S.parse_config(Config, argv, __doc__)[0]


def saved_config(config: dict) -> dict:
    """A checkpoint's settings in this version's names (an earlier checkpoint's domain is preset,
    its out folder gives way to the command line's run folder, its det_index 0 kept the preset's)."""
    config = dict(config)
    for old, new in OLD_NAMES.items():
        if old in config:
            config.setdefault(new, config.pop(old))
    config.pop("out", None)
    if config.get("det_index") == 0:
        config["det_index"] = -1
    return config


def check_settings(cfg: Config):
    """Every number in range, before anything is read or written (also for settings that did not
    come through the command line, e.g. a resumed run's)."""
    flag = lambda k: "--" + k.replace("_", "-")  # noqa: E731
    for k in ("steps_per_actuation", "stats_every", "pdf_bins", "map_bins", "action_bins"):
        if getattr(cfg, k) < 1:
            raise EvalError(f"{flag(k)} {getattr(cfg, k)}: must be >= 1")
    for k in ("init_member", "reset_every", "nx", "ny", "nz", "snapshots", "save_every", "stop_after"):
        if getattr(cfg, k) < 0:
            raise EvalError(f"{flag(k)} {getattr(cfg, k)}: must be >= 0")
    if cfg.det_index < 1 and cfg.det_index != -1:
        raise EvalError(f"--det-index {cfg.det_index}: must be >= 1 (or -1, the preset's)")
    if cfg.eager and cfg.compile:
        raise EvalError("--eager and --compile contradict each other: choose one")
    for k in ("spinup_time", "settle"):
        v = getattr(cfg, k)
        if not (v == -1 or 0 <= v < math.inf):
            raise EvalError(f"{flag(k)} {v:g}: must be >= 0 (or -1, auto)")
    if cfg.opposition_every < 0 or (cfg.opposition_every and cfg.steps_per_actuation % cfg.opposition_every):
        raise EvalError(f"--opposition-every {cfg.opposition_every} must divide --steps-per-actuation "
                        f"{cfg.steps_per_actuation}")
    if cfg.stats_every > 1 and math.gcd(cfg.stats_every, cfg.steps_per_actuation) > 1:
        raise EvalError(f"--stats-every {cfg.stats_every} shares a factor with --steps-per-actuation "
                        f"{cfg.steps_per_actuation}: the samples would see only some phases of the actuation "
                        "hold; choose 1 or a number coprime with it (e.g. 11)")
    for k in ("window_learnt", "window_baseline", "block_min", "pdf_range_u", "pdf_range_w",
              "map_range_u", "map_range_w"):
        if not 0 < getattr(cfg, k) < math.inf:
            raise EvalError(f"{flag(k)} {getattr(cfg, k):g}: must be > 0")
    if not math.isfinite(cfg.opposition_alpha):
        raise EvalError("--opposition-alpha must be finite")


class EvalError(Exception):
    """Bad input or a failed reference case: reported as one line, exit status 2."""


# ----------------------------------------------------------------------------- statistics
def block_se(x, dt: float, min_block_time: float) -> dict:
    """Standard error of the mean of a correlated series x (sample spacing dt) by block averaging.

    Block length L = max(ceil(min_block_time / dt), L_opt) samples, where L_opt is the first
    power of two with L^3 > 2 n (SE_L / SE_1)^4 (Lee et al. 2011): (SE_L/SE_1)^2 estimates the
    integrated correlation time, so the rule balances the bias of short blocks against the noise
    of few blocks. 'plateau' is False when no level with >= 4 blocks meets it (window too short for
    the correlation time: the SE is then an underestimate). Needs >= 2 blocks, else se = NaN."""
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    out = dict(se=float("nan"), block_samples=0, block_time=float("nan"), n_blocks=0, opt_samples=0,
               plateau=False)
    if n < 2:
        return out

    def se_at(L):
        nb = n // L
        if nb < 2:
            return float("nan"), nb
        m = x[: nb * L].reshape(nb, L).mean(1)
        return float(m.std(ddof=1) / math.sqrt(nb)), nb

    se1, _ = se_at(1)
    L_opt, L = 0, 1
    while n // L >= 4:
        se_L, _ = se_at(L)
        if se1 > 0 and L**3 > 2 * n * (se_L / se1) ** 4:
            L_opt = L
            break
        L *= 2
    plateau = L_opt > 0
    if not plateau:
        L_opt = max(1, L // 2)  # the largest level with >= 4 blocks
    Lb = max(int(math.ceil(min_block_time / dt - 1e-9)), L_opt, 1)
    se, nb = se_at(Lb)
    out.update(se=se, block_samples=Lb, block_time=Lb * dt, n_blocks=nb, opt_samples=L_opt, plateau=plateau)
    return out


def fold_spectrum(P2, nx: int, ny: int):
    """Mean |rfft2/N|^2 (Ny, Nx//2+1) -> one-sided 2-D (Ny//2+1, Nx//2+1), and 1-D in x and y.

    Parseval: the full two-sided spectrum sums to the variance; folding the negative kx (the
    rfft's missing half, weight 2 except kx = 0 and the Nyquist column) and the negative ky onto
    the positive ones keeps that sum."""
    E = np.array(P2, dtype=np.float64)
    wx = np.full(nx // 2 + 1, 2.0)
    wx[0] = wx[-1] = 1.0
    E = E * wx[None, :]
    E2 = np.zeros((ny // 2 + 1, nx // 2 + 1))
    E2[0] = E[0]
    E2[1: ny // 2] = E[1: ny // 2] + E[ny - 1: ny // 2: -1]
    E2[ny // 2] = E[ny // 2]
    return E2, E2.sum(0), E2.sum(1)


class Accumulators:
    """Every running sum of the evaluation, float64 on the device. Rows are CASES, not batch
    slots: a batch slot adds into its case's row (index_add_ with the slot -> case map), so a
    member can leave the batch without its sums moving. Masks decide what is counted (torch.where,
    never multiplication, so a diverged member's NaN cannot leak in)."""

    MOMENTS = ("n", "u", "w", "act", "u2", "w2", "act2", "uw", "act_u", "act_w")

    def __init__(self, n_cases, n_act, nz, ny, nx, n_snap, bins, device, snap_dtype):
        z = lambda *s: torch.zeros(s, dtype=torch.float64, device=device)  # noqa: E731
        nb, nm, nh = bins["pdf_bins"], bins["map_bins"], bins["action_bins"]
        self.bins = bins
        self.t = dict(
            ts=z(n_act, n_cases, 7),                  # interval means, see TS_KEYS
            dp=z(n_cases, 2),                         # running (sum dpdx, count) in the window: progress bar
            prof=z(n_cases, len(S.Statistics.NAMES), nz), prof_n=z(n_cases),
            mom=z(n_cases, len(self.MOMENTS)),
            # the flow at the detection plane, sampled with the profiles (flow_plane_sums): (points, u'^2, w'^2, u'w')
            pmom=z(n_cases, 4), quad=z(n_cases, 4), quad_n=z(n_cases, 4),
            spec=z(n_cases, 2, ny, nx // 2 + 1),
            pdf=z(n_cases, nb * nb + 1),              # last entry: samples outside the bins
            quad_s=z(n_cases, 4), quad_s_n=z(n_cases, 4),   # the quadrants at the sensing instants
            map_n=z(n_cases, nm * nm + 1), map_sum=z(n_cases, nm * nm + 1),
            act_hist=z(n_cases, nh), act_stats=z(n_cases, 3),   # (count, sum a, count |a| > 0.99)
            snaps=torch.zeros((n_cases, max(n_snap, 1), 3, ny, nx), dtype=snap_dtype, device=device),
            # the wall field of every interval, averaged over y (a function of x) and over x (of y), and its
            # variance: whether the actuation locks into a pattern set by the box (analyze's fig_actuation_xt)
            act_ymean=torch.zeros((n_act, n_cases, nx), dtype=torch.float32, device=device),
            act_xmean=torch.zeros((n_act, n_cases, ny), dtype=torch.float32, device=device),
            act_var=z(n_act, n_cases),
        )

    ACTUATION = ("act_ymean", "act_xmean", "act_var")   # per-interval records a checkpoint may predate
    TS_KEYS = ("dpdx", "tau_w", "wall_power", "ke_flux", "u_bulk", "pumping_power", "cfl")

    def add_interval(self, it, rows, mask, log, stats):
        """The solver's per-step scalars of one actuation interval, and the profile and plane samples
        Statistics took during it (its sums are moved here and zeroed)."""
        t = self.t
        vals = torch.stack([log[k].mean(0) for k in self.TS_KEYS[:5]]
                           + [(-log["dpdx"] * log["u_bulk"]).mean(0), log["cfl"].amax(0)], 1)
        t["ts"][it].index_copy_(0, rows, vals)
        dp = torch.stack([torch.where(mask, vals[:, 0], 0.0), mask.double()], 1)
        t["dp"].index_add_(0, rows, dp)
        sums, n = stats.pop()
        t["prof"].index_add_(0, rows, torch.where(mask[:, None, None], sums, 0.0))
        t["prof_n"].index_add_(0, rows, mask.double() * n)
        self.add_flow_plane(rows, mask, stats.pop_plane())

    def add_flow_plane(self, rows, mask, sums):
        """The flow's plane sums of the batch slots (flow_plane_sums, summed over samples) into their cases."""
        for k, v in sums.items():
            self.t[k].index_add_(0, rows, torch.where(mask.view(-1, *[1] * (v.dim() - 1)), v, 0.0))

    def add_plane(self, rows, mask, u_d, w_d, ww, a=None):
        """One sensing-instant sample per member: u_d, w_d sensed fluctuations (B, Ny, Nx), ww the
        wall velocity they produced, a the raw decisions (B, Py, Px) (NaN / None for baselines):
        the moments and the policy map of what the controllers do, the actions, and the quadrants as
        sensed. The flow's own plane statistics come through add_interval (flow_plane_sums)."""
        t, bins = self.t, self.bins
        u, w, q = u_d.double(), w_d.double(), ww.double()
        uc = 0.5 * (u + torch.roll(u, 1, -1))        # x face -> cell centre, beside w' and w_w
        ny, nx = u.shape[-2:]
        red = lambda f: torch.where(mask, f.sum((-2, -1)), 0.0)  # noqa: E731
        mom = torch.stack([mask.double() * (ny * nx), red(uc), red(w), red(q), red(uc * uc), red(w * w),
                           red(q * q), red(uc * w), red(q * uc), red(q * w)], 1)
        t["mom"].index_add_(0, rows, mom)
        qs, qn = _quadrant_sums(uc, w)
        t["quad_s"].index_add_(0, rows, torch.where(mask[:, None], qs, 0.0))
        t["quad_s_n"].index_add_(0, rows, torch.where(mask[:, None], qn, 0.0))
        # the conditional policy map over fixed code-unit bins, [u' bin, w' bin] order
        nb = bins["map_bins"]
        idx = _bin2d(uc, w, bins["map_u"], bins["map_w"], nb) + rows[:, None, None] * (nb * nb + 1)
        t["map_n"].view(-1).index_add_(0, idx.reshape(-1), mask.double()[:, None, None].expand_as(uc).reshape(-1))
        t["map_sum"].view(-1).index_add_(0, idx.reshape(-1), torch.where(mask[:, None, None], q, 0.0).reshape(-1))
        if a is not None:
            a = a.double()
            ok = torch.isfinite(a) & mask[:, None, None]
            nh = bins["action_bins"]
            ia = torch.where(ok, torch.floor((a + 1.0) * (nh / 2.0)).clamp(0, nh - 1), 0.0).long()
            ia = ia + rows[:, None, None] * nh
            t["act_hist"].view(-1).index_add_(0, ia.reshape(-1), ok.double().reshape(-1))
            a0 = torch.where(ok, a, 0.0)
            st = torch.stack([ok.double().sum((-2, -1)), a0.sum((-2, -1)),
                              (ok & (a0.abs() > 0.99)).double().sum((-2, -1))], 1)
            t["act_stats"].index_add_(0, rows, st)

    def add_actuation(self, it, rows, ww):
        """Interval it's wall field ww (B, Ny, Nx) of the batch slots: its y and x averages and its variance."""
        q = ww.double()
        self.t["act_ymean"][it].index_copy_(0, rows, q.mean(-2).float())
        self.t["act_xmean"][it].index_copy_(0, rows, q.mean(-1).float())
        self.t["act_var"][it].index_copy_(0, rows, (q - q.mean((-2, -1), keepdim=True)).square().mean((-2, -1)))

    def state_dict(self):
        return {k: v.detach().cpu() for k, v in self.t.items()}

    def load_state_dict(self, state):
        for k, v in self.t.items():
            if k in self.ACTUATION and k not in state:
                v.fill_(float("nan"))   # a checkpoint from before they were kept: no actuation/* for this run
                continue
            if k not in state or state[k].shape != v.shape:
                raise EvalError(f"checkpoint accumulator '{k}' missing or of the wrong shape")
            v.copy_(state[k].to(v.device, v.dtype))


def _quadrant_sums(uc, w):
    """(sum of u'w' in Q1..Q4, points in Q1..Q4), each (B, 4) float64; ties u' = 0 or w' = 0 go to the
    positive side."""
    pu, pw = uc >= 0, w >= 0
    quads = (pu & pw, ~pu & pw, ~pu & ~pw, pu & ~pw)
    prod = uc * w
    return (torch.stack([torch.where(Q, prod, 0.0).sum((-2, -1)) for Q in quads], 1),
            torch.stack([Q.double().sum((-2, -1)) for Q in quads], 1))


def flow_plane_sums(u_d, w_d, bins):
    """The flow's detection-plane statistics of one sample, per member, as sums (float64): pmom (B, 4)
    = (points, u'^2, w'^2, u'w'), quad and quad_n (B, 4), the spectra of u' (as sensed) and w' (B, 2,
    Ny, Nx/2+1; |FFT|^2 normalised so that the full sum is the variance), and the joint-PDF counts
    (B, nb^2 + 1) over fixed code-unit bins in np.histogram2d(u, w) order, the last entry the samples
    outside. u' is averaged from x faces to cell centres, beside w', for all but the spectra."""
    u, w = u_d.double(), w_d.double()
    uc = 0.5 * (u + torch.roll(u, 1, -1))
    B, ny, nx = u.shape
    pmom = torch.stack([torch.full((B,), float(ny * nx), dtype=u.dtype, device=u.device),
                        (uc * uc).sum((-2, -1)), (w * w).sum((-2, -1)), (uc * w).sum((-2, -1))], 1)
    quad, quad_n = _quadrant_sums(uc, w)
    F = torch.fft.rfft2(torch.stack([u, w], 1)) / (ny * nx)
    nb = bins["pdf_bins"]
    idx = _bin2d(uc, w, bins["pdf_u"], bins["pdf_w"], nb) + torch.arange(B, device=u.device)[:, None, None] * (nb * nb + 1)
    pdf = torch.zeros(B * (nb * nb + 1), dtype=u.dtype, device=u.device)
    pdf.index_add_(0, idx.reshape(-1), torch.ones(idx.numel(), dtype=u.dtype, device=u.device))
    return dict(pmom=pmom, quad=quad, quad_n=quad_n, spec=F.real**2 + F.imag**2, pdf=pdf.view(B, -1))


def _every_stats_file_has(folder, key, controlled_only=False) -> bool:
    """Whether every stats_<case>.h5 of an evaluation folder (of a controlled case only, if asked) holds
    dataset key; False for a folder without any."""
    import glob
    import h5py
    files = [f for f in glob.glob(os.path.join(folder, "stats_*.h5"))
             if not (controlled_only and os.path.basename(f) == "stats_noctrl.h5")]

    def has(f):
        with h5py.File(f, "r") as h:
            return key in h
    return bool(files) and all(map(has, files))


def phase_averaged(folder) -> bool:
    """Whether every stats file of an evaluation folder averaged its plane statistics over the actuation
    hold (written since pdf/quadrant_sensed exists)."""
    return _every_stats_file_has(folder, "pdf/quadrant_sensed")


def actuation_recorded(folder) -> bool:
    """Whether every controlled case of an evaluation folder kept every interval's wall field (actuation/*)."""
    return _every_stats_file_has(folder, "actuation/var", controlled_only=True)


class PlaneStatistics(S.Statistics):
    """solver.Statistics, and with each profile sample the flow's detection-plane statistics
    (flow_plane_sums), summed per member until pop_plane()."""

    def __init__(self, flow, bins):
        self.bins = bins
        super().__init__(flow)

    def reset(self):
        super().reset()
        self.plane = {}

    def accumulate(self):
        super().accumulate()
        for k, v in flow_plane_sums(*self.flow.detection_plane(), self.bins).items():
            self.plane[k] = self.plane[k] + v if k in self.plane else v

    def pop_plane(self) -> dict:
        out, self.plane = self.plane, {}
        return out


def _bin2d(u, w, ru, rw, nb):
    """Flat bin u_bin * nb + w_bin over [-ru, ru] x [-rw, rw], nb bins each; nb*nb outside (or NaN)."""
    iu = torch.floor((u + ru) * (nb / (2 * ru)))
    iw = torch.floor((w + rw) * (nb / (2 * rw)))
    ok = (iu >= 0) & (iu < nb) & (iw >= 0) & (iw < nb)
    return torch.where(ok, iu * nb + iw, float(nb * nb)).long()


def plane_results(acc: Accumulators, c: int, u_tau: float, nx: int, ny: int, lx: float, ly: float,
                  controlled: bool, learnt: bool):
    """Detection-plane datasets and group attrs of case c in the analyze.py schema."""
    per_case = (k for k in acc.t if k not in ("ts", "snaps", *Accumulators.ACTUATION))   # not by interval
    t = {k: acc.t[k][c].detach().cpu().numpy() for k in per_case}
    b = acc.bins
    m = dict(zip(Accumulators.MOMENTS, t["mom"]))
    n = m["n"]
    E = {k: v / n if n > 0 else v * np.nan for k, v in m.items() if k != "n"}
    data, gattrs = {}, {}
    pn = t["pmom"][0]                                 # plane points sampled with the profiles
    pm = t["pmom"] / pn if pn > 0 else t["pmom"] * np.nan
    n_planes = pn / (nx * ny)
    data["spectra/kx"] = 2 * np.pi / lx * np.arange(nx // 2 + 1)
    data["spectra/ky"] = 2 * np.pi / ly * np.arange(ny // 2 + 1)
    for j, comp in enumerate(("uu", "ww")):
        E2, Ex, Ey = fold_spectrum(t["spec"][j] / max(n_planes, 1), nx, ny)
        data[f"spectra/E{comp}_2d"], data[f"spectra/E{comp}_x"], data[f"spectra/E{comp}_y"] = E2, Ex, Ey
    nb = b["pdf_bins"]
    counts = t["pdf"][: nb * nb].reshape(nb, nb)
    n_in = counts.sum()
    ue = np.linspace(-b["pdf_u"], b["pdf_u"], nb + 1) / u_tau
    we = np.linspace(-b["pdf_w"], b["pdf_w"], nb + 1) / u_tau
    data["pdf/u_edges"], data["pdf/w_edges"] = ue, we
    data["pdf/joint"] = counts / (n_in * np.diff(ue)[0] * np.diff(we)[0]) if n_in > 0 else counts * np.nan
    data["pdf/quadrant"] = t["quad"] / pn / u_tau**2 if pn > 0 else t["quad"] * np.nan
    data["pdf/occupation"] = t["quad_n"] / pn if pn > 0 else t["quad_n"] * np.nan
    data["pdf/quadrant_sensed"] = t["quad_s"] / n / u_tau**2 if n > 0 else t["quad_s"] * np.nan
    data["pdf/occupation_sensed"] = t["quad_s_n"] / n if n > 0 else t["quad_s_n"] * np.nan
    gattrs["pdf"] = dict(outside_fraction=float(t["pdf"][-1] / pn) if pn > 0 else float("nan"),
                         uw_plus=float(pm[3] / u_tau**2), u_rms_plus=float(np.sqrt(pm[1]) / u_tau),
                         w_rms_plus=float(np.sqrt(pm[2]) / u_tau), uw_plus_sensed=float(E["uw"] / u_tau**2),
                         planes=float(n_planes), planes_sensed=float(n / (nx * ny)),
                         note="u' averaged to cell centres (co-located with w'); density of the in-range samples; "
                              "joint PDF, quadrants and spectra sampled with the profiles, at every phase of the "
                              "actuation hold; *_sensed: at the instants the controllers sense")
    if controlled:
        nm = b["map_bins"]
        cnt = t["map_n"][: nm * nm].reshape(nm, nm)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(cnt > 0, t["map_sum"][: nm * nm].reshape(nm, nm) / cnt, np.nan)
        data["policy_map/u_edges"] = np.linspace(-b["map_u"], b["map_u"], nm + 1)
        data["policy_map/w_edges"] = np.linspace(-b["map_w"], b["map_w"], nm + 1)
        data["policy_map/mean_action"], data["policy_map/count"] = mean, cnt
        var = lambda k, mk: E[k] - E[mk] ** 2  # noqa: E731
        with np.errstate(invalid="ignore", divide="ignore"):
            corr_u = (E["act_u"] - E["act"] * E["u"]) / np.sqrt(var("act2", "act") * var("u2", "u"))
            corr_w = (E["act_w"] - E["act"] * E["w"]) / np.sqrt(var("act2", "act") * var("w2", "w"))
        gattrs["policy_map"] = dict(corr_u=float(corr_u), corr_w=float(corr_w),
                                    note="mean w_w per (u'_c, w') bin, code units; u' at cell centres")
    if learnt and t["act_stats"][0] > 0:
        nh = b["action_bins"]
        data["actions/hist_edges"] = np.linspace(-1.0, 1.0, nh + 1)
        data["actions/hist_counts"] = t["act_hist"]
        gattrs["actions"] = dict(mean=float(t["act_stats"][1] / t["act_stats"][0]))
    act_rms = float(np.sqrt(E["act2"])) if n > 0 else float("nan")
    sat = float(t["act_stats"][2] / t["act_stats"][0]) if t["act_stats"][0] > 0 else float("nan")
    extra = dict(actuation_rms=act_rms, saturated_fraction=sat)
    if controlled:
        extra.update(corr_u=gattrs["policy_map"]["corr_u"], corr_w=gattrs["policy_map"]["corr_w"])
    return data, gattrs, extra


# ----------------------------------------------------------------------------- set-up
@dataclass
class Case:
    name: str
    label: str
    kind: str                    # 'zero', 'opposition' or 'policy'
    window: float                # requested window, time units
    path: str = ""
    sha256: str = ""
    net: object = None
    weights_sha256: str = ""     # the controller's identity (policy.weights_sha256), whatever file holds it
    n_win: int = 0               # window in actuation intervals


LABELS = {"noctrl": "non-actuated", "opposition": "opposition", "gru_marl": "GRU-MARL", "es": "ES"}
DEFAULT_POLICIES = {"gru_marl": "policies/gru_marl_mfu.pt", "es": "policies/gru_marl_es_paper.pt"}


def select_cases(cfg: Config) -> list[Case]:
    """The cases in batch order; policies are loaded here, so a bad checkpoint fails before any DNS."""
    extras = {}
    for item in cfg.policy:
        name, sep, path = item.partition("=")
        name = name.strip()
        if not sep or not name or not path or not all(ch.isalnum() or ch in "_-" for ch in name):
            raise EvalError(f"--policy {item!r}: expected NAME=PATH with NAME of letters, digits, _ or -")
        if name in LABELS or name in extras:
            raise EvalError(f"--policy {name}: the case name is already taken")
        extras[name] = path
    wanted = [c.strip() for c in cfg.cases.split(",") if c.strip()] if cfg.cases else None
    if wanted is not None:
        unknown = [c for c in wanted if c not in LABELS and c not in extras]
        if unknown:
            raise EvalError(f"--cases: unknown case(s) {', '.join(unknown)} (known: "
                            f"{', '.join(list(LABELS) + list(extras))})")
        if "noctrl" not in wanted:
            raise EvalError("--cases must include noctrl, the reference of every drag reduction")
    order = ["noctrl", "opposition", "gru_marl", "es"] + list(extras)
    out = []
    for name in order:
        if wanted is not None and name not in wanted:
            continue
        if name == "noctrl":
            out.append(Case(name, LABELS[name], "zero", cfg.window_baseline))
            continue
        if name == "opposition":
            out.append(Case(name, LABELS[name], "opposition", cfg.window_baseline))
            continue
        given = extras[name] if name in extras else getattr(cfg, name)
        explicit = bool(given) or wanted is not None
        path = given or os.path.join(HERE, DEFAULT_POLICIES[name])
        if not os.path.isfile(path):
            if explicit:
                raise EvalError(f"policy checkpoint not found: {path} (case {name})")
            print(f"skipping {name}: no checkpoint at {os.path.relpath(path)} (give one with "
                  f"--{name.replace('_', '-')} PATH)")
            continue
        try:
            net, _ = P.load_policy(path, pickle_hint=None)
        except P.CheckpointError as e:
            raise EvalError(f"case {name}: {S.one_line(e)}") from None
        out.append(Case(name, LABELS.get(name, name), "policy", cfg.window_learnt, path, S.file_sha256(path), net,
                        P.weights_sha256(net)))
    return out


def solver_config(cfg: Config) -> S.Config:
    over = dict(compile=False, cuda_graph=False) if cfg.eager else dict(compile=True) if cfg.compile else {}
    return S.grid_config(cfg.preset, cfg.nx, cfg.ny, cfg.nz, cfg.det_index, **over)


def device_and_dtype(cfg: Config):
    dev = S.pick_device(cfg.device)
    dt = cfg.dtype if cfg.dtype != "auto" else ("float32" if dev.type == "cuda" else "float64")
    if dt not in ("float32", "float64"):
        raise EvalError(f"--dtype {cfg.dtype!r}: choose float32, float64 or auto")
    return dev, getattr(torch, dt)


GEOMETRY = ("lx", "ly", "lz", "gr", "re_b")  # nz and the wall-parallel grid are checked on the arrays


def read_init(cfg: Config, scfg: S.Config):
    """(fields (Nz, Ny, Nx) or None, tiled?, content checksum) from --init, checked against the domain."""
    if not cfg.init:
        return None, False, ""
    f = S.load_field(cfg.init)
    if not 0 <= cfg.init_member < f["u"].shape[0]:
        raise EvalError(f"--init-member {cfg.init_member}: {cfg.init} holds {f['u'].shape[0]} member(s)")
    fc = f["config"]
    bad = [f"{k}={fc.get(k)} (domain {getattr(scfg, k)})" for k in GEOMETRY
           if not np.isclose(float(fc.get(k, np.nan)), float(getattr(scfg, k)), rtol=1e-9, atol=0)]
    nzf, nyf, nxf = f["u"].shape[1:]
    if nzf != scfg.nz:
        bad.append(f"nz={nzf} (domain {scfg.nz})")
    ty, tx = scfg.ny // nyf if nyf else 0, scfg.nx // nxf if nxf else 0
    tiled = (nyf, nxf) != (scfg.ny, scfg.nx)
    if tiled:
        ok = (ty * nyf == scfg.ny and tx * nxf == scfg.nx
              and np.isclose(fc.get("lx", np.nan) * tx, scfg.lx) and np.isclose(fc.get("ly", np.nan) * ty, scfg.ly))
        if not ok:
            bad.append(f"wall-parallel grid {nyf}x{nxf} of {fc.get('ly')}x{fc.get('lx')} does not tile "
                       f"{scfg.ny}x{scfg.nx} of {scfg.ly}x{scfg.lx}")
        else:
            bad = [b for b in bad if not b.startswith(("lx=", "ly="))]
    if bad:
        raise EvalError(f"init field {cfg.init} does not fit the {cfg.preset} domain: {'; '.join(bad)} "
                        f"(spin one up with solver.py --preset {cfg.preset}, or omit --init)")
    m = cfg.init_member
    fields_ = {k: np.asarray(f[k][m]) for k in "uvwp"}
    # the member's checksum, as refine_es.py records member 0's: runs from one field can be told apart
    sha = S.field_sha256({k: f[k][m:m + 1] for k in "uvwp"})
    if tiled:
        print(f"tiling the {nyf}x{nxf} init field {ty}x{tx} times onto {scfg.ny}x{scfg.nx}")
        fields_ = S.tile_field(fields_, ty, tx, noise=0.02, seed=cfg.seed)
    return fields_, tiled, sha


def spin_up(cfg, scfg, fields_, device, dtype, out_dir, seconds):
    """Uncontrolled run of one flow (from fields_ or a laminar trip); returns its fields."""
    from tqdm import tqdm
    flow = S.Channel(scfg, batch=1, device=device, dtype=dtype)
    if fields_ is None:
        flow.init_laminar(noise=0.3, vortices=0.3, seed=cfg.seed)
    else:
        flow.load_state({**fields_, "ww": np.zeros((scfg.ny, scfg.nx))})
        flow.project()
    n = int(round(seconds / scfg.dt))
    chunk = max(1, cfg.steps_per_actuation)              # the host reads the health once per interval
    bar = tqdm(total=n, desc="spin-up", unit="step", disable=not cfg.progress)
    while flow.nstep < n:
        k = min(chunk, n - flow.nstep)
        flow.advance(k)
        flow.pop_log()
        bar.update(k)
        s = flow.scalars()
        bar.set_postfix_str(f"t={flow.t:.1f} Re_tau={math.sqrt(max(float(s['tau_w'][0]), 0)) / scfg.nu:.1f}")
        if not bool(flow.healthy.all()):
            raise EvalError(f"the spin-up diverged at t={float(flow.bad_time[0]):.2f} (NaN or CFL > {scfg.cfl_max})")
    bar.close()
    path = os.path.join(out_dir, "init_field.h5")
    S.save_field(path, flow)
    print(f"spun up {seconds:g} t.u.; field saved to {path} (reuse it with --init)")
    return {k: getattr(flow, k)[0].detach().cpu().numpy() for k in "uvwp"}


def snap_index(n_win, n_snap):
    """Actuations (within a window of n_win) at which the n_snap snapshots are taken, evenly spaced."""
    return np.unique(np.round(np.linspace(0, n_win - 1, n_snap)).astype(int)) if n_snap else np.zeros(0, int)


def make_controller(case: Case, cfg: Config, scfg: S.Config, device):
    if case.kind == "zero":
        return P.ZeroController()
    if case.kind == "opposition":
        return P.Opposition(cfg.opposition_alpha)
    return P.GRUController(case.net.to(device=device, dtype=torch.float32), batch=1,
                           grid=(scfg.ny, scfg.nx), reset_every=cfg.reset_every)


def build_batch(scfg, batch, fields_, t, nstep, device, dtype, stats_every, bins=None):
    """A Channel of `batch` flows from fields (B, ...) or (Nz, Ny, Nx) broadcast, at time t, step nstep,
    its statistics with the detection plane's (PlaneStatistics; its bins set before the first step)."""
    flow = S.Channel(scfg, batch=batch, device=device, dtype=dtype)
    flow.load_state(fields_, t, nstep)
    flow.record = True
    flow.stats = PlaneStatistics(flow, bins)
    flow.stats.start(every=stats_every)
    return flow


def shrink_batch(flow, keep, scfg, stats_every):
    """A Channel holding only the batch slots `keep` of flow, in the same state (same t, nstep)."""
    idx = torch.tensor(keep, device=flow.device)
    fields_ = {k: v.index_select(0, idx).clone() for k, v in flow.state().items()}
    return build_batch(scfg, len(keep), fields_, flow.t, flow.nstep, flow.device, flow.dtype, stats_every,
                       flow.stats.bins)


# ----------------------------------------------------------------------------- metrics
def reference(x, T_act, block_min, H):
    """Window means of the non-actuated case that every other case is measured against."""
    m = dict(zip(Accumulators.TS_KEYS, x.mean(0)))
    return dict(dpdx=m["dpdx"], se=block_se(x[:, 0], T_act, block_min)["se"],
                E=P.expenditure(m["pumping_power"], m["wall_power"], H),
                E_in=P.expenditure(m["pumping_power"], m["wall_power"] - m["ke_flux"], H))


def case_record(c, j, x, ref, acc, cfg, scfg, g, n_settle, T_act, u_tau_ref):
    """(summary entry, root attrs, datasets, group attrs) of case c from its window x (n_win, 7)."""
    m = dict(zip(Accumulators.TS_KEYS, x.mean(0)))
    H = scfg.lz
    bse = block_se(x[:, 0], T_act, cfg.block_min)
    dp, dp0 = m["dpdx"], ref["dpdx"]
    if c.name == "noctrl":
        dr, dr_se, dr_se_case = 0.0, abs(bse["se"] / dp0), float("nan")
    else:
        dr, dr_se_case = P.drag_reduction(dp, dp0), abs(bse["se"] / dp0)
        dr_se = math.sqrt(dr_se_case**2 + (dp * ref["se"] / dp0**2) ** 2)
    u_tau = math.sqrt(max(m["tau_w"], 0.0))
    E = P.expenditure(m["pumping_power"], m["wall_power"], H)
    # what the wall delivers to the fluid by the solver's discrete KE budget (energy_rates):
    # pressure work <w_w p_wall> = -W_w plus the KE flux; W_w > 0 is work done BY the fluid.
    # E charges the pressure work (policy.expenditure), E_in the KE flux too
    wall_in = m["ke_flux"] - m["wall_power"]
    E_in = P.expenditure(m["pumping_power"], -wall_in, H)
    r = dict(label=c.label, status="ok", policy=S.project_path(c.path) or None, policy_sha256=c.sha256 or None,
             policy_weights_sha256=c.weights_sha256 or None, t_window=c.n_win * T_act,
             n_samples=c.n_win, dpdx_mean=dp, dpdx_se=bse["se"], dpdx_ref=dp0, dr=dr, dr_se=dr_se,
             dr_se_case_only=dr_se_case, block_time=bse["block_time"], block_samples=bse["block_samples"],
             n_blocks=bse["n_blocks"], block_plateau=bse["plateau"], tau_w=m["tau_w"], u_tau=u_tau,
             re_tau_eff=u_tau / scfg.nu, u_bulk=m["u_bulk"], pumping_power=m["pumping_power"],
             wall_power=m["wall_power"], ke_flux=m["ke_flux"], expenditure=E,
             net_saving=P.net_saving(E, ref["E"]), wall_power_in=wall_in,
             net_saving_in=P.net_saving(E_in, ref["E_in"]),
             momentum_residual=abs(m["tau_w"] + dp * H) / (-dp * H), cfl_max=float(x[:, 6].max()))
    data, gattrs, extra = plane_results(acc, j, u_tau, scfg.nx, scfg.ny, scfg.lx, scfg.ly,
                                        controlled=c.kind != "zero", learnt=c.kind == "policy")
    r.update(extra)
    # mean profile and Reynolds stresses over the case's own window (Statistics sums, moved per interval)
    pn = float(acc.t["prof_n"][j])
    pr = dict(zip(S.Statistics.NAMES, (acc.t["prof"][j] / max(pn, 1)).cpu().numpy()))
    for k, (a, b) in dict(uu="UU", vv="VV", ww="WW", uv="UV", uw="UW", vw="VW").items():
        pr[k] = pr[k] - pr[a] * pr[b]
    data.update({f"profiles/{k}": v for k, v in pr.items()})
    data["grid/zc"], data["grid/zf"] = g.zc, g.zf
    data["timeseries/t"] = (np.arange(n_settle, n_settle + c.n_win) + 0.5) * T_act
    for k in ("dpdx", "wall_power", "ke_flux", "pumping_power", "tau_w", "u_bulk"):
        data[f"timeseries/{k}"] = x[:, Accumulators.TS_KEYS.index(k)]
    ks = snap_index(c.n_win, cfg.snapshots)
    if len(ks):
        sn = acc.t["snaps"][j, : len(ks)].double().cpu().numpy()
        data["snapshots/ww"], data["snapshots/u"], data["snapshots/w"] = sn[:, 0], sn[:, 1], sn[:, 2]
        data["snapshots/t"] = (n_settle + ks + 0.5) * T_act
        gattrs["snapshots"] = dict(note="ww: wall velocity held over the interval; u, w: the sensed "
                                        "fluctuations that produced it (u' on x faces)")
    win = slice(n_settle, n_settle + c.n_win)
    if c.kind != "zero" and bool(torch.isfinite(acc.t["act_var"][win, j]).all()):
        data["actuation/t"] = data["timeseries/t"]
        data["actuation/y_mean"] = acc.t["act_ymean"][win, j].double().cpu().numpy()
        data["actuation/x_mean"] = acc.t["act_xmean"][win, j].double().cpu().numpy()
        data["actuation/var"] = acc.t["act_var"][win, j].cpu().numpy()
        gattrs["actuation"] = dict(note="the wall field w_w set at each interval's start: y_mean (n, Nx) its "
                                        "average over y, x_mean (n, Ny) its average over x, var its variance "
                                        "over the wall; t = interval midpoint")
    gattrs["timeseries"] = dict(note="means over each actuation interval; t = interval midpoint")
    gattrs["profiles"] = dict(samples=pn, every_steps=cfg.stats_every)
    attrs = dict(case=c.name, label=c.label, nu=scfg.nu, re_b=scfg.re_b, Lx=scfg.lx, Ly=scfg.ly,
                 Nx=scfg.nx, Ny=scfg.ny, Nz=scfg.nz, gr=scfg.gr, det_index=scfg.det_index,
                 z_det=float(g.zf[scfg.det_index]), z_det_u=float(g.zc[scfg.det_index - 1]),
                 dt=scfg.dt, steps_per_actuation=cfg.steps_per_actuation, t_settle=n_settle * T_act,
                 u_tau_ref=u_tau_ref, policy=S.project_path(c.path), preset=cfg.preset,
                 **{k: r[k] for k in ("t_window", "n_samples", "dpdx_mean", "dpdx_ref", "dr", "dr_se", "u_tau",
                                      "re_tau_eff", "pumping_power", "wall_power", "ke_flux", "net_saving",
                                      "momentum_residual", "actuation_rms", "saturated_fraction", "expenditure",
                                      "block_time", "n_blocks", "wall_power_in", "net_saving_in")})
    return r, attrs, data, gattrs


# ----------------------------------------------------------------------------- outputs
def write_stats_h5(path, attrs, data, gattrs):
    import h5py

    def write(tmp):
        with h5py.File(tmp, "w") as h:
            for k, v in attrs.items():
                h.attrs[k] = v
            for k, v in data.items():
                a = np.asarray(v)
                # lossless: the snapshot planes are most of the file and halve under shuffle + gzip
                z = dict(compression="gzip", compression_opts=4, shuffle=True) if a.size >= 1024 else {}
                h.create_dataset(k, data=a, **z)
            for g, d in gattrs.items():
                for k, v in d.items():
                    h[g].attrs[k] = v
    S.atomic_write(path, write)


def _pct(x, nd=1):
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.{nd}f}%"


def _num(x, fmt):
    return "–" if x is None or not math.isfinite(x) else format(x, fmt)


def markdown_tables(results: dict, cases: list, cfg: Config) -> str:
    lines = ["Drag reduction, friction velocity and effective friction Reynolds number on the "
             f"{cfg.preset} domain. DR against the non-actuated pressure gradient, over "
             f"{cfg.window_learnt:g} convective time units for the learnt controllers and "
             f"{cfg.window_baseline:g} for the remaining cases (Table tab:dr).", "",
             "| Case | DR | u_τ | Re_τ,eff |", "|---|---|---|---|"]
    for c in cases:
        r = results[c.name]
        if r["status"] != "ok":
            lines.append(f"| {c.label} | {r['status']} | – | – |")
            continue
        dr = "0" if c.name == "noctrl" else _pct(r["dr"])
        lines.append(f"| {c.label} | {dr} | {_num(r['u_tau'], '.4f')} | {_num(r['re_tau_eff'], '.1f')} |")
    lines += ["", "Extended: DR with its block standard error (noctrl row: relative s.e. of its mean dp/dx), "
              "net saving (E0 - E)/E0, pumping power P_p, wall power W_w, wall KE flux <w_w^3>/2, streamwise "
              "momentum residual, actuation rms, saturated fraction of raw decisions (|a| > 0.99), window and "
              "s.e. blocks.", "",
              "| Case | DR | DR s.e. | net saving | P_p | W_w | KE flux | mom. residual | w_w rms | saturated "
              "| window (t.u.) | blocks |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        r = results[c.name]
        if r["status"] != "ok":
            lines.append(f"| {c.label} | {r['status']} |" + " – |" * 10)
            continue
        blocks = f"{r['n_blocks']} x {r['block_time']:.1f}" if r["n_blocks"] else "–"
        lines.append(
            f"| {c.label} | {'0' if c.name == 'noctrl' else _pct(r['dr'])} | {_pct(r['dr_se'], 2)} | "
            f"{_pct(r['net_saving'])} | {_num(r['pumping_power'], '.4e')} | {_num(r['wall_power'], '.2e')} | "
            f"{_num(r['ke_flux'], '.2e')} | {_pct(r['momentum_residual'], 2)} | {_num(r['actuation_rms'], '.4f')} | "
            f"{_num(r['saturated_fraction'], '.4f')} | {r['t_window']:.1f} | {blocks} |")
    return "\n".join(lines) + "\n"


def copy_es_log(cases, out_dir):
    """refine_es.py's es_log.jsonl / es_summary.json beside the es checkpoint, copied for analyze.py's
    refinement curve (its deployed star then reads this evaluation's DR)."""
    es = next((c for c in cases if c.name == "es"), None)
    if es is None:
        return
    src = os.path.dirname(os.path.abspath(es.path))
    names = [n for n in ("es_log.jsonl", "es_summary.json") if os.path.isfile(os.path.join(src, n))]
    if not names or os.path.abspath(out_dir) == src:
        return
    for n in names:
        S.atomic_write(os.path.join(out_dir, n), lambda tmp, n=n: shutil.copyfile(os.path.join(src, n), tmp))
    print(f"copied {', '.join(names)} from {src} (analyze.py's refinement curve)")


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    cfg = parse_args(argv)
    if not cfg.run_name and not cfg.resume:
        cfg.run_name = f"eval__{cfg.preset}__{time.strftime('%Y%m%d-%H%M%S')}"
    made = S.new_dirs(os.path.join(cfg.runs_dir, cfg.run_name)) if cfg.run_name else []
    S.load_compile_cache(cfg.compile_cache)
    try:
        return S.report_errors(lambda: run(cfg), EvalError, P.CheckpointError,
                               interrupted="interrupted: the last checkpoint.pt in the run folder continues with "
                                           "--resume (SIGTERM instead stops after the current interval and saves)")
    finally:
        S.discard_new_dirs(made)  # a run that failed before writing leaves no empty folder
        S.save_compile_cache(cfg.compile_cache)


# ----------------------------------------------------------------------------- the run, step by step
@dataclass
class Setup:
    """What the run is, fixed once every input is checked: settings, domain, cases, schedule."""
    cfg: Config
    scfg: S.Config
    out_dir: str
    device: torch.device
    dtype: torch.dtype
    cases: list[Case]
    T_act: float                 # actuation interval, time units
    n_settle: int                # actuations before any window opens
    n_total: int                 # actuations up to the end of the longest window
    init_sha256: str = ""        # content checksum of the --init member the cases start from ('' without one)


@dataclass
class State:
    """What changes as the run goes: the batch, what it has gathered, and the invocation's counts."""
    flow: S.Channel
    rows: list                   # batch slot b holds case rows[b]
    alive: torch.Tensor          # per slot, on the device: not diverged
    controllers: dict            # case name -> controller, for every case
    acc: Accumulators
    u_tau_ref: float             # friction velocity of the initial field, the unit of the bins
    it: int                      # actuations done
    died: dict                   # case name -> [actuation, t] of its divergence
    elapsed: float               # wall seconds of the earlier invocations
    win: torch.Tensor = None     # (n_total, cases) bool: actuation i is inside case j's window
    snap_at: dict = None         # actuation -> [(case, snapshot slot)]
    rows_t: torch.Tensor = None  # rows on the device
    mixed: object = None         # the controllers of the slots, in slot order
    ran: int = 0                 # actuations of this invocation
    steps_done: int = 0          # solver steps of this invocation, summed over members
    wall: float = 0.0            # wall seconds of this invocation's loop


def run(cfg: Config) -> int:
    """The evaluation, top to bottom: settings, set-up, initial state, the loop, the outputs."""
    cfg, ckpt = settings(cfg)
    su, init = set_up(cfg, ckpt)
    st = initial_state(su, ckpt, init)
    if actuation_loop(su, st):  # stopped early: its checkpoint continues with --resume
        return 0
    if cfg.save_fields:
        S.save_field(os.path.join(su.out_dir, "final_fields.h5"), st.flow,
                     extra=dict(cases=json.dumps([su.cases[r].name for r in st.rows])))
    results, files = case_results(su, st)
    write_summary(su, st, results, files)
    for name in st.died:
        print(f"note: case {name} diverged at t={st.died[name][1]:.2f}; it has no stats file")
    if os.path.exists(os.path.join(su.out_dir, "checkpoint.pt")):  # the run is complete: nothing to resume
        os.remove(os.path.join(su.out_dir, "checkpoint.pt"))
    return 0


def settings(cfg: Config):
    """(settings, checkpoint or None): a resumed run takes its saved settings, bar a few run-control flags."""
    ckpt = None
    if cfg.resume and cfg.overwrite:
        raise EvalError("--resume and --overwrite exclude each other")
    if cfg.resume:
        if not cfg.run_name:
            raise EvalError("--resume needs --run-name, the run to continue")
        cpath = os.path.join(cfg.runs_dir, cfg.run_name, "checkpoint.pt")
        if not os.path.isfile(cpath):
            raise EvalError(f"--resume: no {cpath} to continue (leave out --resume to start a new run)")
        ckpt = P.read_checkpoint(cpath, "evaluation checkpoint", pickle_hint=None)
        missing = [k for k in CHECKPOINT_KEYS if not isinstance(ckpt, dict) or k not in ckpt]
        if missing:
            raise EvalError(f"{cpath} is not an evaluate.py checkpoint: missing {', '.join(missing)}")
        try:
            saved = Config(**saved_config(ckpt["config"]))
        except TypeError as e:
            raise EvalError(f"{cpath}: settings this evaluate.py does not know ({S.one_line(e)})") from None
        cfg = dataclasses.replace(saved, **{k: getattr(cfg, k) for k in RESUME_OVERRIDES})
    check_settings(cfg)
    S.set_threads(cfg.threads)
    return cfg, ckpt


def set_up(cfg: Config, ckpt):
    """(Setup, (init fields, tiled) or None): claims the run folder and checks every input before any DNS."""
    out_dir = os.path.join(cfg.runs_dir, cfg.run_name)
    stale = S.claim_run_folder(out_dir, RUN_OUTPUTS, cfg.resume, cfg.overwrite, "checkpoint.pt")
    scfg = solver_config(cfg)
    device, dtype = device_and_dtype(cfg)
    cases = select_cases(cfg)
    for c in cases:
        if c.kind == "policy" and (scfg.ny % c.net.cfg.patch or scfg.nx % c.net.cfg.patch):
            raise EvalError(f"case {c.name}: grid {scfg.ny}x{scfg.nx} (y x x) is not a multiple of the "
                            f"policy's {c.net.cfg.patch}-cell patch")
    T_act = cfg.steps_per_actuation * scfg.dt
    n_settle = 8 if cfg.settle < 0 else int(round(cfg.settle / T_act))
    for c in cases:
        c.n_win = max(1, int(round(c.window / T_act)))
    init = None
    if ckpt is not None:
        sha = str(ckpt.get("init_sha256", ""))
        saved_cases = [(d["name"], d["sha256"]) for d in ckpt["cases"]]
        if saved_cases != [(c.name, c.sha256) for c in cases]:
            raise EvalError("the policies or cases differ from those of the checkpoint "
                            f"(saved: {', '.join(n for n, _ in saved_cases)}); a policy file changed?")
    else:  # read here, so that a bad --init fails before the run folder is touched
        init_fields, tiled, sha = read_init(cfg, scfg)
        init = (init_fields, tiled)
    su = Setup(cfg, scfg, out_dir, device, dtype, cases, T_act, n_settle, n_settle + max(c.n_win for c in cases),
               init_sha256=sha)
    inputs = {os.path.realpath(p) for p in [cfg.init] + [c.path for c in cases] if p}
    for name in stale:  # --overwrite, every input good: the previous run's files go (never an input)
        if os.path.realpath(os.path.join(out_dir, name)) not in inputs:
            os.remove(os.path.join(out_dir, name))
    os.makedirs(out_dir, exist_ok=True)
    copy_es_log(cases, out_dir)
    torch.manual_seed(cfg.seed)
    print(f"evaluate: {cfg.preset} {scfg.nx}x{scfg.ny}x{scfg.nz}, {device} {str(dtype)[6:]}, "
          f"actuation every {cfg.steps_per_actuation} steps ({T_act:.4g} t.u.), settle {n_settle} "
          f"({n_settle * T_act:.4g} t.u.), windows: "
          + ", ".join(f"{c.name} {c.n_win} ({c.n_win * T_act:.4g} t.u.)" for c in cases) + f" -> {out_dir}")
    return su, init


def initial_state(su: Setup, ckpt, init) -> State:
    """The same field for every case (spun up if needed) in one batch, or the batch of the checkpoint."""
    cfg, scfg, cases, device, dtype = su.cfg, su.scfg, su.cases, su.device, su.dtype
    if ckpt is None:
        init_fields, tiled = init
        spin = cfg.spinup_time if cfg.spinup_time >= 0 else (300.0 if (init_fields is None or tiled) else 0.0)
        if spin > 0:
            init_fields = spin_up(cfg, scfg, init_fields, device, dtype, su.out_dir, spin)
        elif init_fields is None:  # --spinup-time 0 without --init: start from the bare trip
            tmp = S.Channel(scfg, batch=1, device="cpu", dtype=torch.float64)
            tmp.init_laminar(noise=0.3, vortices=0.3, seed=cfg.seed)
            init_fields = {k: getattr(tmp, k)[0].numpy() for k in "uvwp"}
        rows = list(range(len(cases)))
        flow = build_batch(scfg, len(cases), {**init_fields, "ww": np.zeros((scfg.ny, scfg.nx))}, 0.0, 0,
                           device, dtype, cfg.stats_every)
        flow.project()  # w_w = 0 from here; removes any divergence a controlled or tiled field carried
        u_tau_ref = math.sqrt(max(float(flow.wall_shear()[0].mean()), 1e-12))
        controllers = {c.name: make_controller(c, cfg, scfg, device) for c in cases}
        it, died, elapsed, alive = 0, {}, 0.0, torch.ones(len(rows), dtype=torch.bool)
    else:
        rows = list(ckpt["rows"])
        flow = build_batch(scfg, len(rows), {k: ckpt["fields"][k] for k in ("u", "v", "w", "p", "ww")},
                           ckpt["t"], ckpt["nstep"], device, dtype, cfg.stats_every)
        u_tau_ref = float(ckpt["u_tau_ref"])
        controllers = {c.name: make_controller(c, cfg, scfg, device) for c in cases}
        for name, sd in ckpt["controllers"].items():
            controllers[name].load_state_dict(sd)
        it, died, elapsed = int(ckpt["it"]), dict(ckpt["died"]), float(ckpt["elapsed"])
        alive = ckpt["alive"].bool()
        torch.set_rng_state(ckpt["rng"])
    bins = dict(pdf_bins=cfg.pdf_bins, map_bins=cfg.map_bins, action_bins=cfg.action_bins,
                pdf_u=cfg.pdf_range_u * u_tau_ref, pdf_w=cfg.pdf_range_w * u_tau_ref,
                map_u=cfg.map_range_u * u_tau_ref, map_w=cfg.map_range_w * u_tau_ref)
    flow.stats.bins = bins   # they span multiples of the initial field's u_tau
    acc = Accumulators(len(cases), su.n_total, scfg.nz, scfg.ny, scfg.nx, cfg.snapshots, bins, device, dtype)
    if ckpt is not None:
        acc.load_state_dict(ckpt["acc"])
    # case j is averaged over actuations [n_settle, n_settle + n_win); its snapshots evenly inside
    win = torch.zeros(su.n_total, len(cases), dtype=torch.bool)
    snap_at = {}
    for j, c in enumerate(cases):
        win[su.n_settle: su.n_settle + c.n_win, j] = True
        for k, i in enumerate(snap_index(c.n_win, cfg.snapshots)):
            snap_at.setdefault(su.n_settle + int(i), []).append((j, k))
    st = State(flow, rows, alive.to(device), controllers, acc, u_tau_ref, it, died, elapsed,
               win=win.to(device), snap_at=snap_at)
    set_rows(su, st, rows)
    return st


def set_rows(su: Setup, st: State, rows):
    """Batch slot b holds case rows[b]: the slots' case indices on the device and their controllers."""
    st.rows = rows
    st.rows_t = torch.tensor(rows, dtype=torch.long, device=su.device)
    st.mixed = P.Mixed([(st.controllers[su.cases[r].name], 1) for r in rows])


def n_end(su: Setup, st: State) -> int:
    """Actuations the run needs now: up to the end of the longest window of a case not diverged."""
    return su.n_settle + max(c.n_win for c in su.cases if c.name not in st.died)


def actuation_loop(su: Setup, st: State) -> bool:
    """One actuation interval per iteration, all cases side by side; True when stopped early (checkpointed)."""
    from tqdm import tqdm
    cfg = su.cfg
    # SIGTERM (a scheduler's time limit) ends the run after the current interval, with a checkpoint
    term = []
    prev_handler = signal.signal(signal.SIGTERM, lambda *_: term.append(1))
    t_start = time.time()
    bar = tqdm(total=n_end(su, st), initial=st.it, desc="evaluate", unit="act", disable=not cfg.progress)
    stopped = False
    try:
        while st.it < n_end(su, st):
            actuate(su, st)
            st.it += 1
            st.ran += 1
            dpm = check_health(su, st, bar)
            bar.total = n_end(su, st)
            bar.update(1)
            bar.set_postfix_str(f"t={st.flow.t:.1f} " + " ".join(
                f"{c.name}={100 * (1 - dpm[j] / dpm[0]):.1f}%" for j, c in enumerate(su.cases)
                if j and dpm[0] and dpm[j] and c.name not in st.died))
            drop_finished(su, st)
            if st.it < n_end(su, st):
                if cfg.save_every and st.it % cfg.save_every == 0:
                    save_checkpoint(su, st, st.elapsed + time.time() - t_start)
                if (cfg.stop_after and st.ran >= cfg.stop_after) or term:
                    save_checkpoint(su, st, st.elapsed + time.time() - t_start)
                    stopped = True
                    break
    finally:
        bar.close()
        signal.signal(signal.SIGTERM, prev_handler)
    if su.device.type == "cuda":
        torch.cuda.synchronize()
    st.wall = time.time() - t_start
    if stopped:
        print(("terminated (SIGTERM): " if term else "") + f"stopped after {st.ran} actuations at t = "
              f"{st.flow.t:.3f} ({st.it}/{n_end(su, st)}); continue with python evaluate.py {resume_flags(cfg)} "
              "--resume")
    return stopped


def actuate(su: Setup, st: State):
    """Actuation interval st.it: sense, set w_w, advance the batch, accumulate the window statistics."""
    cfg, flow, rows = su.cfg, st.flow, st.rows
    u_d, w_d = flow.detection_plane()
    ww, a = st.mixed.act(u_d, w_d)
    ww = torch.where(st.alive[:, None, None], ww, 0.0)  # a diverged member gets no actuation
    flow.set_wall_velocity(ww, check=False)  # every controller is mean-free by construction
    opp_rows = [b for b, r in enumerate(rows) if su.cases[r].name == "opposition"]
    resense = opp_rows and 0 < cfg.opposition_every < cfg.steps_per_actuation
    # the answer to the plane just sensed (a copy only when opposition re-sets it below)
    ww0 = flow.ww.clone() if resense else flow.ww
    if resense:
        # opposition re-senses inside the interval; the other members hold their field
        opp = torch.tensor(opp_rows, device=su.device)
        for sub in range(cfg.steps_per_actuation // cfg.opposition_every):
            if sub:
                # only the opposition rows are re-set (mean-free by construction): passing
                # the held rows through set_wall_velocity again would perturb them by round-off
                u2, w2 = (x[opp] for x in flow.detection_plane())
                w2 = st.controllers["opposition"].act(u2, w2)[0]
                flow.ww[opp] = torch.where(st.alive[opp, None, None], w2, 0.0)
            flow.advance(cfg.opposition_every)
    else:
        flow.advance(cfg.steps_per_actuation)
    st.steps_done += cfg.steps_per_actuation * len(rows)
    log = flow.pop_log()
    st.alive &= flow.healthy
    mask = st.win[st.it, st.rows_t] & st.alive
    st.acc.add_interval(st.it, st.rows_t, mask, log, flow.stats)
    st.acc.add_plane(st.rows_t, mask, u_d, w_d, ww0, a)
    st.acc.add_actuation(st.it, st.rows_t, ww0)
    for j, k in st.snap_at.get(st.it, []):
        if j in rows:
            b = rows.index(j)
            for i, f in enumerate((ww0[b], u_d[b], w_d[b])):
                st.acc.t["snaps"][j, k, i].copy_(f)


def check_health(su: Setup, st: State, bar):
    """Records the members that diverged in the interval just run; returns each case's running mean dp/dx."""
    # the one host synchronisation of the interval: health and the running DR
    dp = st.acc.t["dp"]
    host = torch.cat([st.alive.double(), dp[:, 0] / dp[:, 1].clamp(min=1)]).cpu().numpy()
    for b, r in enumerate(st.rows):
        name = su.cases[r].name
        if host[b] < 0.5 and name not in st.died:
            t_bad = float(st.flow.bad_time[b])
            st.died[name] = [st.it - 1, t_bad if math.isfinite(t_bad) else st.flow.t]
            bar.write(f"case {name} diverged (NaN or CFL > {su.scfg.cfl_max}) during actuation "
                      f"{st.it - 1} (t = {st.died[name][1]:.3f}); it is no longer accumulated, the "
                      "others go on")
    if "noctrl" in st.died:
        raise EvalError(f"the non-actuated reference diverged at t={st.died['noctrl'][1]:.2f}: no drag "
                        "reduction can be measured (check the initial field, dt, the grid)")
    return host[len(st.rows):]  # running window mean of dp/dx per case (0 before its window)


def drop_finished(su: Setup, st: State):
    """Members whose window has ended (or that diverged) leave the batch, so that they cost nothing."""
    gone = [b for b, r in enumerate(st.rows)
            if su.cases[r].name in st.died or st.it >= su.n_settle + su.cases[r].n_win]
    if su.cfg.drop_finished and gone and len(gone) < len(st.rows) and st.it < n_end(su, st):
        keep = [b for b in range(len(st.rows)) if b not in gone]
        st.flow = shrink_batch(st.flow, keep, su.scfg, su.cfg.stats_every)  # the old batch (and its graph) is freed
        if su.device.type == "cuda":
            torch.cuda.empty_cache()
        st.alive = st.alive[keep]
        set_rows(su, st, [st.rows[b] for b in keep])


def save_checkpoint(su: Setup, st: State, elapsed: float):
    """checkpoint.pt: everything a --resume needs to go on to the same numbers."""
    cases, rows = su.cases, st.rows
    state = dict(version=1, config=dataclasses.asdict(su.cfg), init_sha256=su.init_sha256, it=st.it,
                 t=st.flow.t, nstep=st.flow.nstep, rows=list(rows), u_tau_ref=st.u_tau_ref, died=st.died,
                 elapsed=elapsed,
                 cases=[dict(name=c.name, path=c.path, sha256=c.sha256) for c in cases],
                 fields={k: v.detach().cpu().clone() for k, v in st.flow.state().items()},
                 alive=st.alive.cpu(), acc=st.acc.state_dict(), rng=torch.get_rng_state(),
                 controllers={cases[r].name: _cpu(st.controllers[cases[r].name].state_dict()) for r in rows})
    S.atomic_write(os.path.join(su.out_dir, "checkpoint.pt"), lambda tmp: torch.save(state, tmp))


def case_results(su: Setup, st: State):
    """(results, stats files): each case's metrics over its own window, and its stats_<case>.h5 for analyze.py."""
    ts = st.acc.t["ts"].cpu().numpy()
    results, files, ref = {}, [], None
    for j, c in enumerate(su.cases):
        if c.name in st.died:
            results[c.name] = dict(label=c.label, status=f"diverged at t={st.died[c.name][1]:.2f}",
                                   t_window=c.n_win * su.T_act, policy=S.project_path(c.path) or None)
            continue
        x = ts[su.n_settle: su.n_settle + c.n_win, j]
        if c.name == "noctrl":  # first in the batch: the reference of every later case
            ref = reference(x, su.T_act, su.cfg.block_min, su.scfg.lz)
        results[c.name], attrs, data, gattrs = case_record(c, j, x, ref, st.acc, su.cfg, su.scfg, st.flow.grid,
                                                          su.n_settle, su.T_act, st.u_tau_ref)
        path = os.path.join(su.out_dir, f"stats_{c.name}.h5")
        write_stats_h5(path, attrs, data, gattrs)
        files.append(os.path.basename(path))
    return results, files


def write_summary(su: Setup, st: State, results: dict, files: list):
    """summary.json and tab_dr.md (printed too): settings, schedule, timing and the per-case results."""
    cfg, scfg, out_dir, device, wall = su.cfg, su.scfg, su.out_dir, su.device, st.wall
    config = dataclasses.asdict(cfg)  # paths as the project's or as run names, never a machine's
    config.update(init=S.project_path(cfg.init), runs_dir=S.project_path(cfg.runs_dir),
                  gru_marl=S.project_path(cfg.gru_marl),
                  es=S.project_path(cfg.es), policy=[n + "=" + S.project_path(p) for n, _, p in
                                                     (item.partition("=") for item in cfg.policy)])
    summary = dict(
        config=config, run=S.project_path(out_dir), init_sha256=su.init_sha256 or None, preset=cfg.preset,
        grid=[scfg.nx, scfg.ny, scfg.nz], det_index=scfg.det_index, dt=scfg.dt, actuation_interval=su.T_act,
        t_settle=su.n_settle * su.T_act,
        device=str(device), device_name=torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
        dtype=str(su.dtype)[6:], torch=torch.__version__, git_commit=S.git_commit(),
        wall_seconds=st.elapsed + wall, wall_seconds_this_invocation=wall,
        ms_per_actuation=1e3 * wall / max(st.ran, 1), ms_per_step_per_member=1e3 * wall / max(st.steps_done, 1),
        u_tau_ref=st.u_tau_ref, cases=results, files=files + ["tab_dr.md"],
        notes=dict(
            dr_se=f"block standard error, blocks >= {cfg.block_min:g} t.u. and >= the Lee et al. (2011) plateau "
                  "level; noctrl uncertainty propagated assuming independent windows; dr_se_case_only "
                  "leaves it out; the noctrl row gives the relative s.e. of its own mean dp/dx",
            co_location="u' averaged from x faces to cell centres for PDF, quadrants, policy map and "
                        "correlations; spectra and snapshots use u' as sensed",
            expenditure="W_w = -<w_w p_wall> (the formula of the paper's Eq. powers, solver wall_power). By the "
                        "solver's KE budget the wall does the work <w_w p_wall> = -W_w on the fluid, and the paper "
                        "charges the work the actuation does on the fluid: E = P_p - W_w/H, net_saving = "
                        "(E0 - E)/E0. The KE flux <w_w^3>/2 is reported separately; net_saving_in charges it too: "
                        "E_in = P_p + wall_power_in/H, wall_power_in = -W_w + KE flux",
            samples="scalars: per-step values averaged over each actuation interval; profiles and the "
                    f"detection plane's PDF, quadrants and spectra: every {cfg.stats_every} steps (every phase of "
                    "the hold); policy map, correlations, actions, snapshots, pdf/quadrant_sensed: one plane per "
                    "interval, at sensing"))
    S.write_json(os.path.join(out_dir, "summary.json"), summary)
    table = markdown_tables(results, su.cases, cfg)
    S.write_text(os.path.join(out_dir, "tab_dr.md"), table)
    print(table)
    print(f"wrote {', '.join(files)}, summary.json, tab_dr.md to {out_dir} "
          f"({wall:.1f} s, {1e3 * wall / max(st.ran, 1):.1f} ms per actuation)")


def resume_flags(cfg: Config) -> str:
    """The flags that name this run to a later --resume."""
    return f"--run-name {cfg.run_name}" + (f" --runs-dir {cfg.runs_dir}" if os.path.normpath(cfg.runs_dir) != "runs"
                                           else "")


def _cpu(state):
    return {k: (v.detach().cpu().clone() if torch.is_tensor(v) else v) for k, v in state.items()}


if __name__ == "__main__":
    sys.exit(main())
