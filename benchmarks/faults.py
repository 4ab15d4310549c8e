"""Every fault at once under `hivbdm campaign serve`, on the emulated devices (real protocols on
loopback), against a fault-free run of the same length.

The rig: the GigE camera emulator (Aravis fake camera on 127.0.0.1, scenario table4-x, 0.1% of
GVSP packets dropped), the CX-1 emulator on a pseudo-terminal (1% of lines garbled: half with
noise bytes in front, half with a wrong checksum) and the Modbus TCP LVDT emulator (1% of
requests never answered). Serve runs in a subprocess with its own HIVBDM_HOME (its own Prefect
server) and its store on a tmpfs mounted here (root: a real full disk; without root the disk
fault is skipped and says so), bursts of 2 frames every ``--every`` s, method ``target``.
Its acquisition thread stops after ``--captures`` bursts (as in benchmarks/longterm_serve.py)
so that "every capture processed" has an end; serve is stopped once every frame is detected
and every capture is in the current result.

Faults, at fixed fractions of the run (``--captures × --every`` seconds):
- 15%: the host clock steps +2 s, at 55% −2 s. Emulated: serve's WallClock source (the wall
  clock the engine stamps with) reads an offset from a file this script writes; stepping the
  real clock needs root and would disturb the machine's other jobs.
- 20%: the camera is unplugged (its emulator process stopped) for ``--unplug`` s, then started
  again with the same camera clock (``--boot-ns``), like a cable pulled and put back.
- 40%: serve's Prefect server is SIGKILLed (its process group); serve must restart it; while it
  is down a frame chunk committed after the kill (not yet detected) gets one bit flipped.
- 65%: the store's filesystem is filled (a file taking every free byte) for ``--disk-full`` s.

The table: per fault, injected (from the emulators' truth logs and this script), detected
(events in the store) and counted (`hivbdm campaign status` output); acquisition's committed
frame rate (frames stored per second of wall time, from serve's "capture C: N frames committed"
lines) against the fault-free run, outside the unplugged and disk-full windows; captures and
frames processed once / twice / never.

    python benchmarks/faults.py            # 240 captures, a burst every 3 s (12 min + reference)
    python benchmarks/faults.py --quick    # 30 captures, shorter unplug and disk fault
    python benchmarks/faults.py --captures 1200 --reference-captures 300   # the hour (+ 15 min)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.campaign._server import read_server_file
from stores import CampaignStore

SCENARIO = "table4-x"
COMMIT = re.compile(r"^capture (\d+): (\d+) frames committed")
LVDT_RANGE_MM = (0.0, 50.0)


# ---- the serve subprocess ---------------------------------------------------------------------

def stepped_serve(config: str, captures: int, offset_file: str) -> int:
    """`hivbdm campaign serve CONFIG`: acquisition bounded to ``captures`` bursts, its WallClock
    reading the host clock plus the offset (s) written in ``offset_file`` (an emulated step)."""
    import pipeline.acquisition._wallclock as wallclock
    import pipeline.campaign._serve as serve_module

    path = Path(offset_file)
    cache = {"at": 0.0, "us": 0}

    def offset_us() -> int:
        now = time.monotonic()
        if now - cache["at"] > 0.1:
            cache["at"] = now
            try:
                cache["us"] = int(float(path.read_text() or 0) * 1e6)
            except (OSError, ValueError):
                pass
        return cache["us"]

    base_init = wallclock.WallClock.__init__

    def init(self, source=wallclock.host_time_us, **kwargs):
        base_init(self, lambda: source() + offset_us(), **kwargs)

    wallclock.WallClock.__init__ = init
    acquire = serve_module.run_acquisition
    serve_module.run_acquisition = lambda **kw: acquire(**{**kw, "captures": captures})
    from pipeline.cli import main

    return main(["campaign", "serve", config])


class Serve:
    def __init__(self, config: Path, home: Path, captures: int, offset_file: Path):
        self.log = open(config.parent / "serve.log", "a", buffering=1)   # noqa: SIM115
        env = {**os.environ, "HIVBDM_HOME": str(home), "PYTHONPATH": str(ROOT)}
        env.pop("PREFECT_API_URL", None)
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--_serve", str(config), str(captures),
             str(offset_file)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=env, cwd=ROOT)
        self.lines: list[tuple[float, str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append((time.time(), line.rstrip("\n")))
            self.log.write(f"{time.time():.1f} {line}")

    def wait_for(self, pattern: str, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.poll() is None:
            for t, line in list(self.lines):
                if re.search(pattern, line):
                    return t
            time.sleep(0.2)
        return None

    def commits(self) -> dict[int, tuple[float, int]]:
        out = {}
        for t, line in list(self.lines):
            if m := COMMIT.match(line):
                out.setdefault(int(m.group(1)), (t, int(m.group(2))))
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# ---- emulators --------------------------------------------------------------------------------

def spawn(args: list[str], log: Path, ready) -> tuple[subprocess.Popen, str]:
    with open(log, "a") as err:
        proc = subprocess.Popen([sys.executable, "-m", *args], stdout=subprocess.PIPE, stderr=err,
                                text=True, start_new_session=True, cwd=ROOT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise SystemExit(f"emulator {args[0]} exited with {proc.wait()}; see {log}")
        if ready(line.strip()):
            threading.Thread(target=proc.stdout.read, daemon=True).start()   # drain
            return proc, line.strip()
    raise SystemExit(f"emulator {args[0]} not ready")


def stop_proc(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Rig:
    """Camera, CX-1 (pty) and LVDT (Modbus TCP) emulators, with or without faults."""

    def __init__(self, work: Path, faults: bool, ring_captures: int):
        self.work, self.faults = work, faults
        self.cam_args = ["plugins.emulators.gige_camera", "--scenario", SCENARIO, "--captures",
                         str(ring_captures), "--frames-per-capture", "2", "--cache",
                         str(work.parent / "renders"), "--truth", str(work / "camera-truth.jsonl")]
        if faults:
            self.cam_args += ["--lost-ratio", "0.001"]
        self.camera, _ = spawn(self.cam_args, work / "gige.log", self._cam_ready)
        self.boot_ns = self._boot_ns()
        cx1 = ["plugins.emulators.cx1", "--pty", "--link", str(work / "ttyCX1"), "--rate", "100",
               "--scenario", SCENARIO, "--truth", str(work / "cx1-truth.csv")]
        mb = ["plugins.emulators.modbus_lvdt", "--tcp", "0", "--scenario", SCENARIO,
              "--truth", str(work / "lvdt-truth.csv")]
        if faults:
            cx1 += ["--garbage", "0.005", "--bad-checksum", "0.005"]
            mb += ["--timeouts", "0.01"]
        self.cx1, self.cx1_url = spawn(cx1, work / "cx1.log", bool)
        self.lvdt, port = spawn(mb, work / "lvdt.log", bool)
        self.modbus_port = int(port.rsplit(":", 1)[-1])

    @staticmethod
    def _cam_ready(line: str) -> bool:
        return line.startswith("{") and json.loads(line).get("event") == "ready"

    def _boot_ns(self) -> int:
        for line in (self.work / "camera-truth.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec.get("event") == "start":
                boot = int(rec["boot_ns"])
        return boot

    def unplug(self) -> None:
        stop_proc(self.camera)

    def replug(self) -> None:
        self.camera, _ = spawn(self.cam_args + ["--boot-ns", str(self.boot_ns)],
                               self.work / "gige.log", self._cam_ready)

    def close(self) -> None:
        for proc in (self.lvdt, self.cx1, self.camera):
            stop_proc(proc)


def campaign_yaml(rig: Rig, store: Path, every_s: float) -> str:
    from pipeline.simulation import make_scenario

    c = make_scenario(SCENARIO).campaign_dict(oracle=True)    # a live campaign needs intrinsics
    c["name"] = "faults"
    c["store"] = str(store)
    c["camera"].update({"plugin": "gige", "device": "127.0.0.1", "pixel_format": "Mono8",
                        "packet_size": 8192, "frame_timeout_ms": 1000, "reconnect_timeout_s": 2})
    c["camera"]["burst"] = {"frames": 2, "fps": 10}
    c["tilt"].update({"plugin": "cx1", "port": rig.cx1_url, "rate_hz": 100, "units": "deg"})
    low, high = LVDT_RANGE_MM
    c["lvdt"] = {"plugin": "lvdt-modbus", "transport": "tcp", "host": "127.0.0.1",
                 "port": rig.modbus_port, "device_id": 1, "function": "input", "register": 0,
                 "datatype": "uint16", "scale": (high - low) / 65535, "offset": low, "rate_hz": 10}
    c["schedule"] = {"every": f"{every_s:g}s", "process_every": "1h", "debounce": "1s",
                     "batch_resolve_at": None}
    c["processing"] = {"methods": ["target"]}
    return yaml.safe_dump(c, sort_keys=False)


# ---- faults -----------------------------------------------------------------------------------

def kill_prefect_server(home: Path) -> int:
    info = read_server_file(home / "prefect")
    os.killpg(int(info["pid"]), signal.SIGKILL)
    return int(info["pid"])


def flip_newest_chunk(store: Path, after_frame: int) -> int | None:
    """Flip one bit of the newest committed OK frame's chunk past ``after_frame``; its index
    (flagged frames are all zeros: zarr writes no chunk for them)."""
    index = CampaignStore.open(str(store), mode="r").frame_index()
    for i in range(len(index) - 1, after_frame - 1, -1):
        chunk = store / "raw" / "camera" / "frames" / "c" / str(i) / "0" / "0"
        if index.status[i] != 0 or not chunk.exists():
            continue
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0x10
        chunk.write_bytes(bytes(data))
        return i
    return None


def fill_disk(mount: Path) -> Path:
    filler = mount / "filler"
    with open(filler, "wb") as fh:
        block = b"\0" * (1 << 20)
        try:
            while True:
                fh.write(block)
                fh.flush()
        except OSError:
            pass
    return filler


def mount_tmpfs(path: Path, size_mb: int) -> bool:
    if os.geteuid() != 0:
        return False
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
                          check=False, capture_output=True).returncode == 0


# ---- one run ----------------------------------------------------------------------------------

def run(work: Path, *, faults: bool, captures: int, every_s: float, unplug_s: float,
        disk_full_s: float) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    mount = work / "disk"
    size_mb = int(captures * 2 * 4.0 + 300)          # ~3 MB a zstd-1 frame of this scenario
    on_tmpfs = mount_tmpfs(mount, size_mb)
    mount.mkdir(exist_ok=True)
    store, home, offset = mount / "s.zarr", work / "home", work / "clock-offset"
    offset.write_text("0")
    rig = Rig(work, faults, ring_captures=7)
    injected: dict[str, object] = {}
    windows: list[tuple[float, float]] = []
    serve = None
    try:
        cfg = work / "faults.yaml"
        cfg.write_text(campaign_yaml(rig, store, every_s))
        serve = Serve(cfg, home, captures, offset)
        t0 = serve.wait_for(r"^serving campaign", 300)
        if t0 is None:
            raise SystemExit("serve did not start:\n" + "\n".join(x for _, x in serve.lines[-30:]))
        length = captures * every_s
        plan = [] if not faults else [
            (0.15, "clock+"), (0.20, "unplug"), (0.40, "server"), (0.55, "clock-"), (0.65, "disk")]
        for frac, what in plan:
            while time.time() < t0 + frac * length:
                time.sleep(0.2)
            if what == "clock+":
                offset.write_text("2.0")
                injected["clock step"] = "+2 s"
            elif what == "clock-":
                offset.write_text("0")
                injected["clock step"] = "+2 s, −2 s"
            elif what == "unplug":
                a = time.time()
                rig.unplug()
                time.sleep(unplug_s)
                rig.replug()
                windows.append((a, time.time()))
                injected["camera unplug"] = f"{time.time() - a:.0f} s"
            elif what == "server":
                n0 = len(CampaignStore.open(str(store), mode="r").frame_index())
                kill_prefect_server(home)
                injected["Prefect server killed"] = 1
                flipped, deadline = None, time.monotonic() + 30
                while flipped is None and time.monotonic() < deadline:
                    time.sleep(every_s)
                    flipped = flip_newest_chunk(store, n0)
                injected["corrupted chunk"] = 0 if flipped is None else 1
            elif what == "disk":
                if not on_tmpfs:
                    injected["disk full"] = "skipped (needs root for a tmpfs)"
                    continue
                a = time.time()
                filler = fill_disk(mount)
                time.sleep(disk_full_s)
                filler.unlink()
                windows.append((a, time.time()))
                injected["disk full"] = f"{time.time() - a:.0f} s"
        done_acq = serve.wait_for(rf"^capture {captures - 1}: ", length * 3 + 300)
        finished = wait_processed(store, serve, timeout_s=600)
        status = subprocess.run([sys.executable, "-m", "pipeline.cli", "campaign", "status",
                                 str(cfg)], capture_output=True, text=True, cwd=ROOT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False).stdout
        serve.stop()
    finally:
        if serve is not None:
            serve.stop()
        rig.close()
    out = account(store, serve, windows, status)
    out.update(injected=injected, finished=finished, acquired=done_acq is not None,
               truth=emulator_truth(work), on_tmpfs=on_tmpfs, serve_lines=serve.lines)
    if on_tmpfs:
        subprocess.run(["umount", "-l", str(mount)], check=False)
    return out


def wait_processed(store: Path, serve: Serve, timeout_s: float) -> bool:
    """Every frame detected and every capture in the current result of ``target``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and serve.proc.poll() is None:
        s = CampaignStore.open(str(store), mode="r")
        index, det = s.frame_index(), s.read_detections()
        res = s.read_results("target")
        if det is not None and res is not None and len(index):
            caps = set(np.unique(index.capture).tolist())
            if np.isin(np.arange(len(index)), det.frame).all() and \
                    caps <= set(res["capture"].values.tolist()):
                return True
        time.sleep(3)
    return False


