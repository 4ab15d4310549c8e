"""Warm flow-run processes for `campaign serve`.

Prefect's runner starts each flow run of an in-memory deployment with
``prefect.flow_engine.run_flow_in_subprocess``, in a fresh ``spawn`` process that imports
Prefect, xarray, Zarr, GTSAM and OpenCV anew before the flow's first line: 3–4 s on an idle
2-core box, 9–19 s under load 7 (`python benchmarks/serve.py` prints what it does to commit →
result). A ``forkserver`` whose server has imported them once forks each run's process in
~0.1 s instead. The run's process is otherwise the same: its own address space, the
environment and settings Prefect hands it, the serve watchdog of ``flows._exit_with_serve``
(the forkserver is its parent, and exits when serve does).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import os

FLOW_PROCESS_ENV = "HIVBDM_FLOW_PROCESS"    # "spawn": Prefect's own cold start (escape hatch)
PRELOAD = ["pipeline.processing.flows", "pipeline.estimation", "gtsam", "cv2", "xarray", "zarr"]


class _ForkserverMultiprocessing:
    """Stands in for the ``multiprocessing`` module inside ``prefect.flow_engine``: its
    ``get_context("spawn")`` gives the preloaded forkserver context; all else is the module."""

    def __init__(self, context):
        self._context = context

    def get_context(self, method=None):
        return self._context

    def __getattr__(self, name):
        return getattr(multiprocessing, name)


def use_warm_flow_processes(preload: list[str] = PRELOAD) -> None:
    """Make this process's Prefect runner fork flow runs from a preloaded forkserver, and start
    that server now (its imports run while serve starts, not in the first run); nothing when
    ``HIVBDM_FLOW_PROCESS=spawn``."""
    import prefect.flow_engine as engine

    if os.environ.get(FLOW_PROCESS_ENV, "forkserver") == "spawn":
        return
    if isinstance(engine.multiprocessing, _ForkserverMultiprocessing):
        return
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(preload))
    multiprocessing.forkserver.ensure_running()
    engine.multiprocessing = _ForkserverMultiprocessing(context)


def warm_flow_processes_enabled() -> bool:
    """Whether the runner in this process forks runs from the forkserver (for tests)."""
    import prefect.flow_engine as engine

    return isinstance(engine.multiprocessing, _ForkserverMultiprocessing)
