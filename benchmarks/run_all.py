"""Run every benchmark in this folder and print their tables (`make bench`).

Each benchmark is a script printing its own table; pass --quick to run the short versions.
This machine is noisy (2 cores): the scripts quote medians and ratios measured in one run.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ORDER = ["render", "store", "detect", "bayer", "detector_systematics", "calibration_models",
         "burst_sigma", "accuracy", "graph_variants", "pipeline_accuracy", "blind_accuracy", "sensitivity", "yaw_prior",
         "incremental", "ingest", "series_ingest", "memory", "soak", "serve", "longterm_serve",
         "faults", "s3_store", "cluster", "fleet"]


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    scripts = [here / f"{name}.py" for name in ORDER if (here / f"{name}.py").exists()]
    scripts += sorted(p for p in here.glob("*.py") if p.stem not in ORDER and p.stem != "run_all")
    failed = []
    for script in scripts:
        print(f"\n=== {script.name} {' '.join(argv)} ===", flush=True)
        t0 = time.monotonic()
        rc = subprocess.call([sys.executable, str(script), *argv])
        print(f"--- {script.name}: exit {rc}, {time.monotonic() - t0:.0f} s", flush=True)
        if rc:
            failed.append(script.name)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
