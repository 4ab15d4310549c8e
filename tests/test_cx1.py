"""CX-1 plugin against its emulator over a real pty and a real TCP socket, with faults."""

from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pydantic
import pytest

from pipeline.simulation import make_scenario
from plugins.base import SensorContext
from plugins.cx1 import DEFAULT_FORMAT, CX1Tilt, LineError, nmea_checksum, parse_line
from plugins.emulators.cx1 import CX1Emulator, Faults, PtyTransport, TcpTransport, sentence

PATTERN = re.compile(DEFAULT_FORMAT)


def collect(plugin: CX1Tilt, seconds: float) -> dict[str, np.ndarray]:
    """Read for ``seconds`` and concatenate the batches."""
    batches = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        batches.append(plugin.read(0.25))
    out = {"time_us": np.concatenate([b.time_us for b in batches])}
    for v in CX1Tilt.variables:
        out[v] = np.concatenate([b.values[v] for b in batches])
    return out


def match_truth(got: dict[str, np.ndarray], truth) -> tuple[np.ndarray, list[int]]:
    """Index of the truth line each received sample is (values equal, nearest in time)."""
    by_value: dict[tuple, list[int]] = {}
    for i, t in enumerate(truth):
        by_value.setdefault((round(t.tilt_x_deg, 4), round(t.tilt_y_deg, 4)), []).append(i)
    index = []
    for tx, ty, t_us in zip(got["tilt_x_deg"], got["tilt_y_deg"], got["time_us"]):
        candidates = by_value[(round(float(tx), 4), round(float(ty), 4))]
        index.append(min(candidates, key=lambda i: abs(truth[i].time_us - t_us)))
    return np.asarray(index), index


def test_default_sentence_round_trips_with_checksum():
    line = sentence(1.2345, -0.5, 21.25).strip()
    assert line == "$CX1,+1.2345,-0.5000,21.25*" + f"{nmea_checksum(line[1:-3]):02X}"
    values, time_us = parse_line(line, PATTERN)
    assert values == {"tilt_x_deg": 1.2345, "tilt_y_deg": -0.5, "temperature_c": 21.25}
    assert time_us is None


@pytest.mark.parametrize("line, kind", [
    ("$CX1,+1.2345,-0.5000,21.25*00", "checksum"),
    ("$CX1,+1.2345,-0.50", "garbled"),
    ("\ufffd\ufffd" + sentence(0.1, 0.2, 20.0).strip(), "garbled"),
    (sentence(45.0, 0.0, 20.0).strip(), "range"),
    (sentence(0.0, 0.0, 150.0).strip(), "range"),
])
def test_bad_lines_raise_their_fault_kind(line, kind):
    with pytest.raises(LineError) as err:
        parse_line(line, PATTERN, range_deg=30.0, temperature_range_c=(-40.0, 85.0))
    assert err.value.kind == kind


def test_vendor_format_in_mrad_with_its_own_time():
    vendor = re.compile(r"T=(?P<time>\S+) X=(?P<tilt_x_deg>\S+) Y=(?P<tilt_y_deg>\S+)")
    values, time_us = parse_line("T=2026-06-01T08:00:00.100000Z X=10.0 Y=-1000.0", vendor,
                                 units="mrad", range_deg=90.0)
    assert values["tilt_x_deg"] == pytest.approx(math.degrees(0.010))
    assert values["tilt_y_deg"] == pytest.approx(-math.degrees(1.0))
    assert math.isnan(values["temperature_c"])
    assert time_us == 1780300800_100000


def test_config_rejects_format_without_tilt_groups_and_unknown_keys():
    with pytest.raises(pydantic.ValidationError, match="tilt_y_deg"):
        CX1Tilt.Config(port="/dev/null", format=r"(?P<tilt_x_deg>\S+)")
    with pytest.raises(pydantic.ValidationError):
        CX1Tilt.Config(port="/dev/null", parity="E")


