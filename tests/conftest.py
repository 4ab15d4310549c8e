"""Shared fixtures: the CLI runner, a session-scoped Prefect harness, isolated plugin discovery."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def run_cli(*args: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run `hivbdm ARGS` in a fresh interpreter, as a user would."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True,
                          text=True, env=full_env, check=False, timeout=timeout, cwd=ROOT)


def sigkill_after(args: list[str], rows: int, delay_s: float = 0.0) -> None:
    """Run ``python ARGS`` (printing a running row count per line); SIGKILL it at ``rows``."""
    import signal
    import time

    proc = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:          # EOF: it finished before reaching ``rows``
            if int(line) >= rows:
                break
        time.sleep(delay_s)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


@pytest.fixture(scope="session", autouse=True)
def example_plugin_site(tmp_path_factory) -> Path:
    """pip-install tests/example_plugin (a thermometer) into a site folder seen by every test.

    Third-party plugins must work without any change to hivbdm: this installs one the way a
    user would, into a folder on sys.path and PYTHONPATH (so CLI subprocesses see it too).
    """
    site = tmp_path_factory.mktemp("site-packages")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--no-build-isolation", "--target", str(site),
                          str(ROOT / "tests" / "example_plugin")], capture_output=True, text=True,
                         check=False)
    assert out.returncode == 0, out.stderr
    sys.path.insert(0, str(site))
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), str(ROOT),
                                                           os.environ.get("PYTHONPATH")) if p)
    import importlib

    from plugins.registry import refresh_plugins

    importlib.invalidate_caches()
    refresh_plugins()
    return site


@pytest.fixture(scope="session")
def prefect_harness():
    """One temporary Prefect server and database for the whole session (≈ 12 s)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture
def fresh_plugins():
    """Plugin discovery isolated per test: caches cleared before and after."""
    from plugins.registry import refresh_plugins

    refresh_plugins()
    yield
    refresh_plugins()


S3_BUCKET = "hivbdm-test"


@pytest.fixture(scope="session")
def s3_server():
    """One local S3 server (moto, in this process) on 127.0.0.1 and a free port for the whole
    session, with the bucket ``hivbdm-test``; yields the environment that points at it."""
    pytest.importorskip("s3fs")
    moto_server = pytest.importorskip("moto.server")
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_REGION": "us-east-1"}
    import boto3

    boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"], aws_access_key_id="testing",
                 aws_secret_access_key="testing", region_name="us-east-1").create_bucket(
        Bucket=S3_BUCKET)
    try:
        yield env
    finally:
        server.stop()


@pytest.fixture
def s3_url(s3_server, monkeypatch, request):
    """A fresh ``s3://hivbdm-test/<test>/<n>`` prefix with the server's environment set."""
    import re
    import uuid

    for key, value in s3_server.items():
        monkeypatch.setenv(key, value)
    name = re.sub(r"[^A-Za-z0-9_-]+", "-", request.node.name)[:40]
    yield f"s3://{S3_BUCKET}/{name}-{uuid.uuid4().hex[:8]}/campaign"
    from stores import _s3

    _s3.release_all()                 # this process's leases, as at its exit
