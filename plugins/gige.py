"""GigE Vision camera on Aravis 0.8 (PyGObject): bursts of frames with camera and host timestamps.

Opens a camera by Aravis device id or IP address, sets pixel format, ROI, exposure, gain, frame
rate and GVSP packet size, and streams into a ring of pre-allocated buffers. Mono and Bayer
formats come back as they were sent: (H, W) uint8 for the 8-bit ones, uint16 for the others; a
colour camera's frames are its raw mosaic, whose 2×2 pattern is ``color_filter``. A frame that
arrives incomplete (missing packets, size mismatch) or not at all (timeout) comes back flagged
``UNREADABLE`` with no image, and is counted; when the camera stops answering, the plugin
reconnects with backoff and counts that too. :meth:`GigECamera.grab_burst` starts and stops
acquisition per burst; :meth:`GigECamera.stream` keeps the camera streaming until the caller
closes it (the engine's continuous mode cuts it into captures, with no stop/start between
them). ``gi`` is imported in :meth:`GigECamera.open`, so importing this module never needs
Aravis.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from pipeline.core import COLOR_FILTERS, FrameStatus, PixelBox, UserError, color_filter_of
from plugins.base import (
    CameraFormatError,
    CameraPlugin,
    DeliveredFormat,
    Frame,
    PluginConfig,
    SensorFault,
)

INSTALL_HINT = (
    "the gige plugin needs Aravis 0.8 and PyGObject: `apt install gir1.2-aravis-0.8` "
    "(Debian/Ubuntu), then `pip install \"pygobject<3.51\"` (it builds against "
    "libgirepository1.0-dev, libcairo2-dev and pkg-config: `apt install libgirepository1.0-dev "
    "libcairo2-dev pkg-config`)"
)
PFNC = {                            # GenICam PFNC codes (Aravis' ARV_PIXEL_FORMAT_*)
    "Mono8": 0x01080001, "Mono12": 0x01100005, "Mono16": 0x01100007,
    "BayerGR8": 0x01080008, "BayerRG8": 0x01080009, "BayerGB8": 0x0108000A, "BayerBG8": 0x0108000B,
    "BayerGR12": 0x01100010, "BayerRG12": 0x01100011, "BayerGB12": 0x01100012,
    "BayerBG12": 0x01100013,
}
PixelFormat = Literal["Mono8", "Mono12", "Mono16", "BayerRG8", "BayerGR8", "BayerGB8", "BayerBG8",
                      "BayerRG12", "BayerGR12", "BayerGB12", "BayerBG12"]
DTYPES = {name: np.dtype(np.uint8 if name.endswith("8") else "<u2") for name in PFNC}
GVCP_CCP = 0x0A00                   # bootstrap Control Channel Privilege register
CCP_HELD = 0x3                      # exclusive or control access: some controller holds it
BLOCK_ID_MAX = 0xFFFF               # GVSP 1.x block ids are 16 bits and skip 0 when they wrap
RECONNECT_BACKOFF_S = (0.2, 0.5, 1.0, 2.0)
STOP_SETTLE_PERIODS = 1.5   # after a stop, wait this many frame periods for frames in flight
FAULT_FLUSH_S = 5.0     # per-frame faults reach the engine at a burst's end or this often


class AravisMissing(UserError, ImportError):
    """Aravis or PyGObject is not installed; the message says what to install."""


class GigEConfigError(UserError, ValueError):
    """The camera cannot be set as configured (unknown pixel format, ROI off the sensor...)."""


class GigEConfig(PluginConfig):
    """Keys of the campaign's ``camera`` section for the ``gige`` plugin."""

    device: str | None = None             # Aravis device id or IP address; None: the first found
    pixel_format: PixelFormat = "Mono8"
    packet_size: int | None = Field(None, ge=576, le=65000)   # bytes; None: negotiate
    exposure_us: float | None = Field(None, gt=0)
    gain_db: float | None = Field(None, ge=0)
    roi: PixelBox | None = None                    # [x0, y0, x1, y1] sensor pixels
    buffers: int = Field(16, ge=2, le=1024)        # stream buffers of one frame each
    frame_timeout_ms: int = Field(2000, gt=0)      # longest wait for a frame beyond its period
    packet_timeout_ms: int | None = Field(None, gt=0)     # Aravis default 20 ms
    frame_retention_ms: int | None = Field(None, gt=0)    # Aravis default 100 ms
    packet_resend: bool = True
    reconnect_timeout_s: float = Field(30.0, ge=0)
    connect_attempts: int = Field(3, ge=1)         # at open: a GVCP reply lost under load



