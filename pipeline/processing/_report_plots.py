"""The field report's figures (matplotlib, Agg): displacement with ±2σ and thresholds, camera
motion / tilt / temperature (the paper's Figure 5 b–c), LVDT against the camera, detection
quality. Time axes are UTC with the date; lines break at gaps between captures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.core import FrameStatus
from pipeline.estimation import method_names
from pipeline.processing._report_data import (
    SMOOTH_CAPTURES,
    Threshold,
    band_visible,
    break_at_gaps,
    gaps,
    residual_from_smooth,
    threshold_levels,
)

METHOD_PALETTE = ("#9e9e9e", "#e07b39", "#3a7dc9", "#2e9e5b", "#8e44ad", "#c0392b", "#16a085")
FIXED_CAMERA_METHOD = "stationary"    # assumes the camera did not move: no camera motion to plot
AXES = ("x", "y", "z")
AXIS_WORDS = {"d": ("right", "down", "away"),
              "level_d": ("horizontal, target x", "vertical, + down", "horizontal")}
THRESHOLD_COLOR = "#c0392b"
GAP_COLOR = "#d5d8dc"
DPI = 110
TARGET_STYLES = ("o-", "s--", "^:", "d-.")   # one per monitored target, the colour per method
DENSE_SAMPLES = 400   # above this many captures, markers shrink to dots
OFF_SCALE_FACTOR = 10.0   # a series this many times beyond the reference scale is named, not drawn
FOLLOW_LIMIT = 5.0    # residual RMS / median σ above which a local line does not follow the motion


def method_color(method: str) -> str | None:
    """The plot colour of a registered method (None, matplotlib's next, for others)."""
    names = method_names()
    return METHOD_PALETTE[names.index(method) % len(METHOD_PALETTE)] if method in names else None


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def time_us(ds) -> np.ndarray:
    """A result's capture times as int64 µs since the epoch (UTC)."""
    return ds["time"].values.astype("datetime64[us]").astype(np.int64)


def as_datetime(t_us: np.ndarray) -> np.ndarray:
    return np.asarray(t_us, dtype=np.int64).astype("datetime64[us]")


def columns(ds, name: str) -> list[tuple[str, np.ndarray]]:
    """(target label, values) per monitored target ('' when there is one)."""
    if name not in ds:
        return []
    v = ds[name].values
    if v.ndim == 2:
        return [(str(t), v[:, j]) for j, t in enumerate(ds["target"].values)]
    return [("", v)]


def primary_method(results: dict) -> str:
    """The method whose camera motion and detection quality the report shows: the last
    registered one that models a moving camera (graph by default)."""
    moving = [m for m in reversed(method_names()) if m in results and m != FIXED_CAMERA_METHOD]
    return moving[0] if moving else next(iter(results))


def _time_axis(ax, t_us: np.ndarray) -> None:
    """Concise UTC date labels and an axis label that says the zone and the date span."""
    import matplotlib.dates as mdates

    loc = mdates.AutoDateLocator(tz="UTC")
    ax.xaxis.set_major_locator(loc)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc, tz="UTC", show_offset=False))
    if len(t_us):
        first, last = (str(as_datetime(t)).split("T")[0] for t in (t_us.min(), t_us.max()))
        span = first if first == last else f"{first} – {last}"
        ax.set_xlabel(f"time (UTC), {span}")


def _shade_gaps(axes, t_us: np.ndarray) -> None:
    for i, (a, b) in enumerate(gaps(t_us)):
        for ax in axes:
            ax.axvspan(as_datetime(a), as_datetime(b), color=GAP_COLOR, alpha=0.6, lw=0,
                       label="no captures" if i == 0 and ax is axes[0] else None)


def _line(ax, t_us, y, *style, **kw):
    """A series with breaks at gaps; markers only while they can be told apart."""
    tb, yb = break_at_gaps(t_us, y)
    if len(t_us) > DENSE_SAMPLES:
        kw["ms"] = min(kw.get("ms", 2), 0.8)
    return ax.plot(as_datetime(tb), yb, *style, **kw)


def _band(ax, t_us, lo, hi, **kw):
    tb, lb, hb = break_at_gaps(t_us, lo, hi)
    ax.fill_between(as_datetime(tb), lb, hb, lw=0, **kw)


def _figure_legend(fig, axes) -> None:
    """One legend above the panels, each label once (panels stay free of boxes)."""
    seen: dict[str, object] = {}
    for ax in axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label, h)
    if seen:
        fig.legend(list(seen.values()), list(seen), loc="outside upper center",
                   ncol=min(len(seen), 6), fontsize=8, frameon=False)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    _plt().close(fig)
    return path


