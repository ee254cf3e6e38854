"""The house rules, checked statically on every module (docs/architecture.md):

* perception/ and mapping/ are pure libraries: they import neither the simulator, the robot package,
  MuJoCo, Gymnasium nor rerun;
* robot/ never imports sim/ (the robot runs without the twin);
* the command line is a top layer: nothing but ``sim.cli`` and the commands themselves imports
  ``sim.commands``."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"sim", "robot", "mujoco", "gymnasium", "gym", "rerun"}


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module


@pytest.mark.parametrize("package", ["perception", "mapping"])
def test_pure_packages_do_not_import_sim_robot_or_viewers(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no modules"
    bad = [
        f"{f.relative_to(ROOT)}:{line}: import {name}"
        for f in files
        for line, name in _imports(f)
        if name.split(".")[0] in FORBIDDEN
    ]
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_rule_checker_catches_a_forbidden_import(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import numpy\nfrom mujoco import MjModel\nif True:\n    import rerun as rr\n")
    names = [n for _, n in _imports(f)]
    assert [n for n in names if n.split(".")[0] in FORBIDDEN] == ["mujoco", "rerun"]


def _violations(packages, forbidden_prefixes, allowed=lambda f: False):
    bad = []
    for package in packages:
        for f in sorted((ROOT / package).rglob("*.py")):
            if allowed(f):
                continue
            for line, name in _imports(f):
                if any(name == p or name.startswith(p + ".") for p in forbidden_prefixes):
                    bad.append(f"{f.relative_to(ROOT)}:{line}: import {name}")
    return bad


def test_robot_does_not_import_the_twin():
    bad = _violations(["robot"], ["sim", "mujoco", "gymnasium"])
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_only_the_cli_imports_the_commands():
    commands = ROOT / "sim" / "commands"
    bad = _violations(
        ["sim", "robot", "perception", "mapping"],
        ["sim.commands"],
        allowed=lambda f: f == ROOT / "sim" / "cli.py" or commands in f.parents,
    )
    assert not bad, "library code imports the command line:\n" + "\n".join(bad)
