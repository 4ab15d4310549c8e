"""A rehearsal rig: the GigE camera, CX-1 and Modbus LVDT emulators playing one scenario.

Each emulator runs in its own process on loopback. The camera advances one scenario capture
per burst (AcquisitionStart); the CX-1 and the LVDT play capture k during the slot
``[start + k·P, start + (k+1)·P)``, so an acquisition bursting every P seconds from ``start``
sees one coherent capture on all three devices. Leaving the context stops them all.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

READY_TIMEOUT_S = 600.0


def _spawn(args: list[str], ready, log: Path) -> tuple[subprocess.Popen, str]:
    """Start ``python -m ARGS``; return it with the first stdout line that ``ready`` accepts."""
    with open(log, "w") as err:   # the child keeps its own copy of the descriptor
        proc = subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE,
                                stderr=err, text=True, start_new_session=True)
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"emulator {args[0]} exited with {proc.wait()}; see {log}")
        if ready(line.strip()):
            return proc, line.strip()
    stop(proc)
    raise RuntimeError(f"emulator {args[0]} not ready within {READY_TIMEOUT_S:.0f} s")


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM (emulators write their truth on exit), then SIGKILL if it lingers."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@dataclass
class Rig:
    """Connection details of the running emulators and where their truth goes."""

    camera_address: str
    cx1_url: str
    modbus_port: int
    start_us: int
    capture_period_s: float
    camera_truth: Path
    cx1_truth: Path
    lvdt_truth: Path
    procs: list[subprocess.Popen] = field(default_factory=list)

    def close(self) -> None:
        for proc in reversed(self.procs):
            stop(proc)
        self.procs.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_rig(scenario: str, workdir: Path, *, captures: int, frames_per_capture: int,
              capture_period_s: float, seed: int = 0, noise: str | None = None,
              lead_s: float = 3.0, color: str = "mono") -> Rig:
    """Start the three emulators; the series slots begin ``lead_s`` after they are all ready.

    ``color`` (a ``camera.color`` value: ``mono``, ``bayer_rg``...) makes the camera a colour one
    serving the scenario's Bayer mosaics in that pattern's BayerXX8/BayerXX12 formats.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    common = ["--scenario", scenario, "--seed", str(seed)]
    procs: list[subprocess.Popen] = []
    try:
        cam_args = ["plugins.emulators.gige_camera", *common, "--captures", str(captures),
                    "--frames-per-capture", str(frames_per_capture), "--cache", str(workdir / "renders"),
                    "--truth", str(workdir / "camera-truth.jsonl")]
        if noise:
            cam_args += ["--noise", noise]
        if color != "mono":
            cam_args += ["--color", color]
        cam, line = _spawn(cam_args, lambda s: s.startswith("{") and json.loads(s).get("event") == "ready",
                           workdir / "gige-emulator.log")
        procs.append(cam)
        start_us = time.time_ns() // 1000 + int(lead_s * 1e6)
        slots = ["--capture-period", str(capture_period_s), "--start-us", str(start_us)]
        cx1, cx1_url = _spawn(["plugins.emulators.cx1", "--tcp", "0", "--rate", "100", *common, *slots,
                               "--truth", str(workdir / "cx1-truth.csv")], lambda s: bool(s),
                              workdir / "cx1-emulator.log")
        procs.append(cx1)
        mb, mb_port = _spawn(["plugins.emulators.modbus_lvdt", "--tcp", "0", *common, *slots,
                              "--truth", str(workdir / "lvdt-truth.csv")], lambda s: bool(s),
                             workdir / "modbus-emulator.log")
        procs.append(mb)
    except BaseException:
        for p in reversed(procs):
            stop(p)
        raise
    return Rig(camera_address=json.loads(line)["address"], cx1_url=cx1_url,
               modbus_port=int(str(mb_port).rsplit(":", 1)[-1]), start_us=start_us,
               capture_period_s=capture_period_s, camera_truth=workdir / "camera-truth.jsonl",
               cx1_truth=workdir / "cx1-truth.csv", lvdt_truth=workdir / "lvdt-truth.csv", procs=procs)


def served_captures(camera_truth: Path) -> dict[int, int]:
    """Camera timestamp (µs) → scenario capture, from the camera emulator's truth log."""
    out = {}
    for line in camera_truth.read_text().splitlines():
        rec = json.loads(line)
        if "capture" in rec and "camera_time_ns" in rec:
            out[int(rec["camera_time_ns"]) // 1000] = int(rec["capture"])
    return out
