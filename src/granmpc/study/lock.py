"""One writer per output folder: an operating-system file lock that a second command meets and names (and
:func:`writing`, which names the file in a write error that does not).

A command that writes a folder (``granmpc sweep``, ``reproduce``, ``run``) holds an exclusive lock on
``FOLDER/.granmpc.lock`` while it works: a POSIX record lock (``fcntl.lockf``: the process's own, not inherited by
the workers it forks) or ``msvcrt.locking`` on Windows.  The operating system releases it when the process ends,
however it ends (a SIGKILL included), so a lock is never left behind; the file itself stays, holding the last
holder's description (process id, command, start time), which a second command reads to say who holds the folder.
"""

from __future__ import annotations

import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import ValidationError

__all__ = ["folder_lock", "LOCK_NAME", "writing"]

LOCK_NAME = ".granmpc.lock"
#: the folders this process holds
_HELD: set[str] = set()


def _try_lock(fd: int) -> bool:
    """Take the exclusive lock of the open file ``fd`` without waiting; ``False`` when another process holds it."""
    if sys.platform == "win32":  # pragma: no cover - exercised on Windows only
        import msvcrt

        try:
            os.lseek(fd, 0, os.SEEK_SET)
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    import fcntl

    try:  # a POSIX record lock: the process's own (a worker it forks does not inherit it), gone when it ends
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:  # (EACCES or EAGAIN: another process holds it)
        return False


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another granmpc command"
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("since", 0)))
    return f"{info.get('command', 'another granmpc command')} (process {info.get('pid', '?')}, since {since})"


@contextmanager
def folder_lock(folder: str | Path, command: str):
    """Hold ``folder``'s lock while the block runs; a one-line :class:`ValidationError` naming the holder if another
    process holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    key = str(path.resolve())
    if key in _HELD:  # (a record lock does not exclude its own process: a second writer here is refused here)
        raise ValidationError(f"{folder} is in use by {_holder(path)}: one command writes a folder at a time;"
                              " wait for it to finish or use another --out")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if not _try_lock(fd):
            raise ValidationError(f"{folder} is in use by {_holder(path)}: one command writes a folder at a time;"
                                  " wait for it to finish or use another --out")
        _HELD.add(key)
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps({"pid": os.getpid(), "command": command, "since": time.time()}).encode())
        os.fsync(fd)
        try:
            yield path
        finally:
            _HELD.discard(key)
    finally:
        os.close(fd)  # closing releases the lock (and the process's end does, however it ends)


@contextmanager
def writing(path: str | Path):
    """Name ``path`` in an :class:`OSError` raised while it is written (a full disk as pyarrow reports it names no
    file; the command's one line then says which)."""
    try:
        yield
    except OSError as exc:
        if exc.filename:
            raise
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
