"""The staging protocol of gmd.schema.files: write beside the target, fsync, rename into place."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import gmd.schema.files as files
from gmd.schema.files import (
    STAGING_PREFIX,
    atomic_write_json,
    remove_aside,
    rename_into_place,
    staged,
)


def _tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): p.read_text()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _write(folder: Path, content: str) -> None:
    (folder / "sub").mkdir()
    (folder / "a.txt").write_text(content)
    (folder / "sub" / "b.txt").write_text(content * 2)


def test_the_target_appears_only_whole(tmp_path):
    target = tmp_path / "out"
    with staged(target) as work:
        assert work.parent == tmp_path and work.name.startswith(STAGING_PREFIX)
        _write(work, "new")
        assert not target.exists()  # nothing under the final name while it is written
    assert _tree(target) == {"a.txt": "new", "sub/b.txt": "newnew"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_parent_is_made(tmp_path):
    with staged(tmp_path / "a" / "b" / "out") as work:
        _write(work, "x")
    assert _tree(tmp_path / "a" / "b" / "out")["a.txt"] == "x"


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
@pytest.mark.parametrize("directory", [True, False])
def test_an_exception_leaves_neither_target_nor_staging(tmp_path, error, directory):
    target = tmp_path / "out"
    with pytest.raises(error), staged(target, directory=directory) as work:
        if directory:
            _write(work, "half")
        else:
            work.write_text("half")
        raise error("stopped mid-way")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("directory", [True, False])
def test_a_replaced_target_stays_until_the_new_one_is_whole(tmp_path, directory):
    target = tmp_path / "out"
    if directory:
        target.mkdir()
        _write(target, "old")
    else:
        target.write_text("old")
    with staged(target, directory=directory, existing="replace") as work:
        if directory:
            _write(work, "new")
            assert _tree(target) == {"a.txt": "old", "sub/b.txt": "oldold"}
        else:
            work.write_text("new")
            assert target.read_text() == "old"
    if directory:
        assert _tree(target) == {"a.txt": "new", "sub/b.txt": "newnew"}
    else:
        assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # the old one is gone, not aside


def test_a_failed_replacement_keeps_the_old_target(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    _write(target, "old")
    with pytest.raises(ValueError), staged(target, existing="replace") as work:
        _write(work, "new")
        raise ValueError("the new one is wrong")
    assert _tree(target) == {"a.txt": "old", "sub/b.txt": "oldold"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_rename_that_fails_after_setting_the_old_one_aside_puts_it_back(tmp_path, monkeypatch):
    target = tmp_path / "out"
    target.mkdir()
    _write(target, "old")
    rename = os.rename
    tries = []

    def failing(source, destination):
        name = Path(source).name
        if Path(destination) == target and name.startswith(STAGING_PREFIX) and "old" not in name:
            tries.append(source)
            # The first finds the target taken; the second, once the old one is aside, fails.
            if len(tries) == 2:
                raise OSError(5, "I/O error")
        return rename(source, destination)

    monkeypatch.setattr(files.os, "rename", failing)
    with pytest.raises(OSError, match="I/O error"), staged(target, existing="replace") as work:
        _write(work, "new")
    assert len(tries) == 2
    assert _tree(target) == {"a.txt": "old", "sub/b.txt": "oldold"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


@pytest.mark.parametrize("directory", [True, False])
def test_refuses_an_existing_target(tmp_path, directory):
    target = tmp_path / "out"
    if directory:
        target.mkdir()
        (target / "mine.txt").write_text("mine")
    else:
        target.write_text("mine")
    with pytest.raises(FileExistsError), staged(target, directory=directory) as work:
        if directory:
            _write(work, "new")
        else:
            work.write_text("new")
    if directory:
        assert _tree(target) == {"mine.txt": "mine"}
    else:
        assert target.read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_an_empty_folder_counts_as_free(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    with staged(target) as work:
        _write(work, "new")
    assert _tree(target)["a.txt"] == "new"


def test_the_rename_decides_between_two_writers(tmp_path):
    target = tmp_path / "out"
    # The outer writer started first but finishes last: the target is taken by then.
    with pytest.raises(FileExistsError), staged(target) as first:
        _write(first, "first")
        with staged(target) as second:
            _write(second, "second")
    assert _tree(target)["a.txt"] == "second"
    with staged(target, existing="keep") as third:
        _write(third, "third")
    assert _tree(target)["a.txt"] == "second"  # "keep": whoever came first stays
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_keep_discards_a_staged_file(tmp_path):
    target = tmp_path / "cache.npz"
    target.write_text("first")
    with staged(target, directory=False, existing="keep") as temp:
        temp.write_text("second")
    assert target.read_text() == "first"
    assert [p.name for p in tmp_path.iterdir()] == ["cache.npz"]


def test_mode_is_given_whatever_the_umask(tmp_path):
    old = os.umask(0o077)
    try:
        with staged(tmp_path / "open", mode=0o755) as work:
            _write(work, "x")
        with staged(tmp_path / "private") as work:
            _write(work, "x")
    finally:
        os.umask(old)
    assert (tmp_path / "open").stat().st_mode & 0o777 == 0o755
    assert (tmp_path / "private").stat().st_mode & 0o777 == 0o700


def test_everything_is_fsynced_before_the_rename_and_the_rename_after(tmp_path, monkeypatch):
    events = []
    fsync, rename = os.fsync, os.rename
    monkeypatch.setattr(files.os, "fsync", lambda fd: events.append(("fsync", os.fstat(fd).st_ino)))
    monkeypatch.setattr(
        files.os, "rename", lambda a, b: (events.append(("rename", None)), rename(a, b))[1]
    )
    target = tmp_path / "out"
    with staged(target) as work:
        _write(work, "x")
    monkeypatch.setattr(files.os, "fsync", fsync)
    renamed = events.index(("rename", None))
    before = {ino for kind, ino in events[:renamed] if kind == "fsync"}
    after = {ino for kind, ino in events[renamed:] if kind == "fsync"}
    inside = {p.stat().st_ino for p in [target, *target.rglob("*")]}
    assert inside <= before  # every file and folder, the staging folder itself too
    assert tmp_path.stat().st_ino in after  # the rename is in the parent's entries


def test_a_killed_writer_leaves_only_a_staging_name(tmp_path):
    script = textwrap.dedent(
        f"""
        import os, signal
        from pathlib import Path
        from gmd.schema.files import staged
        with staged(Path({str(tmp_path)!r}) / "out") as work:
            (work / "a.txt").write_text("half")
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", script], cwd=repo, timeout=120)
    assert done.returncode == -9
    (leftover,) = tmp_path.iterdir()
    assert leftover.name.startswith(STAGING_PREFIX)  # what the cleaners of leftovers clear


