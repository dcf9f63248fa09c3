"""refine_es.py: evolution-strategy refinement of the GRU-MARL wall controller.

The paper's "Refinement by an evolution strategy" (and Appendix A): every one of the
policy's 48,833 parameters is refined on the large channel by mirrored-sampling ES
(Salimans et al. 2017) with centred ranks and Adam. Each candidate is scored by one
closed-loop flow episode from the same turbulent initial state: 8 actuations of
settling, then 70 scored actuations (29.75 time units) of 50 solver steps each.

Launch:
    python refine_es.py                                   # CPU demo (2 min on 2 cores; 70 s with --threads 2 on an
                                                          # idle machine): runs/es_demo_dr_seed0
    python refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt        # the paper's set-up, one GPU
    python refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt --objective net_saving \\
        --run-name unreg                                                         # Appendix A
    torchrun --nproc_per_node 4 refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt   # 4 GPUs
    torchrun --nnodes 2 --nproc_per_node 8 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt          # 2 nodes
    python refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt --resume      # continue after a kill
    python refine_es.py --preset paper --resume --time-budget 520    # stop cleanly at the generation that fits
    python refine_es.py --preset paper --warm-start runs/mfu_marl/policy.pt --overwrite   # start afresh
    python refine_es.py --help                            # every flag
The warm start is pretrain_marl.py's policy (runs/mfu_marl/policy.pt after README step 2); without
--warm-start it is policies/gru_marl_mfu.pt, which the CPU demo replaces by a seeded random
policy when it is absent. A run folder holding a previous run is refused unless --resume or
--overwrite is given.

On one GPU the candidates run side by side in the solver's batch dimension (chunks of
--chunk), with one population-batched policy forward per actuation. Under torchrun each
rank evaluates a slice of the population; the noise is regenerated from seeds on every
rank, so only fitness scalars travel, and the result equals the single-process run.
Outputs under RUNS_DIR/NAME/ (runs/NAME by default): es_log.jsonl (one line per candidate), es_summary.json,
es_curve.png, policy checkpoints (mean, best, deployed) and es_state.pt (resume).
Generations are numbered from 1 in all of them and on the screen. es_state.pt records the
initial field's content checksum: a run resumed on another field (one regenerated on another
machine need not be bit-identical) re-measures the uncontrolled reference on it, says so, and
compares candidates (best, deployed) only among those scored on the current field. The relaminarisation guard gives
the worst rank to a candidate whose outer-layer u' rms (z >= --guard-z) over the last 10 scored
actuations falls below --guard-rms of the uncontrolled value, or whose DR there exceeds --guard-dr:
relaminarisation empties the whole channel, while a working controller quiets only the wall region
(u' at the sensing plane halves under the shipped actor). A generation in which no
candidate is valid (every one blew up or tripped the relaminarisation guard) stops the run
with an error: it has no gradient, and nothing of it is deployed.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

import policy as P
import solver as S

ROOT = os.path.dirname(os.path.abspath(__file__))
T_START = time.perf_counter()                            # --time-budget counts the set-up too


num = S.number


@dataclass
class Args:
    # --- run ---------------------------------------------------------------------------------------
    preset: str = S.option("auto", "solver grid: paper (256x256x100), mfu (64x64x100), demo (32x32x48); auto = "
                           "paper on CUDA, demo on CPU", choices=("auto", *S.PRESETS))
    run_name: str = S.option("", "run folder RUNS_DIR/NAME (default: es_PRESET_OBJECTIVE_seedS)")
    runs_dir: str = S.option("runs", "parent folder of the run folders")
    init: str = S.option("", "initial turbulent field (HDF5 from solver.py, member 0) (default: "
                         "runs/fields/PRESET_field.h5, or data/demo_field.h5 for the demo)")
    warm_start: str = S.option("", "policy checkpoint (policy.py format) whose parameters are refined (default: "
                               "policies/gru_marl_mfu.pt; the demo falls back to a seeded random policy if it is "
                               "absent)")
    device: str = S.option("auto", "cuda, cuda:N, cpu or auto (cuda when available); under torchrun each rank "
                           "takes its LOCAL_RANK's GPU", type=S.device_name)
    dtype: str = S.option("float32", "solver and policy precision: float32 or float64", choices=("float32", "float64"))
    threads: int = S.option(1, S.THREADS_HELP, type=num(int, lo=0))
    seed: int = S.option(0, "base seed; perturbation k of generation g is drawn from seed (seed, g, k)")
    resume: bool = S.option(False, "continue from RUNS_DIR/NAME/es_state.pt (same seed and device give the same "
                            "result; an error if there is none)")
    overwrite: bool = S.option(False, "start afresh in a run folder that holds a previous run, removing its files")
    allow_pickle: bool = S.option(False, "load checkpoints that need arbitrary unpickling (only for files you trust)")
    compile_cache: str = S.option("", S.COMPILE_CACHE_HELP + "; under torchrun rank 0 writes it")
    time_budget: float = S.option(0.0, "seconds this invocation may run (0 = no limit): after each generation it stops "
                                  "if the next one (timed as the last) would not end within them, its state written; "
                                  "--resume goes on. At least one generation is run", type=num(float, lo=0))
    # --- grid (0 / -1 keep the preset's) -------------------------------------------------------------
    nx: int = S.option(0, "override the preset's streamwise cells (0 keeps it)", type=num(int, lo=4, keep=0))
    ny: int = S.option(0, "override the preset's spanwise cells (0 keeps it)", type=num(int, lo=4, keep=0))
    nz: int = S.option(0, "override the preset's wall-normal cells (0 keeps it)", type=num(int, lo=4, keep=0))
    det_index: int = S.option(-1, "detection plane, CaNS 1-based index k (u at zc[k-1], w at zf[k]); -1 keeps the "
                              "preset's, which must then fit --nz", type=num(int, lo=1, keep=-1))
    # --- the evolution strategy ----------------------------------------------------------------------
    pairs: int = S.option(12, "n mirrored pairs m +- sigma xi_k; the population is 2n", type=num(int, lo=1))
    population: int = S.option(0, "population size 2n instead of --pairs (must be even: candidates come in mirrored "
                               "pairs; 0: use --pairs)", type=num(int, lo=0))
    sigma: float = S.option(0.02, "Gaussian perturbation scale of the parameters", type=num(float, lo=0, above=True))
    lr: float = S.option(0.01, "Adam step size on the mean", type=num(float, lo=0, above=True))
    l2: float = S.option(0.005, "L2 weight decay coefficient added to the (ascent) gradient estimate before Adam, "
                         "as in Salimans et al. 2017, whose Adam step 0.01 and L2 coefficient 0.005 these defaults "
                         "are", type=num(float, lo=0))
    generations: int = S.option(8, "number of generations", type=num(int, lo=1))
    chunk: int = S.option(0, "candidates per solver batch on one device (0: all of this rank's candidates at once)",
                          type=num(int, lo=0))
    # --- the episode and its score -------------------------------------------------------------------
    settle: int = S.option(8, "actuations of settling before scoring starts", type=num(int, lo=0))
    score: int = S.option(70, "scored actuations per candidate (70 x 0.425 = 29.75 time units)", type=num(int, lo=2))
    steps_per_actuation: int = S.option(50, "solver steps per actuation interval (dt 0.0085: 0.425 time units)",
                                        type=num(int, lo=1))
    reset_every: int = S.option(16, "zero the GRU hidden state every K actuations (0: never); the reference "
                                "implementation uses 16", type=num(int, lo=0))
    objective: str = S.option("dr", "dr: DR less the four penalties of Eq. (fitness); net_saving: (E0-E)/E0, E the "
                              "pumping power plus the work the wall does on the fluid (Appendix A)",
                              choices=("dr", "net_saving"))
    lambda_t: float = S.option(0.025, "weight of the temporal penalty <(Delta_t a)^2>", type=num(float, lo=0))
    lambda_s: float = S.option(0.05, "weight of the spatial penalty <(Delta_x a)^2 + (Delta_y a)^2>",
                               type=num(float, lo=0))
    lambda_0: float = S.option(2.0, "weight of the mean penalty <abar^2>", type=num(float, lo=0))
    lambda_e: float = S.option(0.1, "weight of the energy penalty <a^2>", type=num(float, lo=0))
    tolerance: float = S.option(0.0005, "deployed vector = lowest penalty among candidates within this of the best "
                                "fitness of the run", type=num(float, lo=0))
    guard_rms: float = S.option(0.5, "relaminarisation guard: flag a candidate whose u' rms over the outer layer "
                                "(z >= --guard-z) over the last 10 scored actuations falls below this fraction of "
                                "the uncontrolled value", type=num(float, lo=0))
    guard_z: float = S.option(0.2, "where the guard's outer layer starts, in h (0.2 h: z+ 36 at Re_tau 180); the "
                              "sensing plane itself is no test, since a good controller halves u' there",
                              type=num(float, lo=0, hi=0.9))
    guard_dr: float = S.option(0.6, "... or whose DR over the last 10 scored actuations exceeds this (laminar flow "
                               "at Re_b 2870: 0.74)", type=num(float))


class ESError(Exception):
    """Bad input or a failed run: one line on stderr ('error: ...'), exit status 2."""


def parse_args(argv=None) -> Args:
    a, ap = S.parse_config(Args, argv, __doc__)
    if a.population:
        if a.population % 2 or a.population < 2:
            ap.error(f"--population {a.population} must be even and >= 2 (mirrored pairs)")
        a.pairs = a.population // 2
    if a.resume and a.overwrite:
        ap.error("--resume and --overwrite exclude each other")
    return a


# ----------------------------------------------------------------------------------
# ES mechanics: seeded mirrored noise, centred ranks, gradient estimate
# ----------------------------------------------------------------------------------
def noise(seed: int, generation: int, k: int, d: int) -> torch.Tensor:
    """xi_k of a generation, regenerated identically on every rank and after a resume."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + generation * 10_007 + k)
    return torch.randn(d, generator=g, dtype=torch.float64)


