"""Atomic writes: the file appears whole with normal permissions; a failed write keeps the old file."""

import os
import stat

import pytest

from sfpt_warp.atomic import atomic_path, write_atomic


def test_write_atomic_replaces_whole_file_with_umask_permissions(tmp_path):
    p = tmp_path / "sub" / "out.txt"
    write_atomic(p, "first")
    write_atomic(p, b"second")
    assert p.read_bytes() == b"second"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    assert [f.name for f in p.parent.iterdir()] == ["out.txt"]  # no temporary file left


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "out.bin"
    write_atomic(p, b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half")
            raise RuntimeError("killed mid-write")
    assert p.read_bytes() == b"old"
    assert [f.name for f in tmp_path.iterdir()] == ["out.bin"]
