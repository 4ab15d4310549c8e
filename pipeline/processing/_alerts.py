"""Alert rules evaluated on the current result, the capture log and the run log: pure, no I/O.

``evaluate_alerts(alerts, inputs, now_us, state)`` → ``(state, transitions)``. The state of a
rule (active since when, last notified when) is rebuilt from the store's ``alert`` events by
``state_from_events``, so the event log is the one record and evaluating twice on the same
inputs gives no new transition. A condition with no evidence (too few captures, no run yet)
keeps the rule as it was. Threshold rules have hysteresis: raised after ``consecutive``
captures in a row beyond the limit, resolved after as many back within it. A crossing that
began and ended among captures appended since the rule's last transition (a catch-up run) is
still raised, then resolved at the next evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from datetime import UTC, datetime

import numpy as np

from pipeline.config import (
    AXES,
    AlertsModel,
    NoCaptureRule,
    RateRule,
    RunFailedRule,
    TargetLostRule,
    ThresholdRule,
    parse_duration_s,
)

US_PER_S = 1_000_000
US_PER_DAY = 86_400 * US_PER_S
TRANSITIONS = ("raised", "repeated", "resolved")   # kinds of the store's ``alert`` events
RUN_KINDS = ("completed", "failed", "crashed")     # ``process`` events that end a run


@dataclass(frozen=True, eq=False)
class TargetSeries:
    """One monitored target in the current result: per capture (C,)."""

    time_us: np.ndarray                 # int64 µs since the epoch
    capture: np.ndarray                 # int64 capture numbers
    values_mm: dict[str, np.ndarray]    # axis (dx ... level_dz) → float, NaN where not solved
    found: np.ndarray                   # bool: the target's corners were used in the solve


@dataclass(frozen=True, eq=False)
class AlertInputs:
    """What the rules look at, read by the shell from the store."""

    targets: dict[str, TargetSeries] = field(default_factory=dict)
    last_capture_us: int | None = None            # newest committed capture (raw/camera)
    last_run: tuple[str, int, str] | None = None  # (kind, time_us, message) of the newest ended run


@dataclass(frozen=True)
class AlertState:
    """A rule's state: active since ``since_us``, last notified at ``notified_us``; its last
    transition at ``last_event_us`` (0: none yet)."""

    active: bool = False
    since_us: int = 0
    notified_us: int = 0
    last_event_us: int = 0


@dataclass(frozen=True)
class Transition:
    """A change to record and notify: ``kind`` raised | repeated | resolved."""

    rule: str
    rule_kind: str
    kind: str
    time_us: int
    message: str                        # starts with "<rule name>: "


def iso(time_us: int) -> str:
    return datetime.fromtimestamp(time_us / US_PER_S, UTC).strftime("%Y-%m-%d %H:%M:%SZ")


def span(seconds: float) -> str:
    """3 d 4 h, 2 h 5 min, 12 min, 40 s."""
    s = round(seconds)
    for unit, size, sub, sub_size in (("d", 86400, "h", 3600), ("h", 3600, "min", 60)):
        if s >= size:
            rest = (s % size) // sub_size
            return f"{s // size} {unit}" + (f" {rest} {sub}" if rest else "")
    return f"{s // 60} min" if s >= 60 else f"{s} s"


# --- reading the inputs (pure: records and datasets in, AlertInputs out) ------------------------

def alert_inputs(results, capture_time_us: np.ndarray, run_events: list[dict],
                 monitored: list[str]) -> AlertInputs:
    """``results``: an xarray ``results/<method>`` (or None); ``capture_time_us``: the committed
    frames' times; ``run_events``: the store's ``process`` events, oldest first; ``monitored``:
    the campaign's monitored targets (a result without a ``target`` dimension has one)."""
    targets: dict[str, TargetSeries] = {}
    if results is not None and results.sizes.get("capture", 0):
        names = [str(t) for t in results["target"].values] if "target" in results.dims else None
        time_us = results["time"].values.astype("datetime64[us]").astype(np.int64)
        capture = results["capture"].values.astype(np.int64)
        for j, name in enumerate(names or monitored[:1]):
            values = {}
            for axis in AXES:
                if f"{axis}_mm" in results:
                    var = results[f"{axis}_mm"]
                    var = var.isel(target=j) if "target" in var.dims else var
                    values[axis] = np.asarray(var.values, dtype=float)
            corners = results.get(f"corners_{name}")
            found = (np.asarray(corners.values) > 0 if corners is not None
                     else np.isfinite(values.get("dx", np.full(len(capture), np.nan))))
            targets[name] = TargetSeries(time_us, capture, values, found)
    ended = [e for e in run_events if e["kind"] in RUN_KINDS]
    last = ended[-1] if ended else None
    return AlertInputs(
        targets=targets,
        last_capture_us=int(np.max(capture_time_us)) if len(capture_time_us) else None,
        last_run=(last["kind"], last["time_us"], last["message"]) if last else None)


