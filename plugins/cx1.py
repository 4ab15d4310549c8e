"""CX-1 dual-axis tilt sensor on any pyserial port: line framing by regex, checksums, reconnect.

The CX-1's wire format is not public. The default ``format`` is an ASSUMPTION, an NMEA-style
sentence ``$CX1,<tilt_x_deg>,<tilt_y_deg>,<temperature_c>*<hh>\\r\\n`` where ``hh`` is the XOR
of the bytes between ``$`` and ``*`` in hex. A vendor format is one config change: give
``format`` a regex with named groups ``tilt_x_deg``, ``tilt_y_deg`` and optionally
``temperature_c``, ``time`` and ``checksum`` (see docs/sensors.md).
"""

from __future__ import annotations

import contextlib
import math
import re
import time
from datetime import datetime
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from plugins.base import PluginConfig, Samples, SensorFault, SeriesPlugin

DEFAULT_FORMAT = (
    r"\$CX1,(?P<tilt_x_deg>[-+]?\d+(?:\.\d+)?),(?P<tilt_y_deg>[-+]?\d+(?:\.\d+)?),"
    r"(?P<temperature_c>[-+]?\d+(?:\.\d+)?)\*(?P<checksum>[0-9A-Fa-f]{2})"
)
MRAD_TO_DEG = 180.0 / (1000.0 * math.pi)
MAX_LINE_BYTES = 512          # a longer run without a newline is noise, not a sentence
READ_SLICE_S = 0.05           # longest blocking read; read() may overrun its timeout by this
VARIABLES = ("tilt_x_deg", "tilt_y_deg", "temperature_c")


class LineError(Exception):
    """A line that is not a valid sample; ``kind`` names the fault counted for it."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def nmea_checksum(payload: str) -> int:
    """XOR of the payload's bytes (NMEA 0183 style)."""
    value = 0
    for byte in payload.encode("ascii", errors="replace"):
        value ^= byte
    return value


def parse_time_us(text: str) -> int:
    """A line's own timestamp: seconds since the epoch (float) or ISO 8601, to µs."""
    try:
        return round(float(text) * 1e6)
    except ValueError:
        stamp = datetime.fromisoformat(text)
        return round(stamp.timestamp() * 1e6)


def parse_line(
    line: str,
    pattern: re.Pattern,
    *,
    units: str = "deg",
    check: bool = True,
    range_deg: float = 90.0,
    temperature_range_c: tuple[float, float] = (-60.0, 125.0),
) -> tuple[dict[str, float], int | None]:
    """One line → (values in deg/degC, line time µs or None); raises LineError when invalid."""
    match = pattern.fullmatch(line)
    if match is None:
        raise LineError("garbled", f"no match: {line[:60]!r}")
    groups = match.groupdict()
    if check and groups.get("checksum") is not None:
        start = 1 if line.startswith("$") else 0
        payload = line[start:match.start("checksum")].rstrip("*")
        if nmea_checksum(payload) != int(groups["checksum"], 16):
            raise LineError("checksum", f"bad checksum: {line[:60]!r}")
    scale = MRAD_TO_DEG if units == "mrad" else 1.0
    try:
        values = {
            "tilt_x_deg": float(groups["tilt_x_deg"]) * scale,
            "tilt_y_deg": float(groups["tilt_y_deg"]) * scale,
            "temperature_c": float(groups["temperature_c"])
            if groups.get("temperature_c") is not None else math.nan,
        }
        time_us = parse_time_us(groups["time"]) if groups.get("time") else None
    except (ValueError, OverflowError, OSError) as exc:      # OverflowError: time 1e400
        raise LineError("garbled", f"unparsable field in {line[:60]!r}: {exc}") from exc
    for axis in ("tilt_x_deg", "tilt_y_deg"):
        if not abs(values[axis]) <= range_deg:
            raise LineError("range", f"{axis}={values[axis]:.4f} outside ±{range_deg}°")
    low, high = temperature_range_c
    temperature = values["temperature_c"]
    if not math.isnan(temperature) and not low <= temperature <= high:
        raise LineError("range", f"temperature_c={temperature} outside [{low}, {high}]")
    return values, time_us


