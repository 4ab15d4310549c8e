"""An LVDT behind a Modbus analog-input module, on TCP or RTU over a pty pair.

    python -m plugins.emulators.modbus_lvdt --tcp PORT | --rtu-pty [--link PATH]
        [--range 0 50] [--device-id 1] [--exceptions 0.02] [--timeouts 0.02] [--late 0.02]
        [--scenario NAME [--capture-period S] [--start-us T] [--noise P]] [--truth FILE.csv]
        [--seed N]

Register layout (holding and input registers share one block, as many modules do):
  0     uint16   raw 0–65535 over the range (e.g. 0–50 mm): mm = raw × span/65535 + low
  1     int16    mm × 100 (0.01 mm per count, signed)
  2–3   float32  mm, big-endian word order
Each read recomputes the registers from the simulator's LVDT value at that instant.
``--exceptions`` answers a read with SERVER_DEVICE_FAILURE; ``--timeouts`` swallows the reply;
``--late`` answers after ``--late-by`` seconds (after the client gave up).
It prints the port to connect to (TCP port number or the client-side tty path) and runs until
SIGINT/SIGTERM. ``truth`` keeps every request with its host time, value and fate.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import os
import random
import select
import signal
import sys
import tempfile
import threading
import tty
from dataclasses import dataclass

from pipeline.core import relay_signals
from plugins.base import host_time_us
from plugins.emulators.source import SeriesSource, add_playback_args, scenario_playback

RAW_FULL_SCALE = 65535
INT16_COUNTS_PER_MM = 100


@dataclass(frozen=True)
class Request:
    """One read the module handled: host time, registers asked, the value, and its fate."""

    time_us: int
    function: int
    address: int
    count: int
    displacement_mm: float
    status: str          # ok | exception | timeout (no reply) | late (reply after late_by_s)


def module_registers(mm: float, low_mm: float, high_mm: float) -> list[int]:
    """The four registers of the layout above for a displacement ``mm``."""
    from pymodbus.client import ModbusTcpClient

    span = high_mm - low_mm
    raw = min(max(round((mm - low_mm) / span * RAW_FULL_SCALE), 0), RAW_FULL_SCALE)
    counts = min(max(round(mm * INT16_COUNTS_PER_MM), -32768), 32767)
    float_regs = ModbusTcpClient.convert_to_registers(mm, ModbusTcpClient.DATATYPE.FLOAT32)
    return [raw, counts & 0xFFFF, *float_regs]


class PtyPair:
    """A virtual null-modem cable: two ptys whose masters are relayed to each other."""

    def __init__(self, link: str | None = None):
        self.server_master, server_slave = os.openpty()
        self.client_master, client_slave = os.openpty()
        for fd in (server_slave, client_slave):
            tty.setraw(fd)
        self.server_path = os.ttyname(server_slave)
        self.client_path = os.ttyname(client_slave)
        self._slaves = (server_slave, client_slave)     # held open so the relay never sees EIO
        self.link = link
        if link:
            tmp = f"{link}.{os.getpid()}.tmp"
            os.symlink(self.client_path, tmp)
            os.replace(tmp, link)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, name="rtu-relay", daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        peer = {self.server_master: self.client_master, self.client_master: self.server_master}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in ready:
                try:
                    os.write(peer[fd], os.read(fd, 4096))
                except OSError:
                    return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self.server_master, self.client_master, *self._slaves):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link:
            try:
                os.unlink(self.link)
            except OSError:
                pass


class ModbusLvdtEmulator:
    """A Modbus TCP or RTU server (pymodbus SimDevice) serving the simulator's LVDT values."""

    def __init__(self, transport: str = "tcp", *, port: int = 0, device_id: int = 1,
                 range_mm: tuple[float, float] = (0.0, 50.0), exceptions: float = 0.0,
                 timeouts: float = 0.0, late: float = 0.0, late_by_s: float = 0.08,
                 scenario: str | None = None, capture_period_s: float | None = None,
                 start_us: int | None = None, seed: int = 0, noise: str = "default",
                 baudrate: int = 115200, link: str | None = None):
        self.transport = transport
        self.device_id = device_id
        self.range_mm = range_mm
        self.p_exception = exceptions
        self.p_timeout = timeouts
        self.p_late, self.late_by_s = late, late_by_s
        self.baudrate = baudrate
        self.rng = random.Random(seed)
        playback = scenario_playback(scenario, "lvdt", seed, noise)
        self.source = SeriesSource(playback, start_us or host_time_us(), "lvdt",
                                   capture_period_s)
        self.truth: list[Request] = []
        self._tcp_port = port
        self._link = link
        self._pty: PtyPair | None = None
        self._swallow = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="modbus-lvdt", daemon=True)

    @property
    def port(self) -> int | str:
        """What the client connects to: the TCP port, or the client-side tty path."""
        if self.transport == "tcp":
            return self._tcp_port
        return self._pty.link or self._pty.client_path

    def start(self) -> ModbusLvdtEmulator:
        if self.transport == "rtu":
            self._pty = PtyPair(self._link)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise RuntimeError(f"modbus emulator failed to start: {self._error}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._server is not None:
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop)
        self._thread.join(timeout=5.0)
        if self._pty is not None:
            self._pty.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    async def _action(self, function_code, start_address, address, count, registers, values):
        """Called by pymodbus on every access: refresh the registers, maybe inject a fault."""
        from pymodbus.constants import ExcCodes

        if values is not None:           # writes are refused: the inputs are read-only
            return ExcCodes.ILLEGAL_FUNCTION
        t_us = host_time_us()
        mm = self.source.at(t_us)["displacement_mm"]
        registers[:4] = module_registers(mm, *self.range_mm)
        r = self.rng.random()
        status = "ok"
        if r < self.p_exception:
            status = "exception"
        elif r < self.p_exception + self.p_timeout:
            status, self._swallow = "timeout", True
        elif r < self.p_exception + self.p_timeout + self.p_late:
            status = "late"
        self.truth.append(Request(t_us, function_code, address, count, mm, status))
        if status == "late":                 # answer, but after the client gave up
            await asyncio.sleep(self.late_by_s)
        return ExcCodes.DEVICE_FAILURE if status == "exception" else None

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        """Swallow the reply of a request chosen for a timeout."""
        if sending and self._swallow:
            self._swallow = False
            return b""
        return data

    def _serve(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:   # noqa: BLE001 - reported to start() and re-raised there
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        from pymodbus.server import ModbusSerialServer, ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        device = SimDevice(
            id=self.device_id,
            simdata=[SimData(0, count=4, values=0, datatype=DataType.REGISTERS)],
            action=self._action,
        )
        self._loop = asyncio.get_running_loop()
        if self.transport == "tcp":
            self._server = ModbusTcpServer(device, address=("127.0.0.1", self._tcp_port),
                                           trace_packet=self._trace_packet)
        else:
            self._server = ModbusSerialServer(device, port=self._pty.server_path,
                                              baudrate=self.baudrate,
                                              trace_packet=self._trace_packet)
        await self._server.serve_forever(background=True)
        if self.transport == "tcp":
            self._tcp_port = self._server.transport.sockets[0].getsockname()[1]
        self._ready.set()
        await self._server.serving


def write_truth(path: str, truth: list[Request]) -> None:
    """The emulator's truth as CSV."""
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["time_us", "function", "address", "count", "displacement_mm", "status"])
        for r in truth:
            out.writerow([r.time_us, r.function, r.address, r.count,
                          f"{r.displacement_mm:.6f}", r.status])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plugins.emulators.modbus_lvdt",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", type=int, metavar="PORT", help="Modbus TCP on 127.0.0.1:PORT")
    where.add_argument("--rtu-pty", action="store_true", help="Modbus RTU on a pty pair")
    parser.add_argument("--link", help="symlink to the client-side tty (RTU)")
    parser.add_argument("--baudrate", type=int, default=115200)
    parser.add_argument("--device-id", type=int, default=1)
    parser.add_argument("--range", type=float, nargs=2, default=(0.0, 50.0),
                        metavar=("LOW_MM", "HIGH_MM"))
    parser.add_argument("--exceptions", type=float, default=0.0, help="P(exception reply)")
    parser.add_argument("--timeouts", type=float, default=0.0, help="P(no reply)")
    parser.add_argument("--late", type=float, default=0.0, help="P(reply after --late-by)")
    parser.add_argument("--late-by", type=float, default=0.08, metavar="S")
    add_playback_args(parser)
    parser.add_argument("--truth", help="write every request as CSV on exit")
    args = parser.parse_args(argv)

    link = args.link or (os.path.join(tempfile.mkdtemp(prefix="lvdt-"), "ttyLVDT")
                         if args.rtu_pty else None)
    emulator = ModbusLvdtEmulator(
        "rtu" if args.rtu_pty else "tcp", port=args.tcp or 0, device_id=args.device_id,
        range_mm=tuple(args.range), exceptions=args.exceptions, timeouts=args.timeouts,
        late=args.late, late_by_s=args.late_by, scenario=args.scenario,
        capture_period_s=args.capture_period, start_us=args.start_us, noise=args.noise,
        seed=args.seed,
        baudrate=args.baudrate, link=link,
    )
    stop = threading.Event()
    with relay_signals({signal.SIGTERM: stop.set, signal.SIGINT: stop.set}):
        emulator.start()
        print(emulator.port, flush=True)
        stop.wait()
    emulator.stop()
    if args.truth:
        write_truth(args.truth, emulator.truth)
    counts = {s: sum(r.status == s for r in emulator.truth)
              for s in ("ok", "exception", "timeout", "late")}
    print(" ".join(f"{k}={v}" for k, v in counts.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
