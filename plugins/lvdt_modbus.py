"""LVDT (or string potentiometer) read through a Modbus analog-input module, TCP or RTU.

Polls one value at ``rate_hz``: ``register`` (0-based) of the ``function`` table, decoded as
``datatype`` with pymodbus's ``convert_from_registers``, then ``mm = raw × scale + offset``.
Each sample is stamped on the host clock when the module received the request (send time plus,
on RTU, the request's transmission time): the reply's return trip is the uncertain part. Timeouts
and Modbus exception replies are counted (context.report), retried, and never become values.
"""

from __future__ import annotations

import logging
import time
import warnings
from typing import ClassVar, Literal

import numpy as np
from pydantic import model_validator

from plugins.base import PluginConfig, Samples, SensorFault, SeriesPlugin

RECONNECT_BACKOFF_S = (0.5, 10.0)   # a refused connection is retried after 0.5 s, doubling
LATE_REPLY_WAIT_S = 0.05           # after an RTU timeout, at least this long to discard a late reply
REGISTER_COUNT = {"uint16": 1, "int16": 1, "float32": 2}
EXCEPTION_NAMES = {
    1: "ILLEGAL_FUNCTION", 2: "ILLEGAL_ADDRESS", 3: "ILLEGAL_VALUE", 4: "DEVICE_FAILURE",
    5: "ACKNOWLEDGE", 6: "DEVICE_BUSY", 8: "MEMORY_PARITY_ERROR", 10: "GATEWAY_PATH_UNAVAILABLE",
    11: "GATEWAY_NO_RESPONSE",
}


def to_mm(raw: float, scale: float, offset: float) -> float:
    """The module's linear scaling: mm = raw × scale + offset."""
    return raw * scale + offset


