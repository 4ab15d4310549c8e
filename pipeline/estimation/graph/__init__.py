"""The ``graph`` method: one GTSAM factor graph over all captures (keys, prepared
measurements, factors, initial values, conditioning, marginals, iSAM2 appends, the
Cramér–Rao bound) and its windowed entry point ``solve_graph_windows``, which the
method registry names. Importing this package imports gtsam.
"""

from pipeline.estimation.graph._crb import (
    Truth,
    capture_data,
    crb_sigma_mm,
    lab_truth,
    table4_truth,
)
from pipeline.estimation.graph._incremental import (
    IncrementalGraph,
)
from pipeline.estimation.graph._solve import (
    solve_graph,
)
from pipeline.estimation.graph._windows import (
    capture_windows,
    solve_graph_windows,
)

__all__ = [
    "IncrementalGraph",
    "Truth",
    "capture_data",
    "capture_windows",
    "crb_sigma_mm",
    "lab_truth",
    "solve_graph",
    "solve_graph_windows",
    "table4_truth",
]
