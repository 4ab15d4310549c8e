"""The `synthetic` camera: renders a simulator scenario's captures in turn, in process.

The scenario (and which of its captures is in front of the camera) is shared with the
`synthetic-tilt` and `synthetic-lvdt` plugins of the same (scenario, seed, noise), so that one
acquisition sees a coherent world: the tilt sensor reports the pose of the capture being shot.
"""

from __future__ import annotations

import functools
import time
from typing import ClassVar, Literal

from plugins.base import CameraPlugin, Frame, PluginConfig, SensorFault


class SyntheticConfig(PluginConfig):
    """Which simulated world to show."""

    scenario: str = "table4-y"
    seed: int = 0
    noise: str = "default"


class SyntheticCameraConfig(SyntheticConfig):
    pace: bool = True               # wait 1/fps between frames like a real camera
    bit_depth: Literal[8, 16] = 8   # Mono8 or Mono16


class Stage:
    """One simulated world: its Scenario and the capture now in front of the camera."""

    def __init__(self, scenario: str, seed: int, noise: str):
        from pipeline.scenarios import make_scenario

        self.scenario = make_scenario(scenario, seed=seed, noise=noise)
        self.capture = 0
        self.bursts = 0


@functools.lru_cache(maxsize=4)
def stage(scenario: str, seed: int, noise: str) -> Stage:
    """The shared world of (scenario, seed, noise); ``stage.cache_clear()`` resets it."""
    return Stage(scenario, seed, noise)


def open_stage(config: SyntheticConfig) -> Stage:
    """The config's stage, or a SensorFault naming the bad key."""
    try:
        return stage(config.scenario, config.seed, config.noise)
    except ValueError as exc:
        raise SensorFault("config", str(exc)) from None


class SyntheticCamera(CameraPlugin):
    name: ClassVar[str] = "synthetic"
    description: ClassVar[str] = "renders the captures of a simulator scenario in turn"
    Config: ClassVar[type[PluginConfig]] = SyntheticCameraConfig

    def open(self) -> None:
        self._stage = open_stage(self.config)
        self._boot_us = int(self.context.clock_us())     # the camera's own clock starts here

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        """Render the next capture's ``frames`` frames (captures cycle when the scenario ends).

        Frames carry host time and a camera clock counting µs since ``open()``.
        """
        stage_ = self._stage
        scenario = stage_.scenario
        capture = stage_.bursts % scenario.n_captures
        stage_.capture = capture
        stage_.bursts += 1
        out, period_s = [], 1.0 / fps if fps > 0 else 0.0
        start = time.monotonic()
        for k in range(frames):
            image = scenario.render(capture, k, self.config.bit_depth)
            if self.config.pace:
                time.sleep(max(0.0, start + k * period_s - time.monotonic()))
            now_us = int(self.context.clock_us())
            out.append(Frame(image=image, time_us=now_us, camera_time_us=now_us - self._boot_us))
        return out
