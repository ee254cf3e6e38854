"""Writing outputs so that nothing half-written is ever left behind.

:func:`atomic_write_text` / :func:`atomic_write_bytes` write a file through a temporary sibling and
rename it. :func:`output_dir` builds a whole output folder in a temporary sibling folder and moves it
into place only when the block finishes: an exception or Ctrl-C leaves either the complete previous
folder or nothing.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from robot.config import ConfigError

_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the user's usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(out: str | Path) -> Path:
    """Reject an output path that cannot become a folder, before any work starts."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    parent = out.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"--out {out}: parent {parent} is not a folder")
    return out


@contextlib.contextmanager
def output_dir(out: str | Path) -> Iterator[Path]:
    """Yield a temporary folder; on success it replaces ``out`` (created if missing)."""
    out = check_output_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def tum_text(path) -> str:
    """A planar trajectory (N, 4): t [s], x, y [m], yaw [rad] in the TUM format that evo and the TUM
    RGB-D tools read: ``timestamp tx ty tz qx qy qz qw`` per line (z = 0, the yaw as a quaternion about z);
    repeated time stamps keep their last pose."""
    import numpy as np

    p = np.asarray(path, dtype=float).reshape(-1, 4)
    if len(p):
        last = np.r_[np.diff(p[:, 0]) > 0.0, True]
        p = p[last]
    lines = [
        f"{t:.6f} {x:.4f} {y:.4f} 0.0000 0.000000 0.000000 {np.sin(a / 2):.6f} {np.cos(a / 2):.6f}"
        for t, x, y, a in p
    ]
    return "".join(line + "\n" for line in lines)