def centred_ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks mapped to [-0.5, 0.5], averaging to zero (ties broken by index)."""
    n = x.numel()
    r = torch.empty(n, dtype=torch.float64)
    r[torch.argsort(x, stable=True)] = torch.arange(n, dtype=torch.float64)
    return r / (n - 1) - 0.5


def es_gradient(fitness: torch.Tensor, xis: list, sigma: float) -> torch.Tensor:
    """g = 1/(n sigma) sum_k (v+_k - v-_k) xi_k from the 2n fitness values (order +,-,+,-...)."""
    v = centred_ranks(fitness)
    n = len(xis)
    g = torch.zeros_like(xis[0])
    for k, xi in enumerate(xis):
        g += (v[2 * k] - v[2 * k + 1]) * xi
    return g / (n * sigma)


# ----------------------------------------------------------------------------------
# Episodes: the flow, the population-batched controller, the scores
# ----------------------------------------------------------------------------------
class Evaluator:
    """Runs closed-loop episodes of `batch` candidates from one initial field. The
    Channel is built once (on CUDA: compiled and graph-captured once) and reused."""

    def __init__(self, cfg, init_fields, batch, a: Args, device, dtype):
        self.cfg, self.a, self.fields = cfg, a, init_fields
        self.flow = S.Channel(cfg, batch=batch, device=device, dtype=dtype)
        self.grid = (cfg.ny, cfg.nx)
        # the guard's outer layer: cells from the first centre at or above guard_z, weighted by dz
        self.k_out = int(np.searchsorted(self.flow.grid.zc, a.guard_z))
        w = torch.as_tensor(self.flow.grid.dzf[self.k_out:], dtype=torch.float64, device=self.flow.device)
        self.w_out = w / w.sum()

    def episode(self, ctrl, progress=None) -> dict:
        """Scores of each member over the scored window (dict of (B,) float64 tensors)."""
        a, flow = self.a, self.flow
        flow.load_state(self.fields)
        flow.record = True
        flow.pop_log()
        ctrl.reset()
        B, dev = flow.B, flow.device
        z = lambda: torch.zeros(B, dtype=torch.float64, device=dev)
        acc = dict(dpdx=z(), wall_power=z(), ke_flux=z(), pen_t=z(), pen_s=z(), pen_0=z(), pen_e=z(),
                   dpdx_last=z(), uout_last=z())
        prev = None
        n_last = min(10, a.score)
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        for j in range(a.settle + a.score):
            if j == 1:                                   # time the warm actuations only
                sync()
                t1 = time.time()
            # check=False: the controllers are mean-free by construction, and the check would stop the
            # whole run at a blown-up member's NaN wall field (that member is flagged by flow.healthy)
            ww, act, log = P.actuate(flow, ctrl, a.steps_per_actuation, check=False)
            scored = j >= a.settle
            if scored:
                acc["dpdx"] += log["dpdx"].mean(0)
                acc["wall_power"] += log["wall_power"].mean(0)
                acc["ke_flux"] += log["ke_flux"].mean(0)
                if act is not None:                      # no temporal term without a previous actuation
                    for name, term in P.penalty_terms(act.double(), prev).items():
                        acc[PEN_KEYS[name]] += term
                if j >= a.settle + a.score - n_last:
                    acc["dpdx_last"] += log["dpdx"].mean(0)
                    # u' rms of the outer layer (plane variances, dz-weighted): relaminarisation empties the
                    # whole channel of turbulence, while a working controller quiets only the wall region
                    var = flow.u[:, self.k_out:].var(dim=(-2, -1), unbiased=False).double()
                    acc["uout_last"] += (var * self.w_out).sum(-1).sqrt()
            if act is not None:
                prev = act.double()
            if progress is not None:
                progress.update(B)
        sync()
        self.sec_per_actuation = (time.time() - t1) / max(1, a.settle + a.score - 1)
        out = {k: v / (n_last if k.endswith("_last") else a.score) for k, v in acc.items()}
        out["healthy"] = flow.healthy.clone() & torch.isfinite(out["dpdx"])
        out["bad_time"] = flow.bad_time.clone()          # episode time of the first bad step (NaN: none)
        return out


# the episode's score keys of policy.penalty_terms' terms (es_log.jsonl and analyze.py read them so)
PEN_KEYS = dict(temporal="pen_t", spatial="pen_s", mean="pen_0", energy="pen_e")


def fitness_from_scores(s: dict, ref: dict, a: Args) -> dict:
    """DR, penalties, net saving, guard and the fitness for one batch of scores. The episode keeps
    the window means of dp/dx and the wall power alone, so its pumping power is -<dp/dx> U_b with
    U_b = 1 (held by the solver) and H = 1."""
    dr = P.drag_reduction(s["dpdx"], ref["dpdx"])
    pen = P.penalty({name: s[k] for name, k in PEN_KEYS.items()}, a.lambda_t, a.lambda_s, a.lambda_0, a.lambda_e)
    net = P.net_saving(P.expenditure(-s["dpdx"], s["wall_power"], 1.0), -ref["dpdx"])
    dr_last = P.drag_reduction(s["dpdx_last"], ref["dpdx_last"])
    uout_ratio = s["uout_last"] / ref["uout_last"]
    guard = (uout_ratio < a.guard_rms) | (dr_last > a.guard_dr)
    fit = dr - pen if a.objective == "dr" else net
    return dict(fitness=fit, dr=dr, penalty=pen, net_saving=net, guard=guard, dr_last=dr_last, uout_ratio=uout_ratio,
                **{k: s[k] for k in ("pen_t", "pen_s", "pen_0", "pen_e", "wall_power", "ke_flux")},
                healthy=s["healthy"], bad_time=s["bad_time"])


# ----------------------------------------------------------------------------------
# Set-up helpers: device, distributed, inputs
# ----------------------------------------------------------------------------------
def setup_distributed(device: torch.device):
    """(rank, world, device): torchrun sets WORLD_SIZE; NCCL on GPUs (rank r on cuda:LOCAL_RANK),
    gloo on CPUs; one process keeps the --device it was given."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        cuda = device.type == "cuda"
        dist.init_process_group("nccl" if cuda else "gloo")
        rank = dist.get_rank()
        if cuda:
            device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
            torch.cuda.set_device(device)
        return rank, world, device
    return 0, 1, device


