"""Prefect's temporary API server, which exits when the process that started it is gone.

Without ``PREFECT_API_URL`` every `hivbdm process` (and every flow run) starts a temporary
Prefect server as a child process (uvicorn, ~220 MiB) and stops it on a normal exit. SIGKILLed,
the command never stops it: the server was left running, re-parented to init, one more for
every crash (15 after 15 kills in the S3 processing soak, 3.3 GiB). `flows.py` starts the
server through this module instead of ``python -m uvicorn``:

    python -m pipeline.processing._server_guard PARENT_PID <uvicorn arguments>

A daemon thread checks once a second that the process is still PARENT_PID's child; once it is
re-parented it sends itself SIGTERM (uvicorn's graceful shutdown) and exits hard 10 s later if
that did not end it. A watchdog rather than ``PR_SET_PDEATHSIG``: the kernel sends that one
when the forking *thread* exits, and Prefect may start its server from any thread.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

POLL_S = 1.0
GRACE_S = 10.0
ORPHANED_EXIT = 70


def _watch(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(POLL_S)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os._exit(ORPHANED_EXIT)


def main() -> None:
    parent_pid = int(sys.argv[1])
    if os.getppid() != parent_pid:          # the parent died before we got here
        sys.exit(ORPHANED_EXIT)
    threading.Thread(target=_watch, args=(parent_pid,), name="parent-watch", daemon=True).start()
    from uvicorn.main import main as uvicorn_main  # what `python -m uvicorn` runs

    uvicorn_main(args=sys.argv[2:], prog_name="uvicorn")


if __name__ == "__main__":
    main()
