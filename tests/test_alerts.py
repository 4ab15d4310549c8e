"""Alerts: the pure rules, the store-backed shell with a real webhook on 127.0.0.1, the flow's
alerts task, secrets kept out of logs, attrs and events, and the config checks."""

from __future__ import annotations

import json
import logging
import textwrap
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from pipeline.config import ConfigError, parse_campaign
from pipeline.core import redact
from pipeline.processing import (
    AlertInputs,
    AlertState,
    TargetSeries,
    alert_inputs,
    check_alerts,
    evaluate_alerts,
    resolve_notify,
    state_from_events,
)
from stores import CampaignStore
from tests.conftest import run_cli

T0_US = 1_780_000_000_000_000          # 2026-05-28, a fixed clock for every test
MIN_US = 60_000_000
HOUR_US = 60 * MIN_US
DAY_US = 24 * HOUR_US

CAMPAIGN = """\
name: alert-test
camera:
  width: 2592
  height: 2048
  intrinsics: {fx: 10416.7, fy: 10416.7, cx: 1296, cy: 1024}
targets:
  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [700, 850, 1060, 1230]}
  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [1540, 850, 1900, 1230]}
"""


def alerts_of(block: str):
    """The AlertsModel of CAMPAIGN (with a tilt section) plus an ``alerts:`` block."""
    return parse_campaign(CAMPAIGN + "tilt: {plugin: cx1}\n" + textwrap.dedent(block), "t.yaml",
                          validate_plugins=False).alerts


def series(values_mm, axis="dz", step_us=10 * MIN_US, found=None) -> TargetSeries:
    v = np.asarray(values_mm, dtype=float)
    n = len(v)
    return TargetSeries(time_us=T0_US + step_us * np.arange(n, dtype=np.int64),
                        capture=np.arange(n, dtype=np.int64), values_mm={axis: v},
                        found=np.ones(n, bool) if found is None else np.asarray(found, bool))


def run_growing(alerts, values, axis="dz", step_us=10 * MIN_US):
    """Evaluate after each new capture, as processing runs would: the kinds per capture."""
    state, kinds = {}, []
    for i in range(1, len(values) + 1):
        s = series(values[:i], axis, step_us)
        state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), int(s.time_us[-1]), state)
        kinds.append([t.kind for t in trans])
    return kinds


# ---- pure rules --------------------------------------------------------------------------------

def test_threshold_needs_consecutive_captures_and_resolves_with_hysteresis():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: dz-limit, kind: threshold, axis: dz, abs_above_mm: 5, consecutive: 3}
        """)
    #          0    1    2     3    4    5     6    7    8    9   10   11
    values = [0.0, 6.0, -6.0, 1.0, 6.0, -5.5, 6.0, 1.0, 7.0, 0.5, 0.2, 0.1]
    kinds = run_growing(alerts, values)
    # 1-2 cross but 3 does not; 4, 5 (|-5.5|), 6 are three in a row: raised at 6 only
    assert [i for i, k in enumerate(kinds) if k] == [6, 11]
    assert kinds[6] == ["raised"]
    # one dip (7) inside a crossing run does not resolve; 9, 10, 11 within the limit do
    assert kinds[11] == ["resolved"]


def test_a_crossing_inside_one_runs_block_is_raised_then_resolved():
    """A catch-up run appends a whole episode at once (over the limit on 3 captures, then back
    within): the last 3 captures alone say 'within', yet the episode is raised, then resolved
    by the next evaluation; an episode before the rule's last transition is not raised again."""
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: dz-limit, kind: threshold, axis: dz, abs_above_mm: 5, consecutive: 3}
        """)
    values = [0.0, 0.1, 6.0, 7.0, 6.5, 0.2, 0.1, 0.0]
    s = series(values)
    state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), int(s.time_us[-1]), {})
    assert [t.kind for t in trans] == ["raised"]
    assert "captures 2–4" in trans[0].message and "+7.000 mm at capture 3" in trans[0].message
    later = int(s.time_us[-1]) + MIN_US
    state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), later, state)
    assert [t.kind for t in trans] == ["resolved"]
    # the same captures again, and more within the limit: nothing new
    s2 = series(values + [0.1, 0.2])
    state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s2}), later + MIN_US, state)
    assert trans == []
    # a block with fewer than 3 crossings in a row is no episode
    s3 = series([0.0, 6.0, 6.0, 0.0, 0.0, 0.0])
    assert evaluate_alerts(alerts, AlertInputs({"moving": s3}), int(s3.time_us[-1]), {})[1] == []


def test_threshold_message_and_one_sided_limits():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: settle, kind: threshold, axis: level_dy, above_mm: 2, consecutive: 2}
        """)
    inputs = AlertInputs({"moving": series([0, 2.5, 3.0], axis="level_dy")})
    _, trans = evaluate_alerts(alerts, inputs, T0_US, {})
    assert len(trans) == 1
    assert trans[0].message.startswith(
        "settle: level_dy > 2 mm on 2 captures in a row (captures 1–2, target moving)")
    assert "+3.000 mm at capture 2" in trans[0].message
    # heave (negative) beyond -2 is not a crossing of a one-sided 'above' limit
    inputs = AlertInputs({"moving": series([0, -2.5, -3.0], axis="level_dy")})
    assert evaluate_alerts(alerts, inputs, T0_US, {})[1] == []