def state_from_events(events: list[dict]) -> dict[str, AlertState]:
    """Each rule's state from the store's ``alert`` events (oldest first)."""
    state: dict[str, AlertState] = {}
    for e in events:
        if e["kind"] not in TRANSITIONS or ": " not in e["message"]:
            continue
        rule, t = e["message"].split(": ", 1)[0], int(e["time_us"])
        if e["kind"] == "raised":
            state[rule] = AlertState(True, t, t, t)
        elif e["kind"] == "repeated" and rule in state:
            state[rule] = replace(state[rule], notified_us=t, last_event_us=t)
        elif e["kind"] == "resolved":
            state[rule] = AlertState(last_event_us=t)
    return state


# --- the rules ------------------------------------------------------------------------------

def _target(rule, inputs: AlertInputs) -> tuple[str, TargetSeries | None]:
    """The rule's target and its series (the one monitored target when the rule names none)."""
    if rule.target is not None:
        return rule.target, inputs.targets.get(rule.target)
    if len(inputs.targets) == 1:
        return next(iter(inputs.targets.items()))
    return "monitored target", None


def _crosses(rule: ThresholdRule, v: np.ndarray) -> np.ndarray:
    if rule.abs_above_mm is not None:
        return np.abs(v) > rule.abs_above_mm
    out = np.zeros(v.shape, bool)
    if rule.above_mm is not None:
        out |= v > rule.above_mm
    if rule.below_mm is not None:
        out |= v < rule.below_mm
    return out


def _limit_text(rule: ThresholdRule) -> str:
    if rule.abs_above_mm is not None:
        return f"|{rule.axis}| > {rule.abs_above_mm:g} mm"
    parts = []
    if rule.above_mm is not None:
        parts.append(f"{rule.axis} > {rule.above_mm:g} mm")
    if rule.below_mm is not None:
        parts.append(f"{rule.axis} < {rule.below_mm:g} mm")
    return " or ".join(parts)


def threshold_episodes(cross: np.ndarray, consecutive: int) -> list[tuple[int, int | None]]:
    """The episodes of a threshold rule along solved captures ``cross`` (bool, in order), with
    its hysteresis: (index where ``consecutive`` crossings in a row complete, index where as
    many back within complete, or None while it lasts)."""
    episodes: list[tuple[int, int | None]] = []
    active, run = False, 0
    for i, c in enumerate(cross):
        run = run + 1 if bool(c) != active else 0
        if run >= consecutive:
            active, run = not active, 0
            if active:
                episodes.append((i, None))
            else:
                episodes[-1] = (episodes[-1][0], i)
    return episodes


