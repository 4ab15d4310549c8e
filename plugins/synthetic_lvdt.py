"""The `synthetic-lvdt` plugin: a simulated string pot on the camera, streaming its drop (mm).

Like `synthetic-tilt`, it follows the capture the `synthetic` camera is shooting; the reading
is the camera's drop since capture 0, positive down, through pipeline.simulation._scenarios' LVDT model.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import Field

from plugins.base import PluginConfig, Samples, SeriesPlugin
from plugins.synthetic_camera import open_world
from plugins.synthetic_tilt import SeriesClock, SyntheticSeriesConfig


class SyntheticLvdtConfig(SyntheticSeriesConfig):
    rate_hz: float = Field(10.0, gt=0)


class SyntheticLvdt(SeriesPlugin):
    name: ClassVar[str] = "synthetic-lvdt"
    description: ClassVar[str] = "simulated LVDT reading the synthetic camera's drop"
    Config: ClassVar[type[PluginConfig]] = SyntheticLvdtConfig
    variables: ClassVar[dict[str, tuple[str, str]]] = {
        "displacement_mm": ("mm", "camera drop since the first capture, positive down"),
    }

    def open(self) -> None:
        self._scenario, self._stage = open_world(self.config)
        self._clock = SeriesClock(self.context.clock_us, self.config.rate_hz)
        self._rng = np.random.default_rng([self.config.seed, 7102])

    def read(self, timeout_s: float = 1.0) -> Samples:
        from pipeline.simulation import lvdt_reading

        times = self._clock.due(timeout_s)
        scenario, c = self._scenario, self._stage.capture
        drop = np.full(len(times), scenario.t_wc_mm[c, 1] - scenario.t_wc_mm[0, 1])
        return Samples(times, {"displacement_mm": lvdt_reading(drop, scenario.noise, self._rng)})