class CX1Tilt(SeriesPlugin):
    """CX-1 inclinometer (tilt x/y in degrees, temperature) over a serial port or pyserial URL."""

    name: ClassVar[str] = "cx1"
    description: ClassVar[str] = "CX-1 dual-axis tilt sensor over pyserial (device path or URL)"
    variables: ClassVar[dict[str, tuple[str, str]]] = {
        "tilt_x_deg": ("deg", "tilt of the sensor x axis above the horizontal"),
        "tilt_y_deg": ("deg", "tilt of the sensor y axis above the horizontal"),
        "temperature_c": ("degC", "temperature of the tilt sensor"),
    }

    class Config(PluginConfig):
        """Keys of the ``tilt`` section for the CX-1 (see CONTRACT and docs/sensors.md)."""

        port: str | None = None                    # needed only to acquire (archives omit it)
        baudrate: int = 115200
        rate_hz: float = Field(100.0, gt=0)
        format: str = DEFAULT_FORMAT
        request: bytes | None = None
        units: Literal["deg", "mrad"] = "deg"
        checksum: bool = True                      # verify a `checksum` group when present
        range_deg: float = Field(30.0, gt=0)       # |tilt| above this is a fault, not a sample
        temperature_range_c: tuple[float, float] = (-40.0, 85.0)
        reconnect_max_s: float = 5.0

        @field_validator("format")
        @classmethod
        def _valid_format(cls, value: str) -> str:
            try:
                groups = re.compile(value).groupindex
            except re.error as exc:
                raise ValueError(f"format is not a regular expression: {exc}") from exc
            missing = {"tilt_x_deg", "tilt_y_deg"} - set(groups)
            if missing:
                raise ValueError(f"format lacks named groups {sorted(missing)}")
            return value

    def __init__(self, config, context):
        super().__init__(config, context)
        self._pattern = re.compile(config.format)
        self._port = None
        self._buffer = b""
        self._synced = False          # the first fragment after (re)connecting may be a tail
        self._discarding = False      # dropping the rest of an over-long line, up to its end
        self._backoff_s = 0.1
        self._next_attempt = 0.0
        self._next_poll = 0.0
        self._last_stamp_us = 0
        self.lines_ok = 0

    def open(self) -> None:
        """Open the port; a failure here is a SensorFault (the engine retries through read)."""
        if self.config.port is None:
            raise SensorFault("config", "tilt.port: required to acquire (device path or URL)")
        self.close()
        if not self._connect():
            raise SensorFault("connect", f"cannot open {self.config.port}")

    def close(self) -> None:
        """Close the port (safe twice)."""
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):   # a vanished port may fail to close any way
                port.close()

    def _connect(self) -> bool:
        """Try to open the port once; on failure schedule the next attempt with backoff."""
        import serial

        try:
            self._port = serial.serial_for_url(
                self.config.port, baudrate=self.config.baudrate, timeout=READ_SLICE_S
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            self._port = None
            self.context.report("connect", f"{self.config.port}: {exc}")
            self._next_attempt = time.monotonic() + self._backoff_s
            self._backoff_s = min(self._backoff_s * 2.0, self.config.reconnect_max_s)
            return False
        try:
            self._port.reset_input_buffer()     # a backlog would carry stale arrival times
        except (serial.SerialException, OSError):
            pass
        self._buffer = b""
        self._synced = False
        self._backoff_s = 0.1
        self._next_poll = 0.0
        return True

    def _lost(self, exc: Exception) -> None:
        """The port vanished: count it, close it, reconnect later."""
        self.context.report("disconnect", f"{self.config.port}: {exc}")
        self.close()
        self._buffer = b""
        self._next_attempt = time.monotonic() + self._backoff_s

    def read(self, timeout_s: float = 1.0) -> Samples:
        """Lines that arrived within ``timeout_s``, stamped at arrival (or by their `time`).

        Several lines in one read are back-dated one ``rate_hz`` period apart from the last.
        """
        import serial

        deadline = time.monotonic() + timeout_s
        stamps: list[int] = []
        rows: list[dict[str, float]] = []
        if self.config.port is None:
            raise SensorFault("config", "tilt.port: required to acquire (device path or URL)")
        while (now := time.monotonic()) < deadline:
            if self._port is None:
                if now < self._next_attempt:
                    time.sleep(min(self._next_attempt, deadline) - now)
                    continue
                if not self._connect():
                    continue
            try:
                self._poll(now)
                # the port's timeout stays READ_SLICE_S: setting it reconfigures a real port
                chunk = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError) as exc:
                self._lost(exc)
                continue
            if chunk:
                self._take(chunk, self.context.clock_us(), stamps, rows)
        return self._samples(stamps, rows)

    def _poll(self, now: float) -> None:
        """Send the request string on schedule for polled sensors."""
        if self.config.request and now >= self._next_poll:
            self._port.write(self.config.request)
            self._next_poll = now + 1.0 / self.config.rate_hz

    def _take(self, chunk: bytes, arrival_us: int, stamps: list, rows: list) -> None:
        """Split complete lines out of the buffer and parse them; faults are counted."""
        if self._discarding:
            end = chunk.find(b"\n")
            if end < 0:
                return
            chunk, self._discarding = chunk[end + 1:], False
        self._buffer += chunk
        *lines, self._buffer = self._buffer.split(b"\n")
        if len(self._buffer) > MAX_LINE_BYTES:
            # one fault per over-long line, however long: drop the rest of it as it comes
            self.context.report("garbled", f"over {MAX_LINE_BYTES} bytes without a line end")
            self._buffer, self._discarding, self._synced = b"", True, True
        period_us = 1e6 / self.config.rate_hz
        for j, raw in enumerate(lines):
            first, self._synced = not self._synced, True
            if len(raw) > MAX_LINE_BYTES:
                self.context.report("garbled", f"a line of {len(raw)} bytes (over {MAX_LINE_BYTES})")
                continue
            text = raw.rstrip(b"\r").decode("ascii", errors="replace")
            if not text.strip():
                continue
            try:
                values, line_time_us = parse_line(
                    text, self._pattern, units=self.config.units, check=self.config.checksum,
                    range_deg=self.config.range_deg,
                    temperature_range_c=self.config.temperature_range_c,
                )
            except LineError as exc:
                if not first:                   # a cut-off first line is not a sensor fault
                    self.context.report(exc.kind, str(exc))
                continue
            if line_time_us is None:
                # lines that came in one read left the sensor one period apart, the last now
                line_time_us = arrival_us - round((len(lines) - 1 - j) * period_us)
                line_time_us = max(line_time_us, self._last_stamp_us + 1)
            self._last_stamp_us = line_time_us
            stamps.append(line_time_us)
            rows.append(values)
            self.lines_ok += 1

    @staticmethod
    def _samples(stamps: list[int], rows: list[dict[str, float]]) -> Samples:
        """Rows → a Samples batch."""
        return Samples(
            time_us=np.asarray(stamps, dtype=np.int64),
            values={v: np.asarray([r[v] for r in rows], dtype=np.float64) for v in VARIABLES},
        )
