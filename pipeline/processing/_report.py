"""The field report: PNG plots and an index.html of a store's results, with what a monitoring
engineer reads first on top (alert state, latest values with σ, gaps); truth and the paper's
figures when given (synthetic campaigns, the demo).

The figures are ``_report_plots``; what they show is computed in ``_report_data`` (pure).
"""

from __future__ import annotations

import csv
import datetime as dt
import html
import inspect
import json
from pathlib import Path

import numpy as np

from pipeline.core import Quality, UserError, redact
from pipeline.estimation import TiltGain, method_names
from pipeline.processing._report_data import (
    AlertStatus,
    Threshold,
    alert_states,
    fmt_value,
    gaps,
    latest_solved,
    thresholds_from_yaml,
)
from pipeline.processing._report_plots import (
    AXES,
    columns,
    plot_camera,
    plot_displacement,
    plot_error_series,
    plot_errors,
    plot_lvdt,
    plot_quality,
    time_us,
)
from stores import CampaignStore

PAPER_RESULTS = Path(__file__).with_name("paper_results.json")


def read_truth(path: str | Path) -> dict[int, np.ndarray]:
    """truth.csv (capture,dx_mm,dy_mm,dz_mm) → {capture: (3,)}; an unreadable file is a UserError."""
    out = {}
    try:
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                out[int(row["capture"])] = np.array([float(row[f"d{a}_mm"]) for a in AXES])
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return out


def rmse_table(results: dict, truth: dict[int, np.ndarray]) -> dict[str, dict]:
    """RMSE per axis (mm) of each method's solved captures against truth, with counts."""
    table = {}
    for method, ds in results.items():
        caps = ds["capture"].values
        est = np.stack([ds[f"d{a}_mm"].values for a in AXES], axis=1)
        if est.ndim == 3:
            est = est[:, :, 0]
        tru = np.array([truth.get(int(c), np.full(3, np.nan)) for c in caps])
        err = est - tru
        ok = np.isfinite(err).all(axis=1)
        sig = np.stack([ds[f"s{a}_mm"].values for a in AXES], axis=1)
        sig = sig[:, :, 0] if sig.ndim == 3 else sig
        table[method] = {
            "rmse": np.sqrt(np.mean(err[ok] ** 2, axis=0)) if ok.any() else np.full(3, np.nan),
            "n": int(ok.sum()), "total": len(caps),
            "mean_sigma": np.nanmean(sig[ok], axis=0) if ok.any() and np.isfinite(sig[ok]).any()
            else np.full(3, np.nan),
            "err": err, "capture": caps,
        }
    return table


# --- reading ---------------------------------------------------------------------------------

def _store_versions(store) -> bool:
    """Whether this store's ``read_results`` takes a ``version`` (result versions)."""
    return "version" in inspect.signature(store.read_results).parameters


def read_report_results(store, version: str | None = None) -> dict:
    """{method: dataset} in registry order: the current results, or each method's version
    ``version`` (its id or its name); a version no method has is a UserError."""
    current = [m for m in method_names() if m in store.methods()]
    if version is None:
        return {m: ds for m in current if (ds := store.read_results(m)) is not None}
    if not _store_versions(store):
        raise UserError(f"{store.path}: --version: this store has no result versions "
                        "(only the current result of each method)")
    rows = store.result_versions()
    match = [r for r in rows if version in (str(r.get("version")), str(r.get("name")))]
    if not match:
        have = ", ".join(sorted({str(r.get("name") or r.get("version")) for r in rows})) or "none"
        raise UserError(f"{store.path}: --version {version}: no such result version (have: {have})")
    order = {m: i for i, m in enumerate(method_names())}
    match.sort(key=lambda r: order.get(r["method"], len(order)))
    return {r["method"]: store.read_results(r["method"], version=r["version"]) for r in match}


# --- the report ------------------------------------------------------------------------------

