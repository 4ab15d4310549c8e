"""Plots (PNG) and an HTML summary of a store's results; truth and paper figures when given."""

from __future__ import annotations

import csv
import html
import json
from pathlib import Path

import numpy as np

from pipeline.core import UserError, redact
from pipeline.estimation import method_names
from stores import CampaignStore

# Plot colours in the registry's order (stationary, target, tilt, graph, then any added method).
METHOD_PALETTE = ("#9e9e9e", "#e07b39", "#3a7dc9", "#2e9e5b", "#8e44ad", "#c0392b", "#16a085")
FIXED_CAMERA_METHOD = "stationary"    # assumes the camera did not move: no camera motion to plot
PAPER_RESULTS = Path(__file__).with_name("paper_results.json")
AXES = ("x", "y", "z")


def method_color(method: str) -> str | None:
    """The plot colour of a registered method (None, matplotlib's next, for others)."""
    names = method_names()
    return METHOD_PALETTE[names.index(method) % len(METHOD_PALETTE)] if method in names else None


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


def _plot_displacements(results, truth, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True, constrained_layout=True)
    for k, (ax, a) in enumerate(zip(axes, AXES)):
        for method, ds in results.items():
            t = ds["time"].values
            d = ds[f"d{a}_mm"].values
            s = ds[f"s{a}_mm"].values
            d, s = (d[:, 0], s[:, 0]) if d.ndim == 2 else (d, s)
            color = method_color(method)
            ax.plot(t, d, "o-", ms=3, lw=1, color=color, label=method)
            if np.isfinite(s).any():
                ax.fill_between(t, d - 2 * s, d + 2 * s, color=color, alpha=0.2, lw=0)
            lost = ~np.isfinite(d)
            if lost.any():
                ax.plot(t[lost], np.zeros(lost.sum()), "x", color="red", ms=7,
                        label=f"{method}: no result (flagged)")
        if truth:
            ds0 = next(iter(results.values()))
            tt = [truth.get(int(c), np.full(3, np.nan))[k] for c in ds0["capture"].values]
            ax.plot(ds0["time"].values, tt, "k--", lw=1.2, label="truth")
        ax.set_ylabel(f"d{a} (mm)\n{['right', 'down', 'away'][k]}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8, ncol=3)
    axes[0].set_title("Displacement of the monitored target (shaded: ±2σ)")
    path = out / "displacement.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_error_series(results, truth, out: Path) -> Path:
    """Estimate minus truth per capture and axis, with ±2σ bands: what a reviewer checks first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    path = out / "error_series.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_errors(table, paper: dict | None, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(table)
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    width = 0.8 / (len(methods) + (1 if paper else 0))
    x = np.arange(3)
    for i, m in enumerate(methods):
        ax.bar(x + i * width, table[m]["rmse"], width, color=method_color(m), label=m)
        for j, v in enumerate(table[m]["rmse"]):
            if np.isfinite(v):
                ax.text(x[j] + i * width, v, f"{v:.2f}", ha="center", va="bottom", fontsize=7)
    if paper:
        vals = [paper.get(f"rmse_{a}", np.nan) for a in AXES]
        ax.bar(x + len(methods) * width, vals, width, color="white", edgecolor="black", hatch="//",
               label="paper HIVBDM (Table 4)")
    ax.set_xticks(x + width * (len(methods) - (0 if paper else 1)) / 2, ["x (right)", "y (down)", "z (away)"])
    ax.set_ylabel("RMSE against truth (mm)")
    ax.set_yscale("log")
    ax.set_title("Error per axis and method")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    path = out / "errors.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_camera(results, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moving = [m for m in reversed(method_names()) if m in results and m != FIXED_CAMERA_METHOD]
    if not moving:
        return None
    ds = results[moving[0]]
    fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True, constrained_layout=True)
    t = ds["time"].values
    for a in AXES:
        axes[0].plot(t, ds[f"camera_t{a}_mm"].values, "o-", ms=3, label=f"t{a}")
        axes[1].plot(t, ds[f"camera_r{a}_deg"].values * 1e3, "o-", ms=3, label=f"r{a}")
    axes[0].set_ylabel("camera motion (mm)")
    axes[1].set_ylabel("camera rotation (mdeg)")
    for name, label in (("tilt_x_deg", "tilt x"), ("tilt_y_deg", "tilt y")):
        if name in ds:
            axes[2].plot(t, (ds[name].values - np.nanmean(ds[name].values)) * 1e3, "o-", ms=3, label=label)
    axes[2].set_ylabel("CX-1 tilt − mean (mdeg)")
    if "temperature_c" in ds and np.isfinite(ds["temperature_c"].values).any():
        ax2 = axes[2].twinx()
        ax2.plot(t, ds["temperature_c"].values, color="#b03a2e", lw=1, label="temperature")
        ax2.set_ylabel("°C", color="#b03a2e")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="center left", bbox_to_anchor=(1.09, 0.5), fontsize=8, frameon=False)
    axes[0].set_title(f"Camera motion relative to the reference capture ({ds.attrs.get('method')})")
    path = out / "camera.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(store_path: str, out_dir: str, truth: str | None = None,
                 paper_case: str | None = None) -> Path:
    """Write PNG plots and index.html for every method in the store; return the HTML path."""
    store = CampaignStore.open(store_path, mode="r")
    results = {m: store.read_results(m) for m in method_names() if m in store.methods()}
    if not results:
        raise UserError(f"{store_path}: no results yet; run `hivbdm process --store {store_path}`")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth_map = read_truth(truth) if truth else {}
    images = [_plot_displacements(results, truth_map, out)]
    rows = []
    if truth_map:
        table = rmse_table(results, truth_map)
        paper = _paper_figures(paper_case)
        images.append(_plot_error_series(results, truth_map, out))
        images.append(_plot_errors(table, paper, out))
        for m, r in table.items():
            rows.append((m, r["n"], r["total"], *r["rmse"], *r["mean_sigma"]))
    cam = _plot_camera(results, out)
    if cam:
        images.append(cam)
    index = out / "index.html"
    index.write_text(_html(store, results, rows, images, paper_case))
    return index


def _paper_figures(case: str | None) -> dict | None:
    if not case or not PAPER_RESULTS.exists():
        return None
    data = json.loads(PAPER_RESULTS.read_text())
    return data.get("table4_moving_camera_stationary_target_plus_tilt", {}).get(case)


def _html(store, results, rows, images, paper_case) -> str:
    def cell(v):
        return "" if isinstance(v, float) and not np.isfinite(v) else (f"{v:.3f}" if isinstance(v, float) else v)

    head = ("<html><head><meta charset='utf-8'><title>hivbdm report</title>"
            "<style>body{font-family:sans-serif;margin:2em}td,th{padding:4px 10px;text-align:right}"
            "table{border-collapse:collapse}tr:nth-child(even){background:#f3f3f3}</style></head><body>")
    parts = [head,
             f"<h1>hivbdm report</h1><p>store: <code>{html.escape(redact(str(store.path)))}</code></p>"]
    if rows:
        parts.append("<h2>Accuracy against truth (mm)</h2><table><tr><th>method</th><th>solved</th>"
                     "<th>captures</th><th>RMSE x</th><th>RMSE y</th><th>RMSE z</th>"
                     "<th>mean σx</th><th>mean σy</th><th>mean σz</th></tr>")
        for r in rows:
            parts.append("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>")
        parts.append("</table>")
    parts.append("<h2>Methods</h2><ul>")
    for m, ds in results.items():
        q = ds["quality"].values
        parts.append(f"<li><b>{m}</b>: {int((q <= 1).sum())}/{len(q)} captures solved; "
                     f"created {html.escape(str(ds.attrs.get('created', '')))}</li>")
    parts.append("</ul>")
    counts = store.event_counts()
    if counts:
        parts.append("<h2>Sensor events</h2><table><tr><th>section</th><th>kind</th><th>count</th></tr>")
        for sec, kinds in counts.items():
            for kind, n in kinds.items():
                parts.append(f"<tr><td>{html.escape(sec)}</td><td>{html.escape(kind)}</td><td>{n}</td></tr>")
        parts.append("</table>")
    for img in images:
        parts.append(f"<p><img src='{img.name}' style='max-width:100%'></p>")
    parts.append("</body></html>")
    return "\n".join(parts)
