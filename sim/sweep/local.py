"""Local backend: a pool of worker processes (spawn context), one run at a time per worker.

Each worker is a fresh interpreter (``spawn``: no state inherited from the parent, one MuJoCo model and
renderer of its own, ``MUJOCO_GL=egl``, single-threaded numeric libraries) in a session of its own that
ignores SIGINT, so Ctrl-C reaches only the parent, which then stops the workers. A worker warms up
(imports) once and reports ready before it gets a run. A run that raises comes back as an error
record; a run past its time limit, or a worker that dies (segfault, OOM kill), costs that worker, which
is killed and replaced, and the run is recorded with the reason. Nothing a run does reaches the parent
except its result record.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import time
from multiprocessing.connection import wait as mp_wait

KILL_GRACE_S = 2.0  # [s] between terminate and kill when stopping a worker
SINGLE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
"""One run per CPU: numeric libraries in a worker stay single-threaded unless the user set otherwise."""


@contextlib.contextmanager
def _child_env():
    """The environment a worker starts with (spawn copies it): single-threaded numeric libraries (set
    before the child imports numpy) and headless MuJoCo rendering; the parent's own is restored."""
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD + ("MUJOCO_GL",)}
    for k in SINGLE_THREAD:
        os.environ.setdefault(k, "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


WARM_MODULES = {
    "run": (
        "sim.runs.patrol",
        "sim.backend",
        "sim.world.build",
        "sim.sensors.factory",
        "sim.world.mjcf",
        "sim.world.groundtruth",
        "sim.eval.report",
    ),
    "drive": ("sim.runs.drive", "sim.backend", "sim.world.robot_model"),
    "tune": ("sim.tune.trials", "sim.backend", "sim.world.robot_model", "robot.lowlevel"),
}


def warm_up(job: str = "") -> None:
    """Import what every run of ``job`` needs before the worker reports ready (so a run's time limit and
    the first run's time do not pay for interpreter start-up and imports, tens of seconds on a loaded
    machine)."""
    import importlib

    import sim.scenario
    import sim.sweep.jobs  # noqa: F401

    for name in WARM_MODULES.get(job, (job.partition(":")[0],) if ":" in job else ()):
        with contextlib.suppress(ImportError):  # the job itself will report it
            importlib.import_module(name)


def _worker_main(conn, job: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Its own session: the terminal's Ctrl-C goes to the parent only, and with Linux autogroup scheduling
    # (sched_autogroup_enabled) each worker is scheduled as a job of its own, as Ray's workers are, instead
    # of all workers sharing the CPU share of the parent's session (measured: 2 workers got no speedup).
    if hasattr(os, "setsid"):
        with contextlib.suppress(OSError):
            os.setsid()
    warm_up(job)
    from sim.sweep.jobs import execute

    conn.send(("ready", os.getpid()))
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(("result", execute(task)))


class _Worker:
    def __init__(self, ctx, job: str):
        parent, child = ctx.Pipe(duplex=True)
        self.conn = parent
        self.proc = ctx.Process(target=_worker_main, args=(child, job), daemon=True, name="spr-sweep-worker")
        with _child_env():
            self.proc.start()
        child.close()
        self.ready = False
        self.task: dict | None = None
        self.t0 = 0.0

    def stop(self, kill: bool = False) -> None:
        try:
            if not kill and self.proc.is_alive():
                self.conn.send(None)
                self.proc.join(KILL_GRACE_S)
        except (OSError, BrokenPipeError):
            pass
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(KILL_GRACE_S)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


class LocalPool:
    """``workers`` processes, started at once; :meth:`submit` when :attr:`idle` > 0 (a worker is idle once
    it has warmed up), :meth:`wait` for finished records. A run's time limit counts from its dispatch to
    a ready worker."""

    name = "local"
    MAX_WARMUP_DEATHS = 3

    def __init__(self, workers: int, job: str = ""):
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self._ctx = mp.get_context("spawn")
        self.workers = workers
        self._deaths = 0
        self._job = job
        self._pool: list[_Worker] = [_Worker(self._ctx, self._job) for _ in range(workers)]

    @property
    def idle(self) -> int:
        return sum(w.ready and w.task is None for w in self._pool)

    @property
    def busy(self) -> int:
        return sum(w.task is not None for w in self._pool)

    def submit(self, task: dict) -> None:
        for w in self._pool:
            if w.ready and w.task is None:
                w.task, w.t0 = task, time.perf_counter()
                w.conn.send(task)
                return
        raise RuntimeError("no idle worker")

    def _replace(self, i: int) -> None:
        self._pool[i].stop(kill=True)
        self._pool[i] = _Worker(self._ctx, self._job)

    def _fail(self, i: int, reason: str) -> dict:
        from sim.sweep.jobs import lost_record

        w = self._pool[i]
        rec = lost_record(w.task["key"], reason, time.perf_counter() - w.t0)
        w.task = None
        self._replace(i)
        return rec

    @staticmethod
    def _death(w: _Worker) -> str:
        code = w.proc.exitcode
        return (
            f"worker died (killed by signal {-code})"
            if code is not None and code < 0
            else f"worker died (exit code {code})"
        )

    def wait(self, timeout: float) -> list[dict]:
        """Records of runs that finished, failed or timed out within ``timeout`` [s] (maybe none)."""
        now = time.perf_counter()
        deadlines = [w.t0 + w.task["time_limit_s"] for w in self._pool if w.task is not None]
        limit = max(0.0, min([timeout] + [d - now for d in deadlines]))
        mp_wait([w.conn for w in self._pool] + [w.proc.sentinel for w in self._pool], timeout=limit)
        out = []
        for i, w in enumerate(self._pool):
            if w.conn.poll():
                try:
                    kind, payload = w.conn.recv()
                except (EOFError, OSError):
                    kind, payload = "dead", None
                if kind == "ready":
                    w.ready, self._deaths = True, 0
                    continue
                if kind == "result" and w.task is not None:
                    payload["wall_s"] = time.perf_counter() - w.t0
                    w.task = None
                    out.append(payload)
                    continue
            if not w.proc.is_alive():
                if w.task is not None:
                    out.append(self._fail(i, self._death(w)))
                else:  # died while warming up or idle: replace, but not forever
                    self._deaths += 1
                    if self._deaths > self.MAX_WARMUP_DEATHS:
                        raise RuntimeError(f"sweep workers keep dying before any run ({self._death(w)})")
                    self._replace(i)
            elif w.task is not None and time.perf_counter() - w.t0 > w.task["time_limit_s"]:
                out.append(self._fail(i, f"timeout: exceeded the time limit of {w.task['time_limit_s']:g} s"))
        return out

    def close(self, kill: bool = False) -> None:
        for w in self._pool:
            w.stop(kill=kill or w.task is not None)
        self._pool = []
