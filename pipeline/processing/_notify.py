"""The alerts' shell: read the store, evaluate the rules (``_alerts``), record the transitions as
``alert`` events, emit Prefect events and send apprise notifications.

Secrets stay out of everything kept: a notify entry is resolved only here, at send time
(``${VAR}`` and ``env:VAR`` from the environment, ``block:NAME`` from a Prefect ``Secret``
block); the resolved URLs and values are masked in apprise's log records while it sends, and
what is logged or stored about a notification is its position and scheme, never its URL. A
failed notification is a warning and an ``alert``/``notify_failed`` event, never an exception.
apprise and prefect are imported when used.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import re
import tempfile
from collections.abc import Callable, Mapping
from contextlib import contextmanager
from pathlib import Path

from pipeline.config import AlertsModel, Campaign
from pipeline.core import host_time_us
from pipeline.processing._alerts import (
    Transition,
    alert_inputs,
    evaluate_alerts,
    state_from_events,
)

log = logging.getLogger("hivbdm.alerts")
_ENV_REF = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
MASK = "***"
TITLES = {"raised": "ALERT", "repeated": "STILL ACTIVE", "resolved": "RESOLVED"}


class NotifyError(Exception):
    """A notify entry that cannot be resolved or sent (the message names no secret)."""


def resolve_notify(entry: str, environ: Mapping[str, str],
                   load_block: Callable[[str], object] | None = None) -> list[str]:
    """The apprise URLs of one ``alerts.notify`` entry; NotifyError names a missing variable or
    block, never a value."""
    if entry.startswith("env:"):
        name = entry[4:]
        if not environ.get(name):
            raise NotifyError(f"environment variable {name} is not set")
        return environ[name].split()
    if entry.startswith("block:"):
        name = entry[6:]
        try:
            value = (load_block or _load_secret_block)(name)
        except Exception as exc:  # noqa: BLE001 - no server, no block, wrong type: say which
            why = str(exc) if isinstance(exc, LookupError) else type(exc).__name__
            raise NotifyError(f"Prefect block {name!r} could not be loaded ({why})") from None
        urls = value if isinstance(value, list) else str(value).split()
        return [str(u) for u in urls]
    missing = [v for v in _ENV_REF.findall(entry) if v not in environ]
    if missing:
        raise NotifyError(f"environment variable {missing[0]} is not set")
    return [_ENV_REF.sub(lambda m: environ[m.group(1)], entry)]


def _load_secret_block(name: str):
    from prefect.blocks.system import Secret
    from prefect.settings import PREFECT_API_URL

    if not PREFECT_API_URL.value():              # Secret.load would start a temporary server
        raise LookupError("no Prefect API (PREFECT_API_URL) to load the block from")

    return Secret.load(name).get()


def scheme_of(entry: str) -> str:
    return entry.split(":", 1)[0] if ":" in entry else "?"


class _MaskSecrets(logging.Filter):
    """Replaces each secret string in a record's message (apprise logs URLs at debug level)."""

    def __init__(self, secrets: list[str]):
        super().__init__()
        self.secrets = sorted({s for s in secrets if len(s) >= 4}, key=len, reverse=True)

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        cleaned = message
        for s in self.secrets:
            cleaned = cleaned.replace(s, MASK)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        record.exc_info = record.exc_text = None     # a traceback may quote the URL
        return True


@contextmanager
def _masked(logger_name: str, secrets: list[str]):
    logger, mask = logging.getLogger(logger_name), _MaskSecrets(secrets)
    handlers = logging.getLogger().handlers + logger.handlers
    logger.addFilter(mask)
    for h in handlers:
        h.addFilter(mask)
    try:
        yield
    finally:
        logger.removeFilter(mask)
        for h in handlers:
            h.removeFilter(mask)


def send_notification(url: str, title: str, body: str, kind: str) -> bool:
    """One apprise URL, one message; True when apprise says it was delivered."""
    import apprise

    ap = apprise.Apprise()
    if not ap.add(url):
        return False
    notify_type = apprise.NotifyType.SUCCESS if kind == "resolved" else apprise.NotifyType.FAILURE
    return bool(ap.notify(title=title, body=body, notify_type=notify_type))


def _secrets_of(entry: str, urls: list[str], environ: Mapping[str, str]) -> list[str]:
    values = [environ.get(v, "") for v in _ENV_REF.findall(entry)]
    if entry.startswith("env:"):
        values.append(environ.get(entry[4:], ""))
    return values + urls


