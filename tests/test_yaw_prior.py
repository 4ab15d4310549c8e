"""benchmarks/yaw_prior.py on one short blind campaign whose camera creeps in yaw: the graph
with its yaw prior at the default, loosened and released, from the same detections."""

import numpy as np
import pytest

pytest.importorskip("gtsam")

from benchmarks import yaw_prior as B


def test_releasing_the_yaw_prior_widens_the_graphs_bars_on_the_same_detections(prefect_harness, tmp_path):
    out = B.run_campaign("table4-x", 1, 5e-3, 3, 2, tmp_path)
    assert set(out) == {"tilt", "target", "graph, prior 0.01° (default)", "graph, prior 0.05°",
                        "graph, released"}
    for key, (err, sig) in out.items():
        assert err.shape == (2, 3) and np.isfinite(err).all(), key      # both captures solved
    sigma = {k: out[f"graph, {k}"][1] for k in ("prior 0.01° (default)", "prior 0.05°", "released")}
    # the prior is information on yaw: looser or none can only widen z (depth) and x
    assert (sigma["prior 0.05°"][:, [0, 2]] >= 0.99 * sigma["prior 0.01° (default)"][:, [0, 2]]).all()
    assert (sigma["released"][:, 2] > 1.2 * sigma["prior 0.01° (default)"][:, 2]).all()
    assert np.isnan(out["tilt"][1]).all()                   # the paper's method gives no sigma
