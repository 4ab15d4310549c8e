"""benchmarks/blind_accuracy.py --quick: a blind archive (no intrinsics, no noise settings)
goes through simulate → import (calibration) → process three ways and the table says so."""


import pytest

pytest.importorskip("gtsam")

from benchmarks import blind_accuracy as B


def test_quick_blind_benchmark_prints_before_after_and_oracle(prefect_harness, capsys):
    B.main(["--quick"])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ")]
    graph = {line.split("|")[1].strip(): line for line in rows if line.split("|")[2].strip() == "graph"}
    assert set(graph) == {"before", "after", "oracle (truth given)"}
    for line in graph.values():
        cells = [c.strip() for c in line.split("|")]
        assert cells[3] == "3/3" and "nan" not in line       # every capture solved, with σ
    assert "graph (after) RMSE / oracle graph RMSE" in out
