"""A patrol stopped from outside: ``spr run`` in a process of its own gets SIGINT or SIGTERM part-way,
says so in one line with the signal's exit status, and leaves the earlier output as it was, the last
whole snapshot in ``OUT.partial`` and no temporary file or folder behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.runs.outputs import MARKER, output_dir, partial_dir, read_marker

ROOT = Path(__file__).resolve().parents[3]
START_S = 600.0  # [s] wall time allowed for the run to reach its first snapshot on a loaded machine


def _sigint_default() -> None:
    """In the child before it starts: SIGINT as a terminal delivers it (a shell starts background jobs
    with it ignored, and an ignored signal stays ignored across exec, so `spr run` would never see it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _temporaries(folder: Path) -> list[Path]:
    """Whatever the temp-then-rename writes leave while they work (``.*.part``, ``.*.old``)."""
    return [p for p in folder.rglob(".*") if p.name.endswith((".part", ".old"))]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "status", "line"),
    [(signal.SIGINT, 130, "spr: interrupted"), (signal.SIGTERM, 143, "spr: terminated")],
)
def test_a_signal_mid_patrol_stops_cleanly_and_keeps_the_earlier_output(tmp_path, sig, status, line):
    text = (ROOT / "scenarios" / "tiny.toml").read_text()
    assert "duration_s = 120.0" in text
    scenario = tmp_path / "in" / "long.toml"
    scenario.parent.mkdir()
    # laps enough that the patrol outlasts the wait for its first snapshot however fast the machine runs
    long = text.replace("duration_s = 120.0", "duration_s = 600.0") + "\n[stack.patrol]\nlaps = 20\n"
    scenario.write_text(long)
    out = tmp_path / "out"
    with output_dir(out, "run") as tmp:  # an earlier run's output
        (tmp / "metrics.json").write_text('{"earlier": true}\n')
    cmd = [sys.executable, "-m", "sim.cli", "run", str(scenario), "--out", str(out), "--quiet"]
    cmd += ["--snapshot-every", "1.0"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_sigint_default,  # a suite started in the background passes SIGINT on ignored
    )
    try:
        deadline = time.monotonic() + START_S
        while not (partial_dir(out) / MARKER).is_file():  # the patrol is under way: a first snapshot
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no snapshot in time"
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == status
    assert stderr.strip().splitlines()[-1] == line and "Traceback" not in stderr
    assert stdout == ""
    # the earlier output untouched, the last whole snapshot beside it, nothing half-written
    assert json.loads((out / "metrics.json").read_text()) == {"earlier": True}
    assert read_marker(out) == {"command": "run", "complete": True}
    part = partial_dir(out)
    assert read_marker(part) == {"command": "run", "complete": False}
    assert json.loads((part / "map.geojson").read_text())["type"] == "FeatureCollection"
    assert isinstance(json.loads((part / "metrics.json").read_text()), dict)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out", "out.partial"]
    assert _temporaries(tmp_path) == []
