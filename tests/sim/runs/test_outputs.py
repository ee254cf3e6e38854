import pytest

from robot.config import ConfigError
from sim.runs.outputs import atomic_write_text, check_output_dir, output_dir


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
