"""Ray backend (extra ``cluster``): the same task records as the local pool, run as Ray tasks.

Without an address a local Ray is started with ``num_cpus = workers`` (and shut down afterwards); with
one (``ray://host:10001``, ``host:6379`` or ``auto``) the existing cluster is used and left running.
Like the local pool, ``workers`` long-lived *actors* (one CPU each, never restarted, a failure is data)
each warm up once (imports, :func:`sim.sweep.local.warm_up`) and then run one task at a time, so a run's
time limit counts from its dispatch to a ready actor. An actor past its limit is killed
(``ray.kill``) and replaced; an actor that dies mid-run comes back as ``RayActorError`` and is
recorded the same way.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time

INSTALL_HINT = 'the Ray backend needs the cluster extra: pip install "spr-twin[cluster]"'


def import_ray():
    try:
        import ray
    except ImportError:
        from robot.config import ConfigError

        raise ConfigError(f"--backend ray: {INSTALL_HINT}") from None
    return ray


def _local_pythonpath() -> str:
    """The driver's own import roots (not the interpreter's site dirs), so jobs given as
    ``package.module:function`` import the same way in Ray's workers."""
    prefixes = {os.path.realpath(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    roots = [os.getcwd()]
    for p in sys.path:
        rp = os.path.realpath(p) if p else os.getcwd()
        if os.path.isdir(rp) and not any(rp.startswith(x) for x in prefixes) and rp not in roots:
            roots.append(rp)
    return os.pathsep.join(roots)


def _runner_class(ray):
    @ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)
    class SweepRunner:
        def __init__(self, job: str):
            from sim.sweep.local import warm_up

            warm_up(job)

        def ready(self) -> int:
            return os.getpid()

        def run(self, task: dict) -> dict:
            from sim.sweep.jobs import execute

            return execute(task)

    return SweepRunner


class _Slot:
    def __init__(self, cls, job: str):
        self.actor = cls.remote(job)
        self.ready_ref = self.actor.ready.remote()
        self.ref = None
        self.task: dict | None = None
        self.t0 = 0.0


class RayPool:
    name = "ray"
    MAX_WARMUP_DEATHS = 3

    def __init__(self, workers: int | None, address: str | None = None, job: str = ""):
        ray = import_ray()
        self._ray = ray
        from sim.sweep.local import SINGLE_THREAD

        env = {
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
            **{k: os.environ.get(k, "1") for k in SINGLE_THREAD},
        }
        self._started = False
        if not ray.is_initialized():
            if address is None:
                env["PYTHONPATH"] = _local_pythonpath()
                ray.init(
                    num_cpus=workers or os.cpu_count(),
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                    runtime_env={"env_vars": env},
                )
            else:
                ray.init(
                    address=address,
                    log_to_driver=False,
                    configure_logging=False,
                    runtime_env={"env_vars": env},
                )
            self._started = True
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._cls = _runner_class(ray)
        self._deaths = 0
        self._job = job
        self._slots = [_Slot(self._cls, self._job) for _ in range(self.workers)]

    @property
    def idle(self) -> int:
        return sum(s.ready_ref is None and s.task is None for s in self._slots)

    @property
    def busy(self) -> int:
        return sum(s.task is not None for s in self._slots)

    def submit(self, task: dict) -> None:
        for s in self._slots:
            if s.ready_ref is None and s.task is None:
                s.task, s.t0 = task, time.perf_counter()
                s.ref = s.actor.run.remote(task)
                return
        raise RuntimeError("no idle worker")

    def _replace(self, i: int) -> None:
        with contextlib.suppress(Exception):
            self._ray.kill(self._slots[i].actor, no_restart=True)
        self._slots[i] = _Slot(self._cls, self._job)

    def _fail(self, i: int, reason: str) -> dict:
        from sim.sweep.jobs import lost_record

        s = self._slots[i]
        rec = lost_record(s.task["key"], reason, time.perf_counter() - s.t0)
        self._replace(i)
        return rec

    def wait(self, timeout: float) -> list[dict]:
        ray = self._ray
        now = time.perf_counter()
        refs = [s.ready_ref if s.ready_ref is not None else s.ref for s in self._slots]
        refs = [r for r in refs if r is not None]
        deadlines = [s.t0 + s.task["time_limit_s"] for s in self._slots if s.task is not None]
        limit = max(0.0, min([timeout] + [d - now for d in deadlines]))
        if refs:
            ready, _ = ray.wait(refs, num_returns=1, timeout=limit)
            if ready:
                ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        else:
            time.sleep(limit)
            ready = []
        ready = set(ready)
        out = []
        for i, s in enumerate(self._slots):
            if s.ready_ref is not None and s.ready_ref in ready:
                try:
                    ray.get(s.ready_ref)
                    s.ready_ref, self._deaths = None, 0
                except ray.exceptions.RayError as err:
                    self._deaths += 1
                    if self._deaths > self.MAX_WARMUP_DEATHS:
                        raise RuntimeError(
                            f"Ray sweep actors keep dying before any run: {str(err).splitlines()[0]}"
                        ) from err
                    self._replace(i)
            elif s.ref is not None and s.ref in ready:
                try:
                    rec = ray.get(s.ref)
                except ray.exceptions.RayError as err:
                    out.append(self._fail(i, f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"))
                    continue
                rec["wall_s"] = time.perf_counter() - s.t0
                s.ref, s.task = None, None
                out.append(rec)
            elif s.task is not None and time.perf_counter() - s.t0 > s.task["time_limit_s"]:
                out.append(self._fail(i, f"timeout: exceeded the time limit of {s.task['time_limit_s']:g} s"))
        return out

    def close(self, kill: bool = False) -> None:
        ray = self._ray
        for s in self._slots:
            with contextlib.suppress(Exception):
                ray.kill(s.actor, no_restart=True)
        self._slots = []
        if self._started:
            ray.shutdown()
