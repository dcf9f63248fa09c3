"""`python script.py args` without the interpreter's start-up: each run is a process of its own,
forked from one warm process that has imported torch (and torch._dynamo, which the first
torch.optim optimizer imports), matplotlib, h5py and the project's modules once. A cold start of
torch, dynamo and matplotlib takes 3-5 s of one core, most of a tiny run's time.

The child runs the script as `python script.py args` does: its own process (its pid can be sent
signals), sys.argv, sys.path[0] the script's folder, the given cwd and environment, run as
__main__ (runpy), stdin from /dev/null, stdout and stderr of its own, SIGINT raising
KeyboardInterrupt, numpy's and torch's global generators seeded afresh, the exit status of
SystemExit / an uncaught exception, atexit handlers at the end. What differs from a cold start:
the modules were imported before the fork, so import-time output is not on the child's stderr,
environment variables read at import (OMP_NUM_THREADS, CUBLAS_WORKSPACE_CONFIG) are the warm
process's (torch on one thread, as tests/conftest.py sets for the suite), and all children share
the warm process's str hash seed. So tests about a cold start (import-time output, import-time
settings) or a launcher (python -m, torchrun) use subprocess (run() passes any command that is
not `python script.py ...` to it), and a test that holds runs against a reference run (a resumed
run against the uninterrupted one) starts that reference cold, run(..., cold=True)."""
import atexit
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SERVER = r"""
import atexit, json, os, runpy, select, signal, sys, traceback
root = sys.argv[1]
sys.path.insert(0, root)
import torch
torch.set_num_threads(1)
import torch._dynamo
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot
import h5py, numpy, scipy.integrate, scipy.signal, tqdm
import solver, policy, refine_es, pretrain_marl, evaluate, analyze
base_path = [p for p in sys.path if p not in ("", root)]
proto = os.dup(1)
null = os.open(os.devnull, os.O_RDWR)
os.dup2(null, 0)
os.dup2(null, 1)


def exit_code(code):
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def child(job):
    code = 1
    try:
        os.close(proto)
        os.close(jobs_fd)
        os.chdir(job["cwd"])
        os.environ.clear()
        os.environ.update(job["env"])
        for fd, path in ((1, job["stdout"]), (2, job["stderr"])):
            f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, fd)
            os.close(f)
        # as a new interpreter starts: SIGINT raises KeyboardInterrupt, numpy's and torch's global
        # generators are seeded from fresh entropy (random reseeds itself at a fork)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        numpy.random.seed()
        torch.seed()
        script = job["script"]
        sys.argv = [script, *job["args"]]
        sys.path[:] = [os.path.dirname(os.path.abspath(script)), *base_path]
        try:
            runpy.run_path(script, run_name="__main__")
            code = 0
        except SystemExit as e:
            code = exit_code(e.code)
        except KeyboardInterrupt:                  # Python's exit on it: killed by SIGINT
            traceback.print_exc()
            sys.stdout.flush()
            sys.stderr.flush()
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        except BaseException:
            traceback.print_exc()
            code = 1
        atexit._run_exitfuncs()
    except BaseException:                          # the child's own set-up failed
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


jobs_fd = int(sys.argv[2])
children, buf = {}, b""
os.write(proto, b"ready\n")
while True:
    ready, _, _ = select.select([jobs_fd], [], [], 0.01 if children else None)
    if ready:
        data = os.read(jobs_fd, 65536)
        if not data:
            break
        buf += data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            job = json.loads(line)
            pid = os.fork()
            if pid == 0:
                child(job)
            children[pid] = job["id"]
            os.write(proto, f"pid {job['id']} {pid}\n".encode())
    while children:
        pid, status = os.waitpid(-1, os.WNOHANG)
        if pid == 0:
            break
        os.write(proto, f"rc {children.pop(pid)} {os.waitstatus_to_exitcode(status)}\n".encode())
"""


