"""What one acquisition run did: counts per sensor, the camera clock mapping, how it ended.

Apart from the engine so the series threads and the command edge share these types without
importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.acquisition._clock import ClockMap


@dataclass
class SeriesStats:
    """What one series thread did."""

    samples: int = 0
    batches: int = 0
    faults: dict[str, int] = field(default_factory=dict)
    first_us: int = -1
    last_us: int = -1

    @property
    def rate_hz(self) -> float:
        span = (self.last_us - self.first_us) / 1e6
        return (self.samples - 1) / span if self.samples > 1 and span > 0 else 0.0


@dataclass
class AcquisitionReport:
    """The outcome of a run: counts per sensor, the clock mapping, how it ended."""

    captures: int = 0
    frames_stored: int = 0
    frames_flagged: int = 0
    frames_dropped: int = 0
    camera_faults: dict[str, int] = field(default_factory=dict)
    series: dict[str, SeriesStats] = field(default_factory=dict)
    clock: ClockMap | None = None
    duration_s: float = 0.0
    interrupted: bool = False
    events_dropped: int = 0
    continuous: bool = False
    frames_between: int = 0        # continuous mode: streamed between captures, not stored

    def lines(self) -> list[str]:
        """A human summary, one line per sensor."""
        out = [f"camera: {self.captures} captures, {self.frames_stored} frames stored "
               f"({self.frames_flagged} flagged, {self.frames_dropped} dropped) in "
               f"{self.duration_s:.1f} s" + _faults_text(self.camera_faults)]
        if self.clock is not None:
            c = self.clock
            out.append(f"camera clock: {'fitted' if c.valid else 'NOT USED (' + c.reason + ')'}"
                       f" over {c.n_pairs} frames, drift {c.drift_ppm:+.2f} ppm, "
                       f"jitter {c.rms_us / 1e3:.2f} ms")
        for name, s in self.series.items():
            out.append(f"{name}: {s.samples} samples at {s.rate_hz:.1f} Hz"
                       + _faults_text(s.faults))
        return out


def _faults_text(faults: dict[str, int]) -> str:
    return "; faults " + ", ".join(f"{k} {v}" for k, v in sorted(faults.items())) if faults else ""
