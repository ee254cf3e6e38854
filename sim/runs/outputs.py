"""Writing outputs so that nothing half-written is ever left behind and nothing of the user's is lost.

:func:`atomic_write_text` / :func:`atomic_write_bytes` write a file through a temporary sibling and
rename it. :func:`output_dir` builds a whole output folder in a temporary sibling folder and moves it
into place only when the block finishes: an exception, Ctrl-C or a kill leaves either the complete
previous folder or nothing. :func:`write_snapshot` does the same for the partial outputs a long run
writes beside its folder while it runs (``<out>.partial``, marked incomplete); :func:`write_failure` puts
there what a run that failed part-way had, with ``run.json`` saying when and what failed.

Every output folder carries a marker, ``.spr.json`` (``{"command": "run", "complete": true}``), so that a
command replaces only what it wrote itself: :func:`check_output_dir`, called before any work, refuses a
folder that holds anything but an earlier output of the same command (``force`` replaces it anyway),
checks that the folder can be written, and cleans what a killed earlier run left: its temporary
folders (named ``.<out>.<pid>.*.part``, removed once that process is gone) and a previous output moved
aside during the final swap (``.<out>.<pid>.old``, put back when the swap did not finish).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from robot.config import ConfigError

MARKER = ".spr.json"
"""the marker file of an output folder: the command that wrote it and whether it is complete"""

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


# --------------------------------------------------------------------------------------------- markers
def read_marker(folder: str | Path) -> dict | None:
    """The marker of an output folder (``command``, ``complete``), None when it has none."""
    try:
        data = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_marker(folder: str | Path, command: str, complete: bool) -> None:
    """Mark ``folder`` as an output of ``command`` (a folder a command fills in place, as a sweep)."""
    atomic_write_text(Path(folder) / MARKER, json.dumps({"command": command, "complete": complete}) + "\n")


# --------------------------------------------------------------------------------------------- checks
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(out: str | Path) -> list[Path]:
    """Remove what killed runs left beside ``out`` (their temporary folders, once their process is gone)
    and put back a previous output that a killed final swap had moved aside; returns what it removed."""
    out = Path(os.path.abspath(out))
    parent = out.parent
    if not parent.is_dir():
        return []
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.(\d+)\.(?:.+\.part|old)$")
    removed = []
    for p in sorted(parent.iterdir()):
        m = pattern.match(p.name)
        if m is None or int(m.group(1)) == os.getpid() or _alive(int(m.group(1))):
            continue
        if p.name.endswith(".old") and not out.exists():
            os.replace(p, out)  # the swap was cut between its two renames: the earlier output is back
            continue
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _writable(out: Path) -> None:
    """The nearest existing folder on the way to ``out`` takes a new folder (tried, then removed)."""
    anc = out.resolve().parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"--out {out}: {anc} is not a folder")
    try:
        Path(tempfile.mkdtemp(prefix=".spr-probe.", dir=anc)).rmdir()
    except OSError as err:
        raise ConfigError(f"--out {out}: cannot write in {anc} ({err.strerror or err})") from None


def check_output_dir(out: str | Path, command: str | None = None, force: bool = False) -> Path:
    """Before any work starts: ``out`` can become a folder, a folder can be written there, and (with
    ``command``, for a folder the command replaces) it is missing, empty, or an earlier output of
    ``command`` (unless ``force``). Cleans what killed earlier runs left beside it (:func:`clean_stale`)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    parent = out.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"--out {out}: parent {parent} is not a folder")
    _writable(out)
    for folder in (out, partial_dir(out)):
        clean_stale(folder)
    if command is None or force:
        return out
    for folder in (out, partial_dir(out)):
        if folder.is_dir() and any(folder.iterdir()):
            owner = (read_marker(folder) or {}).get("command")
            if owner != command:
                what = f"an output of spr {owner}" if owner else "files spr did not write"
                raise ConfigError(
                    f"--out {out}: {folder} holds {what}, not an earlier spr {command} output; "
                    "choose another folder or give --force to replace it"
                )
    return out


# --------------------------------------------------------------------------------------------- writing
def _temporary(out: Path) -> Path:
    out = Path(os.path.abspath(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", suffix=".part", dir=out.parent))
    os.chmod(tmp, 0o777 & ~_UMASK)
    return tmp


def _swap(tmp: Path, out: Path) -> None:
    """``tmp`` becomes ``out``; an existing ``out`` is moved aside first and removed after."""
    out = Path(os.path.abspath(out))
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.{os.getpid()}.old")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def output_dir(out: str | Path, command: str | None = None, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder; on success it gets the marker of ``command`` and replaces ``out``
    (created if missing), and ``<out>.partial`` (the snapshots of this run) is removed."""
    out = check_output_dir(out, command, force)
    tmp = _temporary(out)
    try:
        yield tmp
        if command is not None:
            write_marker(tmp, command, complete=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _swap(tmp, out)
    if command is not None:
        partial = partial_dir(out)
        if (read_marker(partial) or {}).get("command") == command:
            shutil.rmtree(partial, ignore_errors=True)


def partial_dir(out: str | Path) -> Path:
    """Where a run writing ``out`` keeps its snapshots while it runs: ``<out>.partial``."""
    out = Path(os.path.abspath(out))
    return out.with_name(out.name + ".partial")


def write_snapshot(out: str | Path, command: str, files: dict[str, bytes]) -> Path:
    """Write ``files`` as one snapshot into ``<out>.partial`` (the whole folder at once, marked
    incomplete): a kill leaves the last complete snapshot there, never a mix of two."""
    dest = partial_dir(out)
    tmp = _temporary(dest)
    try:
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        write_marker(tmp, command, complete=False)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _swap(tmp, dest)
    return dest


def error_line(err: BaseException) -> str:
    """``err`` in one line: its type, its message and where it was raised (``file:line``), at most 500
    characters."""
    import traceback

    tb = traceback.extract_tb(err.__traceback__)
    where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
    return f"{type(err).__name__}: {err}{where}".replace("\n", " ")[:500]


class RunFailed(Exception):
    """A run that failed part-way (a defect, not bad input): what it had, with the failure, is in
    ``<out>.partial``; the message says when, what and where."""


def write_failure(
    out: str | Path, command: str, t: float, err: BaseException, files: dict[str, bytes]
) -> RunFailed:
    """A run of ``command`` writing ``out`` failed at time ``t`` [s] with ``err``: ``files`` (what it
    had so far) and ``run.json`` (``complete`` false, the time, the error, its traceback) go to
    ``<out>.partial`` as one snapshot; ``out`` itself is left as it was. Returns the :class:`RunFailed`
    to raise."""
    import traceback

    error = f"{type(err).__name__}: {err}"
    record = {
        "complete": False,
        "stopped_by": "error",
        "failed_at_s": round(float(t), 6),
        "error": error,
        "traceback": traceback.format_exception(err),
    }
    if "run.json" in files:  # the run's own summary so far, with the failure added
        record = {**json.loads(files["run.json"]), **record}
    dest = write_snapshot(out, command, {**files, "run.json": (json.dumps(record, indent=2) + "\n").encode()})
    return RunFailed(f"the run failed at t = {t:.2f} s ({error}); what it had is in {dest}")
