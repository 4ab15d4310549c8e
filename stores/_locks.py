"""Writer locks per store group: one writer at a time across threads and local processes.

A group is locked with a process-wide threading lock and, for local stores, an ``flock`` on a
file outside the store (so Zarr never sees it), in ``$TMPDIR/hivbdm-locks-<uid>/``. The kernel
drops an flock when its process dies, so a lock that cannot be taken means a live writer:
recovery skips that group instead of cutting the rows it is writing.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

_THREAD_LOCKS: dict[tuple[str, str], threading.Lock] = {}
_GUARD = threading.Lock()


def _thread_lock(store_key: str, gpath: str) -> threading.Lock:
    with _GUARD:
        return _THREAD_LOCKS.setdefault((store_key, gpath), threading.Lock())


def lock_dir(local_root: str) -> Path:
    """Where the lock files of the local store at ``local_root`` live."""
    digest = hashlib.sha256(os.path.realpath(local_root).encode()).hexdigest()[:20]
    return Path(tempfile.gettempdir()) / f"hivbdm-locks-{os.getuid()}" / digest


class GroupLocks:
    """Exclusive writer locks for the groups of one store (``local_root`` None: in-process only)."""

    def __init__(self, store_key: str, local_root: str | None):
        self.store_key = store_key
        self.local_root = local_root

    @contextmanager
    def hold(self, gpath: str, blocking: bool = True):
        """Hold the lock of ``gpath``; yields False (holding nothing) if not blocking and busy."""
        tlock = _thread_lock(self.store_key, gpath)
        if not tlock.acquire(blocking):
            yield False
            return
        fd = None
        try:
            if self.local_root is not None:
                fd = self._flock(gpath, blocking)
                if fd is None:
                    yield False
                    return
            yield True
        finally:
            if fd is not None:
                os.close(fd)            # closing the descriptor releases the flock
            tlock.release()

    def _flock(self, gpath: str, blocking: bool) -> int | None:
        directory = lock_dir(self.local_root)
        directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(directory / ((gpath or "root").replace("/", "__") + ".lock"),
                     os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return None
        return fd