def account(store: Path, serve: Serve, windows, status: str) -> dict:
    s = CampaignStore.open(str(store), mode="r")
    index, det = s.frame_index(), s.read_detections()
    frames = det.frame if det is not None else np.zeros(0, int)
    res = s.read_results("target")
    caps = res["capture"].values if res is not None else np.zeros(0, int)
    all_caps = np.unique(index.capture)
    commits = serve.commits()
    times = np.array([t for t, _ in commits.values()])
    nframes = np.array([n for _, n in commits.values()])
    span = (times.max() - times.min()) if len(times) > 1 else float("nan")
    outside = np.ones(len(times), bool)
    excluded_s = 0.0
    for a, b in windows:
        outside &= ~((times >= a) & (times <= b + 1.0))
        excluded_s += b + 1.0 - a
    counts = s.event_counts()
    status_counts = {}
    for line in status.splitlines():
        if m := re.match(r"events (\S+): (.*)", line):
            for part in m.group(2).split(", "):
                kind, n = part.rsplit(" ", 1)
                status_counts[(m.group(1), kind)] = int(n)
    return {
        "frames": len(index), "flagged": int(np.sum(index.status != 0)),
        "frames_ok": int(np.sum(index.status == 0)), "captures": len(all_caps),
        "rate_all": nframes.sum() / span * 60 if len(times) > 1 else float("nan"),
        "rate_outside": nframes[outside].sum() / max(span - excluded_s, 1e-9) * 60
        if len(times) > 1 else float("nan"),
        "excluded_s": excluded_s,
        "det_twice": int(len(frames) - len(np.unique(frames))),
        "det_never": int(np.sum(~np.isin(np.arange(len(index)), frames))),
        "res_twice": int(len(caps) - len(np.unique(caps))),
        "res_never": int(np.sum(~np.isin(all_caps, caps))),
        "events": counts, "status": status_counts, "status_text": status,
    }


