"""Acquisition gaps and stale sensors: pure functions of times (µs since the epoch) and the
schedule; serve records what they return as store events (section ``acquisition``, kind ``gap``)
and ``campaign status`` prints them."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

GAP_FACTOR = 1.5            # captures further apart than this × every are a gap
SILENT_PERIODS = 5          # a series sensor silent for this many sample periods is stale ...
SILENT_MIN_S = 10.0         # ... and at least this long (series are flushed every few seconds)


def iso_us(t_us: int) -> str:
    return dt.datetime.fromtimestamp(t_us / 1e6, dt.UTC).isoformat(timespec="seconds")


def capture_gap(previous_us: int | None, next_us: int, every_s: float) -> str | None:
    """The gap between two consecutive captures' first frames, or None when on schedule."""
    if previous_us is None or previous_us < 0 or next_us < 0:
        return None
    gap_s = (next_us - previous_us) / 1e6
    if gap_s <= GAP_FACTOR * every_s:
        return None
    return (f"camera: no capture from {iso_us(previous_us)} to {iso_us(next_us)} "
            f"({gap_s:.1f} s; schedule every {every_s:g} s)")


def silent_after_s(rate_hz: float | None) -> float:
    """How long a series sensor may be silent before it counts as stale."""
    period_s = 1.0 / rate_hz if rate_hz and rate_hz > 0 else 0.0
    return max(SILENT_PERIODS * period_s, SILENT_MIN_S)


def stale_sensors(last_sample_us: dict[str, int | None], rates_hz: dict[str, float | None],
                  now_us: int) -> dict[str, float]:
    """Sensors silent past ``silent_after_s``: name → seconds since their last sample (inf:
    never sampled)."""
    stale = {}
    for name, last in last_sample_us.items():
        age_s = float("inf") if last is None else (now_us - last) / 1e6
        if age_s > silent_after_s(rates_hz.get(name)):
            stale[name] = age_s
    return stale


@dataclass
class GapWatch:
    """Serve's gap bookkeeping: feed it captures and series sample counts, get event messages.

    ``last_capture_us`` starts at the store's last capture, so the time serve was down is a gap
    when the first capture after the start arrives. A silent sensor is reported once per silence.
    """

    every_s: float
    last_capture_us: int | None = None
    _counts: dict[str, tuple[int, int]] = field(default_factory=dict)   # name → (samples, since µs)
    _silent: set[str] = field(default_factory=set)

    def capture(self, first_us: int) -> str | None:
        message = capture_gap(self.last_capture_us, first_us, self.every_s)
        if first_us >= 0:
            self.last_capture_us = first_us
        return message

    def series(self, samples: dict[str, int], rates_hz: dict[str, float | None],
               now_us: int) -> list[str]:
        messages = []
        for name, n in samples.items():
            seen, since = self._counts.get(name, (None, now_us))
            if seen != n:
                self._counts[name] = (n, now_us)
                self._silent.discard(name)
                continue
            silent_s = (now_us - since) / 1e6
            if silent_s > silent_after_s(rates_hz.get(name)) and name not in self._silent:
                self._silent.add(name)
                messages.append(f"{name}: no sample since {iso_us(since)} ({silent_s:.0f} s)")
        return messages
