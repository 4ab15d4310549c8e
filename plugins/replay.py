"""The `replay` camera: frames of an archive folder played back as if they were live.

Archives name it in their campaign.yaml; `hivbdm import` reads archives directly, and
`hivbdm acquire` with this plugin replays an archive's bursts through the acquisition engine.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import ClassVar

import cv2

from plugins.base import (
    CameraFormatError,
    CameraPlugin,
    DeliveredFormat,
    Frame,
    PluginConfig,
    SensorFault,
)

FORMAT_PROBE_FRAMES = 5     # frames tried for the archive's size before giving up


class ReplayConfig(PluginConfig):
    archive: str | None = None      # archive folder (default: the folder of the campaign file)


class ReplayCamera(CameraPlugin):
    name: ClassVar[str] = "replay"
    description: ClassVar[str] = "plays back the frames of an archive folder (frames.csv + frames/)"
    Config: ClassVar[type[PluginConfig]] = ReplayConfig

    def delivered_format(self) -> DeliveredFormat:
        """Size and bit depth of the archive's first readable frame; the colour cannot be told
        (a Bayer mosaic is stored as one grey value a pixel)."""
        if not self.config.archive:
            return DeliveredFormat()
        root = Path(self.config.archive)
        try:
            with open(root / "frames.csv", newline="") as fh:
                files = [row.get("file") or "" for _, row in zip(range(FORMAT_PROBE_FRAMES),
                                                                 csv.DictReader(fh))]
        except OSError as exc:
            raise CameraFormatError("archive", f"{root}: no frames.csv "
                                               f"({exc.strerror or exc})") from None
        for file in files:
            image = cv2.imread(str(root / file), cv2.IMREAD_UNCHANGED)
            if image is not None:
                bits = 8 * image.dtype.itemsize
                return DeliveredFormat(width_px=image.shape[1], height_px=image.shape[0],
                                       pixel_format=f"{bits}-bit", source=f"{root / file}")
        return DeliveredFormat(unchecked=f"none of the first {len(files)} frames of {root} "
                                         "could be read")

    def open(self) -> None:
        if not self.config.archive:
            raise SensorFault("config", "replay camera needs camera.archive (an archive folder)")
        root = Path(self.config.archive)
        with open(root / "frames.csv", newline="") as fh:
            self._files = [root / row["file"] for row in csv.DictReader(fh)]
        self._next = 0

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        out = []
        for _ in range(frames):
            if self._next >= len(self._files):
                break
            path = self._files[self._next]
            self._next += 1
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            status = 0 if image is not None else 4
            if image is None:
                self.context.report("unreadable", f"{path}: cannot read image")
            out.append(Frame(image=image, time_us=self.context.clock_us(), status=status))
        return out
