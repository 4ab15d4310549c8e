"""Shared fixtures: the CLI runner, a session-scoped Prefect harness, isolated plugin discovery."""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
# serve's campaign locks and standing Prefect server live under HIVBDM_HOME (default
# ~/.hivbdm): tests get their own, one per test process (pytest-xdist workers included)
os.environ["HIVBDM_HOME"] = tempfile.mkdtemp(prefix="hivbdm-home-")
atexit.register(shutil.rmtree, os.environ["HIVBDM_HOME"], True)


def pytest_collection_modifyitems(items):
    """Under pytest-xdist (``make test`` runs two workers, ``--dist loadgroup``) a test file
    runs on one worker (its module fixtures are built once), and every test marked ``camera``
    (UDP port 3956 on loopback, whatever its file) on one and the same worker."""
    for item in items:
        group = "camera" if item.get_closest_marker("camera") else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))


_PREFECT_API: list[str] = []


def prefect_api_url() -> str:
    """A standing Prefect server of this test process's own (started on first use, stopped at
    exit; the kernel stops it if the process dies first): `hivbdm process` runs and benchmark
    subprocesses use it instead of each starting Prefect's temporary server, which costs
    6 s idle and 20-35 s on this loaded 2-core box (NOTES.md). Tests of the temporary server
    (tests/test_server_guard.py, the first run of tests/test_end_to_end.py) and of serve's own
    server do not use it."""
    if not _PREFECT_API:
        from pipeline.campaign._server import _start, stop_server

        home = Path(tempfile.mkdtemp(prefix="hivbdm-test-prefect-"))
        proc, url = _start(home, timeout_s=240)
        atexit.register(shutil.rmtree, home, True)
        atexit.register(stop_server, proc.pid)
        _PREFECT_API.append(url)
    return _PREFECT_API[0]


def with_prefect_api(env: dict | None = None) -> dict:
    """``os.environ`` (and ``env``) with PREFECT_API_URL set to this process's server."""
    return {**os.environ, **(env or {}), "PREFECT_API_URL": prefect_api_url()}


def run_cli(*args: str, env: dict | None = None, timeout: float = 600,
            temporary_prefect: bool = False) -> subprocess.CompletedProcess:
    """Run `hivbdm ARGS` in a fresh interpreter, as a user would. `process` runs its flow on
    :func:`prefect_api_url`'s server unless ``temporary_prefect`` (Prefect's temporary server,
    what a user without PREFECT_API_URL gets) or ``env`` names a server."""
    full_env = {**os.environ, **(env or {})}
    if args[:1] == ("process",) and not temporary_prefect and "PREFECT_API_URL" not in full_env:
        full_env = with_prefect_api(full_env)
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
    # each xdist worker builds its own copy: setuptools builds in the source tree (build/),
    # and two workers building one tree at once fail ("Directory not empty: build/bdist...")
    source = tmp_path_factory.mktemp("example-plugin-src") / "example_plugin"
    shutil.copytree(ROOT / "tests" / "example_plugin", source,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    out = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--no-build-isolation", "--target", str(site), str(source)],
                         capture_output=True, text=True, check=False)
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


BLIND_SEED = 7


@pytest.fixture(scope="session")
def blind_archive(tmp_path_factory) -> Path:
    """`hivbdm simulate table4-x` with the defaults a user gets (blind: calibration/ photographs,
    no intrinsics or settings from the truth), 3 captures of 1 frame: shared by the tests of the
    archive format, calibration at import and weak calibrations (its 12 views cost ≈ 10 s)."""
    out = tmp_path_factory.mktemp("blind") / "archive"
    # --errors none: these tests check the archive format and the calibration path on a flat
    # sheet; a bowed one (board-flatness) has its own test in tests/test_calibrate.py
    done = run_cli("simulate", "table4-x", "--captures", "3", "--frames", "1", "--seed",
                   str(BLIND_SEED), "--errors", "none", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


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
