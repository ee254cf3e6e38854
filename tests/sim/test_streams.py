"""A command's machine-readable result is alone on stdout; everything else goes to stderr."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "COLUMNS": "120"}


def _spr(args, cwd, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=ENV,
    )


# every command with --json, at its smallest
JSON_COMMANDS = {
    "bench sim": ["bench", "sim", "--json", "--steps", "2000", "--sim-seconds", "0.5"],
    "bench perception": ["bench", "perception", "--json", "--frames", "1", "--repeats", "1"],
    "bench run": ["bench", "run", "--json", "--seconds", "1", "--skip-map-scaling"],
    "bench sweep": [
        "bench",
        "sweep",
        "--json",
        "--runs",
        "2",
        "--seconds",
        "0.2",
        "--rounds",
        "1",
        "--no-ray",
    ],
    "eval perception": ["eval", "perception", "--json", "--frames", "1", "--frames-per-lot", "1"],
    "eval ipm-pitch": ["eval", "ipm-pitch", "--json", "--frames", "1", "--out", "ipm.png"],
}


SLOW_COMMANDS = {"bench run", "bench sweep", "eval perception", "eval ipm-pitch"}  # over 10 s each


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_COMMANDS else n for n in JSON_COMMANDS]
)
def test_json_output_is_the_whole_stdout(name, tmp_path):
    r = _spr(JSON_COMMANDS[name], tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("\n") == 1 and r.stdout.endswith("\n")
    assert isinstance(json.loads(r.stdout), dict)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def _python(code, cwd):
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
        env=ENV,
    )


def test_reserved_stdout_holds_only_the_result(tmp_path):
    r = _python(
        """
        import os, sys, warnings
        from sim.streams import emit_json, reserve_stdout
        print("before")
        with reserve_stdout():
            print("python print")
            os.write(1, b"C-level write\\n")
            warnings.warn("a warning")
            emit_json({"a": 1})
        print("after")
        """,
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout == 'before\n{"a": 1}\nafter\n'
    for text in ("python print", "C-level write", "a warning"):
        assert text in r.stderr


def test_mujoco_runtime_warnings_go_to_stderr_not_to_a_log_file(tmp_path):
    r = _python(
        """
        import mujoco, numpy as np
        import sim.backend  # installs the hook, as every simulation does
        m = mujoco.MjModel.from_xml_string(
            '<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>'
        )
        d = mujoco.MjData(m)
        d.qvel[:] = 1e20
        mujoco.mj_step(m, d)
        assert d.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number > 0
        """,
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and "QVEL" in r.stderr
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