def test_threshold_skips_unsolved_captures():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: dz-limit, kind: threshold, axis: dz, abs_above_mm: 5, consecutive: 3}
        """)
    inputs = AlertInputs({"moving": series([6.0, np.nan, 6.0, np.nan, 6.0])})
    _, trans = evaluate_alerts(alerts, inputs, T0_US, {})
    assert [t.kind for t in trans] == ["raised"]
    assert "captures 0–4" in trans[0].message


def test_rate_over_a_day():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: creep, kind: rate, axis: dy, above_mm_per_day: 1, over: 1d}
        """)
    hours = np.arange(49)                    # two days, hourly
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.05, hours.size)
    # 0.5 mm/day on day 1, then 1.5 mm/day on day 2
    slow_then_fast = np.where(hours <= 24, 0.5 * hours / 24, 0.5 + 1.5 * (hours - 24) / 24) + noise
    kinds = run_growing(alerts, slow_then_fast, axis="dy", step_us=HOUR_US)
    raised = [i for i, k in enumerate(kinds) if "raised" in k]
    # a single 2 mm step between neighbours does not make a rate; the fitted day-2 slope does
    assert raised and 30 <= raised[0] <= 48, raised
    assert all(not k for k in kinds[:raised[0]])
    # fewer than half a day of data: no evidence, nothing raised even at 10 mm/day
    short = series(10 * np.arange(6) / 24, axis="dy", step_us=HOUR_US)
    assert evaluate_alerts(alerts, AlertInputs({"moving": short}), T0_US, {})[1] == []
    # a steady -1.2 mm/day (heave) trips |rate| too and says the rate
    down = series(-1.2 * np.arange(25) / 24, axis="dy", step_us=HOUR_US)
    _, trans = evaluate_alerts(alerts, AlertInputs({"moving": down}), T0_US, {})
    assert [t.kind for t in trans] == ["raised"] and "rate -1.200 mm/day" in trans[0].message


