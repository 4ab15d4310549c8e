"""What the emulated sensors measure: the simulator's series, played back on the host clock."""

from __future__ import annotations

import math

import numpy as np


class SeriesSource:
    """Values of a series at host time ``t_us``: a scenario's series replayed from ``start_us``.

    Without a scenario it is a smooth, non-repeating test signal (sinusoids of incommensurate
    periods) so that every emitted value is distinct enough to be matched against the truth.
    """

    def __init__(self, series: dict[str, np.ndarray] | None, start_us: int, fallback: str):
        self.start_us = int(start_us)
        self.fallback = fallback
        self.series = None
        if series is not None:
            time_us = np.asarray(series["time_us"], dtype=np.int64)
            self.series = {
                k: np.asarray(v, dtype=float) for k, v in series.items() if k != "time_us"
            }
            self.t_rel_s = (time_us - time_us[0]) / 1e6
            self.period_s = max(float(self.t_rel_s[-1]), 1e-6)

    def at(self, t_us: int) -> dict[str, float]:
        """The measured values at host time ``t_us``."""
        t_s = (t_us - self.start_us) / 1e6
        if self.series is not None:
            t_s = t_s % self.period_s if len(self.t_rel_s) > 1 else 0.0
            return {k: float(np.interp(t_s, self.t_rel_s, v)) for k, v in self.series.items()}
        if self.fallback == "tilt":
            return {
                "tilt_x_deg": 0.5 * math.sin(2 * math.pi * t_s / 7.3) + 0.01 * t_s,
                "tilt_y_deg": -0.3 * math.cos(2 * math.pi * t_s / 5.1) + 0.2,
                "temperature_c": 20.0 + 2.0 * math.sin(2 * math.pi * t_s / 61.0),
            }
        return {"displacement_mm": 25.0 + 10.0 * math.sin(2 * math.pi * t_s / 9.7) + 0.05 * t_s}


def scenario_series(name: str | None, kind: str) -> dict[str, np.ndarray] | None:
    """The simulator's ``tilt_series()`` / ``lvdt_series()`` of scenario ``name`` (None: none)."""
    if not name:
        return None
    from pipeline.scenarios import make_scenario

    scenario = make_scenario(name)
    return scenario.tilt_series() if kind == "tilt" else scenario.lvdt_series()
