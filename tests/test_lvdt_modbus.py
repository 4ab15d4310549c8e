"""LVDT plugin against the Modbus emulator over real Modbus TCP and RTU on a pty pair."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pydantic
import pytest

from plugins.base import SensorContext
from plugins.emulators.modbus_lvdt import ModbusLvdtEmulator, module_registers
from plugins.lvdt_modbus import ModbusLvdt

RANGE_MM = (0.0, 50.0)
# the emulator's register layout, as a user would configure the plugin for each register
LAYOUTS = {
    "uint16": {"register": 0, "datatype": "uint16", "scale": 50.0 / 65535, "offset": 0.0},
    "int16": {"register": 1, "datatype": "int16", "scale": 0.01, "offset": 0.0},
    "float32": {"register": 2, "datatype": "float32", "scale": 1.0, "offset": 0.0},
}
RESOLUTION_MM = {"uint16": 50.0 / 65535, "int16": 0.01, "float32": 1e-5}


def config_for(emu: ModbusLvdtEmulator, layout: str, **extra) -> ModbusLvdt.Config:
    if emu.transport == "tcp":
        where = {"transport": "tcp", "host": "127.0.0.1", "port": emu.port}
    else:
        where = {"transport": "rtu", "port": emu.port, "baudrate": emu.baudrate}
    return ModbusLvdt.Config(**where, **LAYOUTS[layout], **extra)


def in_order_subset(got: np.ndarray, truth_mm: list[float], atol: float = 1e-5) -> list[int]:
    """Indices of ``truth_mm`` that the stored values are, in order; fails on any other value."""
    index, j = [], 0
    for value in got:
        while j < len(truth_mm) and abs(truth_mm[j] - value) > atol:
            j += 1
        assert j < len(truth_mm), f"{value} is not the answer to any later request"
        index.append(j)
        j += 1
    return index


def collect(plugin: ModbusLvdt, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    batches = [plugin.read(0.5) for _ in range(round(seconds / 0.5))]
    return (np.concatenate([b.time_us for b in batches]),
            np.concatenate([b.values["displacement_mm"] for b in batches]))


def test_module_registers_follow_the_documented_layout():
    regs = module_registers(25.0, *RANGE_MM)
    assert regs[0] == 32768                       # mid-range of 0–65535
    assert regs[1] == 2500                        # 0.01 mm counts
    assert module_registers(-1.0, *RANGE_MM)[1] == (-100) & 0xFFFF
    assert module_registers(80.0, *RANGE_MM)[0] == 65535    # clamped at full scale


@pytest.mark.parametrize("transport, layout, function", [
    ("tcp", "uint16", "input"), ("tcp", "int16", "holding"), ("tcp", "float32", "input"),
    ("rtu", "uint16", "holding"), ("rtu", "float32", "input"),
])
def test_values_and_times_match_the_emulator_truth(transport, layout, function):
    with ModbusLvdtEmulator(transport, range_mm=RANGE_MM) as emu:
        context = SensorContext(section="lvdt")
        with ModbusLvdt(config_for(emu, layout, function=function, rate_hz=20), context) as p:
            time_us, mm = collect(p, 1.0)
    truth = emu.truth
    assert 14 <= len(time_us) <= 21                # 20 Hz for 1 s; late wake-ups skip, never burst
    assert len(truth) == len(time_us) and not context.counters
    assert all(r.function == (3 if function == "holding" else 4) for r in truth)
    truth_mm = np.array([r.displacement_mm for r in truth])
    np.testing.assert_allclose(mm, truth_mm, atol=RESOLUTION_MM[layout])
    assert np.ptp(mm) > 0.05, "the value must follow the simulator, not a constant"
    error_us = time_us - np.array([r.time_us for r in truth])
    assert np.median(np.abs(error_us)) <= 1000, f"time error {np.median(error_us)} µs"


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_timeouts_and_exceptions_are_counted_retried_and_never_become_values(transport):
    with ModbusLvdtEmulator(transport, exceptions=0.1, timeouts=0.1, seed=7) as emu:
        context = SensorContext(section="lvdt")
        config = config_for(emu, "float32", rate_hz=20, timeout_s=0.15, retries=1)
        with ModbusLvdt(config, context) as plugin:
            time_us, mm = collect(plugin, 2.0)
    truth = emu.truth
    injected = {s: sum(r.status == s for r in truth) for s in ("exception", "timeout")}
    assert injected["exception"] >= 2 and injected["timeout"] >= 2
    assert context.counters.get("modbus_exception", 0) == injected["exception"]
    ok = [r.displacement_mm for r in truth if r.status == "ok"]
    stored = in_order_subset(mm, ok)
    # a good reply that came too late on a loaded machine is a counted timeout, never a value
    late_ok = len(ok) - len(stored)
    assert context.counters.get("timeout", 0) == injected["timeout"] + late_ok
    assert late_ok <= 2
    assert np.all(np.diff(time_us) > 0)
    assert plugin.missed_polls == plugin.polls - len(mm)


def test_late_rtu_replies_are_never_taken_for_the_next_request():
    with ModbusLvdtEmulator("rtu", late=0.15, late_by_s=0.12, seed=3) as emu:
        context = SensorContext(section="lvdt")
        config = config_for(emu, "float32", rate_hz=10, timeout_s=0.1, retries=0)
        with ModbusLvdt(config, context) as plugin:
            _, mm = collect(plugin, 2.0)
    late = sum(r.status == "late" for r in emu.truth)
    ok = [r.displacement_mm for r in emu.truth if r.status == "ok"]
    assert late >= 2 and context.counters["timeout"] >= late
    stored = in_order_subset(mm, ok)            # no value shifted by one request
    assert len(ok) - len(stored) == context.counters["timeout"] - late <= 2


def test_unreachable_module_is_a_fault_retried_with_backoff_not_a_flood():
    with ModbusLvdtEmulator("tcp") as emu:
        port = emu.port
    context = SensorContext(section="lvdt")
    plugin = ModbusLvdt(ModbusLvdt.Config(port=port, timeout_s=0.1, rate_hz=20), context)
    assert len(plugin.read(0.3)) == 0                    # the first connect fails
    assert len(plugin.read(1.6)) == 0                    # 32 polls, but tries at 0.5, 1.5 s
    assert 2 <= context.counters["connect"] <= 4         # a flood would be ~38
    plugin.close()
    with ModbusLvdtEmulator("tcp", port=port) as emu:    # the module comes back
        mm: list[float] = []
        deadline = time.monotonic() + 10.0               # backoff is capped well below this
        while len(mm) < 5 and time.monotonic() < deadline:
            mm.extend(plugin.read(0.5).values.get("displacement_mm", []))
    assert len(mm) >= 5


def test_config_is_strict():
    with pytest.raises(pydantic.ValidationError):
        ModbusLvdt.Config(datatype="float64")
    with pytest.raises(pydantic.ValidationError):
        ModbusLvdt.Config(slave=1)
    with pytest.raises(pydantic.ValidationError, match="serial device"):
        ModbusLvdt.Config(transport="rtu", port=502)
    with pytest.raises(pydantic.ValidationError, match="TCP port"):
        ModbusLvdt.Config(transport="tcp", port="/dev/ttyUSB0")


@pytest.mark.parametrize("args", [["--tcp", "0"], ["--rtu-pty"]])
def test_command_line_emulator(args, tmp_path):
    truth = tmp_path / "truth.csv"
    proc = subprocess.Popen([sys.executable, "-m", "plugins.emulators.modbus_lvdt", *args,
                             "--baudrate", "115200", "--truth", str(truth)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        if args[0] == "--tcp":
            config = ModbusLvdt.Config(port=int(port), rate_hz=20, **LAYOUTS["uint16"])
        else:
            config = ModbusLvdt.Config(transport="rtu", port=port, baudrate=115200, rate_hz=20,
                                       **LAYOUTS["uint16"])
        with ModbusLvdt(config, SensorContext(section="lvdt")) as plugin:
            _time_us, mm = collect(plugin, 1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert len(mm) >= 15 and np.all((mm >= 0) & (mm <= 50))
    assert len(truth.read_text().splitlines()) == len(mm) + 1


def test_module_import_stays_light():
    code = "import sys, plugins.lvdt_modbus; sys.exit('pymodbus' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_rate_is_kept_without_bursts_after_a_stall():
    with ModbusLvdtEmulator("tcp") as emu, \
            ModbusLvdt(config_for(emu, "uint16", rate_hz=10), SensorContext("lvdt")) as p:
        p.read(0.3)
        time.sleep(0.5)                      # the engine was busy: no catch-up burst
        time_us = p.read(0.5).time_us
    # A catch-up burst would poll ~10 times back to back (gaps of ~1 ms on loopback); a loaded
    # machine only delays single wake-ups, so gaps stay well above a quarter period.
    assert 3 <= len(time_us) <= 6
    assert np.all(np.diff(time_us) > 25_000)