# --- displacement ------------------------------------------------------------------------

def _series(results, prefix: str, a: str):
    """(method, target, t_us, d, s) for every method and target with this axis."""
    sigma = "s" if prefix == "d" else "level_s"
    out = []
    for method, ds in results.items():
        t = time_us(ds)
        sig = dict(columns(ds, f"{sigma}{a}_mm"))
        for target, d in columns(ds, f"{prefix}{a}_mm"):
            out.append((method, target, t, d, sig.get(target, np.full(len(d), np.nan))))
    return out


def _label(method: str, target: str) -> str:
    return f"{method} ({target})" if target else method


def _draw_thresholds(ax, ths: list[Threshold], data_span: tuple[float, float]) -> None:
    """Limit lines; a limit far outside the data (it would flatten the data) is named in the
    legend as off scale instead of stretching the axis."""
    lo, hi = data_span
    span = max(hi - lo, 1e-6)
    ymin, ymax = lo - 0.08 * span, hi + 0.08 * span
    for th in ths:
        for level in threshold_levels(th):
            if lo - 4 * span <= level <= hi + 4 * span:
                ax.axhline(level, color=THRESHOLD_COLOR, ls="--", lw=1.1, label=th.label())
                ymin, ymax = min(ymin, level - 0.05 * span), max(ymax, level + 0.05 * span)
            else:
                where = "above" if level > hi else "below"
                ax.plot([], [], color=THRESHOLD_COLOR, ls="--", lw=1.1,
                        label=f"{th.label()} (off scale, {where})")
    ax.set_ylim(ymin, ymax)


def plot_displacement(results: dict, truth: dict, thresholds: list[Threshold], out: Path,
                      prefix: str = "d", name: str = "displacement.png") -> Path | None:
    """Displacement per axis over time per method with ±2σ bands, thresholds and truth; a
    residual-from-smooth column where the motion dwarfs σ (the band is then invisible)."""
    per_axis = [_series(results, prefix, a) for a in AXES]
    if not any(per_axis):
        return None
    needs_residual = [not band_visible([s[3] for s in ser], [s[4] for s in ser]) for ser in per_axis]
    ncols = 2 if any(needs_residual) else 1
    plt = _plt()
    fig, axes = plt.subplots(3, ncols, figsize=(11 + 4 * (ncols - 1), 9), sharex=True,
                             constrained_layout=True, squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1] if ncols == 2 else [1]})
    all_t = np.concatenate([time_us(ds) for ds in results.values()])
    for k, (a, ser) in enumerate(zip(AXES, per_axis)):
        ax = axes[k, 0]
        spans = [np.concatenate([s[3], s[3] - 2 * s[4], s[3] + 2 * s[4]]) for s in ser]
        finite = np.concatenate([v[np.isfinite(v)] for v in spans] + [np.zeros(1)])
        targets = list(dict.fromkeys(s[1] for s in ser if s[1])) or [""]
        for method, target, t, d, s in ser:
            color = method_color(method)
            style = TARGET_STYLES[targets.index(target) % len(TARGET_STYLES) if target else 0]
            _line(ax, t, d, style, ms=2.5, lw=1, color=color, label=_label(method, target))
            if np.isfinite(s).any():
                _band(ax, t, d - 2 * s, d + 2 * s, color=color, alpha=0.25)
            lost = ~np.isfinite(d)
            if lost.any():
                ax.plot(as_datetime(t[lost]), np.zeros(lost.sum()), "x", color="red", ms=6,
                        label=f"{_label(method, target)}: no result (flagged)")
        if truth and prefix == "d":
            ds0 = next(iter(results.values()))
            tt = np.array([truth.get(int(c), np.full(3, np.nan))[k] for c in ds0["capture"].values])
            _line(ax, time_us(ds0), tt, "k--", lw=1.2, label="truth")
            finite = np.concatenate([finite, tt[np.isfinite(tt)]])
        axis_name = f"{prefix}{a}"
        _draw_thresholds(ax, [th for th in thresholds if th.axis == axis_name],
                         (float(finite.min()), float(finite.max())))
        ax.set_ylabel(f"{axis_name} (mm)\n{AXIS_WORDS[prefix][k]}")
        ax.grid(alpha=0.3)
        if ncols == 2:
            _plot_residual(axes[k, 1], ser, axis_name)
    _shade_gaps(list(axes.ravel()), all_t)
    _figure_legend(fig, axes.ravel())
    for ax in axes[-1]:
        _time_axis(ax, all_t)
    what = "Displacement of the monitored target" if prefix == "d" else \
        "Displacement in the level frame (from the tilt sensor's gravity)"
    axes[0, 0].set_title(f"{what} (shaded: ±2σ)", fontsize=10)
    if ncols == 2:
        axes[0, 1].set_title(f"minus a line through {SMOOTH_CAPTURES} neighbouring captures: the scatter against ±2σ", fontsize=10)
    return _save(fig, out / name)


