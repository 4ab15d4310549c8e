"""Prefect's temporary server goes when the process that started it is SIGKILLed
(pipeline/processing/_server_guard.py): a crashed `hivbdm process` leaves no server behind."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

CHILD = """
import os, sys, time
os.environ.pop("PREFECT_API_URL", None)
import pipeline.processing.flows  # noqa: F401 - routes the temporary server through the guard
from prefect.server.api.server import SubprocessASGIServer
server = SubprocessASGIServer()
server.start(timeout=240)
print(server.server_process.pid, flush=True)
time.sleep(600)
"""


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"                      # a zombie holds no memory and no port


def test_temporary_server_exits_when_its_starter_is_killed(tmp_path):
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"),
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    starter = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, text=True,
                               env=env)
    try:
        server_pid = int(starter.stdout.readline())
        cmdline = Path(f"/proc/{server_pid}/cmdline").read_bytes().split(b"\0")
        assert b"pipeline.processing._server_guard" in cmdline
        assert cmdline[cmdline.index(b"pipeline.processing._server_guard") + 1] == str(starter.pid).encode()
        assert _running(server_pid)
    finally:
        starter.send_signal(signal.SIGKILL)
        starter.wait()
    deadline = time.monotonic() + 30
    while _running(server_pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    if _running(server_pid):                    # leave no server behind even when failing
        os.kill(server_pid, signal.SIGKILL)
        raise AssertionError("the temporary Prefect server outlived its SIGKILLed starter")
