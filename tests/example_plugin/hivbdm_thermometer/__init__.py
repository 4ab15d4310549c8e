"""An example hivbdm sensor plugin: a thermometer sampled as a time series.

It reads a synthetic daily temperature cycle; a real one would open a serial port in
``open()`` and parse lines in ``read()``. See docs/plugins.md.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import numpy as np
from pydantic import Field, SecretStr

from plugins.base import PluginConfig, Samples, SeriesPlugin


class ThermometerConfig(PluginConfig):
    rate_hz: float = Field(5.0, gt=0, le=1000)
    mean_c: float = 20.0
    amplitude_c: float = Field(3.0, ge=0)
    # a networked thermometer's credential: SecretStr keeps it out of reprs; hivbdm redacts the
    # campaign text it is written in (docs/security.md); better, read it from the environment
    api_token: SecretStr | None = None


class Thermometer(SeriesPlugin):
    name: ClassVar[str] = "thermometer"
    description: ClassVar[str] = "air temperature near the camera (example plugin)"
    Config: ClassVar[type[PluginConfig]] = ThermometerConfig
    variables: ClassVar[dict[str, tuple[str, str]]] = {"air_temperature_c": ("degC", "air temperature")}

    def open(self) -> None:
        self._last_us = self.context.clock_us()

    def read(self, timeout_s: float = 1.0) -> Samples:
        period_us = int(1e6 / self.config.rate_hz)
        time.sleep(min(timeout_s, period_us / 1e6))
        now = self.context.clock_us()
        times = np.arange(self._last_us + period_us, now + 1, period_us, dtype=np.int64)
        if len(times):
            self._last_us = int(times[-1])
        day = 2 * math.pi / 86_400e6
        temps = self.config.mean_c + self.config.amplitude_c * np.sin(day * times.astype(float))
        return Samples(time_us=times, values={"air_temperature_c": temps})