def resolve_preset(a: Args, on_cuda: bool) -> tuple[str, str]:
    if a.preset != "auto":
        return a.preset, ""
    if on_cuda:
        return "paper", "CUDA available: the paper's set-up (preset paper)"
    return "demo", ("no CUDA: the CPU demo (preset demo: 2 pairs, 3 generations, 2 + 6 actuations, sigma 0.1); "
                    "pass --preset paper on a GPU for the paper's set-up")


def load_init(path: str, cfg, a: Args) -> tuple[dict, str]:
    """(member 0's u, v, w, p as tensors, the field's content checksum)."""
    if not os.path.isfile(path):
        raise ESError(f"initial field not found: {path} (make one with solver.py, see README)")
    f = S.load_field(path)
    shp = (cfg.nz, cfg.ny, cfg.nx)
    if f["u"].shape[1:] != shp:
        raise ESError(f"{path} holds a {f['u'].shape[1:]} field, the grid is {shp}")
    return {k: torch.as_tensor(np.asarray(f[k][0])) for k in ("u", "v", "w", "p")}, S.field_sha256(f)


PICKLE_HINT = "if you trust its source, pass --allow-pickle"


def load_warm_start(path: str, a: Args, demo: bool):
    if not os.path.isfile(path) and demo:
        torch.manual_seed(a.seed)
        net = P.PolicyNet()                              # seeded random initialisation
        return net, {"warm_start": "random (seed %d): %s absent" % (a.seed, S.project_path(path))}
    net, meta = P.load_policy(path, allow_pickle=a.allow_pickle, pickle_hint=PICKLE_HINT)
    # the warm start's own metadata, prefixed so it cannot collide with this stage's keys
    return net, {"warm_start": S.project_path(path),
                 **{f"warm_{k}": v for k, v in meta.items() if isinstance(v, (str, int, float))}}


