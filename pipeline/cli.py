"""The `hivbdm` command: argument parsing and error handling only; the work is elsewhere.

Exit codes: 0 success, 2 bad input or configuration (one line naming the file, line or field),
1 anything else. No traceback for user errors (``--debug`` shows one for the rest).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from pipeline import campaign
from pipeline.acquisition import acquire_command, check_archive, check_camera, import_archive
from pipeline.config import load_campaign
from pipeline.core import COLOR_FILTERS, RedactingFilter, UserError, redact_urls
from pipeline.demo import run_demo
from pipeline.estimation import get_method, method_names
from pipeline.processing import export_csv, export_netcdf, write_report
from pipeline.simulation import (
    CALIBRATION_VIEWS,
    ERROR_SOURCES,
    PROFILES,
    SCENARIOS,
    make_scenario,
    write_archive,
)
from plugins.registry import describe_plugins
from stores import CampaignStore


def _methods_epilog() -> str:
    """The registered methods with their one-line summaries, for ``process --help``."""
    names = method_names()
    width = max(len(n) for n in (*names, "all"))
    rows = [f"  {n:<{width}}  {get_method(n).summary}" for n in names]
    return "\n".join(["methods:", *rows, f"  {'all':<{width}}  every method the campaign can run"])


# --- commands --------------------------------------------------------------------------------

def cmd_validate(args) -> int:

    campaign = load_campaign(args.config)
    note = check_camera(campaign, args.config)     # the section against what the camera delivers
    sections = ", ".join(f"{k} ({v.plugin})" for k, v in campaign.sensor_sections().items())
    print(f"{args.config}: ok — campaign {campaign.name!r}, targets {', '.join(campaign.targets)}, "
          f"sensors {sections}")
    if note:
        print(f"note: {note}", file=sys.stderr)
    return 0


def cmd_plugins(args) -> int:
    import warnings


    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rows = describe_plugins()
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    widths = [max(len(r[k]) for r in rows + [{k: k for k in ("name", "kind", "package")}])
              for k in ("name", "kind", "package")]
    print(f"{'name':<{widths[0]}}  {'kind':<{widths[1]}}  {'package':<{widths[2]}}  description")
    for r in rows:
        print(f"{r['name']:<{widths[0]}}  {r['kind']:<{widths[1]}}  {r['package']:<{widths[2]}}  "
              f"{r['description']}")
    return 0


def cmd_simulate(args) -> int:

    if args.scenario not in SCENARIOS:
        raise UserError(f"unknown scenario {args.scenario!r}; choose one of {', '.join(SCENARIOS)}")
    try:
        scenario = make_scenario(args.scenario, captures=args.captures,
                                 frames_per_capture=args.frames, seed=args.seed, noise=args.noise,
                                 color=args.color, errors=args.errors)
    except (KeyError, ValueError) as exc:
        raise UserError(f"simulate {args.scenario}: {exc}") from None
    if args.calibration_views is not None and args.calibration_views < (0 if args.oracle else 1):
        raise UserError("simulate: --calibration-views must be at least 1 (0 only with --oracle)")
    out = write_archive(scenario, args.out, progress=_progress("rendering"), oracle=args.oracle,
                        calibration_views=args.calibration_views)
    kind = "oracle settings" if args.oracle else "blind: calibrate at import"
    on = sorted(scenario.errors.enabled)
    errors = "none" if not on else "all" if len(on) == len(ERROR_SOURCES) else ",".join(on)
    print(f"wrote {out} ({scenario.frame_time_us.size} frames, {len(scenario.capture_time_us)} "
          f"captures; {kind}; site errors: {errors})")
    return 0


def cmd_import(args) -> int:

    archive = Path(args.archive)
    if not (archive / "frames.csv").is_file():
        raise UserError(f"{archive}: not an archive folder (no frames.csv)")

    yaml_text = check_archive(archive)
    store = CampaignStore.create(args.store, campaign_yaml=yaml_text)
    report = import_archive(archive, store, progress=_progress("importing"))
    print(report.summary())
    return 0


def cmd_process(args) -> int:
    from pipeline.config import load_fleet
    from pipeline.processing.flows import run_fleet, run_process

    stores, executor = list(args.store or []), {}
    if args.fleet:
        fleet_stores, executor = load_fleet(args.fleet)
        stores += fleet_stores
    if not stores:
        raise UserError("process: give --store STORE (repeatable) or --fleet FILE")
    executor.update({k: v for k, v in (("executor", args.executor),
                                       ("dask_address", args.dask_address),
                                       ("dask_workers", args.dask_workers)) if v is not None})
    options = {"method": args.method, "reference": args.reference, "force": args.force,
               "config": args.config, "name": args.name,
               "current": True if args.current else None, "executor": executor or None}
    if len(stores) == 1 and not args.fleet:
        print(run_process(stores[0], **options))
        return 0
    lines, code = run_fleet(stores, **options)
    for line in lines:
        print(redact_urls(line))
    return code


def cmd_export(args) -> int:

    if not (args.csv or args.netcdf):
        raise UserError("export: give --csv FILE or --netcdf FILE")
    store = CampaignStore.open(args.store, mode="r")
    ds = store.read_results(args.method, args.version)
    if ds is None:
        have = ", ".join(store.methods()) or "none"
        raise UserError(f"{args.store}: no results for method {args.method!r} (have: {have}); "
                        f"run `hivbdm process --store {args.store} --method {args.method}`")
    if args.csv:
        export_csv(ds, args.csv)
        print(f"wrote {args.csv}")
    if args.netcdf:
        export_netcdf(ds, args.netcdf)
        print(f"wrote {args.netcdf}")
    return 0


def cmd_results(args) -> int:

    store = CampaignStore.open(args.store, mode="r")
    rows = store.result_versions(args.method)
    if not rows:
        print(f"{args.store}: no result versions" + (f" of {args.method}" if args.method else ""))
        return 0
    print(format_versions(rows))
    return 0


def format_versions(rows: list[dict]) -> str:
    """The table of ``hivbdm results``: one line per version, ``*`` marks the current one."""
    import datetime as dt

    head = ("", "method", "version", "name", "created (UTC)", "captures", "kind", "run id")
    table = [head] + [(
        "*" if r["current"] else "", r["method"], r["version"], r["name"] or "-",
        dt.datetime.fromtimestamp(r["created_us"] / 1e6, dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        f"{r['first_capture']}–{r['last_capture']}", r["kind"], r["run_id"]) for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in table)


def cmd_report(args) -> int:

    index = write_report(args.store, args.out, version=args.version, truth=args.truth)
    print(f"wrote {index}")
    return 0


def cmd_acquire(args) -> int:

    return acquire_command(args.config, captures=args.captures, store=args.store)


def cmd_campaign(args) -> int:

    if args.action == "serve":
        return campaign.serve(args.config, captures=args.captures)
    if args.action == "deploy":
        return cmd_deploy(args)
    return campaign.status(args.config, store=args.store)


def cmd_deploy(args) -> int:
    """The campaign's processing deployment on a work pool of a standing Prefect server."""
    if not args.pool:
        raise UserError("campaign deploy: give --pool NAME (a process work pool, docs/fleet.md)")
    if not os.environ.get("PREFECT_API_URL"):
        raise UserError("campaign deploy: needs a standing Prefect server: set PREFECT_API_URL "
                        "(docs/fleet.md)")
    from pipeline.processing.fleet import ensure_fleet_automations, pool_deployment

    cfg = load_campaign(args.config, validate_plugins=False)
    store = args.store or cfg.store
    if not store:
        raise UserError(f"{args.config}: store: no store (give --store)")
    store = store if "://" in store else str(Path(store).resolve())
    deployment = pool_deployment(cfg, store, args.pool, args.source)
    print(f"deployed {cfg.name}-process ({deployment}) on work pool {args.pool!r} for {store}")
    print(f"automations: {', '.join(ensure_fleet_automations())}")
    return 0


