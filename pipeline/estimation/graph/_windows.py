"""The ``graph`` method's entry point: the graph over the whole campaign, or window by window
when the campaign is longer than ``SolveOptions.window_captures``."""

from __future__ import annotations

import numpy as np

from pipeline.core import CaptureData, MethodResult, merge_windows
from pipeline.estimation import SolveOptions
from pipeline.estimation.graph._solve import solve_graph


def capture_windows(n_captures: int, reference: int, size: int) -> list[np.ndarray]:
    """Consecutive windows of at most ``size`` captures, as even as possible, covering the
    campaign; each gets the reference capture too (sorted row indices)."""
    others = np.delete(np.arange(n_captures), reference)
    count = max(1, -(-len(others) // size))
    return [np.union1d(part, [reference]) for part in np.array_split(others, count)]


def solve_graph_windows(data: CaptureData, options: SolveOptions) -> MethodResult:
    """The graph over the whole campaign, or window by window past ``window_captures``: time
    and memory grow with a window (864 captures: ~4 s, ~250 MiB), not with the campaign. Every
    window holds the reference capture, so all displacements share its frame and origin; each
    window estimates the common variables (boards, intrinsics) anew, so a window boundary can
    step by a fraction of the sigmas."""
    size = options.window_captures
    if size is None or data.n_captures <= size + 1:
        return solve_graph(data, options)
    parts = [(rows, solve_graph(data.select(rows), options))
             for rows in capture_windows(data.n_captures, data.reference, size)]
    res = merge_windows(parts, data.n_captures, data.reference)
    res.attrs = dict(parts[-1][1].attrs)      # the newest window's (its intrinsics estimate)
    res.notes.insert(0, f"graph: {data.n_captures} captures solved in {len(parts)} windows of at most "
                        f"{size}, each with the reference capture")
    return res