@pytest.mark.parametrize("transport", [PtyTransport, TcpTransport])
def test_stream_with_garbage_and_drops_loses_nothing_and_counts_every_fault(transport):
    faults = Faults(garbage=0.02, drop=0.02, bad_checksum=0.01)
    with CX1Emulator(transport(), rate_hz=100, faults=faults, seed=3) as emu:
        context = SensorContext(section="tilt")
        with CX1Tilt(CX1Tilt.Config(port=emu.url), context) as plugin:
            got = collect(plugin, 2.5)
    truth = emu.truth
    index, _ = match_truth(got, truth)
    assert len(index) > 200
    assert len(set(index)) == len(index), "a sample was duplicated"
    assert all(truth[i].status == "ok" for i in index), "a faulty line was stored"
    window = truth[index[0]:index[-1] + 1]
    expected = [i for i in range(index[0], index[-1] + 1) if truth[i].status == "ok"]
    assert list(index) == expected, "a good line in the window was lost or reordered"
    assert context.counters.get("garbled", 0) == sum(t.status == "garbage" for t in window)
    assert context.counters.get("checksum", 0) == sum(t.status == "bad_checksum" for t in window)
    # against the instant the emulator sampled the value (lines bunched by a busy host are
    # back-dated one period apart, so a stamp may precede its send, not its sample)
    error_us = got["time_us"] - np.array([truth[i].sample_us for i in index])
    assert np.all(error_us >= -1000), "stamped before the value was measured"
    # a stamp taken at the wrong line or a period late is off by >= 10 ms at 100 Hz; a quarter
    # period leaves room for a loaded machine's loopback latency (medians of 1.0-1.1 ms seen
    # with the suite running beside benchmarks)
    assert np.median(error_us) <= 2500, f"median error {np.median(error_us)} µs"
    assert np.all(np.diff(got["time_us"]) > 0)
    np.testing.assert_allclose(got["temperature_c"],
                               [truth[i].temperature_c for i in index], atol=0.006)


@pytest.mark.parametrize("transport", [PtyTransport, TcpTransport])
def test_reconnects_after_the_port_disappears(transport):
    with CX1Emulator(transport(), rate_hz=100, faults=Faults(disconnect_every_s=0.7)) as emu:
        context = SensorContext(section="tilt")
        with CX1Tilt(CX1Tilt.Config(port=emu.url), context) as plugin:
            got = collect(plugin, 3.0)
    index, _ = match_truth(got, emu.truth)
    assert len(emu.disconnects_us) >= 3
    assert context.counters.get("disconnect", 0) >= 3
    assert len(set(index)) == len(index), "a sample was duplicated"
    assert all(emu.truth[i].status == "ok" for i in index)
    # pyserial's socket:// close() sleeps 0.3 s before a reconnect; a pty reopens at once
    for cut in emu.disconnects_us:
        if cut < got["time_us"][-1] - 800_000:
            after = got["time_us"][got["time_us"] > cut]
            assert after[0] - cut < 800_000, "reconnect slower than the first backoff steps"


class PtyPort:
    """A pyserial port on a pty that reports idle modem lines (a pty has no TIOCMGET)."""

    cts = dsr = ri = cd = False

    def __init__(self, path: str):
        import serial

        self._port = serial.Serial(path, timeout=0.05)

    def __getattr__(self, name):
        return getattr(self._port, name)