class Run:
    """A started run, as much of subprocess.Popen as the tests use."""

    def __init__(self, server, jid, args, folder):
        self._server, self.id, self.args, self._folder = server, jid, args, folder
        self.pid, self.returncode, self._out = None, None, None
        self._started, self._done = threading.Event(), threading.Event()

    def poll(self):
        return self.returncode if self._done.is_set() else None

    def wait(self, timeout=None):
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        if self.returncode is None:
            raise RuntimeError("the warm process ended before the run: " + self._server.log_tail())
        return self.returncode

    def send_signal(self, sig):
        if not self._done.is_set():
            os.kill(self.pid, sig)

    def kill(self):
        self.send_signal(signal.SIGKILL)

    def output(self):
        """(stdout, stderr) as text, once the run has ended."""
        if self._out is None:
            self._out = tuple(open(os.path.join(self._folder, n), errors="replace").read()
                              for n in ("stdout", "stderr"))
            shutil.rmtree(self._folder, ignore_errors=True)
        return self._out

    def communicate(self, timeout=None):
        try:
            self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            self._done.wait()
            raise
        return self.output()


class Server:
    def __init__(self):
        self._log = tempfile.NamedTemporaryFile(prefix="warm_runs_", suffix=".log", delete=False)
        r, self._jobs = os.pipe()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
        self.proc = subprocess.Popen([sys.executable, "-c", SERVER, ROOT, str(r)], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=self._log, pass_fds=(r,), env=env)
        os.close(r)
        self._runs, self._lock, self._ids, self._folders = {}, threading.Lock(), itertools.count(), []
        self._ready, self._ended = threading.Event(), False
        threading.Thread(target=self._read, daemon=True).start()

    def log_tail(self):
        with open(self._log.name, errors="replace") as f:
            return f.read()[-3000:]

    def _read(self):
        for line in self.proc.stdout:
            kind, *rest = line.decode().split()
            if kind == "ready":
                self._ready.set()
                continue
            jid, value = int(rest[0]), int(rest[1])
            run = self._runs[jid]
            if kind == "pid":
                run.pid = value
                run._started.set()
            else:
                run.returncode = value
                del self._runs[jid]
                run._done.set()
        self._ended = True
        self._ready.set()
        with self._lock:                     # the server is gone: nothing pending will end by itself
            for run in list(self._runs.values()):
                run._started.set()
                run._done.set()
            self._runs.clear()

    def start(self, script, args, cwd, env):
        self._ready.wait()
        folder = tempfile.mkdtemp(prefix="warm_run_")
        with self._lock:
            if self._ended:
                raise RuntimeError("the warm process has ended: " + self.log_tail())
            self._folders.append(folder)
            run = Run(self, next(self._ids), [sys.executable, script, *args], folder)
            self._runs[run.id] = run
            job = dict(id=run.id, script=script, args=list(args), cwd=cwd, env=env,
                       stdout=os.path.join(folder, "stdout"), stderr=os.path.join(folder, "stderr"))
            os.write(self._jobs, (json.dumps(job) + "\n").encode())
        run._started.wait()
        if run.pid is None:
            raise RuntimeError("the warm process ended before the run: " + self.log_tail())
        return run

    def close(self):
        os.close(self._jobs)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.unlink(self._log.name)
        for folder in self._folders:        # the output of runs that no one read
            shutil.rmtree(folder, ignore_errors=True)


_server, _server_lock = None, threading.Lock()


def server():
    """The warm process, started on first use (tests/conftest.py starts it as the session begins)."""
    global _server
    with _server_lock:
        if _server is None:
            _server = Server()
            atexit.register(close)
        return _server


def close():
    """End the warm process (runs still going go on to their end)."""
    global _server
    with _server_lock:
        if _server is not None:
            _server.close()
            _server = None


def _script(cmd):
    cmd = [str(c) for c in cmd]
    if len(cmd) >= 2 and cmd[0] == sys.executable and cmd[1].endswith(".py") and os.path.isfile(cmd[1]):
        return cmd[1], cmd[2:]
    return None, None


def start(cmd, cwd=None, env=None):
    """Start `python script.py args` (cmd as for subprocess) in a warm child; a Run."""
    script, args = _script(cmd)
    if script is None:
        raise ValueError(f"not a `python script.py ...` command: {cmd}")
    return server().start(os.path.abspath(script), args, os.path.abspath(cwd or os.getcwd()),
                          dict(os.environ if env is None else env))


def run(cmd, cwd=None, env=None, timeout=None, cold=False):
    """subprocess.run(cmd, capture_output=True, text=True, ...) for `python script.py args`, in a
    warm child; with cold=True, or for any other command, through subprocess itself."""
    script, _ = _script(cmd)
    if script is None or cold:
        return subprocess.run(cmd, cwd=cwd, env=env, timeout=timeout, capture_output=True, text=True)
    p = start(cmd, cwd, env)
    out, err = p.communicate(timeout)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)