def threshold_condition(rule: ThresholdRule, target: str, series: TargetSeries | None,
                        missed_after_us: int | None = None) -> tuple[bool | None, str]:
    """Beyond the limit on the last ``consecutive`` solved captures (True), within it on as
    many (False), or mixed / too few (None: unchanged). With ``missed_after_us`` (the rule is
    not active; its last transition was then), an episode that began and ended among captures
    taken after that time is True too, so that a run appending many captures at once does not
    step over it (the next evaluation resolves it)."""
    if series is None or rule.axis not in series.values_mm:
        return None, ""
    v = series.values_mm[rule.axis]
    ok = np.flatnonzero(np.isfinite(v))
    if len(ok) < rule.consecutive:
        return None, ""
    last = ok[-rule.consecutive:]
    cross = _crosses(rule, v[last])
    if missed_after_us is not None and not cross.all():
        episodes = threshold_episodes(_crosses(rule, v[ok]), rule.consecutive)
        missed = [(a, b) for a, b in episodes if b is not None
                  and series.time_us[ok[a - rule.consecutive + 1]] > missed_after_us]
        if missed:
            a, b = missed[-1]
            run = ok[a - rule.consecutive + 1: b - rule.consecutive + 1]   # beyond the limit
            peak = run[np.argmax(np.abs(v[run]))]
            return True, (f"{_limit_text(rule)} on {rule.consecutive} captures in a row (captures "
                          f"{series.capture[run[0]]}–{series.capture[run[-1]]}, target {target}, "
                          f"among the captures appended since the last check, now back within): "
                          f"{rule.axis} {v[peak]:+.3f} mm at capture {series.capture[peak]}")
    where = (f"captures {series.capture[last[0]]}–{series.capture[last[-1]]}"
             if len(last) > 1 else f"capture {series.capture[last[0]]}")
    latest = f"{rule.axis} {v[last[-1]]:+.3f} mm at capture {series.capture[last[-1]]}"
    if cross.all():
        return True, (f"{_limit_text(rule)} on {rule.consecutive} captures in a row ({where}, "
                      f"target {target}): {latest}")
    if not cross.any():
        return False, f"target {target} back within {_limit_text(rule)} ({where}): {latest}"
    return None, ""


def rate_mm_per_day(time_us: np.ndarray, values_mm: np.ndarray) -> float:
    """Least-squares slope of ``values_mm`` over ``time_us``, in mm/day."""
    t_day = (time_us - time_us[0]) / US_PER_DAY
    return float(np.polyfit(t_day, values_mm, 1)[0])


def rate_condition(rule: RateRule, target: str,
                   series: TargetSeries | None) -> tuple[bool | None, str]:
    """|rate| over the last ``over`` (from the newest solved capture) above the limit; needs
    3 solved captures spanning at least half of ``over``."""
    if series is None or rule.axis not in series.values_mm:
        return None, ""
    v = series.values_mm[rule.axis]
    ok = np.isfinite(v)
    if ok.sum() < 3:
        return None, ""
    over_us = parse_duration_s(rule.over) * US_PER_S
    t_end = series.time_us[ok][-1]
    keep = ok & (series.time_us >= t_end - over_us)
    t, x = series.time_us[keep], v[keep]
    if len(t) < 3 or (t[-1] - t[0]) < over_us / 2:
        return None, ""
    rate = rate_mm_per_day(t, x)
    text = (f"{rule.axis} rate {rate:+.3f} mm/day over {span((t[-1] - t[0]) / US_PER_S)} "
            f"({len(t)} captures to {series.capture[keep][-1]}, target {target}),"
            f" limit {rule.above_mm_per_day:g} mm/day")
    return abs(rate) > rule.above_mm_per_day, text


def target_lost_condition(rule: TargetLostRule, name: str, series: TargetSeries | None,
                          now_us: int) -> tuple[bool | None, str]:
    """Not found on the captures since it was last seen, for at least ``for``."""
    if series is None or not len(series.found):
        return None, ""
    seen = np.flatnonzero(series.found)
    if len(seen) and seen[-1] == len(series.found) - 1:
        return False, f"target {name} found again at capture {series.capture[-1]}"
    first_lost = seen[-1] + 1 if len(seen) else 0
    since_us = int(series.time_us[first_lost])
    lost_s = (now_us - since_us) / US_PER_S
    n = len(series.found) - first_lost
    text = (f"target {name} not found since {iso(since_us)} ({span(lost_s)}, {n} captures "
            f"from {series.capture[first_lost]})")
    return lost_s >= parse_duration_s(rule.for_), text


