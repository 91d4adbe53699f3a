"""Atomic writes: the old file or the new one, never half; and the modes an ordinary write would give."""

from __future__ import annotations

import os
import stat

import pytest

from urbannav_jax import atomic


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_files_and_folders_get_the_umasks_modes_not_mkstemps(tmp_path):
    mask = _umask()
    path = atomic.write_text(tmp_path / "a" / "config.yaml", "x: 1\n")
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask  # 0644 under the usual 022, not 0600
    with atomic.replacing_dir(tmp_path / "bundle") as staging:
        (staging / "f").write_text("y")
    assert stat.S_IMODE((tmp_path / "bundle").stat().st_mode) == 0o777 & ~mask  # not mkdtemp's 0700


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic.write_text(tmp_path / "f.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic.replacing(path) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
    with pytest.raises(RuntimeError):
        with atomic.replacing_dir(tmp_path / "out") as staging:
            (staging / "part").write_text("half")
            raise RuntimeError("killed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