def write_report(store: str | CampaignStore, out_dir: str, version: str | None = None, *,
                 truth: str | None = None, paper_case: str | None = None) -> Path:
    """Write the PNG plots and index.html of the store's current results (or of result
    version ``version``); return the HTML path."""
    if not isinstance(store, CampaignStore):
        store = CampaignStore.open(str(store), mode="r")
    results = read_report_results(store, version)
    if not results:
        raise UserError(f"{store.path}: no results yet; run `hivbdm process --store {store.path}`")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth_map = read_truth(truth) if truth else {}
    thresholds = thresholds_from_yaml(store.campaign_yaml())
    images = [plot_displacement(results, truth_map, thresholds, out)]
    if any("level_dx_mm" in ds for ds in results.values()):
        images.append(plot_displacement(results, {}, thresholds, out, prefix="level_d",
                                        name="level.png"))
    rows = []
    if truth_map:
        table = rmse_table(results, truth_map)
        images.append(plot_error_series(results, truth_map, out))
        images.append(plot_errors(table, _paper_figures(paper_case), out))
        for m, r in table.items():
            rows.append((m, r["n"], r["total"], *r["rmse"], *r["mean_sigma"]))
    images += [plot_camera(results, out), plot_lvdt(results, out),
               plot_quality(results, store.read_detections(), out)]
    alerts = alert_states(store.events(section="alert"))
    index = out / "index.html"
    index.write_text(_html(store, results, rows, [i for i in images if i], alerts, thresholds,
                           version))
    return index


def _paper_figures(case: str | None) -> dict | None:
    if not case or not PAPER_RESULTS.exists():
        return None
    data = json.loads(PAPER_RESULTS.read_text())
    return data.get("table4_moving_camera_stationary_target_plus_tilt", {}).get(case)


# --- HTML ------------------------------------------------------------------------------------

CAPTIONS = {
    "displacement.png": "Displacement per axis and method; shaded ±2σ, dashed red lines: alert "
                        "thresholds, grey spans: no captures.",
    "level.png": "Displacement in the level frame (tilt sensor's gravity): settlement is "
                 "level_dy.",
    "error_series.png": "Error against truth per capture.",
    "errors.png": "RMSE against truth per axis.",
    "camera.png": "Camera motion, tilt and temperature at each capture (cf. the paper's "
                  "Figure 5 b–c).",
    "lvdt.png": "LVDT against the camera's vertical motion.",
    "quality.png": "Detection quality: corners used, reprojection RMS, frames not fully detected.",
}
STYLE = ("body{font-family:sans-serif;margin:2em;max-width:1500px}td,th{padding:4px 10px;"
         "text-align:right}th{background:#e8e8e8}table{border-collapse:collapse;margin-bottom:1em}"
         "tr:nth-child(even){background:#f6f6f6}td.l,th.l{text-align:left}.active{color:#b03a2e;"
         "font-weight:bold}.ok{color:#1e8449}.muted{color:#777}figure{margin:1.5em 0}")