# what a run leaves in runs/NAME (a folder holding any of them is a previous run's); es_state.pt resumes
ES_OUTPUTS = ("es_state.pt", "es_state.pt.tmp", "es_log.jsonl", "es_summary.json", "es_curve.png",
              "policy_mean.pt", "policy_best.pt", "policy_deployed.pt")
STATE_KEYS = ("mean", "adam", "history", "records", "means", "ref", "generation")
# settings a resumed run must share with the run it continues (--generations may grow)
SAME_ON_RESUME = ("pairs", "sigma", "lr", "l2", "seed", "objective", "settle", "score", "steps_per_actuation",
                  "lambda_t", "lambda_s", "lambda_0", "lambda_e", "reset_every", "nx", "ny", "nz", "det_index", "dtype",
                  "guard_rms", "guard_z", "guard_dr")
# settings of es_state.pt files written before the flags were renamed: old name -> new name
OLD_NAMES = dict(name="run_name", steps_per_action="steps_per_actuation", lam_t="lambda_t", lam_s="lambda_s",
                 lam_0="lambda_0", lam_e="lambda_e")


def saved_settings(st: dict) -> dict:
    """The settings an es_state.pt was made with, in this version's names (an earlier state's
    lam_t ... are lambda_t ..., its grid 'NX,NY,NZ' is nx, ny, nz)."""
    saved = dict(st.get("args")) if isinstance(st.get("args"), dict) else {}
    for old, new in OLD_NAMES.items():
        if old in saved:
            saved.setdefault(new, saved.pop(old))
    if "grid" in saved:
        sizes = [int(v) for v in str(saved.pop("grid") or "0,0,0").split(",")]
        saved.update(zip(("nx", "ny", "nz"), sizes))
    return saved


def load_es_state(path: str, a: Args, d: int) -> dict:
    """es_state.pt, checked: its keys, the size of its mean, the settings it was made with."""
    st = P.read_checkpoint(path, "ES state", a.allow_pickle, PICKLE_HINT)
    missing = [k for k in STATE_KEYS if not isinstance(st, dict) or k not in st]
    if missing:
        raise ESError(f"{path} is not a refine_es.py state: missing {', '.join(missing)}")
    if not torch.is_tensor(st["mean"]) or st["mean"].numel() != d:
        n = st["mean"].numel() if torch.is_tensor(st["mean"]) else type(st["mean"]).__name__
        raise ESError(f"{path}: its mean has {n} parameters, the policy {d}")
    g = st["generation"]
    if not isinstance(g, int) or g < 0 or len(st["means"]) != g or len(st["history"]) != g:
        raise ESError(f"{path}: inconsistent state (generation {g}, {len(st['means'])} means, "
                      f"{len(st['history'])} history entries)")
    if not isinstance(st["ref"], dict) or "uout_last" not in st["ref"]:
        raise ESError(f"{path} was made with the sensing-plane relaminarisation guard (u' rms at z_d), which "
                      "flagged controllers that only quiet the wall region; start another --run-name")
    saved = saved_settings(st)
    diff = [f"--{k.replace('_', '-')} {saved[k]} (given {getattr(a, k)})" for k in SAME_ON_RESUME
            if k in saved and saved[k] != getattr(a, k)]
    if diff:
        raise ESError(f"{path} was made with other settings: {'; '.join(diff)}; resume with those, "
                      "or start another --run-name")
    if g and min(r["generation"] for r in st["records"]) == 0:   # an earlier 0-based state: number from 1
        for r in st["records"] + st["history"]:
            r["generation"] += 1
    return st


