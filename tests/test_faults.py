"""Fault handling issue 12 item 3 asks for, one test per handling (benchmarks/faults.py runs them
all at once under `campaign serve`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr
import zarr

from pipeline.config import parse_campaign
from pipeline.core import FrameStatus
from stores import CampaignStore, CorruptFrameError

SMALL = """\
name: small
camera:
  plugin: synthetic
  scenario: table4-x
  width: 64
  height: 48
  intrinsics: {fx: 100, fy: 100, cx: 32, cy: 24}
  burst: {frames: 3, fps: 10}
targets:
  moving:     {cols: 5, rows: 4, square_mm: 31.75, roi: [0, 0, 30, 40]}
  stationary: {cols: 5, rows: 4, square_mm: 31.75, roi: [32, 0, 64, 40]}
schedule: {every: 1s}
"""


def _flip_a_byte(store_path: Path, frame: int) -> None:
    chunk = store_path / "raw" / "camera" / "frames" / "c" / str(frame) / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01          # one bit: a decoder alone could pass it as pixels
    chunk.write_bytes(bytes(data))


def test_a_corrupted_frame_chunk_is_flagged_and_skipped_never_read_as_pixels(tmp_path):
    path = tmp_path / "s.zarr"
    store = CampaignStore.create(str(path), codec="none", campaign_yaml=SMALL)
    frames = np.arange(3 * 48 * 64, dtype=np.uint8).reshape(3, 48, 64)
    store.append_frames("camera", frames, [1_000_000, 1_100_000, 1_200_000], capture=0,
                        status=FrameStatus.OK)
    _flip_a_byte(path, 1)
    with pytest.raises(CorruptFrameError) as err:
        store.read_frames("camera", [0, 1, 2])
    assert err.value.frames == [1]
    np.testing.assert_array_equal(store.read_frame("camera", 2), frames[2])
    with pytest.raises(ValueError, match="checksum"):      # plain zarr refuses it too
        zarr.open_group(str(path), mode="r")["raw/camera/frames"][1]
    assert xr.open_zarr(str(path), group="raw/camera", consolidated=False).sizes["frame"] == 3

    from pipeline.processing._steps import detect_frames

    counts = detect_frames(store, parse_campaign(SMALL, validate_plugins=False), np.arange(3))
    det = store.read_detections()
    assert det.status[1].tolist() == [FrameStatus.UNREADABLE] * 2     # both targets
    assert np.isnan(det.corners_px[1]).all()
    assert FrameStatus.UNREADABLE not in det.status[[0, 2]]
    assert counts["UNREADABLE"] == 2
    events = store.events("camera", "corrupt_frame")
    assert len(events) == 1 and "frame 1" in events[0]["message"]
