"""Importing ``sim`` sets the process defaults that must be in place before mujoco and numpy load, unless the
user chose otherwise."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

_PROBE = (
    "import json, os, sim, numpy\n"
    "out = {k: os.environ.get(k) for k in ('MUJOCO_GL', 'OPENBLAS_NUM_THREADS')}\n"
    "try:\n"
    "    from threadpoolctl import threadpool_info\n"
    "    out['openblas'] = [p['num_threads'] for p in threadpool_info() if p['internal_api'] == 'openblas']\n"
    "except ImportError:\n"
    "    out['openblas'] = None\n"
    "print(json.dumps(out))\n"
)


def _probe(**env) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "OPENBLAS_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env={**base, **env}, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_defaults_when_unset():
    got = _probe()
    assert got["MUJOCO_GL"] == "egl"
    assert got["OPENBLAS_NUM_THREADS"] == "1"
    if got["openblas"]:  # numpy's bundled OpenBLAS, seen through threadpoolctl
        assert set(got["openblas"]) == {1}


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores to tell 2 OpenBLAS threads from 1")
def test_user_choice_kept():
    got = _probe(MUJOCO_GL="disabled", OPENBLAS_NUM_THREADS="2")
    assert got["MUJOCO_GL"] == "disabled"
    assert got["OPENBLAS_NUM_THREADS"] == "2"
    if got["openblas"]:
        assert set(got["openblas"]) == {2}
