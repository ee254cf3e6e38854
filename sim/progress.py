"""Progress of a long command, on stderr: one mechanism for every command.

* On a terminal: a bar redrawn in place (rich), with the status line below beside it.
* Anywhere else (a pipe, a log file, a CI job): the status as one line every ``period`` seconds of wall
  time, and a last one when a job that reported progress ends, e.g.
  ``spr run: patrol 42 %, sim 183.2 s, RTF 1.52, elapsed 2:01, ETA 2:47``.
* ``quiet``: nothing at all.

The status holds what the job knows: how far it is (a share, or ``done/total`` of a count), the sim time
it reached and the real-time factor (sim time per wall second since the job started), a note (e.g. the
failures of a sweep), the elapsed wall time and an ETA from the rate so far. Messages that must stay
(:meth:`Progress.print`) go above the bar or between the lines. Nothing is written to stdout, so a
command's ``--json`` result stays alone there.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

PERIOD_S = 10.0  # [s] of wall time between two status lines off a terminal


def clock_text(seconds: float) -> str:
    """``m:ss`` or ``h:mm:ss``."""
    s = max(0, int(round(seconds)))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """The progress of one job (a context manager; see the module doc).

    ``label``: what runs (``"spr run: patrol"``); ``total``: the amount of work in the units of
    :meth:`update`'s ``done`` (1.0 for a share, a count, None when unknown); ``unit``: the count's
    (``"runs"``: shown as ``3/8 runs``; without a unit the status shows a percentage); ``time_label``:
    what the job's clock is (``sim`` time, a ``log``'s). ``stream`` (stderr), ``terminal`` (whether it is
    one), ``clock`` and ``period`` are there to be replaced in tests.
    """

    def __init__(
        self,
        label: str,
        total: float | None = 1.0,
        *,
        unit: str = "",
        time_label: str = "sim",
        quiet: bool = False,
        stream: TextIO | None = None,
        terminal: bool | None = None,
        period: float = PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.label, self.total, self.unit, self.time_label = label, total, unit, time_label
        self.quiet = quiet
        self.stream = sys.stderr if stream is None else stream
        self.terminal = _is_terminal(self.stream) if terminal is None else terminal
        self.period, self.clock = period, clock
        self.done: float = 0.0
        self.sim_time: float | None = None
        self.note = ""
        self._start = self._last_line = clock()
        self._done0 = 0.0  # done at the (re)start: the ETA counts only what this job did
        self._sim0 = 0.0  # sim time at the (re)start [s]: jobs count their sim time from 0
        self._bar = None
        self._task = None
        self._closed = False
        self._updated = False  # a job that never reported (e.g. refused its input) gets no last line

    # ------------------------------------------------------------------------------------------ life
    def __enter__(self) -> Progress:
        if not self.quiet and self.terminal:
            from rich.console import Console
            from rich.progress import BarColumn, TextColumn
            from rich.progress import Progress as RichProgress

            console = Console(file=self.stream, force_terminal=True)
            self._bar = RichProgress(
                TextColumn("{task.description}", markup=False),
                BarColumn(),
                TextColumn("{task.fields[status]}", markup=False),
                console=console,
                transient=True,
            )
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=None, status="")
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(ok=exc_type is None)

    def close(self, ok: bool = True) -> None:
        """Remove the bar; off a terminal, the last status line (``done`` or ``stopped``)."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        elif not self.quiet and not self.terminal and self._updated:
            self._line(end="done" if ok else "stopped")

    # ------------------------------------------------------------------------------------------ updates
    def update(
        self,
        done: float | None = None,
        *,
        sim_time: float | None = None,
        note: str | None = None,
        total: float | None = None,
    ) -> None:
        """The job reached ``done`` (of ``total``), sim time ``sim_time`` [s]; ``note`` replaces the note."""
        if total is not None:
            self.total = total
        if done is not None:
            self.done = float(done)
        if sim_time is not None:
            self.sim_time = float(sim_time)
        if note is not None:
            self.note = note
        self._updated = True
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, total=self.total, status=self.status())
        elif self.clock() - self._last_line >= self.period:
            self._line()

    def restart(self, done: float = 0.0, total: float | None = None) -> None:
        """Count the rate (and so the ETA) from here, at ``done`` (e.g. a resumed sweep's finished runs)."""
        self._start = self.clock()
        self._done0 = float(done)
        self._sim0 = self.sim_time or 0.0
        self.update(done, total=total)

    def print(self, message: str) -> None:
        """A message that stays (``quiet`` too): above the bar on a terminal, a line of its own elsewhere."""
        if self._bar is not None:
            self._bar.console.print(message, markup=False, highlight=False)
        else:
            self.stream.write(message + "\n")
            self.stream.flush()

    # ------------------------------------------------------------------------------------------ text
    def status(self) -> str:
        """``42 %, sim 183.2 s, RTF 1.52, <note>, elapsed 2:01, ETA 2:47`` (the parts the job knows)."""
        elapsed = self.clock() - self._start
        parts = []
        if self.total and self.unit:
            parts.append(f"{self.done:g}/{self.total:g} {self.unit}")
        elif self.total:
            parts.append(f"{100 * min(self.done / self.total, 1.0):.0f} %")
        if self.sim_time is not None:
            parts.append(f"{self.time_label} {self.sim_time:.1f} s")
            if elapsed > 0 and self.sim_time > self._sim0:
                parts.append(f"RTF {(self.sim_time - self._sim0) / elapsed:.2f}")
        if self.note:
            parts.append(self.note)
        parts.append(f"elapsed {clock_text(elapsed)}")
        eta = self.eta(elapsed)
        if eta is not None:
            parts.append(f"ETA {clock_text(eta)}")
        return ", ".join(parts)

    def eta(self, elapsed: float) -> float | None:
        """[s] left at the rate so far, None while it cannot be told."""
        if not self.total or elapsed <= 0:
            return None
        did = self.done - self._done0
        if did <= 0:
            return None
        left = max(0.0, self.total - self.done)
        return elapsed * left / did

    def _line(self, end: str = "") -> None:
        self._last_line = self.clock()
        status = self.status()
        if end:
            status = status.split(", ETA ")[0] + f", {end}"
        self.stream.write(f"{self.label} {status}\n")
        self.stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
