"""benchmarks/blind_accuracy.py --quick: a blind archive (no intrinsics, no noise settings)
goes through simulate → import (calibration) → process three ways and the table says so."""


import pytest

pytest.importorskip("gtsam")

from benchmarks import blind_accuracy as B


def test_quick_blind_benchmark_prints_before_after_and_oracle(prefect_harness, capsys, tmp_path):
    B.main(["--quick", "--save", str(tmp_path)])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ")]
    graph = {line.split("|")[1].strip(): line for line in rows if line.split("|")[2].strip() == "graph"}
    assert set(graph) == {"before", "after", "oracle (truth given)"}
    for line in graph.values():
        cells = [c.strip() for c in line.split("|")]
        assert cells[3] == "3/3" and "nan" not in line       # every capture solved, with σ
    assert "graph (after) RMSE / oracle graph RMSE" in out
    # the saved campaign gives back the same table without simulating anything
    assert [p.name for p in tmp_path.glob("*.npz")] == ["table4-x-1.npz"]
    assert B.main(["--merge", str(tmp_path)]) == 0
    merged = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("| ")]
    assert [line for line in merged.splitlines() if line.startswith("| ")] == table
    assert B.main(["--merge", str(tmp_path / "none")]) == 2


def test_paired_ratio_pools_squares_and_bootstraps_whole_campaigns():
    import numpy as np

    rng = np.random.default_rng(3)
    runs = []
    for k in range(6):
        tilt = rng.normal(0, 1.0, (7, 3))
        runs.append({("after", "tilt"): (tilt, None),
                     ("after", "graph"): (0.5 * tilt * np.array([1, 2, 1]), None)})
    runs[0][("after", "graph")][0][0] = np.nan              # an unsolved capture is left out
    ratio, lo, hi = B.paired_ratio(runs, ("after", "graph"), ("after", "tilt"))
    assert ratio[1] > 0.99 and ratio[2] < 0.51             # y doubled, x and z halved
    assert np.all(lo <= ratio) and np.all(ratio <= hi) and hi[1] - lo[1] < 0.2