class ModbusLvdt(SeriesPlugin):
    """Displacement in mm from one register of a Modbus TCP/RTU analog-input module."""

    name: ClassVar[str] = "lvdt-modbus"
    description: ClassVar[str] = "LVDT through a Modbus TCP/RTU analog-input module (pymodbus)"
    variables: ClassVar[dict[str, tuple[str, str]]] = {
        "displacement_mm": ("mm", "reference displacement measured by the LVDT"),
    }

    with warnings.catch_warnings():     # `register` (a contract key) shadows ABCMeta.register
        warnings.filterwarnings("ignore", message='Field name "register"')

        class Config(PluginConfig):
            """Keys of the ``lvdt`` section (see CONTRACT and docs/sensors.md)."""

            transport: Literal["tcp", "rtu"] = "tcp"
            host: str = "127.0.0.1"
            port: int | str = 502                      # TCP port, or serial device for rtu
            device_id: int = 1
            function: Literal["holding", "input"] = "input"
            register: int = 0
            datatype: Literal["uint16", "int16", "float32"] = "uint16"
            word_order: Literal["big", "little"] = "big"
            scale: float = 1.0
            offset: float = 0.0
            rate_hz: float = 10.0
            baudrate: int = 19200                      # rtu only
            parity: Literal["N", "E", "O"] = "N"       # rtu only
            timeout_s: float = 0.3
            retries: int = 1                           # immediate retries of a failed poll

            @model_validator(mode="after")
            def _port_fits_transport(self):
                if self.transport == "rtu" and isinstance(self.port, int):
                    raise ValueError("port: rtu needs a serial device (e.g. /dev/ttyUSB0)")
                if self.transport == "tcp" and not str(self.port).isdigit():
                    raise ValueError("port: tcp needs a TCP port number (e.g. 502)")
                return self

    def __init__(self, config, context):
        super().__init__(config, context)
        self._client = None
        self._next_poll = 0.0
        # the module reads its input when the request has arrived: 8 bytes × 11 bits on RTU
        self._request_us = round(8 * 11 / config.baudrate * 1e6) if config.transport == "rtu" else 0
        self._down_until = 0.0                   # no requests before this (monotonic s)
        self._backoff_s = RECONNECT_BACKOFF_S[0]
        self.polls = 0
        self.missed_polls = 0

    def open(self) -> None:
        """Create the client and connect; a refused connection is a SensorFault."""
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient

        self.close()
        # faults are counted and logged through the engine; pymodbus's own dumps would repeat them
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
        c = self.config
        if c.transport == "tcp":
            self._client = ModbusTcpClient(c.host, port=int(c.port), timeout=c.timeout_s,
                                           retries=0)
        else:
            self._client = ModbusSerialClient(str(c.port), baudrate=c.baudrate, parity=c.parity,
                                              timeout=c.timeout_s, retries=0)
        if not self._client.connect():
            self.context.report("connect", f"cannot connect to {self._where()}")
            raise SensorFault("connect", f"cannot connect to {self._where()}")

    def close(self) -> None:
        """Close the connection (safe twice)."""
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _drain_late_reply(self) -> None:
        """RTU has no transaction id: a reply arriving after the timeout would be taken as the
        answer to the next request, so wait out the line and discard what came in."""
        if self.config.transport == "rtu":
            time.sleep(max(LATE_REPLY_WAIT_S, self.config.timeout_s))
            self._flush_rtu_input()

    def _flush_rtu_input(self) -> None:
        """Discard bytes waiting on an RTU line: nothing received before a request answers it."""
        port = getattr(self._client, "socket", None) if self.config.transport == "rtu" else None
        if port is None:
            return
        try:
            port.reset_input_buffer()
        except Exception:   # noqa: BLE001 - a vanished port is reported by the next request
            self._client.close()

    def _where(self) -> str:
        c = self.config
        return f"{c.host}:{c.port}" if c.transport == "tcp" else str(c.port)

    def read(self, timeout_s: float = 1.0) -> Samples:
        """Poll at ``rate_hz`` for about ``timeout_s``; failed polls give no sample."""
        if self._client is None:
            try:
                self.open()
            except SensorFault:
                time.sleep(min(timeout_s, 1.0))
                return Samples(np.zeros(0, np.int64), {"displacement_mm": np.zeros(0)})
        deadline = time.monotonic() + timeout_s
        period_s = 1.0 / self.config.rate_hz
        stamps: list[int] = []
        values: list[float] = []
        while True:
            now = time.monotonic()
            if self._next_poll < now - period_s:       # fell behind: skip, never burst
                self._next_poll = now
            if self._next_poll >= deadline:
                break
            if self._next_poll > now:
                time.sleep(self._next_poll - now)
            self._next_poll += period_s
            sample = self._poll()
            if sample is not None:
                stamps.append(sample[0])
                values.append(sample[1])
        return Samples(np.asarray(stamps, dtype=np.int64),
                       {"displacement_mm": np.asarray(values, dtype=np.float64)})

    def _poll(self) -> tuple[int, float] | None:
        """One value with up to ``retries`` immediate retries; faults are counted."""
        self.polls += 1
        if time.monotonic() >= self._down_until:
            for _ in range(1 + self.config.retries):
                sample = self._request()
                if sample is not None:
                    self._backoff_s = RECONNECT_BACKOFF_S[0]
                    return sample
                if time.monotonic() < self._down_until:
                    break
        self.missed_polls += 1
        return None

    def _request(self) -> tuple[int, float] | None:
        """One Modbus read → (time_us when the module got the request, mm), or None on a fault."""
        from pymodbus.exceptions import ConnectionException, ModbusIOException

        c = self.config
        read = (self._client.read_holding_registers if c.function == "holding"
                else self._client.read_input_registers)
        self._flush_rtu_input()
        t0_us = self.context.clock_us()
        try:
            reply = read(c.register, count=REGISTER_COUNT[c.datatype], device_id=c.device_id)
        except ConnectionException as exc:
            self.context.report("connect", f"{self._where()}: {exc} (next try in "
                                f"{self._backoff_s:.1f} s)")
            self._client.close()
            self._down_until = time.monotonic() + self._backoff_s
            self._backoff_s = min(2 * self._backoff_s, RECONNECT_BACKOFF_S[1])
            return None
        except ModbusIOException as exc:
            self.context.report("timeout", f"{self._where()}: {exc}")
            self._drain_late_reply()
            return None
        if reply.isError():
            code = getattr(reply, "exception_code", -1)
            self.context.report(
                "modbus_exception", f"{self._where()}: exception {code} "
                f"{EXCEPTION_NAMES.get(code, 'UNKNOWN')} reading register {c.register}",
            )
            return None
        datatype = getattr(self._client.DATATYPE, c.datatype.upper())
        raw = self._client.convert_from_registers(reply.registers, datatype,
                                                  word_order=c.word_order)
        return t0_us + self._request_us, to_mm(float(raw), c.scale, c.offset)
