"""Atomic writes: the target is the old file or the whole new one; a full disk names the file."""

import errno
import os

import pytest

from drakehand.base.atomic_files import atomic_write, atomic_write_text


def test_a_full_disk_names_the_file_and_leaves_the_old_one(tmp_path):
    target = tmp_path / "P01" / "angles.csv"
    atomic_write_text(target, "old")

    def fill_the_disk(path):
        path.write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as write() raises it: no file name

    with pytest.raises(OSError, match=r"\[Errno 28\] No space left on device: '.*P01/angles\.csv'") as raised:
        atomic_write(target, fill_the_disk)
    assert raised.value.errno == errno.ENOSPC and raised.value.filename == str(target)
    assert target.read_text() == "old" and sorted(p.name for p in target.parent.iterdir()) == ["angles.csv"]


def test_an_error_that_names_its_file_is_raised_as_it_is(tmp_path):
    def refuse(path):
        raise PermissionError(errno.EACCES, "Permission denied", "/elsewhere/x")

    with pytest.raises(PermissionError) as raised:
        atomic_write(tmp_path / "a.txt", refuse)
    assert raised.value.filename == "/elsewhere/x" and not list(tmp_path.iterdir())
