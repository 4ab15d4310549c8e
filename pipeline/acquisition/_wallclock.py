"""The host clock samples are stamped with, watched for steps against the monotonic clock.

The engine schedules on ``time.monotonic`` (a stepped host clock never moves a burst); every
stamp is the host's wall time, and the difference wall − monotonic is followed call by call: a
change beyond ``STEP_US`` between two reads is a step of the host clock (NTP, an operator's
``date -s``), reported once to ``on_step(step_us, wall_us)`` (called under the clock's lock: it
must not block; the engine queues the event
``acquisition``/``clock_step`` and shifts its camera-clock fit by it). Slewing (a few ppm) is
followed silently.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from pipeline.core import host_time_us

STEP_US = 1_000_000          # wall − monotonic changing by more than this between reads: a step
READ_SLACK_US = 100_000      # a read pair further apart than this (a stalled thread) is not judged


def _monotonic_us() -> int:
    return time.monotonic_ns() // 1000


class WallClock:
    """Callable giving host µs since the epoch; ``steps`` counts the steps seen."""

    def __init__(self, source: Callable[[], int] = host_time_us,
                 on_step: Callable[[int, int], None] | None = None, step_us: int = STEP_US):
        self.source, self.on_step, self.step_us = source, on_step, step_us
        self.steps = 0
        self._lock = threading.RLock()
        self._offset_us = int(source()) - _monotonic_us()

    def __call__(self) -> int:
        before = _monotonic_us()
        wall = int(self.source())
        after = _monotonic_us()
        if after - before > READ_SLACK_US:         # a stalled read: not judged
            return wall
        offset = wall - (before + after) // 2
        if abs(offset - self._offset_us) <= self.step_us:
            self._offset_us = offset               # slewing: followed, no lock on this path
            return wall
        with self._lock:        # a step: reported once, before any thread stamps past it
            if abs(offset - self._offset_us) > self.step_us:
                step = offset - self._offset_us
                self._offset_us = offset
                self.steps += 1
                if self.on_step is not None:
                    self.on_step(step, wall)
        return wall
