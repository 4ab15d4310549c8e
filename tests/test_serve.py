"""`hivbdm campaign serve` for real: a subprocess on the synthetic plugins, its own `prefect
server start` on 127.0.0.1 (HIVBDM_HOME in tmp), a committed capture triggering a run, SIGKILL,
and the restart that puts right what the kill left."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.campaign._server import is_prefect_server, read_server_file, standing_prefect_server
from stores import CampaignStore
from tests.conftest import ROOT
from tests.test_campaign import CONFIG

pytestmark = pytest.mark.slow

SCHEDULE = "schedule: {every: 3s, process_every: 1h, debounce: 1s, batch_resolve_at: null}"


class Serve:
    """`hivbdm campaign serve CONFIG` in a subprocess, its output collected line by line."""

    def __init__(self, config, home):
        env = {**os.environ, "HIVBDM_HOME": str(home)}
        env.pop("PREFECT_API_URL", None)
        self.proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "campaign", "serve",
                                      str(config)], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pattern: str, timeout_s: float = 120) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            assert self.proc.poll() is None, "serve exited:\n" + "\n".join(self.lines)
            time.sleep(0.3)
        raise AssertionError(f"no {pattern!r} in serve's output:\n" + "\n".join(self.lines))

    def kill(self, sig=signal.SIGKILL):
        self.proc.send_signal(sig)
        self.proc.wait(timeout=60)
        self._reader.join(timeout=10)


def _gone(pid: int, timeout_s: float = 30) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not is_prefect_server(pid):
            return True
        time.sleep(0.3)
    return False


def _servers_on(home) -> list[int]:
    """pids of `prefect server start` processes using this HIVBDM_HOME's database."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and is_prefect_server(int(entry)):
            try:
                environ = Path(f"/proc/{entry}/environ").read_bytes()
            except OSError:
                continue
            if f"PREFECT_HOME={home}/prefect".encode() in environ:
                found.append(int(entry))
    return found


def _flow_processes_of(serve_pid: int) -> dict[int, str]:
    """pid -> command line of the processes serve started for its flow runs (the forkserver
    and the runs it forked: they carry serve's pid in their environment)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == serve_pid:
            continue
        try:
            environ = Path(f"/proc/{entry}/environ").read_bytes()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if f"HIVBDM_SERVE_PID={serve_pid}\0".encode() in environ:
            found[int(entry)] = cmdline
    return found


def _all_gone(pids, timeout_s: float = 30) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not any(Path(f"/proc/{pid}").exists() for pid in pids):
            return True
        time.sleep(0.3)
    return False


@contextlib.contextmanager
def _client(url: str):
    """A Prefect client of the server at ``url`` (settings are read once: set them here)."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: url}), \
            get_client(sync_client=True) as client:
        yield client


def _left_running(url: str, campaign: str) -> str:
    """A run of the campaign's deployment set RUNNING with no process behind it (what a crash
    mid-run leaves); its id."""
    from prefect.states import Running

    from pipeline.processing.flows import campaign_tags

    with _client(url) as client:
        dep = client.read_deployment_by_name(f"hivbdm-process/{campaign}-process")
        run = client.create_flow_run_from_deployment(dep.id, tags=campaign_tags(campaign),
                                                     name=f"{campaign}: captures 0–1")
        client.set_flow_run_state(run.id, Running(), force=True)
        return str(run.id)


def _state(url: str, run_id: str) -> str:
    with _client(url) as client:
        return client.read_flow_run(run_id).state.type.value


@pytest.fixture
def serves():
    """Every serve a test starts, SIGKILLed at teardown if the test left it running."""
    started: list[Serve] = []
    yield started
    for serve in started:
        if serve.proc.poll() is None:
            serve.kill()


def test_serve_runs_on_events_dies_with_its_server_and_recovers_after_sigkill(tmp_path,
                                                                              monkeypatch, serves):
    home, store_path = tmp_path / "home", tmp_path / "s.zarr"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(CONFIG.format(store=store_path).replace(
        "schedule: {every: 1s, duration: 30d}", SCHEDULE))

    # 1. a committed capture triggers a run (the interval is 1 h: only the event can)
    first = Serve(cfg, home)
    serves.append(first)
    first.wait_for(r"^capture 0: 2 frames committed", 180)
    m = first.wait_for(r"^run rehearsal: (captures \d+–\d+): Completed", 120)
    store = CampaignStore.open(store_path, mode="r")
    done = store.events("process", "completed")
    assert done and done[0]["message"].startswith("target: ")
    assert store.read_detections() is not None and len(store.read_detections())
    info = read_server_file(home / "prefect")
    assert _servers_on(home) == [info["pid"]]
    left_id = _left_running(info["url"], "rehearsal")
    # flow runs fork from serve's preloaded forkserver (pipeline/campaign/_warm.py), not spawn
    runners = _flow_processes_of(first.proc.pid)
    assert any("forkserver" in cmd for cmd in runners.values()), runners

    # 2. SIGKILL serve: its server and its forkserver go with it
    first.kill()
    assert _gone(info["pid"]), "the Prefect server outlived a SIGKILLed serve"
    assert _all_gone(runners), f"flow-run processes outlived a SIGKILLed serve: {runners}"
    assert _servers_on(home) == []

    # 3. restart: the run left RUNNING is crashed and recorded, the outage is a gap, one server
    second = Serve(cfg, home)
    serves.append(second)
    # the run we left RUNNING, and any real run the kill interrupted
    second.wait_for(r"^recovered: \d+ runs left by a stopped serve marked crashed", 180)
    after = read_server_file(home / "prefect")
    assert _state(after["url"], left_id) == "CRASHED"
    store = CampaignStore.open(store_path, mode="r")
    crashed = store.events("process", "crashed")
    assert "captures 0–1" in [e["message"].split(":")[0] for e in crashed]
    second.wait_for(r"^gap: camera: no capture from", 60)
    assert any(e["message"].startswith("camera: no capture from")
               for e in CampaignStore.open(store_path, mode="r").events("acquisition", "gap"))
    second.wait_for(r"^run rehearsal: captures \d+–\d+: Completed", 120)
    assert _servers_on(home) == [after["pid"]]

    # 4. another user of the same HIVBDM_HOME adopts the running server, never starts a second
    monkeypatch.setenv("HIVBDM_HOME", str(home))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with standing_prefect_server() as handle:
        assert handle.adopted and handle.url == after["url"]
    assert is_prefect_server(after["pid"]), "an adopter stopped a server its owner still uses"

    # 5. status counts the crashed run; a clean stop takes the server down
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "campaign", "status", str(cfg)],
                         capture_output=True, text=True, cwd=ROOT, check=False)
    assert re.search(r"processing: \d+ runs, 0 failed, [1-9]\d* crashed", out.stdout), out.stdout
    assert "last capture " in out.stdout and "last result " in out.stdout
    second.kill(signal.SIGTERM)
    assert _gone(after["pid"])
    assert m.group(1).startswith("captures 0")
