"""Series sensors through the acquisition engine, against the emulators' truth.

    python benchmarks/series_ingest.py [--quick] [--seconds S]

The CX-1 (pty and TCP, 100 Hz) and the Modbus LVDT (TCP and RTU over a pty pair,
10 Hz) run through ``pipeline.acquisition._engine.Acquisition`` into a campaign store for S seconds
(20; ``--quick`` 5), clean and with faults injected. Reported per run: samples/s stored,
good lines/replies the device sent while connected but that were not stored (lost), stored
twice (duplicated), faults injected vs counted in the store's event log, and the time error
of stored stamps against the truth (median, p95, max of |error|): the instant the CX-1
emulator sampled the line's value, the instant the Modbus emulator handled the request.

Each emulator runs in its own process, as a device would; the engine, the plugins and the
store share this one. The camera beside these sensors is measured by benchmarks/ingest.py
(its engine run).
"""

from __future__ import annotations

import argparse
import csv
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.acquisition import Acquisition
from pipeline.core import Series
from plugins.base import SensorContext
from plugins.cx1 import CX1Tilt
from plugins.lvdt_modbus import ModbusLvdt
from stores import CampaignStore

IN_FLIGHT_US = 100_000        # a line sent this shortly before an unplug may die with the port


def quantiles_us(error_us: np.ndarray) -> str:
    """median / p95 / max of |error| in µs."""
    if len(error_us) == 0:
        return "-"
    e = np.abs(error_us)
    return f"{np.median(e):.0f} / {np.quantile(e, 0.95):.0f} / {e.max():.0f}"


def match_lines(stored: Series, truth: list) -> list:
    """The truth line of each stored tilt sample: the next one in order with equal printed values.

    Matching in order (not by nearest time) keeps a slowly varying signal, whose printed
    values repeat for a few lines, from pairing two samples with one line.
    """
    key = [(round(t.tilt_x_deg, 4), round(t.tilt_y_deg, 4)) for t in truth]
    out, j = [], 0
    for x, y in zip(stored.variables["tilt_x_deg"], stored.variables["tilt_y_deg"]):
        want = (round(float(x), 4), round(float(y), 4))
        k = j
        while k < len(truth) and key[k] != want:
            k += 1
        if k == len(truth):
            out.append(None)            # a value the emulator never sent
            continue
        out.append(truth[k])
        j = k + 1
    return out


def rate_hz(time_us: np.ndarray) -> float:
    """Samples per second over the stored span."""
    span_s = (time_us[-1] - time_us[0]) / 1e6 if len(time_us) > 1 else 0.0
    return (len(time_us) - 1) / span_s if span_s > 0 else 0.0


def run_engine(series: dict, store, seconds: float) -> None:
    """The engine with series sensors only, stopped after ``seconds``."""
    stop = threading.Event()
    threading.Timer(seconds, stop.set).start()
    Acquisition(None, series, store, burst_frames=1, burst_fps=1, every_s=1, captures=None,
                stop_event=stop).run()


def spawn(module: str, *args: str) -> tuple[subprocess.Popen, str]:
    """An emulator in its own process (as a real device is); returns it and its address."""
    proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    return proc, proc.stdout.readline().strip()


def finish(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=30)


def read_truth(path: Path) -> list[SimpleNamespace]:
    """An emulator's truth CSV as records with float fields."""
    with open(path, newline="") as fh:
        return [SimpleNamespace(**{k: (v if k == "status" else float(v) if v else np.nan)
                                   for k, v in row.items()}) for row in csv.DictReader(fh)]