def plot_curve(out: str, hist: list):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator
    g = [h["generation"] for h in hist]
    pct = lambda k: [100 * h[k] if h[k] is not None and math.isfinite(h[k]) else math.nan for h in hist]
    fig, ax = plt.subplots(figsize=(5, 3.4), layout="constrained")
    ax.plot(g, pct("best_fitness"), "o-", color="#CC3311", label="best fitness")
    ax.plot(g, pct("mean_dr"), "s--", color="#0077BB", label="population-mean DR")
    ax.axhline(0.0, color="0.6", lw=0.6, zorder=0)
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness, DR (%)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(min(g) - 0.5, max(g) + 0.5)
    fig.legend(loc="outside upper center", ncol=2, frameon=False)   # above the axes, never on the data
    S.atomic_write(os.path.join(out, "es_curve.png"), lambda tmp: fig.savefig(tmp, dpi=130, format="png"))
    plt.close(fig)


def _here(path: str) -> str:
    """A path for a command to type in the working directory: relative when inside it."""
    full = os.path.abspath(path)
    cwd = os.getcwd()
    return os.path.relpath(full, cwd) if os.path.commonpath([full, cwd]) == cwd else full


def next_command(a: Args, preset: str, cfg, init_path: str, out: str) -> str:
    """The evaluate.py command that takes the deployed policy on to the four-case comparison."""
    cmd = ["python", _here(os.path.join(ROOT, "evaluate.py")), "--preset", preset, "--init", _here(init_path),
           "--es", _here(os.path.join(out, "policy_deployed.pt"))]
    base = S.Config.preset(preset)
    for k in ("nx", "ny", "nz", "det_index"):
        if getattr(cfg, k) != getattr(base, k):
            cmd += [f"--{k.replace('_', '-')}", str(getattr(cfg, k))]
    if a.steps_per_actuation != Args.steps_per_actuation:
        cmd += ["--steps-per-actuation", str(a.steps_per_actuation)]
    if preset == "demo":                                # the short CPU windows of evaluate.py's own demo
        cmd += ["--device", "cpu", "--window-learnt", "4.25", "--window-baseline", "2.125", "--block-min", "0.5"]
    if os.path.normpath(a.runs_dir) != "runs":
        cmd += ["--runs-dir", _here(a.runs_dir)]
    return " ".join(cmd + ["--run-name", "eval_" + os.path.basename(out)])


# ----------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------
def main(argv=None):
    a = parse_args(argv)
    S.load_compile_cache(a.compile_cache)
    rc = None
    try:
        rc = S.report_errors(lambda: run(a, argv), ESError, P.CheckpointError,
                             interrupted="interrupted: es_state.pt in the run folder continues with --resume "
                                         "(the generation in progress is run again)")
        return rc
    finally:
        if os.environ.get("RANK", "0") == "0":   # one writer under torchrun
            S.save_compile_cache(a.compile_cache)
        if dist.is_initialized():
            leave_process_group(rc)


def leave_process_group(rc: int | None):
    """End a torchrun rank with exit status rc (None: an exception is on its way up, left to Python).
    A gloo worker thread may still hold the last collective's tensors and need the GIL to free them;
    met during the interpreter's shutdown, that thread aborts the process (std::terminate, SIGABRT)
    after every output is written. So the ranks meet at a barrier (none tears down while another
    still talks), and the process ends, its output flushed, without the interpreter's shutdown."""
    if rc == 0:
        dist.barrier()
    dist.destroy_process_group()
    if rc is not None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)


def run(a: Args, argv=None) -> int:
    S.set_threads(a.threads)
    device = S.pick_device(a.device)
    preset, why = resolve_preset(a, device.type == "cuda")
    if a.preset == "auto" and preset == "demo":          # a newcomer's first run: small and quick
        given = {t.split("=")[0][2:].replace("-", "_") for t in (sys.argv[1:] if argv is None else argv)
                 if t.startswith("--")}
        if "population" in given:
            given.add("pairs")
        for k, v in dict(pairs=2, generations=3, settle=2, score=6, sigma=0.1).items():
            if k not in given:
                setattr(a, k, v)
    dtype = {"float32": torch.float32, "float64": torch.float64}[a.dtype]
    cfg = S.grid_config(preset, a.nx, a.ny, a.nz, a.det_index)
    if cfg.nx % 4 or cfg.ny % 4:
        raise ESError(f"the 4-cell patch does not divide the {cfg.nx}x{cfg.ny} wall grid")
    a.run_name = a.run_name or f"es_{preset}_{a.objective}_seed{a.seed}"
    out = os.path.join(a.runs_dir, a.run_name)
    init_path = a.init or (os.path.join(ROOT, "data", "demo_field.h5") if preset == "demo"
                           else os.path.join("runs", "fields", f"{preset}_field.h5"))
    warm_path = a.warm_start or os.path.join(ROOT, "policies", "gru_marl_mfu.pt")
    # every input is checked before anything is written (or any process group is formed)
    fields, sha = load_init(init_path, cfg, a)
    net, warm_meta = load_warm_start(warm_path, a, demo=preset == "demo" and not a.warm_start)
    m0 = P.get_flat(net).double()
    d = m0.numel()
    state_path = os.path.join(out, "es_state.pt")
    stale = S.claim_run_folder(out, ES_OUTPUTS, a.resume, a.overwrite, "es_state.pt")
    st = load_es_state(state_path, a, d) if a.resume else None

    rank, world, device = setup_distributed(device)
    made = S.new_dirs(out)
    try:
        if rank == 0:
            for f in stale:                              # --overwrite: nothing of the old run outlives it
                os.remove(os.path.join(out, f))
        os.makedirs(out, exist_ok=True)
        return _refine(a, cfg, preset, why, rank, world, device, dtype, (fields, sha), net, warm_meta, m0, out,
                       init_path, st)
    finally:
        S.discard_new_dirs(made)                         # only if nothing was written


