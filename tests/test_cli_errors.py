"""Bad command lines and bad inputs of solver.py, refine_es.py, pretrain_marl.py and evaluate.py,
each run in a folder of its own: exactly one line on stderr, starting with 'error:', exit status 2,
and nothing written (no new file or folder). Every case fails before any simulation. The first case
of each script runs as a subprocess of its own (what a user sees, import-time output included); the
rest run in two worker processes that import torch once and run each script as __main__
(runpy), which spares the table ~60 subprocess start-ups of torch."""
import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import policy as P

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO_FIELD = os.path.join(ROOT, "data", "demo_field.h5")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "MPLBACKEND": "Agg", "PYTHONPATH": ROOT}

EVAL = ["--preset", "demo", "--init", DEMO_FIELD, "--device", "cpu", "--cases", "noctrl", "--no-progress",
        "--run-name", "e"]
ES = "runs/es_demo_dr_seed0"       # the run folder of `python refine_es.py` on a CPU


def _touch(*paths):
    def make(d):
        for p in paths:
            os.makedirs(os.path.dirname(os.path.join(d, p)) or d, exist_ok=True)
            with open(os.path.join(d, p), "w") as fh:
                fh.write("a previous run's file\n")
    return make


def _garbage(path):
    def make(d):
        os.makedirs(os.path.dirname(os.path.join(d, path)) or d, exist_ok=True)
        with open(os.path.join(d, path), "wb") as fh:
            fh.write(b"not what it claims to be")
    return make


def _torch_file(path, obj):
    def make(d):
        os.makedirs(os.path.dirname(os.path.join(d, path)) or d, exist_ok=True)
        torch.save(obj, os.path.join(d, path))
    return make


def _pickled_policy(path):
    def make(d):
        P.save_policy(os.path.join(d, path), P.PolicyNet(), {})
        ck = torch.load(os.path.join(d, path), weights_only=True)
        ck["meta"]["args"] = argparse.Namespace(lr=1.0)   # an object the weights-only reader refuses
        torch.save(ck, os.path.join(d, path))
    return make


