"""The local Prefect server ``serve`` needs (the temporary one cannot schedule).

With no ``PREFECT_API_URL`` we run ``prefect server start`` on 127.0.0.1 with its database under
``$HIVBDM_HOME/prefect`` (default ``~/.hivbdm``). The server is tied to the serve that started
it: its own process group (stopped as a group), and on Linux ``PR_SET_PDEATHSIG`` so the kernel
sends it SIGTERM when serve dies, even by SIGKILL. ``server.json`` beside the database records
pid, port and owner; under ``server.lock`` a new serve adopts that server when it still answers
``/health``, stops it when it does not, and otherwise starts one: never two on one database.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import fcntl
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

LOOPBACK = "127.0.0.1"
SERVER_FILE = "server.json"
LOCK_FILE = "server.lock"
PR_SET_PDEATHSIG = 1
STOP_WAIT_S = 15.0


def hivbdm_home() -> Path:
    return Path(os.environ.get("HIVBDM_HOME", Path.home() / ".hivbdm"))


def prefect_home() -> Path:
    return hivbdm_home() / "prefect"


def prefect_server_command(port: int) -> list[str]:
    """``prefect server start`` on loopback only: ``--host`` wins over a PREFECT_SERVER_API_HOST
    in the environment. To expose a server, run your own and set PREFECT_API_URL (docs/security.md)."""
    return [sys.executable, "-m", "prefect", "server", "start", "--host", LOOPBACK, "--port", str(port)]


@dataclass(frozen=True)
class ServerHandle:
    """The API URL serve uses; ``pid`` None for a server given by PREFECT_API_URL."""

    url: str
    pid: int | None = None
    adopted: bool = False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def healthy(url: str, timeout_s: float = 2.0) -> bool:
    try:
        urllib.request.urlopen(url + "/health", timeout=timeout_s).read()
        return True
    except OSError:
        return False


def is_prefect_server(pid: int) -> bool:
    """Whether ``pid`` is alive and a ``prefect server start`` (not a recycled pid)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return b"prefect" in cmdline and b"server" in cmdline and b"start" in cmdline


def _alive(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def _die_with(parent_pid: int):
    """preexec_fn: the kernel sends SIGTERM to the server when serve's thread exits."""
    libc = ctypes.CDLL(None, use_errno=True)      # loaded before the fork, not in the child

    def preexec() -> None:
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent_pid:        # serve already died before prctl
            os._exit(1)
    return preexec if sys.platform.startswith("linux") else None


def stop_server(pid: int) -> None:
    """SIGTERM the server's process group, SIGKILL after ``STOP_WAIT_S``."""
    for sig, wait_s in ((signal.SIGTERM, STOP_WAIT_S), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, sig)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, os.WNOHANG)
            if not is_prefect_server(pid):
                return
            time.sleep(0.2)


@contextlib.contextmanager
def _locked(path: Path):
    with open(path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def read_server_file(home: Path) -> dict | None:
    try:
        return json.loads((home / SERVER_FILE).read_text())
    except (OSError, ValueError):
        return None


def _start(home: Path, timeout_s: float, port: int | None = None) -> tuple[subprocess.Popen, str]:
    port = port or _free_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    proc = subprocess.Popen(prefect_server_command(port), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=_die_with(os.getpid()))  # noqa: PLW1509 - prctl only
    url = f"http://{LOOPBACK}:{port}/api"
    deadline = time.monotonic() + timeout_s
    while not healthy(url):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_server(proc.pid)
            raise RuntimeError("could not start a local Prefect server "
                               "(set PREFECT_API_URL to a running one)")
        time.sleep(0.5)
    return proc, url


@contextlib.contextmanager
def standing_prefect_server(timeout_s: float = 240.0):
    """Yield a ``ServerHandle``: PREFECT_API_URL's server, an adopted one or one we start
    (given ``timeout_s`` to answer: 12–20 s on an idle 2-core box, over 90 s seen under load
    16–22)."""
    if os.environ.get("PREFECT_API_URL"):
        yield ServerHandle(os.environ["PREFECT_API_URL"])
        return
    home = prefect_home()
    home.mkdir(parents=True, exist_ok=True)
    proc = None
    with _locked(home / LOCK_FILE):
        info = read_server_file(home)
        if info and is_prefect_server(info["pid"]) and healthy(info["url"]):
            handle = ServerHandle(info["url"], info["pid"], adopted=True)
        else:
            if info and is_prefect_server(info["pid"]):
                stop_server(info["pid"])              # alive but not answering: never two
            proc, url = _start(home, timeout_s)
            handle = ServerHandle(url, proc.pid)
        if not (handle.adopted and _alive(info.get("owner_pid"))):   # else its serve still owns it
            info = {"pid": handle.pid, "url": handle.url, "owner_pid": os.getpid(),
                    "adopted": handle.adopted}
            (home / SERVER_FILE).write_text(json.dumps(info))
    os.environ["PREFECT_API_URL"] = handle.url
    try:
        yield handle
    finally:
        os.environ.pop("PREFECT_API_URL", None)
        with _locked(home / LOCK_FILE):
            info = read_server_file(home) or {}
            if info.get("owner_pid") == os.getpid():
                stop_server(info.get("pid") or handle.pid)     # restart_server may have moved it
                with contextlib.suppress(OSError):
                    (home / SERVER_FILE).unlink()
        if proc is not None:
            with contextlib.suppress(Exception):
                proc.wait(timeout=1)


def owns_server(handle: ServerHandle) -> bool:
    """Whether this process owns the server it uses (it started or adopted it): it may restart it."""
    if handle.pid is None:
        return False
    return (read_server_file(prefect_home()) or {}).get("owner_pid") == os.getpid()


def server_alive() -> bool:
    """Whether the server recorded in ``server.json`` is a live ``prefect server start``."""
    info = read_server_file(prefect_home()) or {}
    return bool(info.get("pid")) and is_prefect_server(int(info["pid"]))


class _Forker:
    """One daemon thread that lives as long as the process and starts the servers asked of it:
    ``PR_SET_PDEATHSIG`` fires when the thread that forked exits, not the process."""

    def __init__(self):
        self._calls: queue.Queue = queue.Queue()
        threading.Thread(target=self._loop, name="prefect-server-forker", daemon=True).start()

    def _loop(self) -> None:
        while True:
            fn, future = self._calls.get()
            try:
                future.set_result(fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                future.set_exception(exc)

    def call(self, fn):
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._calls.put((fn, future))
        return future.result()


_forker: list[_Forker] = []


def restart_server(url: str, timeout_s: float = 90.0) -> ServerHandle:
    """Start serve's own server again on the same port and database (the runner and the flow
    runs keep their URL), stopping what is left of the old one first. The new server is forked
    by a thread that lives as long as serve (the kernel stops it when that thread exits)."""
    if not _forker:
        _forker.append(_Forker())
    return _forker[0].call(lambda: _restart(url, timeout_s))


def _restart(url: str, timeout_s: float) -> ServerHandle:
    home = prefect_home()
    port = int(url.rsplit(":", 1)[1].split("/", 1)[0])
    with _locked(home / LOCK_FILE):
        info = read_server_file(home) or {}
        if info.get("pid") and is_prefect_server(int(info["pid"])):
            stop_server(int(info["pid"]))
        proc, url = _start(home, timeout_s, port=port)
        (home / SERVER_FILE).write_text(json.dumps({"pid": proc.pid, "url": url,
                                                    "owner_pid": os.getpid(), "adopted": False}))
    return ServerHandle(url, proc.pid)
