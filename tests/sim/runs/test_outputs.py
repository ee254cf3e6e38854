import subprocess
import sys

import pytest

from robot.config import ConfigError
from sim.runs.outputs import (
    MARKER,
    atomic_write_text,
    check_output_dir,
    output_dir,
    partial_dir,
    read_marker,
    write_snapshot,
)


def test_output_dir_appears_only_when_complete(tmp_path):
    out = tmp_path / "run"
    with output_dir(out) as tmp:
        (tmp / "a.txt").write_text("1")
        assert not out.exists()
    assert (out / "a.txt").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_failed_block_leaves_previous_output_untouched(tmp_path):
    out = tmp_path / "run"
    with output_dir(out) as tmp:
        (tmp / "a.txt").write_text("old")
    with pytest.raises(KeyboardInterrupt), output_dir(out) as tmp:
        (tmp / "a.txt").write_text("new")
        raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


def test_output_path_that_is_a_file_is_rejected(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        check_output_dir(f)


def test_atomic_write_replaces(tmp_path):
    p = tmp_path / "x.json"
    atomic_write_text(p, "1")
    atomic_write_text(p, "2")
    assert p.read_text() == "2" and len(list(tmp_path.iterdir())) == 1


def test_written_files_get_the_usual_permissions(tmp_path):
    p = atomic_write_text(tmp_path / "x.txt", "1")
    assert p.stat().st_mode & 0o044 == 0o044  # group/other readable like any file the user writes


# --------------------------------------------------------------------------------------------- ownership
def dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_folder_of_other_files_is_refused_unless_forced(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"files spr did not write.*--force"):
        check_output_dir(out, "run")
    with pytest.raises(ConfigError), output_dir(out, "run"):
        pass
    assert (out / "notes.txt").read_text() == "mine"
    with output_dir(out, "run", force=True) as tmp:
        (tmp / "a.txt").write_text("1")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "a.txt"]
    assert read_marker(out) == {"command": "run", "complete": True}


def test_an_earlier_output_of_the_same_command_is_replaced_another_commands_refused(tmp_path):
    out = tmp_path / "o"
    with output_dir(out, "drive") as tmp:
        (tmp / "a.txt").write_text("1")
    with output_dir(out, "drive") as tmp:
        (tmp / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    with pytest.raises(ConfigError, match="an output of spr drive, not an earlier spr run output"):
        check_output_dir(out, "run")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert check_output_dir(empty, "run") == empty


def test_an_output_that_cannot_be_written_is_found_before_any_work(tmp_path):
    with pytest.raises(ConfigError, match=r"cannot write in /proc"):
        check_output_dir("/proc/spr-no-such-folder/out", "run")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ConfigError, match="not a folder"):
        check_output_dir(f / "out", "run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # the probe left nothing


def test_what_killed_runs_left_is_cleaned_and_a_cut_swap_put_back(tmp_path):
    out = tmp_path / "run"
    pid = dead_pid()
    (tmp_path / f".run.{pid}.k2j3.part").mkdir()
    (tmp_path / f".run.{pid}.k2j3.part" / "map.geojson").write_text("half")
    (tmp_path / ".run.1.live.part").mkdir()  # pid 1 is alive: its writer may still be at work
    (tmp_path / f".run.{pid}.old").mkdir()  # killed between the two renames of the final swap
    (tmp_path / f".run.{pid}.old" / "metrics.json").write_text("previous")
    (tmp_path / f".run.{pid}.old" / MARKER).write_text('{"command": "run", "complete": true}')
    (tmp_path / ".other.12.x.part").mkdir()  # another output's: not ours to touch
    check_output_dir(out, "run")
    assert (out / "metrics.json").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.12.x.part", ".run.1.live.part", "run"]


def test_snapshots_replace_each_other_and_a_finished_run_removes_them(tmp_path):
    out = tmp_path / "run"
    with output_dir(out, "run") as tmp:
        (tmp / "metrics.json").write_text("old complete")
    for k in range(3):
        write_snapshot(out, "run", {"metrics.json": f"snapshot {k}".encode(), "map.geojson": b"{}"})
    part = partial_dir(out)
    assert (part / "metrics.json").read_text() == "snapshot 2" and (
        out / "metrics.json"
    ).read_text() == "old complete"
    assert read_marker(part) == {"command": "run", "complete": False}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "run.partial"]
    with output_dir(out, "run") as tmp:
        (tmp / "metrics.json").write_text("new complete")
    assert not part.exists() and (out / "metrics.json").read_text() == "new complete"


def test_a_partial_folder_of_someone_else_is_refused(tmp_path):
    out = tmp_path / "run"
    partial_dir(out).mkdir()
    (partial_dir(out) / "keep.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"run\.partial holds files spr did not write"):
        check_output_dir(out, "run")
