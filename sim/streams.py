"""Where the program's output goes: a command's result on stdout, everything else on stderr.

A program reading ``spr bench ... --json`` (or any other machine-readable result) must find nothing on stdout
but that result. Everything else the process says goes to stderr, through this module:

* **MuJoCo's C-level messages** (compiler and runtime warnings such as an unstable simulation): MuJoCo's
  default handler prints them on stdout and appends them to ``MUJOCO_LOG.TXT`` in the working directory;
  :func:`install_mujoco_hook` sends them to the logger ``spr.mujoco`` instead (stderr unless the host
  program routes logging elsewhere).
* **Python warnings** (MuJoCo's compiler warnings reach Python as ``UserWarning``): stderr, as Python
  prints them; the command line routes them through logging too (:func:`configure_cli_logging`).
* **The result**: a command whose output is machine-readable wraps its body in :func:`reserve_stdout`
  (or :func:`machine_readable`). For the length of the block, file descriptor 1 points at stderr, so that
  nothing a library prints, at the Python or the C level (MuJoCo, Mesa, onnxruntime), can reach stdout;
  :func:`emit` writes the result to the real stdout.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextvars import ContextVar
from typing import Any, TextIO

__all__ = [
    "configure_cli_logging",
    "emit",
    "emit_json",
    "install_mujoco_hook",
    "machine_readable",
    "reserve_stdout",
]

MUJOCO_LOGGER = "spr.mujoco"

_result: ContextVar[TextIO | None] = ContextVar("spr_result_stream", default=None)


def _mujoco_warning(message: str) -> None:
    logging.getLogger(MUJOCO_LOGGER).warning("%s", message.rstrip())


def install_mujoco_hook() -> None:
    """Route MuJoCo's C-level warnings to the ``spr.mujoco`` logger (once; a hook the host program set
    first is kept)."""
    import mujoco

    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def configure_cli_logging() -> None:
    """The command line's logging: warnings and errors on stderr as ``spr: <logger>: <message>``, Python
    warnings included."""
    root = logging.getLogger()
    if not any(getattr(h, "_spr", False) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("spr: %(name)s: %(levelname)s: %(message)s"))
        handler._spr = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    logging.captureWarnings(True)


def _fileno(stream: Any) -> int | None:
    try:
        return stream.fileno()
    except (AttributeError, OSError, io.UnsupportedOperation, ValueError):
        return None


@contextlib.contextmanager
def reserve_stdout(active: bool = True) -> Iterator[TextIO]:
    """Keep stdout for the result alone during the block; yields the stream the result is written to.

    With ``active`` false this does nothing and yields ``sys.stdout``. Where stdout is a real file
    descriptor, fd 1 is pointed at stderr for the block (C libraries included) and the yielded stream
    writes to the original stdout; where it is not (a test runner's capture), ``sys.stdout`` is swapped
    for ``sys.stderr`` instead.
    """
    if not active:
        yield sys.stdout
        return
    out_fd, err_fd = _fileno(sys.stdout), _fileno(sys.stderr)
    py_stdout = sys.stdout
    if out_fd is None or err_fd is None:
        sys.stdout = sys.stderr
        token = _result.set(py_stdout)
        try:
            yield py_stdout
        finally:
            _result.reset(token)
            sys.stdout = py_stdout
        return
    py_stdout.flush()
    saved = os.dup(out_fd)
    result = open(saved, "w", encoding="utf-8", closefd=False)  # noqa: SIM115 - closed below
    os.dup2(err_fd, out_fd)
    token = _result.set(result)
    try:
        yield result
    finally:
        _result.reset(token)
        with contextlib.suppress(Exception):
            py_stdout.flush()  # what Python printed during the block belongs to stderr
        result.close()
        os.dup2(saved, out_fd)
        os.close(saved)


def emit(text: str) -> None:
    """Write ``text`` (a line is added) as the command's result: to the stdout a :func:`reserve_stdout`
    block keeps, else to ``sys.stdout``."""
    stream = _result.get() or sys.stdout
    stream.write(text if text.endswith("\n") else text + "\n")
    stream.flush()


def emit_json(obj: Any) -> None:
    """Write ``obj`` as one JSON object on one line (:func:`emit`)."""
    emit(json.dumps(obj))


def machine_readable(option: str = "as_json") -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a command whose keyword ``option`` (a ``--json`` flag) makes its stdout machine-readable:
    while it is set, the command runs inside :func:`reserve_stdout`, so only what it :func:`emit`s reaches
    stdout. The signature is kept for typer."""

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def run(*args: Any, **kwargs: Any) -> Any:
            with reserve_stdout(bool(kwargs.get(option, False))):
                return fn(*args, **kwargs)

        return run

    return wrap