def test_target_lost_for_an_hour_then_found():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: board-lost, kind: target_lost, target: moving, for: 1h}
        """)
    found = [True, True, False, False, False]        # lost from capture 2 (T0 + 20 min)
    s = series([0, 0, np.nan, np.nan, np.nan], found=found)
    lost_at = T0_US + 20 * MIN_US
    state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), lost_at + 59 * MIN_US, {})
    assert trans == []
    state, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), lost_at + 61 * MIN_US, state)
    assert [t.kind for t in trans] == ["raised"]
    assert "not found since 2026-05-28" in trans[0].message and "3 captures from 2" in trans[0].message
    s = series([0, 0, np.nan, np.nan, np.nan, 0.1], found=found + [True])
    _, trans = evaluate_alerts(alerts, AlertInputs({"moving": s}), lost_at + 2 * HOUR_US, state)
    assert [t.kind for t in trans] == ["resolved"]


def test_no_capture_for_30_minutes():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: silent, kind: no_capture, for: 30min}
        """)
    assert evaluate_alerts(alerts, AlertInputs(last_capture_us=None), T0_US, {})[1] == []
    state, trans = evaluate_alerts(alerts, AlertInputs(last_capture_us=T0_US), T0_US + 29 * MIN_US, {})
    assert trans == []
    state, trans = evaluate_alerts(alerts, AlertInputs(last_capture_us=T0_US), T0_US + 31 * MIN_US, state)
    assert [t.kind for t in trans] == ["raised"] and "no capture for 31 min" in trans[0].message
    later = T0_US + 40 * MIN_US
    _, trans = evaluate_alerts(alerts, AlertInputs(last_capture_us=later), later + MIN_US, state)
    assert [t.kind for t in trans] == ["resolved"]