def utc(t_us: int) -> str:
    """'2026-06-01 08:00:00 UTC'."""
    return dt.datetime.fromtimestamp(t_us / 1e6, dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _duration(seconds: float) -> str:
    if seconds >= 86400:
        return f"{seconds / 86400:.1f} d"
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.0f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _cell(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "—" if not np.isfinite(v) else f"{v:.3f}"
    return html.escape(str(v))


def _table(header: list[str], rows: list[list], left: int = 1) -> str:
    th = "".join(f"<th class='l'>{h}</th>" if i < left else f"<th>{h}</th>"
                 for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f"<td class='l'>{c}</td>" if i < left else f"<td>{c}</td>"
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _alerts_html(alerts: list[AlertStatus], thresholds: list[Threshold]) -> str:
    active = [a for a in alerts if a.active]
    parts = ["<h2>Alerts</h2>"]
    if active:
        parts.append(f"<p class='active'>{len(active)} active alert{'s' * (len(active) > 1)}</p>")
    elif alerts:
        parts.append("<p class='ok'>no active alert</p>")
    else:
        parts.append("<p class='ok'>no alert events recorded</p>")
    if alerts:
        rows = [[html.escape(a.rule),
                 "<span class='active'>ACTIVE</span>" if a.active else "resolved",
                 utc(a.since_us), utc(a.last_us), html.escape(a.kind), html.escape(a.message)]
                for a in alerts]
        parts.append(_table(["rule", "state", "since", "last event", "last kind", "message"],
                            rows, left=6))
    if thresholds:
        rows = [[html.escape(t.rule), t.axis, html.escape(t.target or "(the monitored target)"),
                 html.escape(t.label().split(": ", 1)[1])] for t in thresholds]
        parts.append("<p>Thresholds (the campaign's <code>alerts:</code> rules), drawn on the "
                     "plots:</p>" + _table(["rule", "axis", "target", "limit"], rows, left=3))
    return "\n".join(parts)


def noise_model_line(text: str | None) -> str:
    """'; noise model: ...' for a method's list entry (HTML-escaped), '' without one: the
    corner sigma per board and the tilt sigma, each marked (data) or (config), and the
    variance factors the graph estimated."""
    import json

    try:
        nm = json.loads(text) if text else None
    except ValueError:
        return ""
    if not isinstance(nm, dict):
        return ""
    bits = []
    corners = nm.get("corner_sigma_px_median") or {}
    if corners:
        bits.append("corner σ " + ", ".join(f"{n} {v:.3f} px" for n, v in corners.items()
                                           if v is not None)
                    + f" ({nm.get('corner_sigma_source', 'config')})")
    if nm.get("tilt_sigma_deg") is not None:
        bits.append(f"tilt σ {nm['tilt_sigma_deg']:.2g}° ({nm.get('tilt_sigma_source', 'config')}"
                    + (", Allan deviation" if nm.get("tilt_sigma_source") == "data"
                       and nm.get("tilt_noise") else "") + ")")
    est = nm.get("estimated")
    if est and not est.get("held"):
        bits.append("variance factors " + ", ".join(f"{g} {f:.2f}" for g, f in est["factors"].items())
                    + f" after {est['iterations']} solves")
    if nm.get("intrinsics"):
        bits.append(f"intrinsics {nm['intrinsics']}")
    if nm.get("focal_sigma_px") is not None:
        bits.append(f"focal σ {nm['focal_sigma_px']:.2g} px carried")
    if nm.get("tilt_gain") and nm["tilt_gain"].get("captures"):
        gain = TiltGain.from_dict(nm["tilt_gain"])
        g, s = gain.gain, gain.gain_sigma
        scale = " / ".join(f"{g[k, k] - 1:+.4f} ± {s[k, k]:.4f}" if np.isfinite(s[k, k])
                           else "undetermined" for k in range(2))
        bits.append(f"tilt sensor scale error x / y {scale} over a "
                    f"{gain.span_deg.max():.2f}° tilt range "
                    + ("(applied)" if gain.applied else "(not applied: nominal mounting)"))
    return ("; noise model: " + html.escape("; ".join(bits))) if bits else ""


def _latest_html(results: dict) -> str:
    rows = []
    for method, ds in results.items():
        i = latest_solved(ds["quality"].values)
        if i is None:
            rows.append([method, "", "no capture solved", "—", "—", "—", "", ""])
            continue
        cap, t = int(ds["capture"].values[i]), int(time_us(ds)[i])
        for target, _ in columns(ds, "dx_mm"):
            vals = []
            for a in AXES:
                d, s = dict(columns(ds, f"d{a}_mm"))[target][i], dict(columns(ds, f"s{a}_mm"))[target][i]
                vals.append(fmt_value(d, s))
            level = ""
            if "level_dy_mm" in ds:
                ls = dict(columns(ds, "level_sy_mm")).get(target)
                level = fmt_value(dict(columns(ds, "level_dy_mm"))[target][i],
                                  np.nan if ls is None else ls[i])
            rows.append([html.escape(method + (f" ({target})" if target else "")), cap, utc(t),
                         *vals, level, Quality(int(ds["quality"].values[i])).name.lower()])
    header = ["method", "capture", "time", "dx (right)", "dy (down)", "dz (away)",
              "level dy (settlement)", "quality"]
    parts = ["<h2>Latest values</h2>",
             "<p>Last solved capture of each method, ± one σ (“no σ”: the method gives none).</p>",
             _table(header, rows, left=1)]
    ds = next(iter(results.values()))
    i = latest_solved(ds["quality"].values)
    if i is None:
        i = len(ds["capture"]) - 1
    sensors = [(n, label, unit) for n, label, unit in
               (("tilt_x_deg", "tilt x", "deg"), ("tilt_y_deg", "tilt y", "deg"),
                ("temperature_c", "temperature", "°C"), ("lvdt_mm", "LVDT", "mm")) if n in ds]
    if sensors:
        cells = [fmt_value(ds[n].values[i], digits={"deg": 4, "mm": 3}.get(unit, 2), unit=unit,
                           signed=unit != "°C")
                 for n, _, unit in sensors]
        parts.append(f"<p>Sensors at capture {int(ds['capture'].values[i])} (burst means):</p>"
                     + _table([s[1] for s in sensors], [cells], left=0))
    return "\n".join(parts)


def _captures_html(store, results: dict) -> str:
    ds = next(iter(results.values()))
    t = time_us(ds)
    parts = ["<h2>Captures</h2>"]
    if not len(t):
        return parts[0] + "<p>none</p>"
    step = float(np.median(np.diff(t))) / 1e6 if len(t) > 1 else 0.0
    q = ds["quality"].values
    parts.append(f"<p>{len(t)} captures from {utc(int(t[0]))} to {utc(int(t[-1]))}"
                 + (f", median spacing {_duration(step)}" if step else "")
                 + f"; {int((q <= Quality.DEGRADED).sum())} solved.</p>")
    found = gaps(t)
    if found:
        rows = [[utc(a), utc(b), _duration((b - a) / 1e6)] for a, b in found]
        parts.append(f"<p>{len(found)} gap{'s' * (len(found) > 1)} (more than 3× the median "
                     "spacing between captures), drawn as breaks:</p>"
                     + _table(["last capture before", "first capture after", "length"], rows, 2))
    recorded = store.events(section="acquisition", kind="gap")
    if recorded:
        rows = [[utc(e["time_us"]), html.escape(e["message"])] for e in recorded[-20:]]
        parts.append("<p>Acquisition gaps recorded in the store (last 20):</p>"
                     + _table(["time", "message"], rows, left=2))
    return "\n".join(parts)


def _html(store, results, rows, images, alerts, thresholds, version) -> str:
    yaml_name = ""
    try:
        import yaml

        doc = yaml.safe_load(store.campaign_yaml() or "") or {}
        yaml_name = str(doc.get("name", "")) if isinstance(doc, dict) else ""
    except Exception:  # noqa: BLE001 - a title is not worth failing the report for
        yaml_name = ""
    title = "hivbdm field report" + (f" — {html.escape(yaml_name)}" if yaml_name else "")
    now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    which = f"result version <b>{html.escape(version)}</b>" if version else "current results"
    head = (f"<html><head><meta charset='utf-8'><title>{title}</title><style>{STYLE}</style>"
            "</head><body>")
    where = (f"<p>store: <code>{html.escape(redact(str(store.path)))}</code>; {which}; "
             f"written {now}</p>")
    parts = [head, f"<h1>{title}</h1>", where,
             _alerts_html(alerts, thresholds), _latest_html(results), _captures_html(store, results)]
    if rows:
        parts.append("<h2>Accuracy against truth (mm)</h2>" + _table(
            ["method", "solved", "captures", "RMSE x", "RMSE y", "RMSE z", "mean σx", "mean σy",
             "mean σz"], [[_cell(v) for v in r] for r in rows]))
    parts.append("<h2>Methods</h2><ul>")
    for m, ds in results.items():
        q = ds["quality"].values
        ver = ds.attrs.get("version") or ds.attrs.get("version_name")
        parts.append(f"<li><b>{html.escape(m)}</b>: {int((q <= Quality.DEGRADED).sum())}/{len(q)} "
                     f"captures solved; created {html.escape(str(ds.attrs.get('created', '')))}"
                     + (f"; version {html.escape(str(ver))}" if ver else "")
                     + noise_model_line(ds.attrs.get("noise_model")) + "</li>")
    parts.append("</ul>")
    counts = store.event_counts()
    if counts:
        parts.append("<h2>Events</h2>" + _table(
            ["section", "kind", "count"],
            [[html.escape(s), html.escape(k), n] for s, kinds in counts.items() for k, n in kinds.items()],
            left=2))
    for img in images:
        caption = CAPTIONS.get(img.name, "")
        parts.append(f"<figure><img src='{img.name}' style='max-width:100%'>"
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)
