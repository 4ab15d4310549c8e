"""One thread per series sensor (tilt, LVDT, any third-party section), read until stopped.

Each thread appends to ``raw/<section>`` in committed batches, counts its faults and reopens
the sensor with backoff; the engine (``pipeline.acquisition._engine``) starts and stops them.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from pipeline.acquisition._report import SeriesStats
from plugins.base import SensorFault, SeriesPlugin

SERIES_FLUSH_S = 1.0
SERIES_READ_S = 0.25
REOPEN_BACKOFF_S = (0.2, 5.0)


class _SeriesThread(threading.Thread):
    """Reads one series plugin until stopped, appending to the store in committed batches.

    Faults the thread itself sees (a raised SensorFault, an open error) are counted in
    ``stats`` and passed to ``log``, which only stores them.
    """

    def __init__(self, section: str, plugin: SeriesPlugin, store, stop: threading.Event,
                 log: Callable[[str, str, str], None], stats: SeriesStats,
                 flush_s: float = SERIES_FLUSH_S, disk=None):
        super().__init__(name=f"series-{section}", daemon=True)
        self.section, self.plugin, self.store = section, plugin, store
        self.stop, self.log, self.stats, self.flush_s = stop, log, stats, flush_s
        self.disk = disk                    # DiskGuard: a full disk pauses the writes
        self.ready = threading.Event()      # set once the sensor was opened (or failed to)

    def run(self) -> None:
        pending: list = []
        last_flush = time.monotonic()
        backoff = REOPEN_BACKOFF_S[0]
        opened = self._open()
        self.ready.set()
        while not self.stop.is_set():
            if not opened:
                self.stop.wait(backoff)
                backoff = min(backoff * 2, REOPEN_BACKOFF_S[1])
                opened = self._open()
                continue
            try:
                batch = self.plugin.read(SERIES_READ_S)
                backoff = REOPEN_BACKOFF_S[0]
            except SensorFault as exc:
                self._fault(exc.kind, exc.message)
                opened = self._reopen()
                continue
            except Exception as exc:     # noqa: BLE001 - a plugin bug must not stop the others
                self._fault("error", f"{type(exc).__name__}: {exc}")
                opened = self._reopen()
                continue
            if len(batch):
                pending.append(batch)
            if pending and time.monotonic() - last_flush >= self.flush_s:
                self._flush(pending)
                pending, last_flush = [], time.monotonic()
        self._flush(pending)
        self.plugin.close()

    def _open(self) -> bool:
        try:
            self.plugin.open()
            return True
        except SensorFault as exc:
            self._fault(exc.kind, exc.message)
        except Exception as exc:         # noqa: BLE001
            self._fault("error", f"open: {type(exc).__name__}: {exc}")
        return False

    def _reopen(self) -> bool:
        self.plugin.close()
        self.stop.wait(REOPEN_BACKOFF_S[0])
        return self._open()

    def _fault(self, kind: str, message: str) -> None:
        self.stats.faults[kind] = self.stats.faults.get(kind, 0) + 1
        self.log(self.section, kind, message)

    def _flush(self, pending: list) -> None:
        """One committed append of everything pending."""
        if not pending:
            return
        if self.disk is not None and not self.disk.space_back():     # paused: not acquired
            self.disk.count("samples", sum(len(b) for b in pending))
            return
        t = np.concatenate([b.time_us for b in pending]).astype(np.int64)
        names = sorted(set().union(*(b.values for b in pending)))
        values = {v: np.concatenate([b.values.get(v, np.full(len(b), np.nan)) for b in pending])
                  for v in names}
        try:
            self.store.append_series(self.section, t, values,
                                     variables=dict(self.plugin.variables))
        except Exception as exc:         # noqa: BLE001 - a full disk must not stop the sensor
            if self.disk is not None and self.disk.hit(exc):
                self.disk.count("samples", len(t))
                return
            self._fault("write_failed", f"{len(t)} samples lost: {type(exc).__name__}: {exc}")
            return
        self.stats.samples += len(t)
        self.stats.batches += 1
        if self.stats.first_us < 0:
            self.stats.first_us = int(t[0])
        self.stats.last_us = int(t[-1])