def test_run_failed_and_crashed_runs():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: runs, kind: run_failed}
        """)
    def runs(*kinds):
        events = [{"kind": "started", "time_us": T0_US, "message": "captures 0–3"}]
        events += [{"kind": k, "time_us": T0_US + i + 1, "message": f"captures 0–3 {k}"}
                   for i, k in enumerate(kinds)]
        return alert_inputs(None, np.zeros(0, np.int64), events, ["moving"])

    state, trans = evaluate_alerts(alerts, runs("completed"), T0_US, {})
    assert trans == []
    state, trans = evaluate_alerts(alerts, runs("completed", "crashed"), T0_US, state)
    assert [t.kind for t in trans] == ["raised"] and "run crashed" in trans[0].message
    state, trans = evaluate_alerts(alerts, runs("completed", "crashed", "failed"), T0_US, state)
    assert trans == []                                   # still active: one alert, not two
    _, trans = evaluate_alerts(alerts, runs("crashed", "failed", "completed"), T0_US, state)
    assert [t.kind for t in trans] == ["resolved"]


def test_repeat_interval():
    alerts = alerts_of("""\
        alerts:
          repeat: 6h
          rules:
            - {name: silent, kind: no_capture, for: 30min}
            - {name: quiet, kind: no_capture, for: 30min, repeat: null}
            - {name: loud, kind: no_capture, for: 30min, repeat: 1h}
        """)
    inputs = AlertInputs(last_capture_us=T0_US)
    state, trans = evaluate_alerts(alerts, inputs, T0_US + HOUR_US, {})
    assert [(t.rule, t.kind) for t in trans] == [("silent", "raised"), ("quiet", "raised"),
                                                 ("loud", "raised")]
    seen = []
    for hours in (2, 5, 7, 8, 13):
        state, trans = evaluate_alerts(alerts, inputs, T0_US + hours * HOUR_US, state)
        seen += [(hours, t.rule) for t in trans if t.kind == "repeated"]
    # silent: raised at 1 h, repeats at ≥ 7 h and ≥ 13 h; loud every hour it is evaluated;
    # quiet (repeat: null) never
    assert [h for h, r in seen if r == "silent"] == [7, 13]
    assert [h for h, r in seen if r == "loud"] == [2, 5, 7, 8, 13]
    assert not [h for h, r in seen if r == "quiet"]
    assert "still active since 2026-05-28" in next(t for t in trans if t.rule == "silent").message


def test_state_rebuilt_from_events_gives_no_new_transition():
    alerts = alerts_of("""\
        alerts:
          rules:
            - {name: silent, kind: no_capture, for: 30min}
        """)
    inputs = AlertInputs(last_capture_us=T0_US)
    state, trans = evaluate_alerts(alerts, inputs, T0_US + HOUR_US, {})
    events = [{"kind": t.kind, "time_us": t.time_us, "message": t.message} for t in trans]
    events.append({"kind": "notify_failed", "time_us": 0, "message": "silent: notification 1"})
    rebuilt = state_from_events(events)
    t = T0_US + HOUR_US
    assert rebuilt == state == {"silent": AlertState(True, t, t, t)}
    assert evaluate_alerts(alerts, inputs, T0_US + HOUR_US + 1, rebuilt)[1] == []


def test_alert_inputs_from_a_results_dataset():
    ds = results_dataset([0.0, 1.0, 2.0], found=[True, False, True])
    inputs = alert_inputs(ds, np.array([T0_US, T0_US + 5], np.int64), [], ["moving"])
    s = inputs.targets["moving"]
    np.testing.assert_array_equal(s.values_mm["dz"], [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(s.found, [True, False, True])
    assert s.time_us[1] - s.time_us[0] == 10 * MIN_US and inputs.last_capture_us == T0_US + 5


def test_alert_inputs_with_several_targets():
    ds = results_dataset([0.0, 1.0, 2.0])
    north = np.array([[0.0, 10.0, 20.0], [0.0, 1.0, 2.0]]).T        # (capture, target)
    ds = ds.drop_vars("dz_mm").assign(
        dz_mm=(("capture", "target"), north, {"units": "mm", "long_name": "dz"}),
        corners_south=("capture", np.array([20, 0, 0], np.int16), {"units": "1", "long_name": "c"}))
    ds = ds.rename({"corners_moving": "corners_north"}).assign_coords(target=["north", "south"])
    inputs = alert_inputs(ds, np.zeros(0, np.int64), [], ["north", "south"])
    np.testing.assert_array_equal(inputs.targets["north"].values_mm["dz"], [0, 10, 20])
    np.testing.assert_array_equal(inputs.targets["south"].values_mm["dz"], [0, 1, 2])
    np.testing.assert_array_equal(inputs.targets["south"].found, [True, False, False])
    two = CAMPAIGN.replace("  moving:     {", "  north: {").replace(
        "  stationary:", "  south: {cols: 6, rows: 4, square_mm: 31.75}\n  stationary:")
    alerts = parse_campaign(two + textwrap.dedent("""\
        alerts:
          rules:
            - {name: south-dz, kind: threshold, target: south, axis: dz, abs_above_mm: 5, consecutive: 2}
            - {name: north-dz, kind: threshold, target: north, axis: dz, abs_above_mm: 5, consecutive: 2}
        """), "t.yaml").alerts
    _, trans = evaluate_alerts(alerts, inputs, T0_US, {})
    assert [t.rule for t in trans] == ["north-dz"]
    with pytest.raises(ConfigError, match=r"alerts.rules.0.target: required with several"):
        parse_campaign(two + "alerts:\n  rules:\n    - {name: a, kind: target_lost}\n", "t.yaml")


def test_notify_entries_resolve_from_the_environment_only_when_sending():
    env = {"HOOK_TOKEN": "abc123", "SLACK_URL": "slack://T/B/C"}
    assert resolve_notify("json://h/hook/${HOOK_TOKEN}", env) == ["json://h/hook/abc123"]
    assert resolve_notify("env:SLACK_URL", env) == ["slack://T/B/C"]
    assert resolve_notify("block:hooks", env, load_block=lambda n: ["json://a", "json://b"]) == [
        "json://a", "json://b"]
    with pytest.raises(Exception, match="environment variable NOPE is not set"):
        resolve_notify("json://h/${NOPE}", env)


def test_redact_keeps_environment_references():
    text = "notify: ['json://alerts:${PASS}@h/x?token=${HOOK_TOKEN}&a=1']\npassword: ${SMTP}\n"
    assert redact(text) == text
    assert redact("u: json://alerts:pw@h/x?token=abc") == "u: json://***@h/x?token=***"


def test_no_prefect_event_without_an_api():
    """Outside a flow run and without PREFECT_API_URL nothing is emitted (Prefect itself would
    start a temporary server for it) and nothing fails."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from pipeline.processing import Transition, emit_alert_event

    t = Transition("silent", "no_capture", "raised", T0_US, "silent: no capture for 31 min")
    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        assert PREFECT_API_URL.value() is None
        assert emit_alert_event("c", t) is False


