"""The `synthetic` camera: renders a simulator scenario's captures in turn, in process.

Which capture is in front of the camera is shared with the `synthetic-tilt` and
`synthetic-lvdt` plugins of the same (scenario, seed), so that one acquisition sees a coherent
world: the tilt sensor reports the pose of the capture being shot. Each plugin applies its own
noise profile (camera poses do not depend on it).
"""

from __future__ import annotations

import functools
import time
from typing import ClassVar, Literal

from pipeline.core import color_filter_of
from plugins.base import (
    CameraFormatError,
    CameraPlugin,
    DeliveredFormat,
    Frame,
    PluginConfig,
    SensorFault,
)


class SyntheticConfig(PluginConfig):
    """Which simulated world to show."""

    scenario: str = "table4-y"
    seed: int = 0
    noise: str = "default"
    errors: str = "none"            # site error sources: all, none or a comma list (simulate's)


class SyntheticCameraConfig(SyntheticConfig):
    pace: bool = True               # wait 1/fps between frames like a real camera
    bit_depth: Literal[8, 16] = 8   # Mono8 or Mono16 (BayerRG8 or a 16-bit mosaic in colour)


class Stage:
    """The capture now in front of the synthetic camera of one (scenario, seed)."""

    def __init__(self):
        self.capture = 0
        self.bursts = 0


@functools.lru_cache(maxsize=8)
def stage(scenario: str, seed: int) -> Stage:
    """The shared stage of (scenario, seed); see :func:`reset`."""
    return Stage()


@functools.lru_cache(maxsize=8)
def world(scenario: str, seed: int, noise: str, color: str = "mono", errors: str = "none"):
    """The Scenario of (scenario, seed, noise, site errors) rendered by a ``color`` camera, built
    once per process (the poses do not depend on noise or colour)."""
    from pipeline.simulation import make_scenario

    return make_scenario(scenario, seed=seed, noise=noise, color=color, errors=errors)


def reset() -> None:
    """Forget every stage and scenario (tests, or a new acquisition in the same process)."""
    stage.cache_clear()
    world.cache_clear()


def open_world(config: SyntheticConfig, color: str = "mono"):
    """(Scenario, Stage) of a plugin config, or a SensorFault naming the bad value."""
    try:
        scenario = world(config.scenario, config.seed, config.noise, color, config.errors)
    except ValueError as exc:
        raise SensorFault("config", str(exc)) from None
    return scenario, stage(config.scenario, config.seed)


class SyntheticCamera(CameraPlugin):
    name: ClassVar[str] = "synthetic"
    description: ClassVar[str] = "renders the captures of a simulator scenario in turn"
    Config: ClassVar[type[PluginConfig]] = SyntheticCameraConfig

    def delivered_format(self) -> DeliveredFormat:
        """The scenario's sensor size; the colour is the campaign's (it renders what is asked)."""
        color = self._campaign_color()
        try:
            scenario = world(self.config.scenario, self.config.seed, self.config.noise, color,
                             self.config.errors)
        except ValueError as exc:
            raise CameraFormatError("scenario", str(exc)) from None
        bits = self.config.bit_depth
        pattern = color_filter_of(color)
        pixel_format = f"Bayer{pattern[:2]}{bits}" if pattern else f"Mono{bits}"
        return DeliveredFormat(width_px=scenario.width, height_px=scenario.height, color=color,
                               pixel_format=pixel_format,
                               source=f"scenario {self.config.scenario!r}")

    def _campaign_color(self) -> str:
        return getattr(getattr(self.context.campaign, "camera", None), "color", "mono")

    def open(self) -> None:
        # a colour camera (campaign camera.color) renders the raw Bayer mosaic
        color = self._campaign_color()
        self.color_filter = color_filter_of(color)
        self._scenario, self._stage = open_world(self.config, color)
        self._boot_us = int(self.context.clock_us())     # the camera's own clock starts here

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        """Render the next capture's ``frames`` frames (captures cycle when the scenario ends).

        Frames carry host time and a camera clock counting µs since ``open()``.
        """
        scenario, shared = self._scenario, self._stage
        capture = shared.bursts % scenario.n_captures
        shared.capture = capture
        shared.bursts += 1
        out, period_s = [], 1.0 / fps if fps > 0 else 0.0
        start = time.monotonic()
        for k in range(frames):
            image = scenario.render(capture, k, self.config.bit_depth)
            if self.config.pace:
                time.sleep(max(0.0, start + k * period_s - time.monotonic()))
            now_us = int(self.context.clock_us())
            out.append(Frame(image=image, time_us=now_us, camera_time_us=now_us - self._boot_us))
        return out
