"""Security defaults: servers on loopback, secrets redacted everywhere, no code named by a campaign."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

from pipeline.core import is_secret_key, redact
from tests.conftest import ROOT, run_cli
from tests.test_config import MINIMAL

LOOPBACK = "127.0.0.1"


# ---- listening sockets ---------------------------------------------------------------------

def _listening_addresses(pid: int, timeout_s: float = 10.0) -> set[str]:
    """The local addresses a process listens on (TCP), waiting until it listens on any."""
    psutil = pytest.importorskip("psutil")
    proc = psutil.Process(pid)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = {c.laddr.ip for c in proc.net_connections(kind="tcp") if c.status == psutil.CONN_LISTEN}
        if found:
            return found
        time.sleep(0.1)
    return set()


@pytest.mark.parametrize("module", ["plugins.emulators.cx1", "plugins.emulators.modbus_lvdt"])
def test_emulator_processes_listen_on_loopback_only(module):
    proc = subprocess.Popen([sys.executable, "-m", module, "--tcp", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline()          # ready: it printed where to connect
        assert _listening_addresses(proc.pid) == {LOOPBACK}
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        proc.stdout.close()


def test_cx1_tcp_transport_binds_loopback():
    from plugins.emulators.cx1 import TcpTransport

    transport = TcpTransport(0)
    try:
        assert transport.server.getsockname()[0] == LOOPBACK
        assert transport.url.startswith(f"socket://{LOOPBACK}:")
    finally:
        transport.close()


def test_modbus_emulator_binds_loopback():
    from plugins.emulators.modbus_lvdt import ModbusLvdtEmulator

    emulator = ModbusLvdtEmulator("tcp", port=0)
    emulator.start()
    try:
        assert {s.getsockname()[0] for s in emulator._server.transport.sockets} == {LOOPBACK}
    finally:
        emulator.stop()


def test_prefect_server_command_pins_loopback(monkeypatch):
    from pipeline.campaign import prefect_server_command

    monkeypatch.setenv("PREFECT_SERVER_API_HOST", "0.0.0.0")   # --host wins over the setting
    cmd = prefect_server_command(4200)
    assert cmd[cmd.index("--host") + 1] == LOOPBACK
    assert cmd[2:5] == ["prefect", "server", "start"]


def test_gige_emulator_defaults_to_loopback():
    """Read, not run: the GigE port (UDP 3956) is shared with the camera tests."""
    from plugins.emulators import gige_camera

    assert inspect.signature(gige_camera.EmulatedCamera).parameters["interface"].default == "lo"
    args = gige_camera.parse_args([])
    assert (args.interface, args.address) == ("lo", LOOPBACK)


def test_no_server_in_the_code_binds_every_interface():
    pattern = re.compile(r"0\.0\.0\.0|::/0|bind\(\(\s*['\"]{2}|INADDR_ANY|host\s*=\s*['\"]{2}")
    offenders = [f"{p.relative_to(ROOT)}:{n}" for folder in ("pipeline", "plugins", "stores")
                 for p in (ROOT / folder).rglob("*.py")
                 for n, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert offenders == []


# ---- redaction -----------------------------------------------------------------------------

@pytest.mark.parametrize("name, secret", [
    ("password", True), ("smtp_password", True), ("AWS_SECRET_ACCESS_KEY", True), ("apiToken", True),
    ("webhook_url", True), ("access_key", True), ("key", True),
    ("keys", False), ("keypoints", False), ("monkey", False), ("sigma_deg", False), ("port", False),
])
def test_secret_key_names(name, secret):
    assert is_secret_key(name) is secret


def test_redact_keeps_yaml_valid_and_is_idempotent():
    text = textwrap.dedent("""\
        store: s3://AKIAIOSFODNN7EXAMPLE:wJalrXUtnFEMI@bucket/c.zarr  # keys: fine
        air:
          plugin: thermometer
          api_token: T0KEN-1
          flow: {password: "p w", user: bob}
          url: https://example.org/hook?sig=SIG-2&x=1
          smtp_password: |
            BLOCK-3
          keys: [a, b]
        # AWS_SECRET_ACCESS_KEY=ENV-4
        """)
    out = redact(text)
    for secret in ("AKIAIOSFODNN7EXAMPLE", "wJalrXUtnFEMI", "T0KEN-1", "p w", "SIG-2", "BLOCK-3", "ENV-4"):
        assert secret not in out
    assert redact(out) == out
    parsed = yaml.safe_load(out)
    assert parsed["air"]["api_token"] == "***" and parsed["air"]["keys"] == ["a", "b"]
    assert parsed["air"]["flow"] == {"password": "***", "user": "bob"}
    assert parsed["air"]["url"] == "https://example.org/hook?sig=***&x=1"
    assert redact("name: demo\nport: 502\n") == "name: demo\nport: 502\n"


SECRETS = {
    "AWS_SECRET_ACCESS_KEY": "wJalrXUtnFEMIxK7MDENGbPxRfiCYSECRET1",
    "AWS_ACCESS_KEY_ID": "AKIAZZZZZZZZSECRET02",
    "HIVBDM_WEBHOOK_URL": "https://hooks.example.org/services/SECRET3",
    "SMTP_PASSWORD": "hunter2-SECRET4",
}
IN_CAMPAIGN = ["T0KEN-SECRET5", "COMMENT-SECRET6", "USERINFO-SECRET7", "QUERY-SECRET8"]


def test_secrets_never_reach_the_store_logs_or_report(tmp_path):
    """validate → import → process → report with secrets in the campaign and the environment:
    none of them in any file of the store or report, nor in anything the CLI printed."""
    archive, store, report = tmp_path / "archive", tmp_path / "store.zarr", tmp_path / "report"
    env = {**SECRETS}
    # --oracle: a test of secrets, not of calibration (blind views cost ≈ 10 s)
    outputs = [run_cli("simulate", "table4-x", "--captures", "3", "--frames", "2", "--oracle",
                       "--out", str(archive), env=env)]
    campaign = archive / "campaign.yaml"
    campaign.write_text(campaign.read_text() + textwrap.dedent(f"""\
        # webhook_url: https://hooks.example.org/T0/{IN_CAMPAIGN[1]}
        # mirror: https://user:{IN_CAMPAIGN[2]}@example.org/archive?token={IN_CAMPAIGN[3]}
        air:
          plugin: thermometer
          api_token: {IN_CAMPAIGN[0]}
        """))
    outputs.append(run_cli("validate", str(campaign), env=env))
    outputs.append(run_cli("import", str(archive), "--store", str(store), env=env))
    outputs.append(run_cli("--debug", "process", "--store", str(store), "--method", "stationary",
                           env=env))
    outputs.append(run_cli("report", "--store", str(store), "--out", str(report), env=env))
    outputs.append(run_cli("import", str(archive), "--store", str(store), env=env))   # idempotent
    for out in outputs:
        assert out.returncode == 0, out.stderr
    from stores import CampaignStore

    stored = CampaignStore.open(store).campaign_yaml()
    assert yaml.safe_load(stored)["air"]["api_token"] == "***"
    files = [p for folder in (store, report) for p in folder.rglob("*") if p.is_file()]
    assert len(files) > 10
    blobs = [p.read_bytes() for p in files] + [(o.stdout + o.stderr).encode() for o in outputs]
    hits = [s for s in [*SECRETS.values(), *IN_CAMPAIGN] for b in blobs if s.encode() in b]
    assert hits == []


def test_no_code_reads_the_aws_keys_itself():
    """S3 keys are left to botocore's credential chain: no module reads them from the
    environment (so none can log, store or pass them on); the endpoint and region it may."""
    reads = re.compile(r"(environ|getenv)\W*[^\n]*AWS_(SECRET_ACCESS_KEY|ACCESS_KEY_ID|SESSION_TOKEN)"
                       r"|(aws_secret_access_key|aws_access_key_id|aws_session_token)\s*=")
    offenders = [f"{p.relative_to(ROOT)}:{n}" for folder in ("pipeline", "plugins", "stores")
                 for p in (ROOT / folder).rglob("*.py")
                 for n, line in enumerate(p.read_text().splitlines(), 1) if reads.search(line)]
    assert offenders == []


def test_a_bad_secret_value_is_explained_without_echoing_it(tmp_path):
    campaign = tmp_path / "c.yaml"
    campaign.write_text(MINIMAL + "air:\n  plugin: thermometer\n  api_token: [NOT-A-STRING]\n"
                        "  rate_hz: s3://u:URL-SECRET@host\n")
    out = run_cli("validate", str(campaign))
    assert out.returncode == 2 and "air." in out.stderr
    assert "NOT-A-STRING" not in out.stderr and "URL-SECRET" not in out.stderr


# ---- no code named by a campaign -----------------------------------------------------------

EVIL = 'import pathlib; pathlib.Path(__file__).with_suffix(".ran").write_text("imported")\nclass P: pass\n'


@pytest.mark.parametrize("name", ["os:system", "evil", "evil:P", "./evil.py", "../evil.py",
                                  "tests.evil", "pipeline.cli:main", "builtins:eval"])
def test_a_campaign_cannot_name_python_code(tmp_path, name):
    (tmp_path / "evil.py").write_text(EVIL)
    campaign = tmp_path / "c.yaml"
    campaign.write_text(MINIMAL + f"air:\n  plugin: {name!r}\n")
    probe = textwrap.dedent(f"""\
        import sys
        before = set(sys.modules)
        from pipeline.cli import main
        before |= set(sys.modules)
        code = main(["validate", {str(campaign)!r}])
        new = sorted(m for m in set(sys.modules) - before if "evil" in m or m == "tests")
        print("NEW", new, "CODE", code)
        """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         cwd=tmp_path, check=False, timeout=120)
    assert "NEW [] CODE 2" in out.stdout, out.stdout + out.stderr
    assert not (tmp_path / "evil.ran").exists()
    errors = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and "unknown plugin" in errors[0], out.stderr


def test_yaml_is_only_loaded_safely_and_nothing_evaluates_input():
    unsafe = re.compile(r"yaml\.(load|unsafe_load|full_load)\(|Loader=yaml\.(Unsafe|Full)?Loader\b|"
                        r"\beval\(|\bexec\(|pickle\.loads?\(|__import__\(|exec_module\(|"
                        r"spec_from_file_location\(|runpy\.")
    offenders = [f"{p.relative_to(ROOT)}:{n}" for folder in ("pipeline", "plugins", "stores")
                 for p in (ROOT / folder).rglob("*.py")
                 for n, line in enumerate(p.read_text().splitlines(), 1) if unsafe.search(line)]
    assert offenders == []
    sources = [Path(ROOT, f).read_text() for f in ("plugins/registry.py", "pipeline/config.py")]
    assert "entry_points(group=GROUP)" in sources[0]
    assert sum(s.count("import_module(") for s in sources) == 1   # the entry point's own target
