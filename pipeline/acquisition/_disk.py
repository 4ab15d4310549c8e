"""A full disk under acquisition: stop writing cleanly, say so once, resume when space returns.

The engine and its series threads hand every failed store write to ``DiskGuard.hit``: an
``ENOSPC`` (errno 28, anywhere in the exception's chain) pauses acquisition — one line on
stderr and one event (``acquisition``/``disk_full``, written once there is room for it) — and
the engine then looks at the free space of the store's filesystem; once ``resume_bytes`` are
free it resumes (one line, event ``acquisition``/``disk_resumed`` with what was not acquired).
The engine asks ``space_back`` at each slot of its schedule, the series threads at each flush.
Nothing committed is touched: a store write is committed by its record only after every chunk
is written, and zarr's LocalStore writes each key to a temporary file first.
"""

from __future__ import annotations

import errno
import shutil
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

MARGIN_BYTES = 4_000_000        # free space needed beyond one burst's raw bytes to resume


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is ENOSPC or EDQUOT."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def free_bytes(path) -> int | None:
    """Free bytes on the filesystem of a local store path (None for a remote store)."""
    if "://" in str(path):
        return None
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


class DiskGuard:
    """Shared by the engine's threads: ``full`` is set from a failed write until space returns."""

    def __init__(self, path, resume_bytes: int, log: Callable[[str, str], None],
                 say: Callable[[str], None] | None = None,
                 clock_s: Callable[[], float] = time.monotonic):
        self.path, self.resume_bytes, self.log = path, int(resume_bytes), log
        self.say = say or (lambda text: print(f"hivbdm acquire: {text}", file=sys.stderr, flush=True))
        self.clock_s = clock_s
        self.full = threading.Event()
        self.episodes = 0
        self._lock = threading.Lock()
        self._since = 0.0
        self.lost = {"frames": 0, "samples": 0, "slots": 0}

    def hit(self, exc: BaseException) -> bool:
        """A failed write: True (and paused, said once per episode) when the disk is full."""
        if not is_disk_full(exc):
            return False
        with self._lock:
            if not self.full.is_set():
                self.full.set()
                self.episodes += 1
                self._since = self.clock_s()
                self.lost = {"frames": 0, "samples": 0, "slots": 0}
                message = (f"disk full writing {self.path}: acquisition paused, nothing committed "
                           f"is damaged; it resumes when {self.resume_bytes / 1e6:.0f} MB are free")
                self.say(message)
                self.log("disk_full", message)
        return True

    def count(self, what: str, n: int = 1) -> None:
        """Data not acquired while paused (``frames``, ``samples``, ``slots``: bursts skipped)."""
        with self._lock:
            self.lost[what] = self.lost.get(what, 0) + n

    def space_back(self) -> bool:
        """Paused: whether space returned (then resumed: one line and an event)."""
        if not self.full.is_set():
            return True
        free = free_bytes(self.path)
        if free is not None and free < self.resume_bytes:
            return False
        with self._lock:
            if not self.full.is_set():            # another thread resumed meanwhile
                return True
            paused_s = self.clock_s() - self._since
            lost = ", ".join(f"{n} {k}" for k, n in self.lost.items())
            message = (f"disk space back after {paused_s:.0f} s: acquisition resumes "
                       f"(not acquired meanwhile: {lost})")
            self.full.clear()
        self.say(message)
        self.log("disk_resumed", message)
        return True