COLS = ("fitness", "dr", "penalty", "net_saving", "guard", "healthy", "pen_t", "pen_s", "pen_0",
        "pen_e", "wall_power", "ke_flux", "bad_time", "dr_last", "uout_ratio")   # one row of a generation's table


def restore(st, mean, opt, state_path, log):
    """(history, records, means, reference, generations done) of a resumed state, mean and Adam loaded."""
    if st is None:
        return [], [], [], None, 0
    with torch.no_grad():
        mean.copy_(st["mean"])
    try:
        opt.load_state_dict(st["adam"])
    except (KeyError, ValueError, TypeError) as e:
        raise ESError(f"{state_path}: unreadable optimiser state ({type(e).__name__})") from None
    log(f"resumed {state_path} after generation {st['generation']}")
    return st["history"], st["records"], st["means"], st["ref"], st["generation"]


def track_field(st, sha, ref, gen0, init_path, log):
    """(fields scored on, reference or None to measure): [{sha256, first_generation, reference}], the last
    one current. A field regenerated on another machine may differ: its reference is re-measured, and
    candidates are compared (best, deployed) only among the generations scored on the current field."""
    seen = list(st.get("fields") or []) if st is not None else []
    if st is not None and not seen:                      # a state from before checksums: its field is taken as this
        seen = [dict(sha256=sha, first_generation=1, reference=ref, assumed=True)]
    if not seen or seen[-1]["sha256"] != sha:
        if seen:
            log(f"initial field {S.project_path(init_path)} (sha256 {sha[:12]}) differs from the one generations "
                f"{seen[-1]['first_generation']}..{gen0} were scored on ({seen[-1]['sha256'][:12]}): "
                "the uncontrolled reference is re-measured on it, and from here on candidates are compared only "
                "with those scored on it")
            ref = None
        seen.append(dict(sha256=sha, first_generation=gen0 + 1, reference=None))
    return seen, ref


def measure_reference(cfg, fields, a, device, dtype, rank, world, log) -> dict:
    """The uncontrolled episode over the same window from the same state: rank 0 runs it, all get it."""
    t0 = time.time()
    vec = torch.zeros(3, dtype=torch.float64, device=device)
    if rank == 0:
        ev = Evaluator(cfg, fields, 1, a, device, dtype)
        refsc = ev.episode(P.ZeroController())
        del ev
        vec = torch.stack([refsc["dpdx"][0], refsc["dpdx_last"][0], refsc["uout_last"][0]])
    if world > 1:
        dist.broadcast(vec, 0)
    ref = dict(dpdx=float(vec[0]), dpdx_last=float(vec[1]), uout_last=float(vec[2]))
    if not all(math.isfinite(v) for v in ref.values()) or ref["dpdx"] >= 0:
        raise ESError(f"the uncontrolled reference episode is not a turbulent channel (dp/dx = {ref['dpdx']:.3g}): "
                      "check the initial field")
    log(f"reference (uncontrolled, same initial field and window): dpdx = {ref['dpdx']:.6f}, "
        f"u' rms of the outer layer z >= {a.guard_z:g} = {ref['uout_last']:.4f} ({time.time() - t0:.1f} s)")
    return ref


def score_population(thetas, mine, chunk, evaluators, cfg, fields, a, device, dtype, reft, bar, world):
    """The generation's fitness table (population x COLS): this rank's candidates in chunks of the
    solver batch, one population-batched policy per chunk, the rows summed over the ranks."""
    table = torch.zeros(len(thetas), len(COLS), dtype=torch.float64, device=device)
    for c0 in range(0, len(mine), chunk):
        idx = mine[c0:c0 + chunk]
        if len(idx) not in evaluators:
            evaluators[len(idx)] = Evaluator(cfg, fields, len(idx), a, device, dtype)
        ev = evaluators[len(idx)]
        params = torch.stack([thetas[i] for i in idx]).to(device, dtype)
        ctrl = P.GRUController(params, batch=len(idx), grid=ev.grid, reset_every=a.reset_every)
        sc = fitness_from_scores(ev.episode(ctrl, bar), reft, a)
        for j, i in enumerate(idx):
            table[i] = torch.stack([sc[c][j].double() for c in COLS])
    if world > 1:
        dist.all_reduce(table)                           # each row is filled by exactly one rank
    return table.cpu()


