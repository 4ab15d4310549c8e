"""The live half of `hivbdm demo`: emulated devices → real plugins → acquisition engine → store.

The campaign file it writes (``OUT/campaign.yaml``) is an ordinary one: `gige` on 127.0.0.1,
`cx1` on the CX-1 emulator's TCP socket, `lvdt-modbus` on the Modbus emulator.
"""

from __future__ import annotations

import csv
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from pipeline.acquisition import (
    CALIBRATION_DIR,
    calibrate_at_import,
    print_progress,
    run_acquisition,
)
from pipeline.config import load_campaign
from pipeline.simulation import CALIBRATION_VIEWS, make_scenario
from plugins.emulators.rig import served_captures, start_rig
from stores import CampaignStore

CAPTURE_PERIOD_MARGIN_S = 2.0     # slot length beyond the burst itself
LVDT_RANGE_MM = (0.0, 50.0)       # emulated analog-input module: raw 0–65535 over this range


def calibrate_before_campaign(scenario, out_dir: Path, views: int) -> dict:
    """What a user does before a live campaign: photograph the calibration board ``views`` times
    (OUT/calibration/), calibrate with the import's code, and return the camera section's
    intrinsics and intrinsics_sigma: the live campaign is blind like a simulated archive."""
    folder = out_dir / CALIBRATION_DIR
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for k in range(views):
        cv2.imwrite(str(folder / f"view_{k:03d}.png"), scenario.render_calibration(k),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
    done = calibrate_at_import(out_dir, yaml.safe_dump(scenario.campaign_dict()))
    print(done.message, flush=True)
    if done.weak:
        print(f"WARNING: {done.weak}", flush=True)
    camera = yaml.safe_load(done.campaign_yaml)["camera"]
    return {"intrinsics": camera["intrinsics"], "intrinsics_sigma": camera["intrinsics_sigma"]}


def live_campaign(scenario, rig, store_path: Path, pixel_format: str = "Mono8",
                  calibrated: dict | None = None) -> dict:
    """The scenario's blind campaign with the real plugins pointed at the rig's emulators and
    the camera section completed by ``calibrate_before_campaign``."""
    campaign = scenario.campaign_dict()
    campaign["camera"].update(calibrated or {})
    campaign["name"] = f"{scenario.name}-live"
    campaign["store"] = str(store_path)
    campaign["camera"].update({"plugin": "gige", "device": rig.camera_address,
                               "pixel_format": pixel_format, "packet_size": 8192})
    campaign["tilt"].update({"plugin": "cx1", "port": rig.cx1_url, "rate_hz": 100, "units": "deg"})
    low, high = LVDT_RANGE_MM
    campaign["lvdt"] = {"plugin": "lvdt-modbus", "transport": "tcp", "host": "127.0.0.1",
                        "port": rig.modbus_port, "device_id": 1, "function": "input", "register": 0,
                        "datatype": "uint16", "scale": (high - low) / 65535, "offset": low, "rate_hz": 10}
    campaign["schedule"] = {"every": f"{rig.capture_period_s}s"}
    return campaign


def write_truth_for_store(store, scenario, camera_truth: Path, path: Path) -> Path:
    """truth.csv for the store's captures, mapping each to the scenario capture the camera served."""

    served = served_captures(camera_truth)
    index = store.frame_index("camera")
    rows = []
    for cap in index.captures():
        cams = index.camera_time_us[index.capture == cap]
        hits = [served[int(t)] for t in cams if int(t) in served]
        if not hits:
            continue
        s = int(np.bincount(hits).argmax())
        rows.append((int(cap), *scenario.truth_displacement_mm[s]))
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["capture", "dx_mm", "dy_mm", "dz_mm"])
        for cap, dx, dy, dz in rows:
            w.writerow([cap, f"{dx:.6f}", f"{dy:.6f}", f"{dz:.6f}"])
    return path


def acquire_with_emulators(scenario_name: str, out_dir: Path, store_path: Path, *,
                           frames_per_capture: int, seed: int = 1, color: str = "mono",
                           pixel_format: str = "Mono8", calibration_views: int = CALIBRATION_VIEWS
                           ) -> Path:
    """Calibrate, run the rig, acquire every capture of the scenario into ``store_path``; return
    truth.csv. A ``color`` camera (``bayer_rg``) serves ``pixel_format`` mosaics (``BayerRG8``)."""

    scenario = make_scenario(scenario_name, frames_per_capture=frames_per_capture, seed=seed,
                             color=color)
    captures = len(scenario.capture_time_us)
    period = frames_per_capture / 10.0 + CAPTURE_PERIOD_MARGIN_S
    shutil.rmtree(store_path, ignore_errors=True)
    calibrated = calibrate_before_campaign(scenario, out_dir, calibration_views)
    print(f"starting emulators (GigE camera renders {captures}×{frames_per_capture} frames once; "
          f"cached in {out_dir / 'rig' / 'renders'})", flush=True)
    with start_rig(scenario_name, out_dir / "rig", captures=captures, frames_per_capture=frames_per_capture,
                   capture_period_s=period, seed=seed, color=color) as rig:
        config_path = out_dir / "campaign.yaml"
        config_path.write_text(yaml.safe_dump(live_campaign(scenario, rig, store_path, pixel_format,
                                                            calibrated),
                                              sort_keys=False))
        campaign = load_campaign(config_path)
        store = CampaignStore.create(str(store_path), campaign_yaml=config_path.read_text())
        time.sleep(max(0.0, rig.start_us / 1e6 - time.time()))
        report = run_acquisition(campaign, store, captures=captures, back_to_back=False,
                                 progress=print_progress)
        for line in report.lines():
            print(line)
    return write_truth_for_store(store, scenario, rig.camera_truth, out_dir / "truth.csv")