def format_color_filter(pixel_format: str) -> str | None:
    """The 2×2 pattern a Bayer pixel format sends from its top-left pixel (BayerRG12 → RGGB)."""
    if not pixel_format.startswith("Bayer"):
        return None
    return COLOR_FILTERS["bayer_" + pixel_format[5:7].lower()]


def color_of_format(pixel_format: str) -> str:
    """The ``camera.color`` value of what a pixel format sends (BayerRG8 → bayer_rg, Mono12 → mono)."""
    sent = format_color_filter(pixel_format)
    return next(k for k, v in COLOR_FILTERS.items() if v == sent)


def check_color(pixel_format: str, color: str) -> None:
    """GigEConfigError when ``pixel_format`` does not send what the campaign's camera.color says."""
    sent, expected = format_color_filter(pixel_format), color_filter_of(color)
    if sent == expected:
        return
    order = expected[:2] if expected else None              # RGGB → RG, as in BayerRG8
    fix = f"Bayer{order}8 or Bayer{order}12" if order else "Mono8, Mono12 or Mono16"
    key = color_of_format(pixel_format)
    raise GigEConfigError(f"pixel_format {pixel_format!r} sends {sent or 'mono'} pixels but "
                          f"camera.color is {color!r}: set camera.color: {key}, or pixel_format "
                          f"to {fix}")


def shifted_pattern(pattern: str, x: int, y: int) -> str:
    """The 2×2 pattern seen from pixel (x, y) of a mosaic whose (0, 0) starts ``pattern``."""
    rows = [pattern[:2], pattern[2:]][::-1 if y % 2 else 1]
    return "".join(row[::-1 if x % 2 else 1] for row in rows)


def check_bayer_offset(region: tuple[int, int, int, int], pixel_format: str) -> None:
    """GigEConfigError when a Bayer region starts on an odd pixel (its pattern would shift)."""
    pattern = format_color_filter(pixel_format)
    x, y = region[:2]
    if pattern is not None and (x % 2 or y % 2):
        raise GigEConfigError(f"roi starts at x={x} y={y}: with {pixel_format} it must start on "
                              f"even x and y (from there the {pattern} mosaic reads as "
                              f"{shifted_pattern(pattern, x, y)})")