def cx1_run(transport: str, faulty: bool, seconds: float, workdir: Path) -> dict:
    truth_path = workdir / f"cx1-{transport}-{faulty}.csv"
    where = ["--pty", "--link", str(workdir / "ttyCX1")] if transport == "pty" else ["--tcp", "0"]
    faults = (["--garbage", "0.01", "--drop", "0.01", "--bad-checksum", "0.005",
               "--disconnect-every", f"{seconds / 2.5:g}"] if faulty else [])
    proc, url = spawn("plugins.emulators.cx1", *where, "--rate", "100", *faults, "--seed", "11",
                      "--truth", str(truth_path))
    store = CampaignStore.create(workdir / f"cx1-{transport}-{faulty}.zarr")
    try:
        plugin = CX1Tilt(CX1Tilt.Config(port=url), SensorContext("tilt"))
        run_engine({"tilt": plugin}, store, seconds)
    finally:
        finish(proc)
    truth = read_truth(truth_path)
    disconnects = [t.time_us for t in truth if t.status == "disconnect"]
    lines = [t for t in truth if t.status != "disconnect"]
    stored = store.read_series("tilt")
    matched = match_lines(stored, [t for t in lines if t.status == "ok"])
    known = [t for t in matched if t is not None]
    lo, hi = known[0].time_us, known[-1].time_us
    window = [t for t in lines if lo <= t.time_us <= hi]
    got = {t.time_us for t in known}
    lost = [t for t in window if t.status == "ok" and t.time_us not in got]
    stored_t = np.sort(np.array(list(got)))

    def in_reconnect(t) -> bool:
        """Sent after an unplug and before the first line stored after it."""
        before = [d for d in disconnects if d <= t.time_us]
        if not before:
            return False
        first_after = stored_t[np.searchsorted(stored_t, before[-1])]
        return t.time_us < first_after

    near_cut = sum(1 for t in lost if in_reconnect(t))
    in_flight = sum(1 for t in lost if any(0 < d - t.time_us <= IN_FLIGHT_US for d in disconnects))
    counts = store.event_counts().get("tilt", {})
    injected = sum(t.status in ("garbage", "bad_checksum") for t in window)
    counted = counts.get("garbled", 0) + counts.get("checksum", 0)
    error = np.array([s - t.sample_us for s, t in zip(stored.time_us, matched) if t])
    return {
        "run": f"cx1 {transport} {'faults' if faulty else 'clean'}",
        "rate": rate_hz(stored.time_us),
        "lost": f"{len(lost)} ({near_cut} while reconnecting, {in_flight} in flight at an unplug)",
        "dup": len(known) - len(got) + (len(matched) - len(known)),
        "faults": f"{injected} / {counted} (+{counts.get('disconnect', 0)} disconnects of "
                  f"{len(disconnects)})",
        "error": quantiles_us(error),
    }


def lvdt_run(transport: str, faulty: bool, seconds: float, workdir: Path) -> dict:
    truth_path = workdir / f"lvdt-{transport}-{faulty}.csv"
    where = ["--tcp", "0"] if transport == "tcp" else ["--rtu-pty", "--baudrate", "115200"]
    faults = ["--exceptions", "0.02", "--timeouts", "0.02"] if faulty else []
    proc, port = spawn("plugins.emulators.modbus_lvdt", *where, *faults, "--seed", "11",
                       "--truth", str(truth_path))
    store = CampaignStore.create(workdir / f"lvdt-{transport}-{faulty}.zarr")
    try:
        conn = ({"port": int(port)} if transport == "tcp" else
                {"transport": "rtu", "port": port, "baudrate": 115200})
        plugin = ModbusLvdt(ModbusLvdt.Config(**conn, register=2, datatype="float32",
                                              rate_hz=10, timeout_s=0.1), SensorContext("lvdt"))
        run_engine({"lvdt": plugin}, store, seconds)
    finally:
        finish(proc)
    truth = read_truth(truth_path)
    stored = store.read_series("lvdt")
    good = [r for r in truth if r.status == "ok"]
    counts = store.event_counts().get("lvdt", {})
    injected = sum(r.status != "ok" for r in truth)
    counted = counts.get("timeout", 0) + counts.get("modbus_exception", 0)
    index, j = [], 0
    for value in stored.variables["displacement_mm"]:       # each stored value answers a later request
        while j < len(good) and abs(good[j].displacement_mm - value) > 1e-5:
            j += 1
        index.append(j)
        j += 1
    alien = sum(i >= len(good) for i in index)
    error = np.array([t - good[i].time_us for t, i in zip(stored.time_us, index)
                      if i < len(good)])
    return {
        "run": f"lvdt {transport} {'faults' if faulty else 'clean'}",
        "rate": rate_hz(stored.time_us),
        "lost": f"{len(good) - len(stored) + alien}"
                + (f" ({alien} VALUES NOT SENT)" if alien else ""),
        "dup": len(stored) - len(np.unique(stored.time_us)),
        "faults": f"{injected} / {counted}",
        "error": quantiles_us(error),
    }


def series_table(seconds: float, workdir: Path) -> str:
    rows = [cx1_run(t, f, seconds, workdir) for t in ("pty", "tcp") for f in (False, True)]
    rows += [lvdt_run(t, f, seconds, workdir) for t in ("tcp", "rtu") for f in (False, True)]
    head = ("| run | stored samples/s | good not stored | duplicated | faults injected / "
            "counted | stamp − truth µs: median / p95 / max |\n|---|---|---|---|---|---|")
    body = "\n".join(f"| {r['run']} | {r['rate']:.1f} | {r['lost']} | {r['dup']} | "
                     f"{r['faults']} | {r['error']} |" for r in rows)
    return f"{head}\n{body}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seconds", type=float)
    args = parser.parse_args(argv)
    seconds = args.seconds or (5.0 if args.quick else 20.0)
    with tempfile.TemporaryDirectory(prefix="series-bench-") as tmp:
        print(f"series sensors through the engine, {seconds:g} s per run\n")
        print(series_table(seconds, Path(tmp)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
