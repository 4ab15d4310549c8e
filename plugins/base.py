"""The sensor plugin contract: a small base class with class-level metadata.

A plugin is one module under ``plugins/`` (or any installed package) exposing a subclass
of :class:`CameraPlugin` or :class:`SeriesPlugin`, registered under the entry-point group
``hivbdm.sensors``. Its ``Config`` is a pydantic model (``extra="forbid"``) of the keys of
its campaign section that the core does not own. See docs/plugins.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

from pipeline.core import UserError, host_time_us


class PluginConfig(BaseModel):
    """Base for a plugin's own config keys; unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class SensorFault(Exception):
    """A recoverable sensor problem: the engine logs it, counts it and retries."""

    def __init__(self, kind: str, message: str):
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


class CameraFormatError(UserError, ValueError):
    """The camera cannot deliver what its plugin keys ask (a pixel format it does not offer, a
    region off its sensor); ``field`` is the plugin key of the camera section to fix."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class DeliveredFormat:
    """What a camera will deliver as configured: frame size and colour, None where it cannot tell.

    ``color`` is a ``camera.color`` value (a key of ``pipeline.core.COLOR_FILTERS``: ``mono``,
    ``bayer_rg``...); ``pixel_format`` names the format as the device does (``Mono8``,
    ``BayerRG8``); ``source`` says where the answer came from (a scenario, an archive file, a
    device address) for messages; ``unchecked`` says why the device could not be asked.
    """

    width_px: int | None = None
    height_px: int | None = None
    color: str | None = None
    pixel_format: str | None = None
    source: str = ""
    unchecked: str | None = None


@dataclass
class SensorContext:
    """What the engine gives a plugin: its section name, the campaign, a clock and a fault sink."""

    section: str
    campaign: object = None                      # pipeline.config.Campaign (or None in tests)
    clock_us: Callable[[], int] = host_time_us
    fault: Callable[[str, str], None] = lambda kind, message: None
    counters: dict[str, int] = field(default_factory=dict)

    def report(self, kind: str, message: str) -> None:
        """Count a fault of this sensor and pass it to the engine's log."""
        self.counters[kind] = self.counters.get(kind, 0) + 1
        self.fault(kind, message)


@dataclass
class Samples:
    """A batch of time-series samples: ``time_us`` (n,) int64 and one (n,) array per variable."""

    time_us: np.ndarray
    values: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.time_us)


@dataclass
class Frame:
    """One camera frame: pixels, host time, camera timestamp, status (pipeline.core._quality.FrameStatus)."""

    image: np.ndarray | None
    time_us: int
    camera_time_us: int = -1
    status: int = 0


class SensorPlugin:
    """Common metadata of every sensor plugin."""

    name: ClassVar[str] = ""
    kind: ClassVar[str] = ""            # "camera" or "series"
    description: ClassVar[str] = ""
    Config: ClassVar[type[PluginConfig]] = PluginConfig

    def __init__(self, config: PluginConfig, context: SensorContext):
        self.config = config
        self.context = context

    def open(self) -> None:
        """Connect to the device (may raise SensorFault)."""

    def close(self) -> None:
        """Release the device; must be safe to call twice."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SeriesPlugin(SensorPlugin):
    """A sensor sampled as a time series (tilt, LVDT, a thermometer...)."""

    kind: ClassVar[str] = "series"
    # variable name -> (units, long_name); these become raw/<section>/<variable>
    variables: ClassVar[dict[str, tuple[str, str]]] = {}

    def read(self, timeout_s: float = 1.0) -> Samples:
        """Return the samples that arrived (possibly none) within about ``timeout_s``."""
        raise NotImplementedError


class CameraPlugin(SensorPlugin):
    """A camera delivering bursts of frames."""

    kind: ClassVar[str] = "camera"
    color_filter: str | None = None
    """After open: the frames' 2×2 Bayer pattern ("RGGB", "GRBG", "GBRG", "BGGR"); None if mono."""

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        """Acquire ``frames`` frames at ``fps``; failed frames come back with a status and no image."""
        raise NotImplementedError

    def delivered_format(self) -> DeliveredFormat:
        """The size and colour of the frames this camera will deliver as configured, before
        ``open()`` and without acquiring (``hivbdm validate`` and the start of ``acquire`` compare
        them with the camera section). Optional: the default tells nothing. May ask the device;
        an unreachable one is a ``DeliveredFormat(unchecked=why)``, not an error; a device that
        cannot do what the plugin keys ask raises CameraFormatError."""
        return DeliveredFormat()