def emulator_truth(work: Path) -> dict:
    out = {}
    path = work / "cx1-truth.csv"
    if path.exists():
        with open(path) as fh:
            rows = list(csv.DictReader(fh))
        out["cx1_garbage"] = sum(r.get("status") == "garbage" for r in rows)
        out["cx1_bad_checksum"] = sum(r.get("status") == "bad_checksum" for r in rows)
        out["cx1_lines"] = len(rows)
    path = work / "lvdt-truth.csv"
    if path.exists():
        with open(path) as fh:
            rows = list(csv.DictReader(fh))
        out["modbus_timeouts"] = sum(r.get("status") == "timeout" for r in rows)
        out["modbus_requests"] = len(rows)
    return out


# ---- the table --------------------------------------------------------------------------------

def fault_rows(r: dict) -> list[tuple[str, str, str, str]]:
    ev, st, tr, inj = r["events"], r["status"], r["truth"], r["injected"]

    def n(section, *kinds):
        return sum(ev.get(section, {}).get(k, 0) for k in kinds)

    def c(section, *kinds):
        return sum(st.get((section, k), 0) for k in kinds)

    def both(section, *kinds):
        return f"{n(section, *kinds)}", f"{c(section, *kinds)}"

    other = [k for k in ev.get("tilt", {}) if k not in ("connect", "disconnect", "checksum")]
    return [
        ("CX-1 bad checksum (0.5%)", f"{tr.get('cx1_bad_checksum', '?')} of {tr.get('cx1_lines', '?')}",
         *both("tilt", "checksum")),
        ("CX-1 noise bytes (0.5%)", f"{tr.get('cx1_garbage', '?')} of {tr.get('cx1_lines', '?')}",
         *both("tilt", *other)),
        ("Modbus timeouts (1%)", (f"{tr.get('modbus_timeouts', '?')} of "
         f"{tr.get('modbus_requests', '?')}"), *both("lvdt", "timeout")),
        ("camera unplugged", inj.get("camera unplug", "-"), *both("camera", "disconnect")),
        ("GVSP packet loss (0.1%)", "0.1% of packets", *both("camera", "incomplete", "skipped")),
        ("Prefect server killed", str(inj.get("Prefect server killed", "-")),
         *(f"{a} / {b}" for a, b in zip(both("process", "server_lost"),
                                       both("process", "server_restored")))),
        ("host clock step ±2 s", inj.get("clock step", "-"), *both("acquisition", "clock_step")),
        ("disk full", inj.get("disk full", "-"),
         *(f"{a} / {b}" for a, b in zip(both("acquisition", "disk_full"),
                                       both("acquisition", "disk_resumed")))),
        ("corrupted frame chunk", str(inj.get("corrupted chunk", "-")),
         *both("camera", "corrupt_frame")),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--captures", type=int)
    ap.add_argument("--every", type=float, default=3.0)
    ap.add_argument("--unplug", type=float)
    ap.add_argument("--disk-full", type=float)
    ap.add_argument("--no-reference", action="store_true", help="skip the fault-free run")
    ap.add_argument("--reference-captures", type=int,
                    help="bursts of the fault-free run (default: --captures); it gives a rate only")
    ap.add_argument("--keep", type=Path, help="work folder to keep (default: a temporary one)")
    ap.add_argument("--_serve", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._serve:
        return stepped_serve(args._serve[0], int(args._serve[1]), args._serve[2])
    captures = args.captures or (30 if args.quick else 240)
    unplug_s = args.unplug if args.unplug is not None else (10.0 if args.quick else 30.0)
    disk_s = args.disk_full if args.disk_full is not None else (8.0 if args.quick else 20.0)
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="hivbdm-faults-")
    work = args.keep or Path(tmp.name)
    t_start = time.time()
    with_faults = run(work / "faults", faults=True, captures=captures, every_s=args.every,
                      unplug_s=unplug_s, disk_full_s=disk_s)
    ref_captures = args.reference_captures or captures
    ref = None if args.no_reference else run(work / "reference", faults=False, captures=ref_captures,
                                             every_s=args.every, unplug_s=0, disk_full_s=0)
    print(f"\nall faults at once under campaign serve: {captures} captures, a burst of 2 frames "
          f"every {args.every:g} s, method target (fault-free run: {ref_captures} captures); "
          f"{time.time() - t_start:.0f} s wall")
    print(f"{'fault':<26} {'injected':>22} {'detected (store)':>17} {'counted (status)':>17}")
    for name, inj, det, cnt in fault_rows(with_faults):
        print(f"{name:<26} {inj:>22} {det:>17} {cnt:>17}")
    r = with_faults
    print(f"\n{'':<44} {'faults':>10} {'fault-free':>11}")
    rr = ref or {}

    def row(label, key, fmt="{:.1f}"):
        a = fmt.format(r[key]) if key in r else "-"
        b = fmt.format(rr[key]) if key in rr else "-"
        print(f"{label:<44} {a:>10} {b:>11}")

    row("frames committed", "frames", "{}")
    row("  of which flagged (incomplete, lost)", "flagged", "{}")
    row("committed frames / min, whole run", "rate_all")
    row("committed frames / min, outside unplug+disk", "rate_outside")
    row("  seconds excluded", "excluded_s", "{:.0f}")
    row("frames detected twice", "det_twice", "{}")
    row("frames never detected", "det_never", "{}")
    row("captures in the result twice", "res_twice", "{}")
    row("captures missing from the result", "res_never", "{}")
    if ref:
        ratio = r["rate_outside"] / ref["rate_all"]
        print(f"committed rate outside the unplugged/disk-full time vs fault-free: {ratio:.3f}")
    if not r["finished"]:
        print("NOT every capture was processed before the timeout")
    (work / "faults-serve.log").write_text("\n".join(x for _, x in r["serve_lines"]))
    print(f"serve's output: {work / 'faults-serve.log'}" if args.keep else "")
    print("\ncampaign status at the end of the faults run:\n" + r["status_text"])
    bad = r["det_twice"] or r["det_never"] or r["res_twice"] or r["res_never"] or not r["finished"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
