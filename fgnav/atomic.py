"""Atomic file writes: nothing half-written ever stands under the final name.

A write goes to a hidden temporary file beside the target, ``.<name>.<host>.<pid>.<random>.tmp``, is
fsync'ed and then renamed over the target. The temporary file is removed when the write raises
(including ``KeyboardInterrupt`` and the ``SystemExit`` the command line raises on SIGTERM). A
writer killed outright (SIGKILL, power loss) cannot clean up; the next write into the same
folder removes the temporary files of writers on this host whose process no longer exists.
"""

from __future__ import annotations

import os
import re
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write", "write_text", "remove_stale_temporaries"]

_HOST = socket.gethostname().replace(".", "-")
_TMP = re.compile(r"^\..+\.(?P<host>[^.]+)\.(?P<pid>\d+)\.[^.]+\.tmp$")


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once: os.umask is process-wide and not thread-safe to probe


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of dead writers in ``folder``; returns what was removed."""
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _TMP.match(p.name)
        if (m and m["host"] == _HOST and int(m["pid"]) != os.getpid()
                and not _alive(int(m["pid"]))):  # another host's writers are not ours to judge
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def atomic_write(path: str | os.PathLike, write: Callable, *, binary: bool = False) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, fsync it, then ``os.replace``.

    The temporary file is removed if ``write`` raises, so an interrupted write leaves the old
    file (or none) in place. The result gets the usual file mode (``0666 & ~umask``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{_HOST}.{os.getpid()}.",
                               suffix=".tmp")
    try:
        # mkstemp creates the file 0600; a result file gets the mode open() would give it.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb" if binary else "w") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda fh: fh.write(text))
