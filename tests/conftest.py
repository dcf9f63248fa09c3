"""Shared test set-up: the repository root on sys.path, one CPU thread (two threads on a
busy 2-core machine spin against each other and run ~100x slower).

The README's main command (`python refine_es.py`, the CPU demo: about 2 minutes on one thread) is
started in the background as soon as the session knows its test is selected, so that it runs on the
second core beside the rest of the suite; its test (test_refine_es.py) waits for it and checks it.
The warm process of tests/warm_runs.py (the scripts' runs without torch's start-up) is started then
too when a selected test's module uses it, so that its imports are done by the first run."""
import os
import shutil
import subprocess
import sys
import tempfile

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
torch.set_num_threads(1)

NEWCOMER = "test_newcomer_command_runs_the_demo_and_the_fitness_rises"


def pytest_collection_finish(session):
    if any(getattr(getattr(item, "module", None), "warm_runs", None) for item in session.items):
        import warm_runs
        warm_runs.server()
    if not any(item.name == NEWCOMER for item in session.items):
        return
    d = tempfile.mkdtemp(prefix="newcomer_")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "MPLBACKEND": "Agg"}
    with open(os.path.join(d, "stdout"), "w") as out, open(os.path.join(d, "stderr"), "w") as err:
        proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "refine_es.py")], cwd=d, env=env,
                                stdout=out, stderr=err)
    session.config.newcomer = (d, proc)


def pytest_unconfigure(config):
    import warm_runs
    warm_runs.close()
    d, proc = getattr(config, "newcomer", (None, None))
    if proc is not None:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(d, ignore_errors=True)
