"""The `synthetic-tilt` plugin: a simulated CX-1 streaming the scenario's tilt at ``rate_hz``.

It reads the pose of the capture the `synthetic` camera is shooting (same scenario and
seed) and applies the CX-1 model of pipeline.simulation._scenarios (noise, offset, temperature drift)
and, with ``errors``, the sensor's scale and cross-axis gain; the errors that need the series'
history (bias walk, hysteresis, thermal lag, clock offset) are in archives only (docs/simulation.md).
"""

from __future__ import annotations

import time
from typing import ClassVar

import numpy as np
from pydantic import Field

from plugins.base import PluginConfig, Samples, SeriesPlugin
from plugins.synthetic_camera import SyntheticConfig, open_world


class SyntheticSeriesConfig(SyntheticConfig):
    rate_hz: float = Field(20.0, gt=0)


class SeriesClock:
    """Sample times at ``rate_hz`` on the host clock: what is due since the last read."""

    def __init__(self, clock_us, rate_hz: float):
        self.clock_us = clock_us
        self.period_us = 1e6 / rate_hz
        self.next_us = float(clock_us())

    def due(self, timeout_s: float) -> np.ndarray:
        """Wait (at most ``timeout_s``) for the next sample, then return every due time (µs)."""
        wait_s = (self.next_us - self.clock_us()) / 1e6
        if wait_s > 0:
            time.sleep(min(wait_s, timeout_s))
        now = self.clock_us()
        n = int(np.floor((now - self.next_us) / self.period_us)) + 1 if now >= self.next_us else 0
        times = self.next_us + self.period_us * np.arange(n)
        self.next_us += self.period_us * n
        return np.round(times).astype(np.int64)


class SyntheticTilt(SeriesPlugin):
    name: ClassVar[str] = "synthetic-tilt"
    description: ClassVar[str] = "simulated CX-1 inclinometer following the synthetic camera"
    Config: ClassVar[type[PluginConfig]] = SyntheticSeriesConfig
    variables: ClassVar[dict[str, tuple[str, str]]] = {
        "tilt_x_deg": ("deg", "tilt of the sensor x axis above horizontal"),
        "tilt_y_deg": ("deg", "tilt of the sensor y axis above horizontal"),
        "temperature_c": ("degC", "sensor temperature"),
    }

    def open(self) -> None:
        self._scenario, self._stage = open_world(self.config)
        self._clock = SeriesClock(self.context.clock_us, self.config.rate_hz)
        self._rng = np.random.default_rng([self.config.seed, 7101])

    def read(self, timeout_s: float = 1.0) -> Samples:
        from pipeline.simulation import cx1_reading

        times = self._clock.due(timeout_s)
        scenario, c = self._scenario, self._stage.capture
        n = len(times)
        truth = np.tile(np.asarray(scenario.true_tilt_deg(c)) @ scenario.errors.tilt_gain.T, (n, 1))
        temp = np.full(n, float(scenario.temperature_c[c]))
        tilt, temp_read = cx1_reading(truth, temp, scenario.noise, self._rng)
        return Samples(times, {"tilt_x_deg": tilt[:, 0], "tilt_y_deg": tilt[:, 1],
                               "temperature_c": temp_read})