# (id, script, arguments, set-up of the folder, a phrase the error line must hold)
CASES = [
    ("solver-dtype", "solver.py", ["--dtype", "float16"], None, "invalid choice: 'float16'"),
    ("solver-device", "solver.py", ["--device", "foo"], None, "--device"),
    ("solver-time-negative", "solver.py", ["--time", "-5"], None, "--time"),
    ("solver-time-text", "solver.py", ["--time", "abc"], None, "not a number"),
    ("solver-gr-negative", "solver.py", ["--gr", "-0.5"], None, "--gr"),
    ("solver-save-every", "solver.py", ["--save-every", "-1"], None, "--save-every"),
    ("solver-nz", "solver.py", ["--nz", "2"], None, "--nz"),
    ("solver-batch", "solver.py", ["--batch", "0"], None, "--batch"),
    ("solver-preset", "solver.py", ["--preset", "huge"], None, "invalid choice"),
    ("solver-stats-after-end", "solver.py", ["--time", "1", "--stats-from", "5"], None, "--stats-from"),
    ("solver-det-index", "solver.py", ["--preset", "demo", "--det-index", "48"], None,
     "--det-index 48 does not fit nz = 48"),
    ("solver-det-index-preset", "solver.py", ["--preset", "demo", "--nz", "8"], None,
     "--det-index 10 (the demo preset's) does not fit nz = 8"),
    ("solver-old-flag", "solver.py", ["--out", "runs/s"], None, "unrecognized arguments: --out"),
    ("solver-tile-without-init", "solver.py", ["--tile", "4", "4"], None, "--tile needs"),
    ("solver-init-missing", "solver.py", ["--init", "nope.h5"], None, "field file not found"),
    ("solver-init-corrupt", "solver.py", ["--preset", "demo", "--device", "cpu", "--init", "bad.h5"],
     _garbage("bad.h5"), "corrupt or incomplete field file"),
    ("solver-resume-nothing", "solver.py", ["--resume", "--run-name", "s"], None, "--resume: no runs/s/field.h5"),
    ("solver-previous-run", "solver.py", ["--preset", "demo", "--device", "cpu", "--run-name", "s"],
     _touch("runs/s/field.h5", "runs/s/summary.json"), "holds a previous run"),
    ("solver-resume-and-overwrite", "solver.py", ["--resume", "--overwrite", "--run-name", "s"],
     _touch("runs/s/field.h5"), "exclude each other"),
    ("es-dtype", "refine_es.py", ["--dtype", "float16"], None, "invalid choice: 'float16'"),
    ("es-device", "refine_es.py", ["--device", "foo"], None, "--device"),
    ("es-nz-text", "refine_es.py", ["--nz", "abc"], None, "not an integer"),
    ("es-nx-small", "refine_es.py", ["--nx", "2"], None, "--nx"),
    ("es-grid-patch", "refine_es.py", ["--nx", "30", "--ny", "30"], None, "4-cell patch"),
    ("es-det-index-preset", "refine_es.py", ["--nx", "16", "--ny", "16", "--nz", "8"], None,
     "--det-index 10 (the demo preset's) does not fit nz = 8: give --det-index 1..7"),
    ("es-det-index", "refine_es.py", ["--det-index", "60"], None, "--det-index 60 does not fit nz = 48"),
    ("es-old-flag", "refine_es.py", ["--steps_per_action", "5"], None, "unrecognized arguments"),
    ("es-chunk", "refine_es.py", ["--chunk", "-1", "--generations", "1"], None, "--chunk"),
    ("es-population", "refine_es.py", ["--population", "5"], None, "must be even"),
    ("es-sigma", "refine_es.py", ["--sigma", "0"], None, "--sigma"),
    ("es-lambda", "refine_es.py", ["--lambda-e", "-1"], None, "--lambda-e"),
    ("es-init-missing", "refine_es.py", ["--init", "nope.h5"], None, "initial field not found"),
    ("es-warm-missing", "refine_es.py", ["--warm-start", "nope.pt"], None, "policy checkpoint not found"),
    ("es-warm-corrupt", "refine_es.py", ["--warm-start", "bad.pt"], _garbage("bad.pt"), "corrupt"),
    ("es-warm-pickled", "refine_es.py", ["--warm-start", "pickled.pt"], _pickled_policy("pickled.pt"),
     "pass --allow-pickle"),
    ("es-resume-nothing", "refine_es.py", ["--resume"], None, f"--resume: no {ES}/es_state.pt"),
    ("es-previous-run", "refine_es.py", [], _touch(f"{ES}/es_state.pt", f"{ES}/es_summary.json"),
     "holds a previous run"),
    ("es-resume-missing-keys", "refine_es.py", ["--resume"],
     _torch_file(f"{ES}/es_state.pt", {"mean": torch.zeros(3), "generation": 1}), "missing adam"),
    ("es-resume-corrupt", "refine_es.py", ["--resume"], _garbage(f"{ES}/es_state.pt"), "corrupt"),
    ("es-resume-pickled", "refine_es.py", ["--resume"],
     _torch_file(f"{ES}/es_state.pt", {"args": argparse.Namespace(a=1)}), "pass --allow-pickle"),
    ("marl-device", "pretrain_marl.py", ["--device", "foo"], None, "--device"),
    ("marl-det-index", "pretrain_marl.py", ["--preset", "demo", "--det-index", "48"], None,
     "--det-index 48 does not fit nz = 48"),
    ("marl-det-index-text", "pretrain_marl.py", ["--det-index", "x"], None, "not an integer"),
    ("marl-gamma", "pretrain_marl.py", ["--preset", "demo", "--gamma", "1.5"], None, "gamma"),
    ("marl-resume-nothing", "pretrain_marl.py", ["--resume", "--run-name", "m"], None, "no checkpoint to resume"),
    ("marl-time-budget", "pretrain_marl.py", ["--preset", "demo", "--time-budget", "-1"], None, "--time-budget"),
    ("marl-reward-at", "pretrain_marl.py", ["--preset", "demo", "--reward-at", "start"], None, "--reward-at"),
    ("eval-device", "evaluate.py", EVAL + ["--device", "foo"], None, "--device"),
    ("eval-dtype", "evaluate.py", EVAL + ["--dtype", "float16"], None, "invalid choice: 'float16'"),
    ("eval-preset", "evaluate.py", EVAL + ["--preset", "huge"], None, "invalid choice"),
    ("eval-old-flag", "evaluate.py", EVAL + ["--domain", "demo"], None, "unrecognized arguments: --domain"),
    ("eval-det-index", "evaluate.py", EVAL + ["--det-index", "48"], None, "--det-index 48 does not fit nz = 48"),
    ("eval-det-index-zero", "evaluate.py", EVAL + ["--det-index", "0"], None, "--det-index 0: must be >= 1"),
    ("eval-snapshots", "evaluate.py", EVAL + ["--snapshots", "-1"], None, "--snapshots -1"),
    ("eval-settle", "evaluate.py", EVAL + ["--settle", "-5"], None, "--settle -5"),
    ("eval-spinup", "evaluate.py", EVAL + ["--spinup-time", "-3"], None, "--spinup-time -3"),
    ("eval-window", "evaluate.py", EVAL + ["--window-baseline", "0"], None, "--window-baseline"),
    ("eval-init-corrupt", "evaluate.py", EVAL + ["--init", "bad.h5"], _garbage("bad.h5"), "corrupt"),
    ("eval-policy-pickled", "evaluate.py", EVAL + ["--cases", "noctrl,es", "--es", "pickled.pt"],
     _pickled_policy("pickled.pt"), "only weights-only files are read"),
    ("eval-resume-nothing", "evaluate.py", ["--resume", "--run-name", "e"], None, "--resume: no runs/e/checkpoint.pt"),
    ("eval-resume-no-name", "evaluate.py", ["--resume"], None, "--resume needs --run-name"),
    ("eval-eager-compile", "evaluate.py", ["--eager", "--compile"], None, "contradict each other"),
    ("eval-previous-run", "evaluate.py", EVAL, _touch("runs/e/summary.json", "runs/e/stats_noctrl.h5"),
     "holds a previous run"),
    ("eval-unfinished-run", "evaluate.py", EVAL, _touch("runs/e/checkpoint.pt"), "--resume to continue it"),
    ("eval-resume-missing-keys", "evaluate.py", ["--resume", "--run-name", "e"],
     _torch_file("runs/e/checkpoint.pt", {"config": {}}), "not an evaluate.py checkpoint"),
    ("eval-resume-pickled", "evaluate.py", ["--resume", "--run-name", "e"],
     _torch_file("runs/e/checkpoint.pt", {"config": argparse.Namespace(a=1)}), "only weights-only files"),
]


