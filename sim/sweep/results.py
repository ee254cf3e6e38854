"""The results table of a sweep: ``results.csv``, one row per finished run, appended atomically.

Each row is written with a single ``write`` on an ``O_APPEND`` descriptor and fsynced, so a row is either
whole or (after a crash mid-write) a torn last line without its newline, which :func:`repair` cuts off
before the next append. Columns: ``key, index, status, error, seed, repeat``, one column per sweep
parameter, one per metric, then ``run_s`` and ``cpu_s`` (wall and CPU time inside the job), ``wall_s``
(dispatch to result) [s], ``backend``. Values: numbers as ``repr``, strings as-is, anything else as JSON;
missing = empty.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from robot.config import ConfigError

FIXED = ["key", "index", "status", "error", "seed", "repeat"]
TAIL = ["run_s", "cpu_s", "wall_s", "backend"]
FILENAME = "results.csv"


def columns(params: list[str], metrics: list[str]) -> list[str]:
    clash = [c for c in params + metrics if c in FIXED + TAIL]
    if clash:
        raise ConfigError(f"sweep: column name {clash[0]!r} is reserved (rename the axis with label=...)")
    return FIXED + list(params) + list(metrics) + TAIL


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, (int, str)):
        return str(v)
    return json.dumps(v, sort_keys=True, default=str)


def parse_cell(s: str) -> Any:
    """A cell back to a value: '' → None, numbers, true/false, JSON lists/tables, else the string."""
    if s == "":
        return None
    if s in ("true", "false"):
        return s == "true"
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        pass
    if s[:1] in "[{":
        try:
            return json.loads(s)
        except ValueError:
            pass
    return s


def _line(values: list[Any]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_cell(v) for v in values])
    return buf.getvalue().encode()


class ResultsTable:
    """Append-only CSV with a fixed header (the sweep's parameters and metrics)."""

    def __init__(self, out: Path, cols: list[str]):
        self.path = Path(out) / FILENAME
        self.cols = cols
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            repair(self.path)
            header = self.path.read_text().split("\n", 1)[0]
            if header != _line(cols).decode().rstrip("\n"):
                raise ConfigError(
                    f"{self.path}: was written by a sweep with other parameters or metrics; "
                    f"use another --out or delete it"
                )
        else:
            tmp = self.path.with_suffix(".csv.part")
            tmp.write_bytes(_line(cols))
            os.replace(tmp, self.path)

    def append(self, row: dict[str, Any]) -> None:
        data = _line([row.get(c) for c in self.cols])
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)

    def rows(self) -> list[dict[str, Any]]:
        return read_rows(self.path)


def repair(path: Path) -> None:
    """Cut a torn last line (no trailing newline) left by a crash mid-write."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def read_rows(path: Path) -> list[dict[str, Any]]:
    """All complete rows, values parsed (a torn last line is ignored)."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    return [{k: parse_cell(v) if k != "key" else v for k, v in r.items()} for r in reader]


def latest_by_key(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The last row of every key (a retried run's newest result wins)."""
    out: dict[str, dict[str, Any]] = {}
    for r in rows:
        out[r["key"]] = r
    return out