def _plot_residual(ax, ser, axis_name: str) -> None:
    """Each method's scatter about a local line with its ±2σ band around zero; where the
    motion turns faster than a local line follows (residual RMS above FOLLOW_LIMIT σ), only
    the band, so that σ stays readable and no false scatter is drawn."""
    with_sigma = [s for s in ser if np.isfinite(s[4]).any()]
    skipped = []
    for method, target, t, d, s in with_sigma or ser:
        color = method_color(method)
        r = residual_from_smooth(d, t / 3.6e9)
        if np.isfinite(s).any() and np.sqrt(np.nanmean(r ** 2)) > FOLLOW_LIMIT * np.nanmedian(s):
            skipped.append(_label(method, target))
        else:
            _line(ax, t, r, "o-", ms=2, lw=0.8, color=color, label=_label(method, target))
        if np.isfinite(s).any():
            _band(ax, t, -2 * s, 2 * s, color=color, alpha=0.25)
    if skipped:
        ax.text(0.5, 0.95, f"{', '.join(skipped)}: the motion turns faster than a line through "
                f"{SMOOTH_CAPTURES} captures follows;\nonly its ±2σ band is drawn",
                ha="center", va="top", fontsize=7, color="#555", transform=ax.transAxes)
    ax.axhline(0, color="black", lw=0.7)
    ax.set_ylabel(f"{axis_name} − local line (mm)")
    ax.grid(alpha=0.3)


# --- truth (synthetic campaigns) -------------------------------------------------------------