def cmd_demo(args) -> int:

    return run_demo(args.out, quick=args.quick, emulators=not args.no_emulators,
                    camera=args.camera)


# --- parser ----------------------------------------------------------------------------------

def _progress(label: str):
    if not sys.stderr.isatty():
        return None

    def show(done: int, total: int) -> None:
        print(f"\r{label} {done}/{total}", end="" if done < total else "\n", file=sys.stderr)

    return show


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hivbdm", description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="show tracebacks for internal errors")
    p.add_argument("-v", "--verbose", action="store_true", help="show Prefect flow and task logs")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("demo", help="simulated lab campaign through emulated devices, end to end")
    s.add_argument("--out", default="out/demo")
    s.add_argument("--quick", action="store_true", help="fewer frames per capture")
    s.add_argument("--no-emulators", action="store_true", help="synthetic plugins instead of emulated devices")
    s.add_argument("--camera", choices=("mono", "colour", "both"), default="mono",
                   help="mono camera, the paper's colour camera (BayerRG8 mosaics), or both "
                        "side by side")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("validate", help="check a campaign YAML")
    s.add_argument("config")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("plugins", help="list installed sensor plugins")
    s.set_defaults(func=cmd_plugins)

    s = sub.add_parser("simulate", help="write a synthetic archive as a user has it, with truth.csv")
    s.add_argument("scenario")
    s.add_argument("--out", required=True)
    s.add_argument("--captures", type=int)
    s.add_argument("--frames", type=int, help="frames per capture")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", default="default", help=f"noise profile: {', '.join(PROFILES)}")
    s.add_argument("--color", default="mono", choices=tuple(COLOR_FILTERS),
                   help="camera: mono, or a colour camera's Bayer mosaic (bayer_rg: the paper's "
                        "Genie Nano C2590)")
    s.add_argument("--calibration-views", type=int,
                   help=f"calibration/ photographs (default {CALIBRATION_VIEWS}; none with --oracle)")
    s.add_argument("--oracle", action="store_true",
                   help="write the simulator's true settings (intrinsics and sigmas, tilt.sigma_deg, "
                        "processing) and ROIs over every capture: experiments only, never a figure")
    s.add_argument("--errors", default="all",
                   help="site error sources on: all (default: the site-like world), none, or a "
                        f"comma list of {', '.join(ERROR_SOURCES)} (docs/simulation.md)")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("acquire", help="run the campaign's ingest plugins into its store")
    s.add_argument("config")
    s.add_argument("--captures", type=int)
    s.add_argument("--store")
    s.set_defaults(func=cmd_acquire)

    s = sub.add_parser("import", help="load an archive folder into a store (idempotent)")
    s.add_argument("archive")
    s.add_argument("--store", required=True)
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("process", help="detection, solve and composition", epilog=_methods_epilog(),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--store", action="append",
                   help="campaign store; repeat for several (one summary line each)")
    s.add_argument("--fleet", help="YAML file listing stores (docs/fleet.md)")
    s.add_argument("--method", default="graph", choices=(*method_names(), "all"))
    s.add_argument("--reference", type=int, help="reference capture (default: campaign's)")
    s.add_argument("--force", action="store_true", help="redo detection and solving")
    s.add_argument("--config", help="campaign YAML overriding the one stored with the data "
                                    "(writes a named version, named after the file unless --name)")
    s.add_argument("--name", help="name the result version (a named version is never pruned "
                                  "and does not become current unless --current)")
    s.add_argument("--current", action="store_true",
                   help="make a named or --config version the current result")
    s.add_argument("--executor", choices=("local", "dask"),
                   help="where detection runs (default: the campaign's processing.executor)")
    s.add_argument("--dask-address", help="Dask scheduler, tcp://host:8786 (with --executor dask)")
    s.add_argument("--dask-workers", type=int,
                   help="workers of a temporary LocalCluster (without --dask-address)")
    s.set_defaults(func=cmd_process)

    s = sub.add_parser("export", help="write results as CSV or NetCDF")
    s.add_argument("--store", required=True)
    s.add_argument("--method", default="graph", choices=method_names())
    s.add_argument("--csv")
    s.add_argument("--netcdf")
    s.add_argument("--version", help="result version id (v0003, 3) or name; default the current")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("results", help="list the result versions of a store")
    s.add_argument("--store", required=True)
    s.add_argument("--method", choices=method_names())
    s.set_defaults(func=cmd_results)

    s = sub.add_parser("report", help="plots (PNG) and an HTML summary")
    s.add_argument("--store", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--truth", help="truth.csv of a synthetic archive, to plot errors")
    s.add_argument("--version", help="a result version (id or name) instead of the current "
                   "results; needs a store with result versions (`hivbdm results`)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("campaign", help="scheduled multi-day campaigns")
    s.add_argument("action", choices=("serve", "status", "deploy"))
    s.add_argument("config")
    s.add_argument("--captures", type=int, help="serve: stop after N captures")
    s.add_argument("--store")
    s.add_argument("--pool", help="deploy: the process work pool (docs/fleet.md)")
    s.add_argument("--source", help="deploy: the folder holding hivbdm on every worker "
                                    "(default: this checkout) or a git URL")
    s.set_defaults(func=cmd_campaign)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    args = build_parser().parse_args(argv)
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO" if args.verbose or args.debug else "WARNING")
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    for handler in logging.getLogger().handlers:
        handler.addFilter(RedactingFilter())
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except UserError as exc:         # ConfigError, StoreError, PluginError, ArchiveError, ...
        print(f"error: {redact_urls(str(exc))}", file=sys.stderr)
        return 2
    except Exception as exc:
        if args.debug:
            raise
        print(f"error: {type(exc).__name__}: {redact_urls(str(exc))} (run with --debug for details)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