def notify(alerts: AlertsModel, campaign_name: str, transition: Transition, store=None,
           environ: Mapping[str, str] | None = None, sender=send_notification) -> int:
    """Send one transition to every ``alerts.notify`` entry; returns how many were delivered.
    A failure is logged and recorded (``alert``/``notify_failed``), never raised."""
    environ = os.environ if environ is None else environ
    title = f"hivbdm {campaign_name}: {TITLES[transition.kind]} {transition.rule}"
    delivered = 0
    for i, entry in enumerate(alerts.notify, 1):
        what = f"notification {i} ({scheme_of(entry)})"
        reason, urls = None, []
        try:
            urls = resolve_notify(entry, environ)
            with _masked("apprise", _secrets_of(entry, urls, environ)):
                sent = [sender(url, title, transition.message, transition.kind) for url in urls]
            reason = None if sent and all(sent) else "not delivered"
        except NotifyError as exc:
            reason = str(exc)
        except Exception as exc:  # noqa: BLE001 - a notifier must never stop processing
            reason = f"{type(exc).__name__}"
        if reason is None:
            delivered += 1
            continue
        log.warning("%s: %s of %s failed: %s", transition.rule, what, transition.kind, reason)
        if store is not None:
            _record(store, "notify_failed", f"{transition.rule}: {what} of {transition.kind} "
                                             f"failed: {reason}")
    return delivered


def emit_alert_event(campaign_name: str, transition: Transition) -> bool:
    """``hivbdm.alert.raised|resolved`` to Prefect when an API is configured (a standing server,
    or the temporary one of the flow run we are in); False otherwise. Never starts a server
    (Prefect's own default would start a temporary one) and never raises."""
    if transition.kind not in ("raised", "resolved"):
        return False
    try:
        from prefect.context import FlowRunContext, TaskRunContext
        from prefect.events import emit_event
        from prefect.settings import PREFECT_API_URL

        in_run = FlowRunContext.get() is not None or TaskRunContext.get() is not None
        if not PREFECT_API_URL.value() and not in_run:
            return False

        event = emit_event(
            event=f"hivbdm.alert.{transition.kind}",
            resource={"prefect.resource.id": f"hivbdm.alert.{campaign_name}.{transition.rule}",
                      "prefect.resource.name": transition.rule},
            related=[{"prefect.resource.id": f"hivbdm.campaign.{campaign_name}",
                      "prefect.resource.role": "campaign",
                      "prefect.resource.name": campaign_name}],
            payload={"campaign": campaign_name, "rule": transition.rule,
                     "rule_kind": transition.rule_kind, "message": transition.message})
        return event is not None
    except Exception as exc:  # noqa: BLE001 - no API, no events: the store and apprise still have it
        log.debug("no Prefect event for %s: %s", transition.rule, type(exc).__name__)
        return False


def _record(store, kind: str, message: str, time_us: int | None = None) -> None:
    try:
        store.log_event("alert", kind, message, time_us=time_us)
    except Exception as exc:  # noqa: BLE001 - a read-only or failing store: the log says so
        log.warning("could not record alert event %s in %s: %s", kind, store.path, type(exc).__name__)


@contextmanager
def _evaluation_lock(store):
    """One evaluation at a time per local store (the flow's task and serve's tick), so a
    transition is recorded once."""
    local = str(store.path)
    if "://" in local and not local.startswith("file://"):
        yield                                  # object storage: no shared file system to lock on
        return
    digest = hashlib.sha256(os.path.realpath(local.removeprefix("file://")).encode()).hexdigest()[:20]
    path = Path(tempfile.gettempdir()) / f"hivbdm-locks-{os.getuid()}" / f"alerts-{digest}"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def check_alerts(store, campaign: Campaign, now_us: int | None = None, *,
                 environ: Mapping[str, str] | None = None) -> list[Transition]:
    """Evaluate ``campaign.alerts`` on ``store`` (opened for append) at ``now_us`` (default:
    now), record each transition as an ``alert`` event, emit it to Prefect and notify it.

    For the flow's last task and for ``serve``'s periodic tick (time-based rules: no capture,
    target lost). Returns the transitions; never raises for a notifier or Prefect."""
    alerts = campaign.alerts
    if alerts is None or not alerts.rules:
        return []
    now_us = host_time_us() if now_us is None else int(now_us)
    monitored = [n for n, r in campaign.roles().items() if r == "moving"]
    with _evaluation_lock(store):
        inputs = alert_inputs(store.read_results(alerts.method), store.frame_index("camera").time_us,
                              store.events(section="process"), monitored)
        state = state_from_events(store.events(section="alert"))
        _, transitions = evaluate_alerts(alerts, inputs, now_us, state)
        for t in transitions:
            _record(store, t.kind, t.message, time_us=t.time_us)
    for t in transitions:
        log.info("alert %s: %s", t.kind, t.message)
        emit_alert_event(campaign.name, t)
        notify(alerts, campaign.name, t, store=store, environ=environ)
    return transitions