def test_rename_into_place_leaves_a_refused_staging_to_its_caller(tmp_path):
    staging, target = tmp_path / ".pull-s", tmp_path / "s"
    staging.mkdir()
    _write(staging, "new")
    target.mkdir()
    _write(target, "old")
    with pytest.raises(FileExistsError):
        rename_into_place(staging, target)
    assert _tree(staging)["a.txt"] == "new" and _tree(target)["a.txt"] == "old"
    assert rename_into_place(staging, target, existing="keep") is False
    assert rename_into_place(staging, target, existing="replace") is True
    assert _tree(target)["a.txt"] == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    with pytest.raises(ValueError, match="existing must be one of"):
        rename_into_place(target, tmp_path / "t", existing="overwrite")


def test_remove_aside(tmp_path):
    doomed = tmp_path / "shard"
    doomed.mkdir()
    _write(doomed, "x")
    remove_aside(doomed)
    remove_aside(doomed)  # already gone: no error
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_json_replaces_and_leaves_nothing_else(tmp_path):
    path = tmp_path / "d" / "manifest.json"
    atomic_write_json(path, {"a": 1})
    atomic_write_json(path, {"b": 2}, indent=None)
    assert path.read_text() == '{"b": 2}\n'
    assert [p.name for p in path.parent.iterdir()] == ["manifest.json"]