def rank_fitness(table, gen, tag, gi, state_path, log):
    """(records, valid records, fitness for the ranks): a candidate that blew up or heads for laminar
    gets the worst rank; a generation without a valid candidate is an error."""
    pop = table.shape[0]
    rec = [dict(generation=gen, index=i, pair=i // 2, sign="+" if i % 2 == 0 else "-", field=tag,
                **{c: float(table[i, j]) for j, c in enumerate(COLS)}) for i in range(pop)]
    for r in rec:
        r["guard"], r["healthy"] = bool(r["guard"] > 0.5), bool(r["healthy"] > 0.5)
    fit = table[:, 0].clone()
    bad = ~(table[:, 5] > 0.5) | (table[:, 4] > 0.5) | ~torch.isfinite(fit)
    for r in rec:
        if not r["healthy"] or not math.isfinite(r["fitness"]):
            when = f" at t = {r['bad_time']:.2f} of its episode" if math.isfinite(r["bad_time"]) else ""
            log(f"  candidate {r['index']} of generation {gen}: NaN or CFL blow-up{when}, given the worst rank")
        elif r["guard"]:
            log(f"  candidate {r['index']} of generation {gen}: relaminarisation guard (outer-layer u' rms "
                f"{r['uout_ratio']:.2f} of uncontrolled, DR of the last 10 actuations {100 * r['dr_last']:.1f} %), "
                "given the worst rank")
    ok = [r for r in rec if r["healthy"] and not r["guard"] and math.isfinite(r["fitness"])]
    if not ok:
        kept = f"{state_path} still holds generation {gi}" if gi else "nothing was saved"
        raise ESError(f"generation {gen}: no valid candidate (all {pop} blew up or tripped the relaminarisation "
                      f"guard), so there is no gradient; {kept} (a smaller --sigma may help)")
    good = fit[~bad]
    fit[bad] = good.min() - 1.0 - torch.arange(int(bad.sum()), dtype=torch.float64)
    return rec, ok, fit