def _listing(d):
    out = set()
    for root, dirs, files in os.walk(d):
        out.update(os.path.relpath(os.path.join(root, x), d) for x in dirs + files)
    return out


# runs [script, args, folder] triples as `python script args` would, in one process: the exit
# status and stderr of each, as JSON on stdout
WORKER = r"""
import contextlib, io, json, os, runpy, sys
out = []
for script, args, d in json.load(sys.stdin):
    os.chdir(d)
    sys.argv, err, rc = [script, *args], io.StringIO(), 0
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException as e:
            rc = 1
            print(f"Traceback (uncaught) {type(e).__name__}: {e}", file=sys.stderr)
    out.append([rc, err.getvalue()])
sys.__stdout__.write(json.dumps(out))
"""


def _prepare(case, base):
    name, script, args, setup, _ = case
    d = os.path.join(base, name)
    os.makedirs(d)
    if setup:
        setup(d)
    return [os.path.join(ROOT, script), args, d]


def _cold(job):
    r = subprocess.run([sys.executable, job[0], *job[1]], cwd=job[2], env=ENV, capture_output=True,
                       text=True, timeout=300)
    return r.returncode, r.stderr


def _warm(jobs):
    r = subprocess.run([sys.executable, "-c", WORKER], input=json.dumps(jobs), env=ENV, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """{case id: (exit status, stderr, the folder's listing before, after)}."""
    base = str(tmp_path_factory.mktemp("cli"))
    jobs = [_prepare(c, base) for c in CASES]
    before = [_listing(j[2]) for j in jobs]
    cold = sorted({c[1]: i for i, c in reversed(list(enumerate(CASES)))}.values())   # each script's first
    warm = [i for i in range(len(CASES)) if i not in cold]
    halves = [warm[0::2], warm[1::2]]
    with ThreadPoolExecutor(max_workers=len(cold) + 2) as pool:
        runs = dict(zip(cold, pool.map(lambda i: _cold(jobs[i]), cold)))
        for h, rs in zip(halves, pool.map(lambda h: _warm([jobs[i] for i in h]), halves)):
            runs.update(zip(h, rs))
    return {c[0]: (*runs[i], before[i], _listing(jobs[i][2])) for i, c in enumerate(CASES)}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(results, case):
    rc, stderr, before, after = results[case[0]]
    lines = stderr.splitlines()
    assert rc == 2, (rc, stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr[-2000:]
    assert case[4] in lines[0], lines[0]
    # no torch advice, no other program's flags, no terminal escape codes
    for bad in ("Traceback", "weights_only", "allow_pickle=True", "\x1b"):
        assert bad not in stderr, (bad, lines[0])
    assert after == before, sorted(after - before)
