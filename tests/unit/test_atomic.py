"""Atomic writes: nothing half-written under the final name, and the usual file mode."""

import os
import stat

import pytest

from fgnav.atomic import atomic_write, write_text


def test_result_files_get_the_usual_mode(tmp_path):
    p = write_text(tmp_path / "a.txt", "x")
    mode = stat.S_IMODE(p.stat().st_mode)
    mask = os.umask(0)
    os.umask(mask)
    assert mode == 0o666 & ~mask  # 0644 under umask 022, not mkstemp's 0600


def test_failed_write_leaves_nothing(tmp_path):
    def boom(fh):
        fh.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "b.txt", boom)
    assert list(tmp_path.iterdir()) == []