def import_aravis():
    """The Aravis 0.8 module through PyGObject, or AravisMissing naming what to install."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise AravisMissing(f"{INSTALL_HINT} ({type(exc).__name__}: {exc})") from exc
    return Aravis


def resolve_device(Aravis, device: str | None) -> str | None:
    """An Aravis device id, serial or MAC found by discovery → its IP address (IPs pass through).

    Opening by address lets the stream go out on the interface that routes to the camera;
    discovery may attribute a camera to another interface that also heard its reply.
    """
    if device is None or all(part.isdigit() for part in device.split(".")):
        return device
    Aravis.update_device_list()
    seen = []
    for i in range(Aravis.get_n_devices()):
        names = (Aravis.get_device_id(i), Aravis.get_device_physical_id(i),
                 Aravis.get_device_serial_nbr(i))
        if device in names:
            is_gige = Aravis.get_device_protocol(i) == "GigEVision"
            return Aravis.get_device_address(i) if is_gige else device
        seen.append(names[0])
    raise SensorFault("connect", f"no camera {device!r} found by discovery "
                                 f"(found: {', '.join(seen) or 'none'})")


def frames_skipped(previous_id: int | None, frame_id: int) -> int:
    """Frames the camera sent between two received block ids (16-bit ids wrap past 0)."""
    if previous_id is None or frame_id == previous_id:
        return 0
    if frame_id > previous_id:
        return frame_id - previous_id - 1
    if previous_id <= BLOCK_ID_MAX and frame_id < previous_id:
        return (BLOCK_ID_MAX - previous_id) + (frame_id - 1)
    return 0


def fresh_stamp_ns(stamp_ns: int, last_stamp_ns: int) -> int:
    """A buffer's camera timestamp, or 0 when it is not this frame's.

    A frame whose leader packet was lost keeps the stamp of the buffer's previous frame (one
    ring of buffers earlier), so a stamp not after the last one seen is stale.
    """
    return stamp_ns if stamp_ns > last_stamp_ns else 0


def region_from(roi: tuple[int, int, int, int] | None, campaign_size: tuple[int, int] | None,
                sensor_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """The (x, y, width, height) to set: the roi, else the campaign's size, else the sensor."""
    sensor_w, sensor_h = sensor_size
    if roi is not None:
        x0, y0, x1, y1 = roi
        region = (x0, y0, x1 - x0, y1 - y0)
    elif campaign_size is not None:
        region = (0, 0, *campaign_size)
    else:
        region = (0, 0, sensor_w, sensor_h)
    x, y, w, h = region
    if x + w > sensor_w or y + h > sensor_h:
        raise GigEConfigError(f"region x={x} y={y} {w}x{h} runs off the {sensor_w}x{sensor_h} "
                              "sensor (check camera width/height or roi)")
    return region


def probe_camera(device: str | None) -> tuple[tuple[int, int], list[str]]:
    """(sensor width, height) and the pixel formats a camera offers, read without configuring
    it (AravisMissing, or SensorFault when nothing answers at ``device``).

    Control is left only if this probe took it: a camera held by a running acquisition stays
    held (reading registers needs no control).
    """
    Aravis = import_aravis()
    from gi.repository import GLib

    try:
        camera = Aravis.Camera.new(resolve_device(Aravis, device))
    except GLib.Error as exc:
        raise SensorFault("connect", exc.message) from None
    if camera is None:
        raise SensorFault("connect", "no camera found")
    try:
        sensor = camera.get_sensor_size()
        offered = list(camera.dup_available_pixel_formats_as_strings())
    except GLib.Error as exc:
        raise SensorFault("connect", f"reading the camera: {exc.message}") from None
    finally:
        if camera.is_gv_device() and camera.get_device().is_controller():
            release_control(camera)
    return (sensor.width, sensor.height), offered


def release_control(camera) -> None:
    """Leave a camera's control channel after a failed setup.

    The traceback keeps the Aravis camera (and so its control privilege) alive, which would lock
    out the next open until it is collected.
    """
    from gi.repository import GLib

    if not camera.is_gv_device():
        return
    try:
        camera.get_device().leave_control()
    except GLib.Error:      # the camera is unreachable: it drops the privilege on its own
        return


def _not_offered(pixel_format: str, offered: list[str], where: str) -> str:
    """One line: the format asked, what the camera offers, and the settings of a colour camera."""
    message = f"{pixel_format!r} is not offered by the {where} (it offers {', '.join(offered)})"
    bayer = [f for f in offered if f.startswith("Bayer")]
    if bayer and len(bayer) == len(offered):
        message += (f": a colour camera; set pixel_format: {bayer[0]} and camera.color: "
                    f"{color_of_format(bayer[0])}")
    return message