# ---- config ----------------------------------------------------------------------------------

@pytest.mark.parametrize(("block", "expected"), [
    ("  rules:\n    - {name: a, kind: threshold, axis: dq, abs_above_mm: 5}\n",
     "t.yaml:11: alerts.rules.0.axis: Input should be 'dx'"),
    ("  rules:\n    - {name: a, kind: threshold, axis: dz}\n",
     "t.yaml:11: alerts.rules.0: abs_above_mm: give abs_above_mm"),
    ("  rules:\n    - {name: a, kind: threshold, axis: dz, target: stationary, abs_above_mm: 1}\n",
     "t.yaml:11: alerts.rules.0.target: 'stationary' is not a monitored target"),
    ("  rules:\n    - {name: a, kind: no_capture, for: soon}\n",
     "t.yaml:11: alerts.rules.0.for: expected a duration"),
    ("  rules:\n    - {name: a, kind: run_failed}\n    - {name: a, kind: run_failed}\n",
     "t.yaml:11: alerts.rules: rule name 'a' is used twice"),
    ("  rules:\n    - {name: a, kind: rate, axis: level_dy, above_mm_per_day: 1}\n",
     "t.yaml:11: alerts.rules.0.axis: level_dy needs a tilt section"),
    ("  notify: [hooks.example.org/x]\n", "t.yaml:10: alerts.notify: expected an apprise URL"),
    ("  method: nope\n", "t.yaml:10: alerts.method: unknown method 'nope'"),
    ("  rules:\n    - {name: a, kind: treshold}\n",
     "t.yaml:11: alerts.rules.0.kind: expected one of threshold, rate, target_lost, no_capture"),
    ("  rules:\n    - {name: a}\n",
     "t.yaml:11: alerts.rules.0.kind: expected one of threshold, rate"),
    ("  rules:\n    - {name: a, kind: run_failed, colour: red}\n",
     "t.yaml:11: alerts.rules.0.colour: unknown key"),
])
def test_bad_alert_config_names_the_field(block, expected):
    with pytest.raises(ConfigError) as info:
        parse_campaign(CAMPAIGN + "alerts:\n" + block, "t.yaml")
    assert str(info.value).startswith(expected), str(info.value)


