"""The crash soak (benchmarks/soak.py --quick): kill -9 during acquisition, import and processing."""

from __future__ import annotations

import re
import subprocess
import sys

from tests.conftest import ROOT, with_prefect_api


def test_quick_soak_loses_changes_and_duplicates_nothing():
    # its `hivbdm process` runs on one standing Prefect server, not a temporary one each
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--quick"],
                          capture_output=True, text=True, check=False, timeout=900, cwd=ROOT,
                          env=with_prefect_api())                  # timeout: a hang, not a speed
    # (how long the soak takes is a benchmark figure: benchmarks/soak.py prints it)
    assert done.returncode == 0, done.stdout + done.stderr
    header, rows, kills = None, [], {}
    for line in done.stdout.splitlines():
        m = re.match(r"(\w+) \(.*\): (\d+) kills, (\d+) failed runs", line)
        if m:
            kills[m[1]] = int(m[2])
            assert m[3] == "0", line
        cells = [c.strip() for c in line.strip("|").split("|")] if line.startswith("|") else None
        if cells and cells[0] == "group":
            header = cells
        elif cells and header and cells[0] != "---":
            rows.append(dict(zip(header, cells, strict=True)))
    assert set(kills) == {"acquisition", "import", "processing"}
    assert all(n >= 3 for n in kills.values()), kills
    groups = {r["group"] for r in rows}
    assert {"raw/camera", "raw/tilt", "raw/lvdt", "detections", "results/tilt", "(vs clean)"} <= groups
    for r in rows:
        for col in ("lost", "changed", "duplicates", "unreadable"):
            assert r[col] == "0", (r, done.stdout)
    assert int(next(r for r in rows if r["group"] == "raw/camera")["rows"]) > 0
