"""A CX-1 tilt sensor on a pseudo-terminal or a TCP socket, streaming the simulator's tilt.

    python -m plugins.emulators.cx1 --pty [--link PATH] | --tcp PORT  --rate 100
        [--garbage 0.01 --drop 0.01 --bad-checksum 0 --disconnect-every S]
        [--scenario NAME [--capture-period S] [--start-us T] [--noise P]] [--truth FILE.csv]
        [--seed N]

It prints the port to connect to (a device path or ``socket://127.0.0.1:PORT``) on its first
line and runs until SIGINT/SIGTERM. Every line it emits (or withholds) is kept in ``truth``
with its host time and fate, so tests can check alignment, loss and fault counts.
"""

from __future__ import annotations

import argparse
import csv
import os
import random
import signal
import socket
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass

from pipeline.core import relay_signals
from plugins.base import host_time_us
from plugins.cx1 import nmea_checksum
from plugins.emulators.source import SeriesSource, add_playback_args, scenario_playback


@dataclass(frozen=True)
class Faults:
    """Per-line probabilities of each injected fault, and the disconnect period (0: never)."""

    garbage: float = 0.0
    drop: float = 0.0
    bad_checksum: float = 0.0
    disconnect_every_s: float = 0.0


@dataclass(frozen=True)
class TruthLine:
    """One sentence: host time it was sent, the time it was sampled for, values and fate."""

    time_us: int
    sample_us: int
    tilt_x_deg: float
    tilt_y_deg: float
    temperature_c: float
    status: str          # ok | garbage | bad_checksum | dropped | unsent


def sentence(tilt_x_deg: float, tilt_y_deg: float, temperature_c: float) -> str:
    """The assumed CX-1 sentence (see plugins/cx1.py) with its XOR checksum."""
    payload = f"CX1,{tilt_x_deg:+.4f},{tilt_y_deg:+.4f},{temperature_c:.2f}"
    return f"${payload}*{nmea_checksum(payload):02X}\r\n"


