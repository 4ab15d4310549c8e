"""Peak memory of `hivbdm import` and `hivbdm process` on a small and a large archive.

Memory must not grow with the campaign: import and processing stream frames capture by
capture. Each command runs in its own process; its peak RSS comes from wait4's rusage.
Archives are the longterm-6d scenario at 1 frame per capture (full 2592x2048 frames).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_measured(args: list[str]) -> tuple[float, float]:
    """Run `hivbdm ARGS`; return (peak RSS MiB of that process, seconds)."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise SystemExit(f"hivbdm {' '.join(args)} failed: {proc.stderr.read().decode()[-2000:]}")
    return usage.ru_maxrss / 1024.0, time.monotonic() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sizes", type=int, nargs=2, default=(50, 400), help="captures of the two archives")
    p.add_argument("--quick", action="store_true", help="20 and 80 captures")
    args = p.parse_args()
    sizes = (20, 80) if args.quick else tuple(args.sizes)
    work = Path(tempfile.mkdtemp(prefix="hivbdm-mem-"))
    rows = []
    try:
        for n in sizes:
            archive, store = work / f"a{n}", work / f"s{n}.zarr"
            _, t_sim = run_measured(["simulate", "longterm-6d", "--captures", str(n), "--frames", "1",
                                     "--out", str(archive)])
            rss_imp, t_imp = run_measured(["import", str(archive), "--store", str(store)])
            rss_proc, t_proc = run_measured(["process", "--store", str(store), "--method", "target"])
            rows.append((n, t_sim / n, n / t_imp, rss_imp, t_imp, rss_proc, t_proc))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"{'captures':>8} {'render s/frame':>15} {'import fr/s':>12} {'import peak MiB':>16} "
          f"{'process peak MiB':>17} {'process s':>10}")
    for n, ts, fps, ri, ti, rp, tp in rows:
        print(f"{n:>8} {ts:>15.2f} {fps:>12.1f} {ri:>16.0f} {rp:>17.0f} {tp:>10.1f}")
    (n0, *_, ri0, _, rp0, _), (n1, *_, ri1, _, rp1, _) = rows
    print(f"peak RSS ratio {n1} vs {n0} captures: import {ri1 / ri0:.2f}, process {rp1 / rp0:.2f} "
          f"(goal: within 1.20)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