def _refine(a, cfg, preset, why, rank, world, device, dtype, init, net, warm_meta, m0, out, init_path, st):
    log = (lambda *m: print(*m, flush=True)) if rank == 0 else (lambda *m: None)
    fields, sha = init
    if why:
        log(why)
    log(f"warm start: {warm_meta['warm_start']}")
    d = m0.numel()
    pop = 2 * a.pairs
    mine = list(range(rank, pop, world))                 # this rank's candidates
    chunk = a.chunk or len(mine)
    state_path = os.path.join(out, "es_state.pt")

    # state: mean, Adam, generation, history; everything else is regenerated from seeds.
    # Generations are numbered from 1 everywhere (log, files, plot); gi = generation - 1 seeds the noise.
    mean = m0.clone().requires_grad_(True)
    opt = torch.optim.Adam([mean], lr=a.lr)
    hist, records, means, ref, gen0 = restore(st, mean, opt, state_path, log)
    fields_seen, ref = track_field(st, sha, ref, gen0, init_path, log)
    if ref is None:                                      # measured once per initial field
        ref = measure_reference(cfg, fields, a, device, dtype, rank, world, log)
    fields_seen[-1]["reference"] = ref
    tag = sha[:12]
    reft = {k: torch.tensor(v, dtype=torch.float64, device=device) for k, v in ref.items()}

    from tqdm import tqdm
    evaluators = {}
    stopped = False
    for gi in range(gen0, a.generations):
        gen = gi + 1
        if a.time_budget and gi > gen0 and out_of_time(a.time_budget, hist[-1]["seconds"], world, device):
            stopped = True
            break
        t0 = time.time()
        m = mean.detach().clone()
        xis = [noise(a.seed, gi, k, d) for k in range(a.pairs)]
        thetas = [m + (1 if i % 2 == 0 else -1) * a.sigma * xis[i // 2] for i in range(pop)]
        bar = tqdm(total=len(mine) * (a.settle + a.score), desc=f"gen {gen}/{a.generations}",
                   unit="act", disable=rank != 0, leave=False)
        table = score_population(thetas, mine, chunk, evaluators, cfg, fields, a, device, dtype, reft, bar, world)
        bar.close()
        rec, ok, fit = rank_fitness(table, gen, tag, gi, state_path, log)
        g = es_gradient(fit, xis, a.sigma)
        opt.zero_grad()
        mean.grad = -(g - a.l2 * mean.detach())          # ascent with L2 decay, as a loss gradient
        opt.step()
        means.append(m)
        records.extend(rec)
        hist.append(dict(generation=gen, field=tag, best_fitness=max(r["fitness"] for r in ok),
                         mean_dr=float(np.mean([r["dr"] for r in ok])),
                         mean_fitness=float(np.mean([r["fitness"] for r in ok])),
                         mean_penalty=float(np.mean([r["penalty"] for r in ok])),
                         n_flagged=pop - len(ok), seconds=time.time() - t0,
                         sec_per_actuation=sum(e.sec_per_actuation for e in evaluators.values())))
        if rank == 0:
            state = dict(mean=mean.detach().clone(), adam=opt.state_dict(), history=hist, records=records,
                         means=means, ref=ref, generation=gen, args=dataclasses.asdict(a), fields=fields_seen)
            S.atomic_write(state_path, lambda tmp: torch.save(state, tmp))
            write_outputs(out, a, cfg, preset, hist, records, means, mean.detach(), net, warm_meta, ref, d, init_path,
                          fields_seen)
        h = hist[-1]
        log(f"generation {gen}: best fitness {h['best_fitness']:.4f}, mean DR {h['mean_dr']:.4f}, "
            f"mean penalty {h['mean_penalty']:.4f}, {h['n_flagged']} flagged, {h['seconds']:.1f} s "
            f"({h['sec_per_actuation']:.3f} s per actuation of all {len(mine)} candidates)")
    if stopped:
        log(f"stopped by --time-budget {a.time_budget:g} s after generation {hist[-1]['generation']} "
            f"of {a.generations}; continue with the same command and --resume")
    if rank == 0:
        report(out, a, preset, cfg, init_path, log)
    return 0


def out_of_time(budget: float, last_seconds: float, world: int, device) -> bool:
    """Whether another generation, timed as the last one (plus the writes), would overrun the budget.
    Rank 0 decides for all ranks, so every rank stops after the same generation."""
    late = time.perf_counter() - T_START + 1.1 * last_seconds + 10 > budget
    if world > 1:
        flag = torch.tensor([float(late)], device=device)
        dist.broadcast(flag, 0)
        late = bool(flag.item())
    return late


def report(out, a, preset, cfg, init_path, log):
    """The deployed candidate, the outputs and the next command, on the screen."""
    with open(os.path.join(out, "es_summary.json")) as fh:
        s = json.load(fh)
    dep = s["deployed"]
    log(json.dumps({k: s[k] for k in ("best_fitness", "mean_dr")}))
    log(f"deployed: generation {dep['generation']}, candidate {dep['index']}, fitness {dep['fitness']:.4f}, "
        f"DR {100 * dep['dr']:.2f}%, penalty {dep['penalty']:.4f}")
    log(f"outputs in {out}: es_summary.json (per-generation fitness and DR, the deployed candidate), "
        "es_curve.png (the refinement curve), es_log.jsonl (every candidate), policy_deployed.pt (the controller "
        "to evaluate), policy_best.pt, policy_mean.pt, es_state.pt (for --resume)")
    log(f"next: {next_command(a, preset, cfg, init_path, out)}")


def write_outputs(out, a, cfg, preset, hist, records, means, mean, net, warm_meta, ref, d, init_path, fields_seen):
    """es_log.jsonl, es_summary.json, es_curve.png and the mean/best/deployed policies."""
    S.write_text(os.path.join(out, "es_log.jsonl"),
                 "".join(json.dumps(S.strict_json(r), allow_nan=False) + "\n" for r in records))
    tag = fields_seen[-1]["sha256"][:12]                # best and deployed: among candidates of the current field
    ok = [r for r in records if r["healthy"] and not r["guard"] and math.isfinite(r["fitness"])
          and r.get("field", tag) == tag]
    best = max(ok, key=lambda r: r["fitness"])           # every generation has a valid candidate
    near = [r for r in ok if r["fitness"] >= best["fitness"] - a.tolerance] or [best]
    deployed = min(near, key=lambda r: r["penalty"])

    def theta(r):
        xi = noise(a.seed, r["generation"] - 1, r["pair"], d)
        return means[r["generation"] - 1] + (1 if r["sign"] == "+" else -1) * a.sigma * xi

    command = " ".join([S.project_path(sys.argv[0])] + sys.argv[1:])
    meta = dict(stage="refine_es", preset=preset, objective=a.objective, grid=f"{cfg.nx}x{cfg.ny}x{cfg.nz}",
                generations=len(hist), command=command, **warm_meta)
    for tag, vec, extra in (("mean", mean, {}), ("best", theta(best), dict(fitness=best["fitness"])),
                            ("deployed", theta(deployed), dict(fitness=deployed["fitness"], dr=deployed["dr"],
                                                               penalty=deployed["penalty"], generation=deployed["generation"]))):
        P.set_flat(net, vec.float())
        P.save_policy(os.path.join(out, f"policy_{tag}.pt"), net, {**meta, **extra, "which": tag})
    args = dataclasses.asdict(a)
    args.update(init=S.project_path(a.init), warm_start=S.project_path(a.warm_start))
    summary = dict(preset=preset, objective=a.objective, args=args, init=S.project_path(init_path),
                   warm_start=warm_meta["warm_start"], generation_numbering="from 1", reference=ref,
                   field_sha256=fields_seen[-1]["sha256"], fields=fields_seen,
                   best_fitness=[h["best_fitness"] for h in hist], mean_dr=[h["mean_dr"] for h in hist],
                   mean_fitness=[h["mean_fitness"] for h in hist], mean_penalty=[h["mean_penalty"] for h in hist],
                   n_flagged=[h["n_flagged"] for h in hist], seconds=[h["seconds"] for h in hist],
                   best={k: best[k] for k in ("generation", "index", "fitness", "dr", "penalty", "net_saving")},
                   deployed={k: deployed[k] for k in ("generation", "index", "fitness", "dr", "penalty",
                                                       "net_saving", "wall_power")})
    S.write_json(os.path.join(out, "es_summary.json"), summary)
    plot_curve(out, hist)


if __name__ == "__main__":
    sys.exit(main())
