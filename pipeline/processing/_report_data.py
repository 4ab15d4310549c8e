"""What the field report shows, computed without plotting: gaps, alert state, thresholds from
the campaign's ``alerts:`` section, latest values and their text. Pure functions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import yaml

from pipeline.core import Quality

GAP_FACTOR = 3.0          # a gap: time between captures above this many times the median spacing
SMOOTH_CAPTURES = 5       # captures in the local line of the residual-from-smooth panels
BAND_VISIBLE_FRACTION = 0.05   # a ±2σ band narrower than this share of the axis range is invisible
ALERT_KINDS = ("raised", "repeated", "resolved")
DISPLACEMENT_AXES = ("dx", "dy", "dz", "level_dx", "level_dy", "level_dz")


# --- gaps ------------------------------------------------------------------------------------

def gap_mask(time_us: np.ndarray, factor: float = GAP_FACTOR) -> np.ndarray:
    """(N-1,) True where the step from sample i to i+1 exceeds ``factor`` × the median step."""
    t = np.asarray(time_us, dtype=np.int64)
    if len(t) < 3:
        return np.zeros(max(len(t) - 1, 0), dtype=bool)
    step = np.diff(t)
    median = np.median(step)
    return step > factor * median if median > 0 else np.zeros(len(step), dtype=bool)


def gaps(time_us: np.ndarray, factor: float = GAP_FACTOR) -> list[tuple[int, int]]:
    """(last sample before, first sample after) in µs for every gap."""
    t = np.asarray(time_us, dtype=np.int64)
    return [(int(t[i]), int(t[i + 1])) for i in np.flatnonzero(gap_mask(t, factor))]


def break_at_gaps(time_us: np.ndarray, *values: np.ndarray,
                  factor: float = GAP_FACTOR) -> tuple[np.ndarray, ...]:
    """Insert one NaN sample in the middle of every gap so that plotted lines break there.

    ``time_us`` (N,) int64 µs; each of ``values`` (N,) or (N, ...). Returns the time (int64,
    the gap's midpoint inserted) and each values array as float with a NaN row inserted."""
    t = np.asarray(time_us, dtype=np.int64)
    where = np.flatnonzero(gap_mask(t, factor)) + 1
    mid = (t[where - 1] + t[where]) // 2
    out = [np.insert(t, where, mid)]
    for v in values:
        v = np.asarray(v, dtype=float)
        out.append(np.insert(v, where, np.nan, axis=0))
    return tuple(out)


# --- smoothing and band visibility ----------------------------------------------------------

def local_line(values: np.ndarray, x: np.ndarray | None = None,
               window: int = SMOOTH_CAPTURES) -> np.ndarray:
    """Each sample's value on a straight line fitted (least squares, over ``x``, default the
    index) to the ``window`` nearest finite samples around it: follows drifts and ramps
    without following the scatter; NaN where fewer than 3 finite samples are near."""
    v = np.asarray(values, dtype=float)
    x = np.arange(len(v), dtype=float) if x is None else np.asarray(x, dtype=float)
    ok = np.flatnonzero(np.isfinite(v))
    out = np.full(len(v), np.nan)
    if len(ok) < 3:
        return out
    w = min(window, len(ok))
    pos = np.searchsorted(ok, np.arange(len(v)))
    lo = np.clip(pos - w // 2, 0, len(ok) - w)
    near = ok[lo[:, None] + np.arange(w)]              # (N, w) nearest finite samples
    xs, vs = x[near], v[near]
    xm, vm = xs.mean(axis=1), vs.mean(axis=1)
    sxx = ((xs - xm[:, None]) ** 2).sum(axis=1)
    sxv = ((xs - xm[:, None]) * (vs - vm[:, None])).sum(axis=1)
    fit = sxx > 0
    out[fit] = vm[fit] + sxv[fit] / sxx[fit] * (x[fit] - xm[fit])
    return out


def residual_from_smooth(values: np.ndarray, x: np.ndarray | None = None,
                         window: int = SMOOTH_CAPTURES) -> np.ndarray:
    """Values minus their local line (``local_line``): the scatter a ±2σ band should cover."""
    v = np.asarray(values, dtype=float)
    return v - local_line(v, x, window)


def band_visible(values: list[np.ndarray], sigmas: list[np.ndarray],
                 fraction: float = BAND_VISIBLE_FRACTION) -> bool:
    """Whether a ±2σ band can be seen at the scale of the plotted values: its median width
    against the range of all values (True when nothing has a σ: there is no band to lose)."""
    finite = [v[np.isfinite(v)] for v in values]
    finite = [v for v in finite if v.size]
    widths = np.concatenate([4 * s[np.isfinite(s)] for s in sigmas]) if sigmas else np.zeros(0)
    if not finite or not widths.size:
        return True
    span = float(np.ptp(np.concatenate(finite)))
    return span <= 0 or float(np.median(widths)) >= fraction * span


# --- alerts and thresholds ------------------------------------------------------------------

@dataclass(frozen=True)
class AlertStatus:
    """One rule's last alert event: ``active`` while raised/repeated and not resolved since."""

    rule: str
    active: bool
    kind: str           # raised, repeated or resolved: the last event of the rule
    since_us: int       # time of the raise that is (or was) active
    last_us: int        # time of the rule's last event
    message: str        # that event's message, without the "<rule>: " prefix


def alert_states(events: list[dict]) -> list[AlertStatus]:
    """Per rule, from the store's ``alert`` events (``message`` starts ``"<rule name>: "``),
    oldest first: active = raised or repeated with no later ``resolved``. Active rules first."""
    state: dict[str, AlertStatus] = {}
    for e in sorted(events, key=lambda e: e["time_us"]):
        if e.get("section", "alert") != "alert" or e["kind"] not in ALERT_KINDS:
            continue
        rule, sep, text = e["message"].partition(": ")
        if not sep:
            rule, text = e["message"].strip(), ""
        prev = state.get(rule)
        if prev is None or (not prev.active and e["kind"] != "resolved"):
            since = e["time_us"]          # a new episode starts (a raise after a resolve)
        else:
            since = prev.since_us         # the episode goes on, or ends here
        active = e["kind"] != "resolved"
        state[rule] = AlertStatus(rule, active, e["kind"], since, e["time_us"], text)
    return sorted(state.values(), key=lambda s: (not s.active, -s.last_us))


@dataclass(frozen=True)
class Threshold:
    """A limit line: ``axis`` one of DISPLACEMENT_AXES, ``value_mm``, ``side`` above|below|abs."""

    rule: str
    axis: str
    value_mm: float
    side: str
    target: str | None = None

    def label(self) -> str:
        op = {"above": ">", "below": "<", "abs": "|·| >"}[self.side]
        return f"{self.rule}: {op} {self.value_mm:g} mm"


def _axis_name(raw) -> str | None:
    """'dz', 'z', 'dz_mm', 'level_dy' → a DISPLACEMENT_AXES name (None if not one)."""
    name = str(raw).strip().lower().removesuffix("_mm")
    if name in ("x", "y", "z"):
        name = "d" + name
    return name if name in DISPLACEMENT_AXES else None


def thresholds_from_yaml(text: str | None) -> list[Threshold]:
    """Threshold lines from a campaign YAML's ``alerts:`` (a list of rules, or a mapping with
    ``rules:``); read leniently: anything that is not a usable ``kind: threshold`` rule is
    skipped (validating the section is the alerts configuration's job)."""
    try:
        doc = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return []
    alerts = doc.get("alerts") if isinstance(doc, dict) else None
    rules = alerts.get("rules") if isinstance(alerts, dict) else alerts
    out = []
    for i, rule in enumerate(rules if isinstance(rules, list) else []):
        if not isinstance(rule, dict) or rule.get("kind") != "threshold":
            continue
        axis = _axis_name(rule.get("axis", ""))
        if axis is None:
            continue
        name = str(rule.get("name") or f"threshold {i + 1}")
        target = rule.get("target")
        for key, side in (("abs_above_mm", "abs"), ("above_mm", "above"), ("below_mm", "below")):
            value = rule.get(key)
            if isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value):
                out.append(Threshold(name, axis, float(value), side,
                                     None if target is None else str(target)))
    return out


def threshold_levels(th: Threshold) -> list[float]:
    """The y values where a threshold's lines go (two for an absolute limit)."""
    return [th.value_mm, -th.value_mm] if th.side == "abs" else [th.value_mm]


# --- values as text --------------------------------------------------------------------------

def fmt_value(value, sigma=None, digits: int = 3, unit: str = "mm", signed: bool = True) -> str:
    """'+1.234 ± 0.010 mm', '+1.234 mm (no σ)' (a NaN σ), '1.234 mm' (σ None), or '—' when
    there is no value; never 'nan'."""
    if value is None or not np.isfinite(value):
        return "—"
    text = f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"
    if sigma is None:
        return f"{text} {unit}".rstrip()
    if not np.isfinite(sigma):
        return f"{text} {unit} (no σ)".replace("  ", " ")
    return f"{text} ± {sigma:.{digits}f} {unit}".replace("  ", " ")


def latest_solved(quality: np.ndarray) -> int | None:
    """Index of the last capture solved (quality OK or DEGRADED), None if none is."""
    ok = np.flatnonzero(np.asarray(quality) <= Quality.DEGRADED)
    return int(ok[-1]) if len(ok) else None
