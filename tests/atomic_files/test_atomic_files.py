"""Atomic writes: a reader sees the old file or the new one, never half of one, and a failed write
leaves no temporary file and names its target."""

from __future__ import annotations

import errno

import numpy as np
import pytest

import atomic_files
from atomic_files import (
    atomic_open,
    cache_folder_problem,
    folder_problem,
    save_npz_atomic,
    temp_path_for,
    write_text_atomic,
)


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "entry.npz"
    save_npz_atomic(path, a=np.arange(3))
    assert path.is_file() and not path.with_name("entry.npz.npz").exists()  # no suffix appended
    with pytest.raises(RuntimeError), atomic_open(path, "wb") as fh:
        fh.write(b"half")
        raise RuntimeError("interrupted")
    with np.load(path) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["entry.npz"]


def test_each_writer_has_its_own_hidden_temporary_name(tmp_path):
    a, b = temp_path_for(tmp_path / "x.json"), temp_path_for(tmp_path / "x.json")
    assert a != b and a.parent == tmp_path
    assert a.name.startswith(".x.json.") and a.name.endswith(".tmp")


def test_a_full_disk_is_reported_against_the_target_not_the_temporary(tmp_path, monkeypatch):
    real_open = open

    class FullDisk:
        """A real file (so a temporary one exists) whose writes fail as on a full disk."""

        def __init__(self, path, *args, **kwargs):
            self._fh = real_open(path, *args, **kwargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._fh.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic_files, "open", FullDisk, raising=False)
    target = tmp_path / "record.json"
    target.write_text("precious")
    with pytest.raises(OSError, match="record.json") as info:
        write_text_atomic(target, "{}")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert [p.name for p in tmp_path.iterdir()] == ["record.json"] and target.read_text() == "precious"


def test_folder_problems_are_found_before_writing(tmp_path, monkeypatch):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    assert folder_problem(tmp_path / "new" / "deeper") is None
    assert folder_problem(blocker) == "is a file, not a folder"
    assert folder_problem(blocker / "cache").startswith(f"lies under {blocker}")
    monkeypatch.setenv(atomic_files.CACHE_VARIABLE, str(blocker))
    message = cache_folder_problem(blocker)
    assert message is not None and f"{atomic_files.CACHE_VARIABLE}={blocker}" in message and "unset it" in message
    assert "pass a writable folder as --cache" in cache_folder_problem(blocker, given_as="--cache")