def no_capture_condition(rule: NoCaptureRule, last_capture_us: int | None,
                         now_us: int) -> tuple[bool | None, str]:
    """No capture committed for at least ``for`` (no evidence before the first capture)."""
    if last_capture_us is None:
        return None, ""
    idle_s = (now_us - last_capture_us) / US_PER_S
    if idle_s >= parse_duration_s(rule.for_):
        return True, f"no capture for {span(idle_s)} (last at {iso(last_capture_us)})"
    return False, f"captures again (last at {iso(last_capture_us)})"


def run_failed_condition(rule: RunFailedRule,
                         last_run: tuple[str, int, str] | None) -> tuple[bool | None, str]:
    """The newest ended processing run failed or crashed."""
    if last_run is None:
        return None, ""
    kind, time_us, message = last_run
    return kind in ("failed", "crashed"), f"processing run {kind} at {iso(time_us)}: {message}"


def condition(rule, inputs: AlertInputs, now_us: int,
              before: AlertState | None = None) -> tuple[bool | None, str]:
    """(active, what is seen) for any rule; active None: no evidence, keep the state.
    ``before``: the rule's state (a threshold rule that is not active looks for a crossing
    it stepped over since its last transition)."""
    if isinstance(rule, ThresholdRule):
        missed_after = None if before is None or before.active else before.last_event_us
        return threshold_condition(rule, *_target(rule, inputs), missed_after)
    if isinstance(rule, RateRule):
        return rate_condition(rule, *_target(rule, inputs))
    if isinstance(rule, TargetLostRule):
        return target_lost_condition(rule, *_target(rule, inputs), now_us)
    if isinstance(rule, NoCaptureRule):
        return no_capture_condition(rule, inputs.last_capture_us, now_us)
    if isinstance(rule, RunFailedRule):
        return run_failed_condition(rule, inputs.last_run)
    raise TypeError(f"unknown alert rule {rule!r}")


def repeat_s(rule, alerts: AlertsModel) -> float | None:
    """The rule's repeat interval in seconds (its own ``repeat``, even null, else the section's);
    None: never repeat."""
    value = rule.repeat if "repeat" in rule.model_fields_set else alerts.repeat
    seconds = parse_duration_s(value) if value is not None else 0.0
    return seconds if seconds > 0 else None


def evaluate_alerts(alerts: AlertsModel, inputs: AlertInputs, now_us: int,
                    state: dict[str, AlertState]) -> tuple[dict[str, AlertState], list[Transition]]:
    """New state and the transitions to record and notify, for every rule of ``alerts``."""
    new_state = dict(state)
    transitions: list[Transition] = []
    for rule in alerts.rules:
        before = state.get(rule.name, AlertState())
        active, seen = condition(rule, inputs, now_us, before)
        kind = None
        if active and not before.active:
            kind, new_state[rule.name] = "raised", AlertState(True, now_us, now_us, now_us)
            text = seen
        elif active and before.active:
            every = repeat_s(rule, alerts)
            if every is not None and now_us - before.notified_us >= every * US_PER_S:
                kind, new_state[rule.name] = "repeated", replace(before, notified_us=now_us,
                                                                     last_event_us=now_us)
                text = f"still active since {iso(before.since_us)}: {seen}"
        elif active is False and before.active:
            kind, new_state[rule.name] = "resolved", AlertState(last_event_us=now_us)
            text = f"resolved after {span((now_us - before.since_us) / US_PER_S)}: {seen}"
        if kind is not None:
            transitions.append(Transition(rule.name, rule.kind, kind, now_us, f"{rule.name}: {text}"))
    return new_state, transitions
