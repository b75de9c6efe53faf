"""Writing files: whole or not at all, never over what the package did not write,
with the permissions the user's umask gives, and one line for a user's error."""

import errno
import json
import os
import stat

import pytest

from lerobot_gaussianwam import files
from lerobot_gaussianwam.commands import reported_user_errors
from lerobot_gaussianwam.config_errors import ConfigError, check_number
from lerobot_gaussianwam.files import OUTPUT_MARKER, OutputRefused, atomic_directory, atomic_write_bytes


@pytest.fixture
def umask_002():
    old = os.umask(0o002)
    yield
    os.umask(old)


def write_output(destination, kind="test output", names=("a.txt",)):
    with atomic_directory(destination, kind) as staging:
        for name in names:
            (staging / name).write_text(name)


def test_files_and_directories_get_the_umask_permissions(tmp_path, umask_002):
    atomic_write_bytes(tmp_path / "report" / "quality.json", b"{}")
    assert stat.S_IMODE((tmp_path / "report" / "quality.json").stat().st_mode) == 0o664
    write_output(tmp_path / "export")
    assert stat.S_IMODE((tmp_path / "export").stat().st_mode) == 0o775
    assert stat.S_IMODE((tmp_path / "export" / OUTPUT_MARKER).stat().st_mode) == 0o664


def test_an_output_is_written_new_into_an_empty_directory_or_over_its_own_earlier_self(tmp_path):
    write_output(tmp_path / "new", names=("a.txt", "b.txt"))
    marker = json.loads((tmp_path / "new" / OUTPUT_MARKER).read_text())
    assert marker == {"written_by": "lerobot_gaussianwam", "kind": "test output", "files": ["a.txt", "b.txt"]}
    (tmp_path / "empty").mkdir()
    write_output(tmp_path / "empty")
    assert (tmp_path / "empty" / "a.txt").read_text() == "a.txt"
    write_output(tmp_path / "new", names=("c.txt",))  # its own earlier output: replaced whole
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == [OUTPUT_MARKER, "c.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "new"]  # no staging or old copy left


def test_a_users_directory_a_file_a_link_and_another_kind_are_refused_untouched(tmp_path):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    with pytest.raises(
        OutputRefused,
        match=rf"^--output_dir={user} already exists and is not written by this package "
        r"as a test output \(1 files: notes.txt\); pass a new directory, or remove it "
        r"yourself$",
    ):
        write_output(user)
    assert (user / "notes.txt").read_text() == "keep me"
    file = tmp_path / "file"
    file.write_text("keep me too")
    with pytest.raises(OutputRefused, match=rf"^--output_dir={file} is a file, not a directory: pass a new directory$"):
        write_output(file)
    assert file.read_text() == "keep me too"
    with pytest.raises(OutputRefused, match=rf"^--output_dir={file / 'x'} cannot be created: {file} is a file$"):
        write_output(file / "x")
    (tmp_path / "link").symlink_to(user)
    with pytest.raises(OutputRefused, match="is a symbolic link; pass the directory itself or a new path"):
        write_output(tmp_path / "link")
    write_output(tmp_path / "dataset", kind="recorded dataset")
    with pytest.raises(OutputRefused, match=r"already exists and is a recorded dataset \(1 files: a.txt\)"):
        write_output(tmp_path / "dataset")
    assert (tmp_path / "dataset" / "a.txt").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "file", "link", "mine"]


def test_an_earlier_output_holding_a_users_file_is_refused(tmp_path):
    write_output(tmp_path / "out")
    (tmp_path / "out" / "sub").mkdir()
    (tmp_path / "out" / "sub" / "results.csv").write_text("mine")
    with pytest.raises(
        OutputRefused,
        match=r"is an earlier test output but also holds files it did not write "
        r"\(sub/results.csv\); pass a new directory, or move them out",
    ):
        write_output(tmp_path / "out")
    assert (tmp_path / "out" / "sub" / "results.csv").read_text() == "mine"


def test_a_failure_while_writing_leaves_the_earlier_output_as_it_was(tmp_path):
    write_output(tmp_path / "out")
    with pytest.raises(RuntimeError, match="interrupted"):
        with atomic_directory(tmp_path / "out", "test output") as staging:
            (staging / "half.txt").write_text("half")
            raise RuntimeError("interrupted")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [OUTPUT_MARKER, "a.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def reported(command: str, path, capsys) -> str:
    """What ``command`` prints when writing ``path`` fails: its exit status must be 2."""
    with pytest.raises(SystemExit) as exit_info:
        with reported_user_errors(command):
            atomic_write_bytes(path, b"x" * 100)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_a_full_disk_names_the_file_and_ends_the_command_in_one_line(tmp_path, monkeypatch, capsys):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    shard = tmp_path / "cache" / "shard-00000.safetensors"
    assert reported("lerobot-gaussianwam-precompute", shard, capsys) == (
        f"lerobot-gaussianwam-precompute: cannot use {shard}: no space is left on its device: free some, or write "
        "elsewhere (No space left on device)\n"
    )
    assert list((tmp_path / "cache").iterdir()) == []  # the temporary file is gone too


def test_a_read_only_directory_and_a_file_in_the_path_end_in_one_line(tmp_path, monkeypatch, capsys):
    def read_only(*args, dir=None, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(dir))

    (tmp_path / "file").write_text("")
    assert reported("lerobot-gaussianwam-export", tmp_path / "file" / "config.json", capsys) == (
        f"lerobot-gaussianwam-export: cannot use {tmp_path / 'file'}: a part of the path is a file, not a directory: "
        "check the path (File exists)\n"
    )
    monkeypatch.setattr(files.tempfile, "mkstemp", read_only)
    assert reported("lerobot-gaussianwam-export", tmp_path / "out" / "config.json", capsys) == (
        f"lerobot-gaussianwam-export: cannot use {tmp_path / 'out'}: it is on a read-only file system: pass a writable "
        "path (Read-only file system)\n"
    )


def test_a_bug_is_not_reported_as_a_users_error():
    with pytest.raises(KeyError, match="bug"):
        with reported_user_errors("lerobot-gaussianwam-export"):
            raise KeyError("bug")


@pytest.mark.parametrize(
    "value, message",
    [
        (float("nan"), "lambda must be a finite number >= 0, got nan"),
        (float("inf"), "lambda must be a finite number >= 0, got inf"),
        (-0.5, "lambda must be a finite number >= 0, got -0.5"),
        ("1", "lambda must be a finite number >= 0, got '1'"),
        (True, "lambda must be a finite number >= 0, got True"),
    ],
)
def test_numbers_are_checked_finite_and_in_range(value, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        check_number("lambda", value, low=0)


def test_integer_and_open_bounds_are_checked():
    check_number("steps", 0, low=0, integer=True)
    check_number("alpha", 0.5, low=0, high=1, low_open=True, high_open=True)
    with pytest.raises(ValueError, match=r"^steps must be an integer >= 1, got 2.5$"):
        check_number("steps", 2.5, low=1, integer=True)
    with pytest.raises(ValueError, match=r"^alpha must be a finite number > 0 and < 1, got 1$"):
        check_number("alpha", 1, low=0, high=1, low_open=True, high_open=True)
    with pytest.raises(SystemExit):  # a ConfigError is a user's error too
        with reported_user_errors("x"):
            raise ConfigError("bad")
