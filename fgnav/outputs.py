"""Where results go: output locations checked before any work, and run folders held by a lock.

* :func:`check_output_file` -- a file target (``simulate -o``, ``bench -o``): its folder can be
  created and written, and the target is not a folder or a device (writing replaces the node).
* :class:`RunFolder` -- a run folder (``run --out``, the ``fgnav gnss``/``fuse`` folders, sweeps):
  checked, created, locked for its lifetime with an exclusive lock on the hidden file
  ``.fgnav.lock`` (a second run on the same folder is refused with the holder's pid), and
  cleared of the outputs a previous run left there (the files this folder's owner writes:
  ``report.*``, ``*.png``, ``positions_*.csv``...), so no stale figure stands beside a new
  report.

Problems are :class:`~fgnav.errors.ConfigError` naming the option, raised before any work.
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from fgnav.errors import ConfigError

__all__ = ["check_output_file", "check_writable_dir", "RunFolder", "LOCK_NAME"]

LOCK_NAME = ".fgnav.lock"
"""Name of the lock file a :class:`RunFolder` holds while it is in use."""


def check_writable_dir(path: Path, option: str, *, create: bool = True) -> None:
    """``path`` is (or can be made) a folder we can write into.

    With ``create`` the folder is made; without, nothing is left behind: the nearest existing
    ancestor is probed with a temporary file instead.
    """
    path = Path(path)
    existing = path
    for parent in (path, *path.parents):
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(option, f"'{parent}' exists and is not a folder")
            existing = parent
            break
    try:
        if create:
            path.mkdir(parents=True, exist_ok=True)
            existing = path
        with tempfile.NamedTemporaryFile(dir=existing, prefix=".fgnav-probe-"):
            pass
    except OSError as exc:
        raise ConfigError(option, f"cannot write into '{path}': {exc.strerror or exc}") from None


def check_output_file(path: str | os.PathLike, option: str) -> Path:
    """Refuse a file target we cannot (or must not) replace; creates its folder."""
    if not str(path).strip():
        raise ConfigError(option, "empty file name")
    path = Path(path)
    if path.exists() or path.is_symlink():
        st = os.stat(path) if path.exists() else None
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise ConfigError(option, f"'{path}' is a folder; give a file name")
        if st is not None and not stat.S_ISREG(st.st_mode):
            raise ConfigError(option, f"'{path}' is not a regular file (a device or pipe);"
                              " writing would replace it")
    check_writable_dir(path.parent if str(path.parent) else Path("."), option, create=False)
    return path


class RunFolder:
    """A locked, checked output folder (use as a context manager).

    Parameters
    ----------
    path : Path
        The folder; created if missing.
    option : str
        The command option that named it (for messages).
    owned : iterable of str
        Glob patterns of the files a run writes there; files matching them that a previous run
        left are removed on entry.
    """

    def __init__(self, path: str | os.PathLike, option: str, owned: Iterable[str]):
        self.path = Path(path)
        self.option = option
        self.owned = tuple(owned)
        self._fd: int | None = None
        self._created = False

    def __enter__(self) -> RunFolder:
        self._created = not self.path.exists()
        check_writable_dir(self.path, self.option)
        lock = self.path / LOCK_NAME
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise ConfigError(self.option, f"'{self.path}' is in use by another fgnav"
                                  f" run (pid {holder}); choose another folder") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        for pattern in self.owned:
            for stale in self.path.glob(pattern):
                if stale.is_file():
                    stale.unlink()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
            # The lock file stays: unlinking it would let a run that opened it just before
            # lock an orphaned inode while a third run locks a new file. Only a folder this
            # run created and left empty (it failed before writing anything) is removed.
            if exc_type is not None and self._created:
                entries = [p.name for p in self.path.iterdir()]
                if entries == [LOCK_NAME]:
                    (self.path / LOCK_NAME).unlink(missing_ok=True)
                    self.path.rmdir()