class GigECamera(CameraPlugin):
    """A GigE Vision camera (e.g. Teledyne DALSA Genie Nano) through Aravis."""

    name: ClassVar[str] = "gige"
    description: ClassVar[str] = "GigE Vision camera through Aravis 0.8 (device id or IP)"
    Config: ClassVar[type[PluginConfig]] = GigEConfig

    def __init__(self, config: GigEConfig, context):
        super().__init__(config, context)
        self._aravis = None
        self._camera = None
        self._stream = None
        self._last_block_id: int | None = None
        self._last_stamp_ns = 0
        self._streaming = False
        self._started_ns = 0
        self._fps = 1.0
        self._faults: list[tuple[str, str]] = []
        self._flushed_at = 0.0
        self.reconnects = 0
        self.region: tuple[int, int, int, int] | None = None

    def delivered_format(self) -> DeliveredFormat:
        """The pixel format and region :meth:`open` will set, checked against the device.

        The colour follows from ``pixel_format``, the size from ``roi`` (else the section's width
        and height, which open sets at offset 0). The device is read, never configured: a format
        it does not offer or a region off its sensor is a CameraFormatError; an unreachable
        device (or no Aravis) leaves the configured answer with ``unchecked`` saying why.
        """
        cfg = self.config
        section = getattr(self.context.campaign, "camera", None)
        size = (section.width, section.height) if getattr(section, "width", None) else None
        where = f"camera at {cfg.device}" if cfg.device else "first camera found"
        source = f"pixel_format {cfg.pixel_format!r}"
        if cfg.roi is not None:
            x0, y0, x1, y1 = cfg.roi
            size, source = (x1 - x0, y1 - y0), f"{source}, roi {list(cfg.roi)}"
        known = DeliveredFormat(width_px=size[0] if size else None,
                                height_px=size[1] if size else None,
                                color=color_of_format(cfg.pixel_format),
                                pixel_format=cfg.pixel_format, source=source)
        try:
            sensor, offered = probe_camera(cfg.device)
        except (AravisMissing, SensorFault) as exc:
            reason = exc.message if isinstance(exc, SensorFault) else str(exc)
            return dataclasses.replace(known, unchecked=f"the {where} did not answer ({reason})")
        if cfg.pixel_format not in offered:
            raise CameraFormatError("pixel_format", _not_offered(cfg.pixel_format, offered, where))
        if cfg.roi is None and size is not None and (size[0] > sensor[0] or size[1] > sensor[1]):
            field = "width" if size[0] > sensor[0] else "height"
            raise CameraFormatError(field, f"{size[0]}x{size[1]} is larger than the "
                                           f"{sensor[0]}x{sensor[1]} sensor of the {where}: set "
                                           "camera.width and camera.height within it")
        try:
            region = region_from(cfg.roi, size, sensor)
            check_bayer_offset(region, cfg.pixel_format)
        except GigEConfigError as exc:
            raise CameraFormatError("roi" if cfg.roi else "width", f"{exc} ({where})") from None
        return dataclasses.replace(known, width_px=region[2], height_px=region[3],
                                   source=f"{source}, {where}")

    def open(self) -> None:
        """Connect and configure the camera (AravisMissing, GigEConfigError or SensorFault).

        A pixel format at odds with the campaign's ``camera.color`` fails first, without Aravis.
        """
        section = getattr(self.context.campaign, "camera", None)
        if section is not None:
            check_color(self.config.pixel_format, getattr(section, "color", "mono"))
        self._aravis = import_aravis()
        for attempt in range(self.config.connect_attempts):
            try:
                self._connect()
                return
            except SensorFault:
                if attempt + 1 == self.config.connect_attempts:
                    raise
                time.sleep(RECONNECT_BACKOFF_S[min(attempt, len(RECONNECT_BACKOFF_S) - 1)])

    def close(self) -> None:
        """Stop acquisition and release camera and stream; safe to call twice."""
        self._stop_acquisition()
        self._stream = None
        self._camera = None

    def grab_burst(self, frames: int, fps: float) -> list[Frame]:
        """``frames`` frames at ``fps``; failed ones come back UNREADABLE with no image."""
        return list(self.stream(fps, frames))

    def stream(self, fps: float, frames: int | None = None) -> Iterator[Frame]:
        """Frames at ``fps`` until ``frames`` were yielded (None: until the caller closes it).

        One AcquisitionStart for the whole stream; a camera gone mid-stream is reconnected and
        restarted in place (SensorFault when that fails); closing the generator stops it.
        """
        if self._aravis is None:
            self.open()
        elif self._camera is None:
            self._reconnect("the last reconnection failed")
        self._start_acquisition(fps)
        timeout_us = int(1e6 / fps + self.config.frame_timeout_ms * 1e3)
        yielded = 0
        self._flushed_at = time.monotonic()
        try:
            while frames is None or yielded < frames:
                frame = self._next_frame(timeout_us)
                yielded += 1
                yield frame
                if frame.status == FrameStatus.UNREADABLE and frame.camera_time_us < 0:
                    self._check_link(fps)
                if time.monotonic() - self._flushed_at > FAULT_FLUSH_S:
                    self._flush_faults()
        finally:
            self._stop_acquisition()
            self._flush_faults()

    def _fault(self, kind: str, message: str) -> None:
        """Hold a per-frame fault: a slow fault sink must not stall the frame loop."""
        self._faults.append((kind, message))

    def _flush_faults(self) -> None:
        """Pass the held faults to the engine (counted in ``context.counters``)."""
        faults, self._faults = self._faults, []
        for kind, message in faults:
            self.context.report(kind, message)
        self._flushed_at = time.monotonic()

    def _next_frame(self, timeout_us: int) -> Frame:
        """Pop one buffer as a Frame; a timeout or an incomplete buffer gives an UNREADABLE one."""
        Aravis = self._aravis
        buffer = self._stream.timeout_pop_buffer(timeout_us)
        while buffer is not None and buffer.get_system_timestamp() < self._started_ns:
            self._stream.push_buffer(buffer)        # in flight when the last burst stopped
            buffer = self._stream.timeout_pop_buffer(timeout_us)
        now_us = self.context.clock_us()
        if buffer is None:
            self._fault("timeout", f"no frame within {timeout_us / 1e3:.0f} ms")
            return Frame(image=None, time_us=now_us, status=int(FrameStatus.UNREADABLE))
        try:
            arrival_delay_us = max(0, (time.time_ns() - buffer.get_system_timestamp()) // 1000)
            time_us = now_us - arrival_delay_us
            stamp_ns = fresh_stamp_ns(buffer.get_timestamp(), self._last_stamp_ns)
            self._last_stamp_ns = max(stamp_ns, self._last_stamp_ns)
            camera_time_us = stamp_ns // 1000 if stamp_ns > 0 else -1
            block_id = buffer.get_frame_id()
            skipped = frames_skipped(self._last_block_id, block_id)
            if skipped:
                self._fault("skipped", f"{skipped} frames never arrived before "
                                               f"block {block_id} (buffers or network)")
            self._last_block_id = block_id
            status = buffer.get_status()
            if status != Aravis.BufferStatus.SUCCESS:
                self._fault("incomplete", f"block {block_id}: {status.value_nick}")
                return Frame(None, time_us, camera_time_us, int(FrameStatus.UNREADABLE))
            image = self._image(buffer)
            if image is None:
                self._fault("incomplete", f"block {block_id}: unexpected size or format")
                return Frame(None, time_us, camera_time_us, int(FrameStatus.UNREADABLE))
            return Frame(image, time_us, camera_time_us, int(FrameStatus.OK))
        finally:
            self._stream.push_buffer(buffer)

    def _image(self, buffer) -> np.ndarray | None:
        """A copy of the buffer's pixels as (height, width), or None if it does not fit."""
        dtype = DTYPES[self.config.pixel_format]
        if buffer.get_image_pixel_format() != PFNC[self.config.pixel_format]:
            return None
        width, height = buffer.get_image_width(), buffer.get_image_height()
        data = buffer.get_data()                  # bytes: already a copy out of the ring
        if len(data) < width * height * dtype.itemsize:
            return None
        image = np.frombuffer(data, dtype=dtype, count=width * height).reshape(height, width)
        return image

    def _connect(self) -> None:
        """Open the device and set it up; GLib errors become SensorFault('connect')."""
        from gi.repository import GLib

        Aravis = self._aravis
        try:
            camera = Aravis.Camera.new(resolve_device(Aravis, self.config.device))
        except GLib.Error as exc:
            raise SensorFault("connect", f"{self.config.device or 'first camera'}: "
                                         f"{exc.message}") from exc
        if camera is None:
            where = self.config.device or "any address"
            raise SensorFault("connect", f"no camera found at {where}")
        try:
            self._configure(camera)
            self._stream = self._make_stream(camera)
        except GLib.Error as exc:
            release_control(camera)
            message = f"configuring {self.config.device}: {exc.message}"
            raise SensorFault("connect", message) from exc
        except GigEConfigError:
            release_control(camera)
            raise
        self._camera = camera
        self._last_block_id = None
        self._last_stamp_ns = 0

    def _configure(self, camera) -> None:
        """Free-run, pixel format, region, exposure, gain, packet size; read back where it matters.

        A region or pixel format the camera will not take is a GigEConfigError, and so is a Bayer
        region starting on an odd pixel; exposure or gain quantized by the camera is reported as a
        ``config`` fault and acquisition goes on.
        """
        from gi.repository import GLib

        cfg = self.config
        available = camera.dup_available_pixel_formats_as_strings()
        if cfg.pixel_format not in available:
            raise GigEConfigError(f"pixel_format {cfg.pixel_format!r} not offered by the camera "
                                  f"(it offers {', '.join(available)})")
        camera.set_acquisition_mode(self._aravis.AcquisitionMode.CONTINUOUS)
        try:                             # free-run: a trigger left on by another tool stalls us
            camera.clear_triggers()
        except GLib.Error as exc:
            self.context.report("config", f"cannot switch triggers off: {exc.message}")
        camera.set_pixel_format_from_string(cfg.pixel_format)
        got_format = camera.get_pixel_format_as_string()
        if got_format != cfg.pixel_format:
            raise GigEConfigError(f"camera set pixel format {got_format} instead of "
                                  f"{cfg.pixel_format}")
        self.color_filter = format_color_filter(cfg.pixel_format)
        sensor = camera.get_sensor_size()
        section = getattr(self.context.campaign, "camera", None)
        size = (section.width, section.height) if getattr(section, "width", None) else None
        region = region_from(cfg.roi, size, (sensor.width, sensor.height))
        check_bayer_offset(region, cfg.pixel_format)
        camera.set_region(*region)
        got = camera.get_region()
        if (got.x, got.y, got.width, got.height) != region:
            raise GigEConfigError(f"camera set region {got.x},{got.y} {got.width}x{got.height} "
                                  f"instead of {region}: check its offset/size increments")
        self.region = region
        if cfg.exposure_us is not None:
            if camera.is_exposure_auto_available():
                camera.set_exposure_time_auto(self._aravis.Auto.OFF)
            camera.set_exposure_time(cfg.exposure_us)
            got_us = camera.get_exposure_time()
            if abs(got_us - cfg.exposure_us) > 0.01 * cfg.exposure_us:
                self.context.report("config", f"exposure {cfg.exposure_us:g} µs set as {got_us:g}")
        if cfg.gain_db is not None:
            if camera.is_gain_auto_available():
                camera.set_gain_auto(self._aravis.Auto.OFF)
            camera.set_gain(cfg.gain_db)
            got_db = camera.get_gain()
            if abs(got_db - cfg.gain_db) > 0.1:
                self.context.report("config", f"gain {cfg.gain_db:g} dB set as {got_db:g}")
        if camera.is_gv_device():
            if cfg.packet_size is not None:
                camera.gv_set_packet_size(cfg.packet_size)
            else:
                camera.gv_auto_packet_size()

    def _make_stream(self, camera):
        """A GVSP stream with ``buffers`` frame buffers and the configured resend policy."""
        Aravis = self._aravis
        stream = camera.create_stream(None, None)
        if isinstance(stream, Aravis.GvStream):
            stream.set_property("packet-resend", Aravis.GvStreamPacketResend.ALWAYS
                                if self.config.packet_resend else Aravis.GvStreamPacketResend.NEVER)
            stream.set_property("socket-buffer", Aravis.GvStreamSocketBuffer.AUTO)
            if self.config.packet_timeout_ms is not None:
                stream.set_property("packet-timeout", self.config.packet_timeout_ms * 1000)
            if self.config.frame_retention_ms is not None:
                stream.set_property("frame-retention", self.config.frame_retention_ms * 1000)
        payload = camera.get_payload()
        for _ in range(self.config.buffers):
            stream.push_buffer(Aravis.Buffer.new_allocate(payload))
        return stream

    def _start_acquisition(self, fps: float) -> None:
        """Set the frame rate, drop frames left from the last burst, start; reconnect if gone."""
        from gi.repository import GLib

        try:
            self._start_stream(fps)
        except GLib.Error as exc:
            self.context.report("disconnect", f"{self.config.device}: cannot start: {exc.message}")
            self._reconnect("the camera did not answer at the start of a burst")
            self._start_stream(fps)

    def _start_stream(self, fps: float) -> None:
        camera = self._camera
        if camera.is_frame_rate_available():
            camera.set_frame_rate(fps)
            actual = camera.get_frame_rate()
            if abs(actual - fps) > 0.01 * fps:
                self.context.report("frame_rate", f"asked {fps:g} fps, the camera runs at "
                                                  f"{actual:.3g} fps")
        while (stale := self._stream.try_pop_buffer()) is not None:
            self._stream.push_buffer(stale)
        self._last_block_id = None
        self._last_stamp_ns = 0
        self._started_ns = time.time_ns()
        self._fps = fps
        camera.start_acquisition()
        self._streaming = True

    def _stop_acquisition(self) -> None:
        """Stop, then let a frame still in flight land (and recycle it) before the next burst."""
        if self._camera is None or not self._streaming:
            return
        self._streaming = False
        from gi.repository import GLib

        try:
            self._camera.stop_acquisition()
        except GLib.Error as exc:  # a camera gone from the network cannot be stopped
            self.context.report("stop", f"stop_acquisition failed: {exc}")
            return
        settle_us = int(min(max(STOP_SETTLE_PERIODS / self._fps, 0.02), 0.2) * 1e6)
        for _ in range(self.config.buffers + 2):       # bounded: a camera that keeps sending
            late = self._stream.timeout_pop_buffer(settle_us)
            if late is None:
                break
            self._stream.push_buffer(late)

    def link_alive(self) -> bool:
        """Whether the camera answers GVCP and still has a controller (a rebooted one has none)."""
        from gi.repository import GLib

        try:
            privilege = self._camera.get_device().read_register(GVCP_CCP)
        except GLib.Error:
            return False
        return bool(privilege & CCP_HELD)

    def _check_link(self, fps: float) -> None:
        """After a timeout: if the camera is gone, reconnect and resume streaming."""
        self._flush_faults()
        if self.link_alive():
            return
        self.context.report("disconnect", f"{self.config.device}: camera stopped answering")
        self._streaming = False
        self._reconnect("camera stopped answering")
        self._start_stream(fps)

    def _reconnect(self, why: str) -> None:
        """Reopen the camera with backoff for up to ``reconnect_timeout_s``; else SensorFault."""
        self._stream = None
        self._camera = None
        deadline = time.monotonic() + self.config.reconnect_timeout_s
        attempt = 0
        while True:
            try:
                self._connect()
            except SensorFault as exc:
                if time.monotonic() >= deadline:
                    message = (f"{why}; reconnecting failed for "
                               f"{self.config.reconnect_timeout_s:.0f} s: {exc.message}")
                    raise SensorFault("disconnected", message) from exc
                time.sleep(RECONNECT_BACKOFF_S[min(attempt, len(RECONNECT_BACKOFF_S) - 1)])
                attempt += 1
                continue
            self.reconnects += 1
            self.context.report("reconnect", f"{self.config.device}: reconnected after {why} "
                                             f"({attempt + 1} attempts)")
            return
