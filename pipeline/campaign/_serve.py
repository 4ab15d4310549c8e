"""`hivbdm campaign serve`: acquisition emitting capture events, processing as an event-driven
Prefect deployment, a housekeeping tick, one console line per capture and per run.

Threads in the serve process: acquisition (its own writer calls ``_Serve.committed`` per
capture: a Prefect event, a gap check, a progress line), housekeeping (every ``schedule.every``:
silent sensors; the place for alerts), a run monitor (one line per finished run, each distinct
warning of the runs once) and, in the main thread, Prefect's runner (``prefect.serve``).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import os
import signal
import sys
import threading
import time
import zoneinfo
from pathlib import Path

from pipeline.acquisition import run_acquisition
from pipeline.campaign._gaps import GapWatch
from pipeline.campaign._server import hivbdm_home, standing_prefect_server
from pipeline.core import UserError

RUNNER_POLL_S = 1.0          # how often the runner looks for runs due (Prefect's default: 10 s)
MONITOR_POLL_S = 2.0         # how often serve looks for finished runs to print
SERVER_POLL_S = 2.0          # how often serve asks its Prefect server for /health
SERVER_HUNG_S = 30.0         # serve's own server alive but not answering this long: restarted
STOP_GRACE_S = 30.0          # after SIGTERM, the runner's own shutdown may take this long


def host_timezone() -> str:
    """The host's IANA zone name (for the nightly cron), UTC when it cannot be told."""
    candidates = [os.environ.get("TZ", "").lstrip(":")]
    with contextlib.suppress(OSError):
        candidates.append(str(Path("/etc/localtime").resolve()).split("zoneinfo/", 1)[-1])
    with contextlib.suppress(OSError):
        candidates.append(Path("/etc/timezone").read_text().strip())
    for name in candidates:
        with contextlib.suppress(Exception):
            if name:
                zoneinfo.ZoneInfo(name)
                return name
    return "UTC"