def plot_error_series(results, truth, out: Path) -> Path:
    """Estimate minus truth per capture and axis, with ±2σ bands: what a reviewer checks first."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True, constrained_layout=True)
    off_scale = []
    for k, (ax, a) in enumerate(zip(axes, AXES)):
        spans = []
        for method, ds in results.items():
            caps = ds["capture"].values
            d = ds[f"d{a}_mm"].values
            s = ds[f"s{a}_mm"].values
            d, s = (d[:, 0], s[:, 0]) if d.ndim == 2 else (d, s)
            err = d - np.array([truth.get(int(c), np.full(3, np.nan))[k] for c in caps])
            color = method_color(method)
            ax.plot(caps, err, "o-", ms=3, lw=1, color=color, label=method)
            if np.isfinite(s).any():
                ax.fill_between(caps, -2 * s, 2 * s, color=color, alpha=0.15, lw=0)
            if method != FIXED_CAMERA_METHOD or len(results) == 1:
                spans.append(np.nanmax(np.abs(np.concatenate([err, 2 * np.nan_to_num(s)]))))
        if spans and np.isfinite(max(spans)):
            lim = 1.15 * max(max(spans), 1e-3)
            ax.set_ylim(-lim, lim)
            if FIXED_CAMERA_METHOD in results and len(results) > 1:
                off_scale.append(a)
        ax.axhline(0, color="black", lw=0.8)
        ax.set_ylabel(f"error d{a} (mm)")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("capture")
    axes[0].legend(loc="upper left", fontsize=8, ncol=4)
    note = " (y range set by the other methods; 'stationary' may run off scale)" if off_scale else ""
    axes[0].set_title("Error against truth per capture (shaded: ±2σ around zero)" + note, fontsize=10)
    return _save(fig, out / "error_series.png")


def plot_errors(table, paper: dict | None, out: Path) -> Path:
    """RMSE against truth per axis and method (and the paper's Table 4 figures when given)."""
    plt = _plt()
    methods = list(table)
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    width = 0.8 / (len(methods) + (1 if paper else 0))
    x = np.arange(3)
    for i, m in enumerate(methods):
        ax.bar(x + i * width, table[m]["rmse"], width, color=method_color(m),
               label=f"{m} (simulated)" if paper else m)
        for j, v in enumerate(table[m]["rmse"]):
            if np.isfinite(v):
                ax.text(x[j] + i * width, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    if paper:
        vals = [paper.get(f"rmse_{a}", np.nan) for a in AXES]
        ax.bar(x + len(methods) * width, vals, width, color="white", edgecolor="black", hatch="//",
               label="paper HIVBDM (Table 4, the paper's laboratory)")
    ax.set_xticks(x + width * (len(methods) - (0 if paper else 1)) / 2, ["x (right)", "y (down)", "z (away)"])
    ax.set_ylabel("RMSE against truth (mm)")
    ax.set_yscale("log")
    ax.set_title("Error per axis and method against the truth"
                 + ("; hatched: the paper's laboratory figure" if paper else ""))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, out / "errors.png")


# --- camera, tilt, temperature (Figure 5 b–c) ------------------------------------------------

def _finite(ds, name: str) -> bool:
    return name in ds and np.isfinite(ds[name].values).any()


def plot_camera(results: dict, out: Path) -> Path | None:
    """Camera translation and rotation since the reference capture (a moving-camera method),
    the CX-1 tilt and the temperature at each capture (the paper's Figure 5 b–c)."""
    method = primary_method(results)
    ds = results[method]
    moving = method != FIXED_CAMERA_METHOD and _finite(ds, "camera_tx_mm")
    tilt = [n for n in ("tilt_x_deg", "tilt_y_deg") if _finite(ds, n)]
    temp = _finite(ds, "temperature_c")
    panels = (["t", "r"] if moving else []) + (["tilt"] if tilt else []) + (["temp"] if temp else [])
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 2.3 * len(panels) + 1), sharex=True,
                             constrained_layout=True, squeeze=False)
    axes = list(axes[:, 0])
    t = time_us(ds)
    ref = int(ds.attrs.get("reference_capture", ds["capture"].values[0]))
    ref_i = np.flatnonzero(ds["capture"].values == ref)
    ref_i = int(ref_i[0]) if len(ref_i) else 0
    for ax, panel in zip(axes, panels):
        if panel == "t":
            for a in AXES:
                _line(ax, t, ds[f"camera_t{a}_mm"].values, "o-", ms=2, lw=1, label=f"t{a}")
            ax.set_ylabel("camera centre\nmotion (mm)")
        elif panel == "r":
            for a in AXES:
                _line(ax, t, ds[f"camera_r{a}_deg"].values * 1e3, "o-", ms=2, lw=1, label=f"r{a}")
            ax.set_ylabel("camera rotation\n(mdeg)")
        elif panel == "tilt":
            for n in tilt:
                v = ds[n].values
                _line(ax, t, (v - v[ref_i]) * 1e3, "o-", ms=2, lw=1, label=n.replace("_deg", ""))
            ax.set_ylabel(f"CX-1 tilt since\ncapture {ref} (mdeg)")
        else:
            _line(ax, t, ds["temperature_c"].values, "o-", ms=2, lw=1, color="#b03a2e",
                  label="temperature")
            ax.set_ylabel("temperature (°C)")
        ax.grid(alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    _shade_gaps(axes, t)
    _time_axis(axes[-1], t)
    src = f"camera motion from method {method}; " if moving else ""
    axes[0].set_title(f"Camera motion, tilt and temperature at each capture ({src}"
                      f"relative to capture {ref})", fontsize=10)
    return _save(fig, out / "camera.png")


# --- LVDT against the camera -----------------------------------------------------------------

def plot_lvdt(results: dict, out: Path) -> Path | None:
    """The LVDT's reading (camera drop, positive down) since the reference capture against the
    camera's own vertical motion (camera_ty_mm, y down) from each moving-camera method."""
    with_lvdt = [m for m, ds in results.items() if _finite(ds, "lvdt_mm")]
    if not with_lvdt:
        return None
    ds = results[with_lvdt[0]]
    t = time_us(ds)
    ref = int(ds.attrs.get("reference_capture", ds["capture"].values[0]))
    ref_i = np.flatnonzero(ds["capture"].values == ref)
    lvdt = ds["lvdt_mm"].values - ds["lvdt_mm"].values[int(ref_i[0]) if len(ref_i) else 0]
    plt = _plt()
    fig, (ax, sc) = plt.subplots(1, 2, figsize=(14, 4.8), constrained_layout=True,
                                 gridspec_kw={"width_ratios": [2.2, 1]})
    _line(ax, t, lvdt, "k.-", ms=3, lw=1, label="LVDT")
    primary = primary_method(results)
    scale = [lvdt]
    for method, dsm in results.items():
        if method == FIXED_CAMERA_METHOD or not _finite(dsm, "camera_ty_mm"):
            continue
        cam = dsm["camera_ty_mm"].values
        both = np.isfinite(cam) & np.isfinite(lvdt) if len(cam) == len(lvdt) else np.zeros(0, bool)
        rms = float(np.sqrt(np.mean((cam[both] - lvdt[both]) ** 2))) if both.any() else np.nan
        span = np.nanmax(np.abs(lvdt)) + 1.0
        # a method far off the LVDT's scale is named, not allowed to flatten the others
        off = method != primary and np.nanmax(np.abs(cam)) > OFF_SCALE_FACTOR * span
        note = f"RMS {rms:.3f} mm" if np.isfinite(rms) else "no common captures"
        label = f"camera ty ({method}): {note}" + (" — off scale" if off else "")
        color = method_color(method)
        if off:
            ax.plot([], [], "o-", ms=2, lw=1, color=color, label=label)
            continue
        _line(ax, time_us(dsm), cam, "o-", ms=2, lw=1, color=color, label=label)
        scale.append(cam)
        if both.any():
            sc.plot(lvdt[both], cam[both], "o", ms=3, color=color, label=method)
    lo = min(float(np.nanmin(v)) for v in scale)
    hi = max(float(np.nanmax(v)) for v in scale)
    if np.isfinite([lo, hi]).all():
        sc.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="1:1")
    ax.set_ylabel(f"vertical camera motion since\ncapture {ref} (mm, + down)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _shade_gaps([ax], t)
    _time_axis(ax, t)
    ax.set_title("LVDT against the camera's vertical motion", fontsize=10)
    sc.set_xlabel("LVDT (mm)")
    sc.set_ylabel("camera ty (mm)")
    sc.grid(alpha=0.3)
    sc.legend(fontsize=8)
    sc.set_aspect("equal", adjustable="datalim")
    sc.locator_params(nbins=5)
    return _save(fig, out / "lvdt.png")


# --- detection quality -----------------------------------------------------------------------

STATUS_BARS = ((FrameStatus.PARTIAL, "partial board", "#f5b041"),
               (FrameStatus.MISSING, "target missing", "#e67e22"),
               (FrameStatus.REJECTED, "rejected (burst outlier)", "#8e44ad"),
               (FrameStatus.UNREADABLE, "unreadable frame", "#34495e"))


def frame_status_counts(det) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Per capture: (capture, mean time µs, {status: frames whose worst target status it is})."""
    worst = det.status.max(axis=1) if det.status.ndim == 2 else det.status
    caps, inverse = np.unique(det.capture, return_inverse=True)
    t = np.bincount(inverse, weights=det.time_us.astype(float)) / np.bincount(inverse)
    counts = {int(s): np.bincount(inverse, weights=(worst == s).astype(float),
                                  minlength=len(caps)).astype(int) for s, _, _ in STATUS_BARS}
    return caps, t.astype(np.int64), counts


def plot_quality(results: dict, detections, out: Path) -> Path | None:
    """Corners used per target and reprojection RMS (primary method), and frames per capture
    that were partial, missing a target, rejected or unreadable (the detections' status)."""
    from matplotlib.ticker import MaxNLocator

    method = primary_method(results)
    ds = results[method]
    corners = [n for n in ds.data_vars if n.startswith("corners_")]
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True, constrained_layout=True)
    t = time_us(ds)
    for n, style in zip(corners, ("o-", "s--", "^:", "d-.") * len(corners)):
        _line(axes[0], t, ds[n].values.astype(float), style, ms=3, lw=1, mfc="none",
              label=n.removeprefix("corners_"))
    top = max([float(np.nanmax(ds[n].values)) for n in corners if ds[n].size] + [1.0])
    axes[0].set_ylim(0, 1.1 * top)
    axes[0].set_ylabel("corners used\nper target")
    for m, dsm in results.items():
        if _finite(dsm, "reproj_rms_px"):
            _line(axes[1], time_us(dsm), dsm["reproj_rms_px"].values, "o-", ms=2, lw=1,
                  color=method_color(m), label=m)
    axes[1].set_ylabel("reprojection\nRMS (px)")
    if detections is not None and len(detections):
        caps, tc, counts = frame_status_counts(detections)
        step = np.median(np.diff(tc)) if len(tc) > 1 else 60e6
        bottom = np.zeros(len(caps))
        for status, label, color in STATUS_BARS:
            c = counts[int(status)]
            if c.any():
                axes[2].bar(as_datetime(tc), c, width=np.timedelta64(int(0.8 * step), "us"),
                            bottom=bottom, color=color, label=label)
                bottom += c
        if not bottom.any():
            axes[2].text(0.5, 0.5, "every frame found both targets completely", ha="center",
                         va="center", transform=axes[2].transAxes, color="#555")
    axes[2].set_ylabel("frames per capture\nnot fully detected")
    axes[2].yaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    _shade_gaps(list(axes), t)
    _time_axis(axes[-1], t)
    axes[0].set_title(f"Detection quality per capture (corners used: method {method})", fontsize=10)
    return _save(fig, out / "quality.png")