class Rfc2217Gateway:
    """A serial-to-Ethernet gateway (pyserial's RFC 2217 PortManager) in front of a device."""

    def __init__(self, device: str):
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(5)
        self.port = self.server.getsockname()[1]
        self.device = PtyPort(device)
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.conn = None
        self.threads = [threading.Thread(target=self._serve, daemon=True)]

    def write(self, data: bytes) -> None:
        """PortManager's connection: to the network."""
        with self.lock:
            self.conn.sendall(data)

    def _serve(self) -> None:
        from serial.rfc2217 import PortManager

        self.conn, _ = self.server.accept()
        self.conn.settimeout(0.1)
        self.manager = PortManager(self.device, self)
        self.threads.append(threading.Thread(target=self._device_to_net, daemon=True))
        self.threads[-1].start()
        while not self.stop.is_set():
            try:
                data = self.conn.recv(1024)
            except TimeoutError:
                continue
            if not data:
                break
            self.device.write(b"".join(self.manager.filter(data)))

    def _device_to_net(self) -> None:
        import serial

        while not self.stop.is_set():
            try:
                data = self.device.read(self.device.in_waiting or 1)
            except serial.SerialException:   # a pty can report readiness with nothing to read
                time.sleep(0.01)             # (once seen under load): a gateway carries on
                continue
            if data:
                try:
                    self.write(b"".join(self.manager.escape(data)))
                except OSError:          # the client hung up
                    return

    def __enter__(self):
        self.threads[0].start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=2)
        for closable in (self.conn, self.server, self.device):
            if closable is not None:
                closable.close()


@pytest.mark.filterwarnings("ignore::DeprecationWarning:serial.rfc2217")  # pyserial 3.5 (2020)
def test_rfc2217_url_through_a_serial_to_ethernet_gateway():
    with CX1Emulator(PtyTransport(), rate_hz=100) as emu, Rfc2217Gateway(emu.url) as gateway:
        config = CX1Tilt.Config(port=f"rfc2217://127.0.0.1:{gateway.port}", baudrate=115200)
        context = SensorContext(section="tilt")
        with CX1Tilt(config, context) as plugin:
            got = collect(plugin, 1.5)
    index, _ = match_truth(got, emu.truth)
    assert len(index) > 100 and len(set(index)) == len(index)
    assert not context.counters


def test_polled_sensor_answers_each_request():
    with CX1Emulator(TcpTransport(), polled=b"?\r\n") as emu:
        config = CX1Tilt.Config(port=emu.url, request=b"?\r\n", rate_hz=20)
        with CX1Tilt(config, SensorContext(section="tilt")) as plugin:
            got = collect(plugin, 1.0)
    assert 12 <= len(got["time_us"]) <= 22         # 20 Hz for 1 s on a loaded machine
    assert len(emu.truth) - len(got["time_us"]) <= 1


def test_missing_port_is_a_counted_fault_then_retried_with_backoff(tmp_path):
    context = SensorContext(section="tilt")
    plugin = CX1Tilt(CX1Tilt.Config(port=str(tmp_path / "nope")), context)
    assert len(plugin.read(0.5)) == 0
    assert 2 <= context.counters["connect"] <= 4     # 0.1, 0.2, 0.4 s apart: not a busy loop


def test_command_line_emulator_serves_until_sigterm(tmp_path):
    truth = tmp_path / "truth.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "plugins.emulators.cx1", "--tcp", "0", "--rate", "50",
         "--garbage", "0.1", "--truth", str(truth)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:")
        context = SensorContext(section="tilt")
        with CX1Tilt(CX1Tilt.Config(port=url), context) as plugin:
            got = collect(plugin, 1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert len(got["time_us"]) > 25
    rows = truth.read_text().splitlines()
    assert rows[0].startswith("time_us,sample_us,tilt_x_deg") and len(rows) > len(got["time_us"])
    assert "garbage=" in err


def test_module_import_stays_light():
    code = "import sys, plugins.cx1; sys.exit('serial' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_scenario_playback_follows_one_capture_per_period():

    scenario = make_scenario("table4-y")
    tilt_y = [scenario.true_tilt_deg(k)[1] for k in range(3)]
    assert abs(tilt_y[1] - tilt_y[0]) > 0.1              # the captures differ: a real check
    with CX1Emulator(TcpTransport(), scenario="table4-y", capture_period_s=0.6) as emu, \
            CX1Tilt(CX1Tilt.Config(port=emu.url), SensorContext(section="tilt")) as plugin:
        got = collect(plugin, 1.75)
    slot = (got["time_us"] - emu.source.start_us) // 600_000
    for k in (1, 2):
        mean_y = got["tilt_y_deg"][slot == k].mean()
        assert mean_y == pytest.approx(tilt_y[k], abs=0.03), f"capture {k}"