class Console:
    """serve's output: progress lines, and each distinct warning once."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self._warned: set[str] = set()
        self._lock = threading.Lock()

    def line(self, text: str) -> None:
        with self._lock:
            print(text, file=self.stream, flush=True)

    def warn(self, text: str) -> bool:
        """Print ``warning: text`` unless printed before; whether it was printed."""
        with self._lock:
            if text in self._warned:
                return False
            self._warned.add(text)
            print(f"warning: {text} (printed once)", file=self.stream, flush=True)
            return True


@contextlib.contextmanager
def campaign_lock(name: str):
    """One serve per campaign: a second one is a user error naming the holder."""
    path = hivbdm_home() / f"serve-{name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            raise UserError(f"campaign {name!r} is already served (pid {fh.read().strip() or '?'}, "
                            f"lock {path})") from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        yield


class _Serve:
    def __init__(self, campaign, store, console: Console):
        self.campaign, self.store, self.console = campaign, store, console
        index = store.frame_index("camera") if "camera" in store.sections() else None
        last_us = None
        if index is not None and len(index):
            last_us = int(index.time_us[index.capture == index.capture.max()].min())
        self.gaps = GapWatch(campaign.schedule.every_s, last_us)
        self.snapshot: dict = {}
        self.stop = threading.Event()            # serve stops (its threads end)
        self.acquisition_stop = threading.Event()   # the engine's own: it sets it when it ends
        self.acquisition: threading.Thread | None = None
        self._held: list[tuple] = []             # serve's events not yet written (full disk)
        self._events_lock = threading.Lock()
        self.dropped = 0             # redundant waiting runs deleted (run monitor)
        self.server_down = threading.Event()    # the Prefect API does not answer
        self.outages = 0
        self.recorded: set[str] = set()         # flow run ids whose crash is in the store already

    # ---- acquisition side (writer thread) --------------------------------------------------

    def committed(self, done) -> None:
        from prefect.events import emit_event

        from pipeline.processing.flows import CAPTURE_COMMITTED, campaign_resource_id

        name = self.campaign.name
        emit_event(event=CAPTURE_COMMITTED,
                   resource={"prefect.resource.id": campaign_resource_id(name),
                             "prefect.resource.name": name},
                   payload={"capture": done.capture, "frames": done.frames,
                            "first_time_us": done.first_time_us, "store": str(self.campaign.store)})
        gap = self.gaps.capture(done.first_time_us)
        if gap:
            self.log_event("acquisition", "gap", gap)
            self.console.line(f"gap: {gap}")
        series = ", ".join(f"{n} {s['samples']}" for n, s in self.snapshot.get("series", {}).items())
        self.console.line(f"capture {done.capture}: {done.frames} frames committed"
                          + (f"; {series}" if series else ""))

    def progress(self, snapshot: dict) -> None:
        self.snapshot = snapshot

    # ---- housekeeping tick -----------------------------------------------------------------

    def housekeeping(self) -> None:
        """Every ``schedule.every``: silent sensors become gap events (once per silence)."""
        every_s = max(self.campaign.schedule.every_s, 1.0)
        while not self.stop.wait(every_s):
            now_us = time.time_ns() // 1000
            series = self.snapshot.get("series", {})
            for message in self.gaps.series(self.series_rows(series),
                                            {n: s["rate_hz"] for n, s in series.items()}, now_us):
                self.log_event("acquisition", "gap", message)
                self.console.line(f"gap: {message}")
            self.check_alerts(now_us)
            self.flush_events()

    def series_rows(self, series: dict) -> dict[str, int]:
        """Rows each series sensor has committed, read from the store (the engine's progress
        snapshot is refreshed per burst only: a camera hanging in a reconnect would make
        every sensor look silent)."""
        out = {}
        for name, stats in series.items():
            try:
                out[name] = self.store.committed_rows(name)
            except Exception:  # noqa: BLE001 - a store busy or full: the engine's count
                out[name] = stats["samples"]
        return out

    def log_event(self, section: str, kind: str, message: str) -> None:
        """A store event from serve's own threads; one that cannot be written (a full disk) is
        held with its time and written with the next one or at the next housekeeping tick,
        never raised; the failure is printed once per kind of error."""
        with self._events_lock:
            self._held.append((section, kind, message, time.time_ns() // 1000))
        self.flush_events()

    def flush_events(self) -> None:
        """Write the held events, oldest first, until one fails."""
        with self._events_lock:
            while self._held:
                section, kind, message, time_us = self._held[0]
                try:
                    self.store.log_event(section, kind, message, time_us=time_us)
                except Exception as exc:  # noqa: BLE001 - housekeeping must go on
                    if len(self._held) > 10_000:
                        self._held.pop(0)
                    self.console.warn(f"store events held (not yet written): {type(exc).__name__}"
                                      f": {exc.strerror if isinstance(exc, OSError) else exc}")
                    return
                self._held.pop(0)

    def check_alerts(self, now_us: int) -> None:
        """The time-based alert rules (no capture, target lost) between processing runs; the
        processing runs check the rest (docs/alerts.md)."""
        if self.campaign.alerts is None:
            return
        from pipeline.processing import check_alerts

        try:
            for t in check_alerts(self.store, self.campaign, now_us):
                self.console.line(f"alert {t.kind}: {t.message}")
        except Exception as exc:  # noqa: BLE001 - alerting must not stop acquisition
            self.console.warn(f"alerts not evaluated: {type(exc).__name__}: {exc}")

    # ---- Prefect server watch --------------------------------------------------------------

    def watch_server(self, server, deployment_id) -> None:
        """Acquisition never waits on Prefect; when the API stops answering: one line and an
        event (``process``/``server_lost``); serve's own server is started again on its port
        when its process is gone (or hung for ``SERVER_HUNG_S``: ``server_restarted``); once it
        answers (``server_restored``), runs left RUNNING by a dead process are crashed and one
        catch-up run takes every capture committed meanwhile (their events were lost)."""
        from pipeline.campaign._server import healthy, owns_server, restart_server, server_alive

        own = owns_server(server)
        down_since = None
        while not self.stop.wait(SERVER_POLL_S):
            if healthy(server.url, timeout_s=5.0):
                if down_since is not None:
                    self.restored(deployment_id, time.monotonic() - down_since)
                    down_since = None
                self.server_down.clear()       # also when only the runner had given up
                continue
            if down_since is None:
                down_since = time.monotonic()
                self.server_down.set()
                self.outages += 1
                message = f"Prefect API {server.url} does not answer; acquisition goes on"
                self.console.line(f"warning: {message}")
                self.log_event("process", "server_lost", message)
            hung = time.monotonic() - down_since > SERVER_HUNG_S
            if own and (hung or not server_alive()):
                try:
                    restart_server(server.url)
                except Exception as exc:  # noqa: BLE001 - try again next poll
                    self.console.warn(f"Prefect server not restarted: {type(exc).__name__}: {exc}")
                    continue
                message = f"Prefect server restarted on {server.url}"
                self.console.line(message)
                self.log_event("process", "server_restarted", message)

    def restored(self, deployment_id, outage_s: float) -> None:
        """The API answers again: crash the runs whose process died meanwhile, queue a catch-up."""
        from pipeline.campaign._recovery import catch_up_after_outage

        try:
            crashed = catch_up_after_outage(self.campaign.name, deployment_id, self.store)
            self.recorded.update(crashed)
        except Exception as exc:  # noqa: BLE001 - the interval schedule catches up anyway
            self.console.warn(f"no catch-up run queued: {type(exc).__name__}: {exc}")
            crashed = []
        message = (f"Prefect API back after {outage_s:.0f} s; {len(crashed)} runs left by dead "
                   "processes marked crashed, one catch-up run queued")
        self.console.line(message)
        self.log_event("process", "server_restored", message)
        self.server_down.clear()

    # ---- run monitor -----------------------------------------------------------------------

    def monitor(self, deployment_id, since: dt.datetime, recorded=()) -> None:
        """One line per finished run of the deployment; each distinct run warning once; at most
        one waiting run besides the batch re-solves (``_recovery.drop_surplus_runs``). A run
        Prefect reports CRASHED (its process died, maybe before the flow's code started, which
        then logged nothing) becomes a store event ``process``/``crashed`` and the alerts are
        evaluated (rule ``run_failed``); ``recorded``: ids the recovery recorded already."""
        from prefect.client.orchestration import get_client
        from prefect.client.schemas.filters import (
            DeploymentFilter,
            DeploymentFilterId,
            FlowRunFilter,
            FlowRunFilterEndTime,
            FlowRunFilterState,
            FlowRunFilterStateType,
            LogFilter,
            LogFilterFlowRunId,
            LogFilterLevel,
        )
        from prefect.client.schemas.objects import TERMINAL_STATES

        from pipeline.campaign._recovery import died_message, drop_surplus_runs

        self.recorded.update(str(i) for i in recorded)
        seen = self.recorded
        while not self.stop.wait(MONITOR_POLL_S):
            try:
                with get_client(sync_client=True) as client:
                    self.dropped += drop_surplus_runs(client, deployment_id)
                    if self.dropped:
                        self.console.warn("processing is slower than the captures: a waiting run "
                                          "takes the captures of the events behind it (their "
                                          "runs are dropped)")
                    runs = client.read_flow_runs(
                        flow_run_filter=FlowRunFilter(
                            end_time=FlowRunFilterEndTime(after_=since),
                            state=FlowRunFilterState(type=FlowRunFilterStateType(
                                any_=list(TERMINAL_STATES)))),
                        deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id])))
                    for run in sorted(runs, key=lambda r: r.end_time or since):
                        if str(run.id) in seen:
                            continue
                        seen.add(str(run.id))
                        if run.state.type.value == "CRASHED":
                            self.log_event("process", "crashed",
                                           died_message(run.name, run.state.message))
                            self.check_alerts(time.time_ns() // 1000)
                        elif run.state.type.value == "FAILED" and not self._failure_recorded(run):
                            self.log_event("process", "failed", unrecorded_failure_message(
                                run.name, run.state.message))
                            self.check_alerts(time.time_ns() // 1000)
                        logs = client.read_logs(LogFilter(flow_run_id=LogFilterFlowRunId(any_=[run.id]),
                                                          level=LogFilterLevel(ge_=30)))
                        for log in logs:
                            self.console.warn(log.message)
                        self.console.line(f"run {run.name}: {run.state.name} in "
                                          f"{run.total_run_time.total_seconds():.1f} s")
            except Exception as exc:  # noqa: BLE001 - the monitor only prints
                self.console.warn(f"cannot read runs from Prefect: {type(exc).__name__}: {exc}")


    def _failure_recorded(self, run) -> bool:
        """Did the failed run write its own ``process``/``failed`` event? (One processing run at a
        time, so an event between its start and end is its own.) A run that failed on a full
        disk could not."""
        start, end = run.start_time or run.expected_start_time, run.end_time
        if start is None or end is None:
            return False
        lo, hi = (int(t.timestamp() * 1e6) for t in (start, end))
        return any(lo - 1_000_000 <= int(e["time_us"]) <= hi + 1_000_000
                   for e in self.store.events("process", "failed"))


def unrecorded_failure_message(run_name: str, state_message: str | None) -> str:
    """The event serve writes for a run that failed without recording it (a full disk)."""
    why = (state_message or "no message").strip().splitlines()[0][:300]
    return f"run {run_name!r} failed and could not record it in the store: {why}"


def serve_forever(campaign, store, console: Console | None = None) -> int:
    """Acquire and process until Ctrl-C/SIGTERM (the runner's signal handling stops it)."""
    console = console or Console()
    os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")   # serve prints
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    with campaign_lock(campaign.name), standing_prefect_server() as server:
        from prefect.settings import PREFECT_API_URL, temporary_settings

        from pipeline.campaign._recovery import recover_runs
        from pipeline.campaign._warm import use_warm_flow_processes
        from pipeline.processing import pending_detection
        from pipeline.processing.flows import SERVE_PID_ENV, process_deployment

        stack = contextlib.ExitStack()     # prefect may have read its settings before: set the URL
        stack.enter_context(temporary_settings(updates={PREFECT_API_URL: server.url}))
        os.environ[SERVE_PID_ENV] = str(os.getpid())     # flow runs exit when serve is gone
        use_warm_flow_processes()                         # runs fork from a preloaded server
        started = dt.datetime.now(dt.UTC)
        deployment = process_deployment(campaign, campaign.store, timezone=host_timezone())
        deployment_id = deployment.apply()
        pending = pending_detection(store)
        caps = store.frame_index("camera").capture[pending] if len(pending) else []
        fallback = f"captures {int(min(caps))}–{int(max(caps))}" if len(caps) else "no new captures"
        recovery = recover_runs(campaign.name, deployment_id, store, fallback)
        s = _Serve(campaign, store, console)
        sched = campaign.schedule
        console.line(
            f"serving campaign {campaign.name!r}: bursts every {sched.every_s:g} s; processing on "
            f"each capture (debounce {sched.debounce_s:g} s), every {sched.process_every_s:g} s "
            f"to catch up, batch re-solve "
            + (f"daily at {sched.batch_resolve_at} {host_timezone()}" if sched.batch_resolve_cron
               else "off")
            + f"; Prefect API {server.url}" + (" (adopted)" if server.adopted else "")
            + "; Ctrl-C stops")
        if recovery.crashed or recovery.dropped_late:
            console.line(f"recovered: {len(recovery.crashed)} runs left by a stopped serve marked "
                         f"crashed, {recovery.dropped_late} missed runs replaced by one catch-up run")
        threads = [
            threading.Thread(target=run_acquisition, name="acquisition", daemon=True,
                             kwargs={"campaign": campaign, "store": store, "captures": None,
                                     "stop_event": s.acquisition_stop, "progress": s.progress,
                                     "on_commit": s.committed, "check_format": False}),
            threading.Thread(target=s.housekeeping, name="housekeeping", daemon=True),
            threading.Thread(target=s.monitor, args=(deployment_id, started, recovery.crashed_ids),
                             name="run-monitor", daemon=True),
            threading.Thread(target=s.watch_server, args=(server, deployment_id),
                             name="server-watch", daemon=True),
        ]
        s.acquisition = threads[0]
        for t in threads:
            t.start()
        try:
            run_runner(s, deployment)
        finally:
            s.stop.set()
            s.acquisition_stop.set()
            threads[0].join(timeout=30)
            stack.close()
    return 0


def run_runner(s: _Serve, deployment) -> None:
    """Prefect's runner (``prefect.serve``'s, one run at a time) until SIGTERM or Ctrl-C. The
    runner gives up after a few minutes of an unanswering API (or returns on its own during
    an outage): it is then started again once serve's server watch sees the API answer."""
    import asyncio

    from prefect.runner import Runner

    class _Runner(Runner):
        def handle_sigterm(self, *args, **kwargs):
            s.stop.set()
            threading.Thread(target=_exit_if_stuck, args=(s,), name="stop-grace",
                             daemon=True).start()
            super().handle_sigterm(*args, **kwargs)

    while not s.stop.is_set():
        runner = _Runner(limit=1, query_seconds=RUNNER_POLL_S, prefetch_seconds=0)
        try:
            runner.add_deployment(deployment)
            asyncio.run(runner.start())
        except KeyboardInterrupt:
            s.stop.set()
        except Exception as exc:  # noqa: BLE001 - an API gone while (re)starting: wait for it
            s.console.warn(f"Prefect runner stopped: {type(exc).__name__}: {exc}")
        if s.stop.is_set():
            return
        s.console.line("Prefect runner stopped (API unreachable): started again once it answers")
        s.server_down.set()             # the watch clears it once /health answers
        previous = {sig: signal.signal(sig, lambda *_: s.stop.set())
                    for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            while s.server_down.is_set() and not s.stop.wait(SERVER_POLL_S):
                pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def _exit_if_stuck(s: _Serve) -> None:
    """SIGTERM: the runner's shutdown talks to the Prefect API and retries for minutes when it
    is gone. Past ``STOP_GRACE_S`` acquisition is stopped cleanly (what arrived is committed)
    and serve exits; its server dies with it, runs left are recovered at the next start."""
    time.sleep(STOP_GRACE_S)
    s.console.line(f"Prefect runner did not stop within {STOP_GRACE_S:g} s (API unreachable?): "
                   "stopping acquisition and exiting")
    s.acquisition_stop.set()
    if s.acquisition is not None:
        s.acquisition.join(timeout=60)
    os._exit(0)
