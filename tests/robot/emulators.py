"""Emulated serial devices on a pseudo-terminal, speaking the real protocols, for the driver tests.

Each emulator owns the master side of a pty and runs a thread that answers like the device; the
driver under test opens the slave side with pyserial exactly as it would open ``/dev/ttyACM0``.

Nothing here measures time. A device that streams on its own (scans, status frames) does so when the
test calls its ``step(dt)``, with its own clock advanced by ``dt``; the drivers get a
:class:`ManualClock` that the test advances, so every rate and timeout is a count of the test's steps.
Bytes crossing the pty are waited for (:meth:`PtyDevice.wait_for`, :func:`poll_until`) with a
generous bound that only a broken driver reaches; nothing asserts how many arrive in a window.
"""

from __future__ import annotations

import os
import pty
import select
import threading
import time
import tty

import serial

WAIT_S = 10.0
"""[s] how long to wait for bytes to cross the pty before calling the test failed: far beyond any load."""


class PtyDevice:
    """Base: a pty pair, a reader thread, a record of every byte received.

    A subclass answers requests in :meth:`on_bytes` (the reader thread) and does what the device does on
    its own over ``dt`` seconds of its time in :meth:`advance`; :meth:`step` runs that from the test.
    :meth:`live` instead steps the device from its thread at a real-time period, for tests of a whole
    robot (``tests/robot/test_real.py``) that read live devices the way the robot does.
    """

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.received = bytearray()
        self.answering = True
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._state = threading.RLock()  # device state: shared by the reader thread and step()
        self._live_period: float | None = None
        self._live_last = 0.0
        self._out = bytearray()  # written by the device thread as the driver reads: write() never blocks
        self._thread = threading.Thread(target=self._run, daemon=True)

    def step(self, dt: float = 0.0) -> None:
        """Let ``dt`` [s] of the device's own time pass (what it streams, its timeouts)."""
        with self._state:
            self.advance(dt)

    def advance(self, dt: float) -> None:
        pass

    def live(self, period: float):
        """Step the device every ``period`` [s] of real time from its own thread; returns self."""
        self._live_period = period
        return self

    def open_client(self, **kw) -> serial.Serial:
        return serial.Serial(self.port, baudrate=kw.pop("baudrate", 115200), timeout=0, **kw)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self.master)
        os.close(self.slave)

    def write(self, data: bytes) -> None:
        """Send ``data`` to the driver (queued; the device thread writes it as the pty drains)."""
        with self._lock:
            self._out.extend(data)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                pending = bool(self._out)
            wait = 0.002 if (self._live_period or pending) else 0.01
            r, w, _ = select.select([self.master], [self.master] if pending else [], [], wait)
            if w:
                with self._lock:
                    try:
                        n = os.write(self.master, bytes(self._out[:4096]))
                        del self._out[:n]
                    except BlockingIOError:
                        pass
            if r:
                try:
                    data = os.read(self.master, 4096)
                except BlockingIOError:
                    continue
                except OSError:
                    return
                with self._lock:
                    self.received.extend(data)
                with self._state:
                    self.on_bytes(data)
            if self._live_period is not None:
                now = time.monotonic()
                if now - self._live_last >= self._live_period:
                    self._live_last = now
                    self.step(self._live_period)

    def on_bytes(self, data: bytes) -> None:  # pragma: no cover - overridden
        pass

    def wait_for(self, predicate, timeout: float = WAIT_S) -> bool:
        """Wait until ``predicate()`` holds (bytes crossing the pty); False after ``timeout`` [s]."""
        return poll_until(lambda: None, predicate, timeout)


class ManualClock:
    """A clock [s] that moves only when the test says so: ``clock()`` reads it, ``advance(dt)`` moves it."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        self.t += dt
        return self.t


def poll_until(poll, done, timeout: float = WAIT_S) -> bool:
    """Call ``poll()`` until ``done()`` holds; False after ``timeout`` [s] of waiting."""
    end = time.monotonic() + timeout
    while True:
        poll()
        if done():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.002)


def collect(poll, n: int, timeout: float = WAIT_S) -> list:
    """Items of ``poll()`` (which returns a list) until there are at least ``n``."""
    got: list = []
    poll_until(lambda: got.extend(poll()), lambda: len(got) >= n, timeout)
    return got
