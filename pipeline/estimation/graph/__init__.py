"""The ``graph`` method: one GTSAM factor graph over all captures (keys, prepared
measurements, factors, initial values, conditioning, marginals, iSAM2 appends, the
Cramér–Rao bound). Importing this package imports gtsam.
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

__all__ = [
    "IncrementalGraph",
    "Truth",
    "capture_data",
    "crb_sigma_mm",
    "lab_truth",
    "solve_graph",
    "table4_truth",
]