class PtyTransport:
    """A pseudo-terminal whose slave path is published through a symlink that survives replugs."""

    def __init__(self, link: str | None = None):
        self._own_dir = None if link else tempfile.mkdtemp(prefix="cx1-")   # removed by close()
        self.link = link or os.path.join(self._own_dir, "ttyCX1")
        self.master = self.slave = -1
        self.on_request = None
        self.plug()

    @property
    def url(self) -> str:
        return self.link

    def plug(self) -> None:
        """Create a new pty (raw, non-blocking master) and point the link at it."""
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = f"{self.link}.{os.getpid()}.tmp"
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        """Close the pty: the reader sees the device vanish."""
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master = self.slave = -1

    def replug(self) -> None:
        self.unplug()
        self.plug()

    def send(self, data: bytes) -> bool:
        """Write one line whole, or not at all (nobody reading and the buffer full)."""
        try:
            return os.write(self.master, data) == len(data)
        except (BlockingIOError, OSError):
            return False

    def poll_requests(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        self.unplug()
        try:
            os.unlink(self.link)
        except OSError:
            pass
        if self._own_dir:
            try:
                os.rmdir(self._own_dir)
            except OSError:
                pass


class TcpTransport:
    """A TCP server on 127.0.0.1 streaming to every connected client."""

    def __init__(self, port: int = 0):
        self.server = socket.create_server(("127.0.0.1", port))
        self.server.settimeout(0.1)
        self.port = self.server.getsockname()[1]
        self.clients: list[socket.socket] = []
        self.lock = threading.Lock()
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._accept, name="cx1-accept", daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while not self.closed.is_set():
            try:
                conn, _ = self.server.accept()
            except (TimeoutError, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setblocking(False)
            with self.lock:
                self.clients.append(conn)

    def send(self, data: bytes) -> bool:
        sent = False
        with self.lock:
            for conn in list(self.clients):
                try:
                    sent = conn.send(data) == len(data) or sent
                except (BlockingIOError, OSError):
                    self.clients.remove(conn)
                    conn.close()
        return sent

    def poll_requests(self) -> bytes:
        data = b""
        with self.lock:
            for conn in self.clients:
                try:
                    data += conn.recv(4096)
                except (BlockingIOError, OSError):
                    pass
        return data

    def replug(self) -> None:
        """Drop every client connection (the server keeps listening)."""
        with self.lock:
            for conn in self.clients:
                conn.close()
            self.clients.clear()

    def close(self) -> None:
        self.closed.set()
        self.replug()
        self.server.close()
        self.thread.join(timeout=1.0)


class CX1Emulator:
    """Streams sentences at ``rate_hz`` (or answers ``polled`` requests) with injected faults."""

    def __init__(self, transport, *, rate_hz: float = 100.0, faults: Faults = Faults(),
                 scenario: str | None = None, capture_period_s: float | None = None,
                 start_us: int | None = None, seed: int = 0, noise: str = "default",
                 polled: bytes | None = None):
        self.transport = transport
        self.rate_hz = rate_hz
        self.faults = faults
        self.polled = polled
        self.rng = random.Random(seed)
        playback = scenario_playback(scenario, "tilt", seed, noise)
        self.source = SeriesSource(playback, start_us or host_time_us(), "tilt",
                                   capture_period_s)
        self.truth: list[TruthLine] = []
        self.disconnects_us: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cx1-emulator", daemon=True)

    @property
    def url(self) -> str:
        return self.transport.url

    def start(self) -> CX1Emulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.transport.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        t0, start_us = time.monotonic(), host_time_us()
        next_unplug = t0 + self.faults.disconnect_every_s
        pending = b""
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.faults.disconnect_every_s and now >= next_unplug:
                self.transport.replug()
                self.disconnects_us.append(host_time_us())
                next_unplug = now + self.faults.disconnect_every_s
            if self.polled:
                pending += self.transport.poll_requests()
                while self.polled in pending:
                    pending = pending.split(self.polled, 1)[1]
                    self._emit(host_time_us())
                time.sleep(0.0005)
                continue
            k += 1
            delay = t0 + k * period_s - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            self._emit(start_us + int(k * period_s * 1e6))

    def _emit(self, sample_us: int) -> None:
        """Build the sentence sampled at ``sample_us``, inject its fault, send it, record it."""
        v = self.source.at(sample_us)
        line = sentence(v["tilt_x_deg"], v["tilt_y_deg"], v["temperature_c"]).encode()
        status = "ok"
        r = self.rng.random()
        f = self.faults
        if r < f.drop:
            status = "dropped"
        elif r < f.drop + f.garbage:
            junk = bytes(self.rng.randrange(0x80, 0xFF) for _ in range(self.rng.randint(1, 8)))
            line, status = junk + line, "garbage"
        elif r < f.drop + f.garbage + f.bad_checksum:
            line, status = line[:-4] + (b"00" if line[-4:-2] != b"00" else b"FF") + b"\r\n", \
                "bad_checksum"
        t_us = host_time_us()
        if status != "dropped" and not self.transport.send(line):
            status = "unsent"
        self.truth.append(TruthLine(t_us, sample_us, v["tilt_x_deg"], v["tilt_y_deg"],
                                    v["temperature_c"], status))


def write_truth(path: str, truth: list[TruthLine], disconnects_us: list[int] = ()) -> None:
    """The emulator's truth as CSV (time_us, values, status); unplug instants as `disconnect`."""
    rows = [(t.time_us, t.sample_us, f"{t.tilt_x_deg:+.4f}", f"{t.tilt_y_deg:+.4f}",
             f"{t.temperature_c:.2f}", t.status) for t in truth]      # as printed in the line
    rows += [(d, d, "", "", "", "disconnect") for d in disconnects_us]
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["time_us", "sample_us", "tilt_x_deg", "tilt_y_deg", "temperature_c",
                      "status"])
        out.writerows(sorted(rows))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plugins.emulators.cx1", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0: any)")
    parser.add_argument("--link", help="symlink to the pty's device path (default: a temp path)")
    parser.add_argument("--rate", type=float, default=100.0, help="sentences per second")
    parser.add_argument("--garbage", type=float, default=0.0, help="P(noise bytes before a line)")
    parser.add_argument("--drop", type=float, default=0.0, help="P(line not sent)")
    parser.add_argument("--bad-checksum", type=float, default=0.0, help="P(wrong checksum)")
    parser.add_argument("--disconnect-every", type=float, default=0.0, metavar="S",
                        help="unplug the port every S seconds")
    parser.add_argument("--polled", help="answer one line per request string instead of streaming")
    add_playback_args(parser)
    parser.add_argument("--truth", help="write what was sent as CSV on exit")
    args = parser.parse_args(argv)

    transport = PtyTransport(args.link) if args.pty else TcpTransport(args.tcp)
    faults = Faults(args.garbage, args.drop, args.bad_checksum, args.disconnect_every)
    polled = args.polled.encode().decode("unicode_escape").encode("latin-1") if args.polled \
        else None
    emulator = CX1Emulator(transport, rate_hz=args.rate, faults=faults, scenario=args.scenario,
                           capture_period_s=args.capture_period, start_us=args.start_us,
                           noise=args.noise,
                           seed=args.seed, polled=polled)
    stop = threading.Event()
    with relay_signals({signal.SIGTERM: stop.set, signal.SIGINT: stop.set}):
        print(emulator.url, flush=True)
        emulator.start()
        stop.wait()
    emulator.stop()
    if args.truth:
        write_truth(args.truth, emulator.truth, emulator.disconnects_us)
    counts = {s: sum(t.status == s for t in emulator.truth) for s in
              ("ok", "garbage", "bad_checksum", "dropped", "unsent")}
    print(" ".join(f"{k}={v}" for k, v in counts.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