def test_validate_bad_alerts_is_one_line_exit_2(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(CAMPAIGN + "alerts:\n  rules:\n    - {name: a, kind: threshold, axis: dz, "
                               "abs_above_mm: -1}\n")
    proc = run_cli("validate", str(path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "alerts.rules.0.abs_above_mm" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_processing_face_imports_neither_apprise_nor_prefect():
    import subprocess
    import sys

    code = ("import sys, pipeline.processing; "
            "print([m for m in ('apprise', 'prefect') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]"


# ---- end to end: real store, real webhook on 127.0.0.1 ------------------------------------------

def results_dataset(dz_mm, found=None) -> xr.Dataset:
    n = len(dz_mm)
    found = np.ones(n, bool) if found is None else np.asarray(found, bool)
    time = (np.datetime64(T0_US, "us") + np.arange(n) * np.timedelta64(10, "m")).astype("datetime64[ns]")
    mm = {"units": "mm"}
    data = {f"d{a}_mm": ("capture", np.zeros(n) if a != "z" else np.asarray(dz_mm, float),
                         {**mm, "long_name": f"displacement {a}"}) for a in "xyz"}
    data["corners_moving"] = ("capture", np.where(found, 20, 0).astype(np.int16),
                              {"units": "1", "long_name": "corners used"})
    return xr.Dataset(data, coords={"capture": ("capture", np.arange(n), {"long_name": "capture"}),
                                    "time": ("capture", time, {"long_name": "capture time"})})


class Webhook:
    """An apprise ``json://`` receiver on 127.0.0.1: every POST's path and JSON body."""

    def __init__(self):
        received = self.received = []

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                received.append({"path": self.path, **json.loads(body)})
                self.send_response(200)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def webhook():
    hook = Webhook()
    yield hook
    hook.close()


SECRET = "tok-9f3a71c2e5"


def alert_campaign(port: int, extra_rules: str = "") -> str:
    return CAMPAIGN + textwrap.dedent(f"""\
        alerts:
          method: graph
          repeat: 6h
          notify:
            - "json://127.0.0.1:{port}/hook/${{HOOK_TOKEN}}"
            - "json://127.0.0.1:1/closed"
          rules:
            - {{name: dz-limit, kind: threshold, axis: dz, abs_above_mm: 5, consecutive: 3}}
        """) + extra_rules


def test_threshold_end_to_end_notifies_once_repeats_and_resolves(tmp_path, webhook, caplog):
    caplog.set_level(logging.DEBUG)
    text = alert_campaign(webhook.port)
    store = CampaignStore.create(str(tmp_path / "s.zarr"), campaign_yaml=text)
    campaign = parse_campaign(store.campaign_yaml(), "stored")
    env = {"HOOK_TOKEN": SECRET}

    def tick(dz, now_us):
        store.write_results("graph", results_dataset(dz))
        return [t.kind for t in check_alerts(store, campaign, now_us, environ=env)]

    history = [0.1, 0.2, 6.0, 6.2]
    assert tick(history, T0_US + HOUR_US) == []                 # two in a row: not yet
    history.append(6.5)
    assert tick(history, T0_US + 2 * HOUR_US) == ["raised"]      # three in a row
    history.append(6.9)
    assert tick(history, T0_US + 3 * HOUR_US) == []              # still active: no second alert
    assert tick(history, T0_US + 8 * HOUR_US + 1) == ["repeated"]  # 6 h after raising
    assert tick(history, T0_US + 9 * HOUR_US) == []
    history += [1.0, 0.5, 0.4]
    assert tick(history, T0_US + 10 * HOUR_US) == ["resolved"]

    got = webhook.received
    assert [m["title"].split(": ", 1)[1] for m in got] == [
        "ALERT dz-limit", "STILL ACTIVE dz-limit", "RESOLVED dz-limit"]
    assert all(m["path"] == f"/hook/{SECRET}" for m in got)       # ${HOOK_TOKEN} was expanded
    assert got[0]["message"].startswith("dz-limit: |dz| > 5 mm on 3 captures in a row (captures 2–4")
    assert got[2]["message"].startswith("dz-limit: resolved after 8 h") and got[2]["type"] == "success"

    events = store.events(section="alert")
    assert [e["kind"] for e in events if e["kind"] != "notify_failed"] == [
        "raised", "repeated", "resolved"]
    failed = [e["message"] for e in events if e["kind"] == "notify_failed"]
    assert len(failed) == 3 and failed[0].startswith("dz-limit: notification 2 (json) of raised")

    # the token is nowhere kept: not in the store's files, its events, or any log record
    for path in Path(store.path).rglob("*"):
        if path.is_file():
            assert SECRET.encode() not in path.read_bytes(), path
    assert not [e for e in events if SECRET in e["message"]]
    assert "apprise" in {r.name.split(".")[0] for r in caplog.records}   # it did log, masked
    assert not [r for r in caplog.records if SECRET in r.getMessage()]


def test_a_failing_notifier_never_raises(tmp_path):
    text = CAMPAIGN + textwrap.dedent("""\
        alerts:
          notify: ["json://127.0.0.1:1/x", "env:NOT_SET", "block:no-such-block"]
          rules:
            - {name: runs, kind: run_failed}
        """)
    store = CampaignStore.create(str(tmp_path / "s.zarr"), campaign_yaml=text)
    store.log_event("process", "failed", "captures 0–3: SolverError: singular")
    trans = check_alerts(store, parse_campaign(text, "c.yaml"), T0_US, environ={})
    assert [t.kind for t in trans] == ["raised"]
    failed = [e["message"] for e in store.events(section="alert", kind="notify_failed")]
    assert len(failed) == 3
    assert "environment variable NOT_SET is not set" in failed[1]
    assert "Prefect block 'no-such-block' could not be loaded" in failed[2]


@pytest.mark.slow
def test_process_flow_runs_the_alerts_and_emits_a_prefect_event(prefect_harness, tmp_path, webhook,
                                                                monkeypatch):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.sorting import LogSort
    from prefect.events.filters import EventFilter, EventNameFilter

    from pipeline.acquisition import import_archive
    from pipeline.processing.flows import process_flow
    from pipeline.simulation import make_scenario, write_archive

    # oracle: a test of alerts, not of calibration (blind views cost ≈ 10 s)
    archive = write_archive(make_scenario("table2-y", captures=4, frames_per_capture=2, seed=5),
                            tmp_path / "archive", oracle=True)
    text = (archive / "campaign.yaml").read_text()
    store_path = str(tmp_path / "s.zarr")
    import_archive(archive, CampaignStore.create(store_path, campaign_yaml=text))
    config = tmp_path / "alerts.yaml"
    config.write_text(text + textwrap.dedent(f"""\
        alerts:
          method: stationary
          notify: ["json://127.0.0.1:{webhook.port}/hook/${{HOOK_TOKEN}}"]
          rules:
            - {{name: dy-limit, kind: threshold, axis: dy, abs_above_mm: 1, consecutive: 2}}
        """))
    monkeypatch.setenv("HOOK_TOKEN", SECRET)

    lines = process_flow(store_path, ["stationary"], config_path=str(config), current=True)
    # table2-y moves 0, 0, 1.6, 3.2 mm in y: the last two captures are beyond 1 mm
    assert any(line.startswith("alert raised: dy-limit: |dy| > 1 mm on 2 captures") for line in lines)
    assert [m["title"].split(": ", 1)[1] for m in webhook.received] == ["ALERT dy-limit"]
    store = CampaignStore.open(store_path)
    assert [e["kind"] for e in store.events(section="alert")] == ["raised"]
    process_flow(store_path, ["stationary"], config_path=str(config), current=True)   # nothing new: no repeat
    assert len(webhook.received) == 1

    name_filter = EventFilter(event=EventNameFilter(prefix=["hivbdm.alert."]))
    deadline = time.monotonic() + 20
    with get_client(sync_client=True) as client:      # events and logs are sent in the background
        while time.monotonic() < deadline:
            events = client.read_events(filter=name_filter, limit=10).events
            logs = client.read_logs(limit=200, sort=LogSort.TIMESTAMP_DESC)
            if events and any(log.message.startswith("alert raised") for log in logs):
                break
            time.sleep(0.5)
    assert [e.event for e in events] == ["hivbdm.alert.raised"]
    assert events[0].payload["rule"] == "dy-limit" and SECRET not in json.dumps(events[0].payload)
    assert any(log.message.startswith("alert raised: dy-limit") for log in logs)   # in the run's log
    assert not [log for log in logs if SECRET in log.message]                     # no token
    for path in Path(store_path).rglob("*"):
        if path.is_file():
            assert SECRET.encode() not in path.read_bytes(), path
