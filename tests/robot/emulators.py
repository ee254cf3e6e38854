"""Emulated serial devices on a pseudo-terminal, speaking the real protocols, for the driver tests.

Each emulator owns the master side of a pty and runs a thread that answers like the device; the
driver under test opens the slave side with pyserial exactly as it would open ``/dev/ttyACM0``.
"""

from __future__ import annotations

import os
import pty
import select
import threading
import time
import tty

import serial


class PtyDevice:
    """Base: a pty pair, a reader thread, a record of every byte received."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.received = bytearray()
        self.answering = True
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)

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
        os.write(self.master, data)

    def _run(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.01)
            if not r:
                self.tick()
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            with self._lock:
                self.received.extend(data)
            self.on_bytes(data)
            self.tick()

    def on_bytes(self, data: bytes) -> None:  # pragma: no cover - overridden
        pass

    def tick(self) -> None:
        pass

    def wait_for(self, predicate, timeout: float = 2.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.005)
        return False
