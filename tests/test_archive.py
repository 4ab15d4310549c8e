"""Archive import: strict CSVs, sorting and de-duplication, unreadable frames, idempotence."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.acquisition import (
    ArchiveError,
    check_archive,
    format_time_us,
    import_archive,
    parse_time_us,
    read_archive_table,
)
from pipeline.core import FrameStatus
from stores import CampaignStore

T0_US = 1_780_300_800_000_000          # 2026-06-01T08:00:00Z
CAMPAIGN = """\
name: tiny
camera:
  plugin: replay
  width: 64
  height: 48
  intrinsics: {fx: 100.0, fy: 100.0, cx: 32.0, cy: 24.0}
tilt:
  plugin: cx1
targets:
  moving: {cols: 5, rows: 4, square_mm: 10.0}
  stationary: {cols: 4, rows: 3, square_mm: 10.0}
"""


def frame_pixels(i: int, dtype=np.uint8) -> np.ndarray:
    hi = 256 if dtype == np.uint8 else 65536
    return np.random.default_rng(i).integers(1, hi, (48, 64)).astype(dtype)


def write_archive(root: Path, n_frames: int = 6, dtype=np.uint8, ext: str = "png",
                  frame_rows: list[str] | None = None, lvdt: bool = True) -> Path:
    """A tiny archive: ``n_frames`` 64×48 images in bursts of 3, tilt at 20 Hz, LVDT."""
    (root / "frames").mkdir(parents=True)
    (root / "campaign.yaml").write_text(CAMPAIGN)
    rows = []
    for i in range(n_frames):
        name = f"frames/{i:04d}.{ext}"
        cv2.imwrite(str(root / name), frame_pixels(i, dtype))
        rows.append(f"{format_time_us(T0_US + i * 100_000 + 7)},{i // 3},{name}")
    lines = ["time,capture,file", *(frame_rows if frame_rows is not None else rows)]
    (root / "frames.csv").write_text("\n".join(lines) + "\n")
    tilt = ["time,tilt_x_deg,tilt_y_deg,temperature_c"]
    tilt += [f"{format_time_us(T0_US + k * 50_000)},{0.01 * k:.4f},-0.5,21.5" for k in range(2 * n_frames)]
    (root / "tilt.csv").write_text("\n".join(tilt) + "\n")
    if lvdt:
        rows_l = [f"{format_time_us(T0_US + k * 200_000)},{0.1 * k:.3f}" for k in range(n_frames)]
        (root / "lvdt.csv").write_text("\n".join(["time,displacement_mm", *rows_l]) + "\n")
    return root


@pytest.fixture
def archive(tmp_path) -> Path:
    return write_archive(tmp_path / "ARCHIVE")


@pytest.fixture
def store(tmp_path) -> CampaignStore:
    return CampaignStore.create(tmp_path / "store.zarr")


def test_time_parsing_is_exact_and_utc():
    assert parse_time_us("2026-06-01T08:00:00.100000Z") == T0_US + 100_000
    assert parse_time_us("2026-06-01T08:00:00.000001Z") == T0_US + 1
    assert parse_time_us("2026-06-01T10:00:00.5+02:00") == T0_US + 500_000
    assert format_time_us(T0_US + 123_457) == "2026-06-01T08:00:00.123457Z"
    with pytest.raises(ValueError, match="zone"):
        parse_time_us("2026-06-01T08:00:00")


def test_import_round_trips_pixels_times_and_series(archive, store):
    report = import_archive(archive, store)
    assert (report.frames_added, report.unreadable, report.duplicates_dropped) == (6, 0, 0)
    assert (report.tilt_added, report.lvdt_added) == (12, 6)
    index = store.frame_index("camera")
    np.testing.assert_array_equal(index.time_us, T0_US + np.arange(6) * 100_000 + 7)
    np.testing.assert_array_equal(index.capture, [0, 0, 0, 1, 1, 1])
    assert index.source[4] == "frames/0004.png"
    np.testing.assert_array_equal(store.read_frame("camera", 4), frame_pixels(4))
    tilt = store.read_series("tilt")
    np.testing.assert_allclose(tilt.variables["tilt_x_deg"], 0.01 * np.arange(12))
    np.testing.assert_array_equal(tilt.time_us, T0_US + np.arange(12) * 50_000)
    assert store.series_variables("tilt")["tilt_x_deg"][0] == "deg"
    np.testing.assert_allclose(store.read_series("lvdt").variables["displacement_mm"], 0.1 * np.arange(6))
    assert store.campaign_yaml() == CAMPAIGN
    assert "6 frames added" in report.summary()


def test_unsorted_and_duplicated_rows_are_sorted_and_counted(tmp_path, store):
    rows = [f"{format_time_us(T0_US + i * 100_000)},{i // 3},frames/{i:04d}.png" for i in range(6)]
    shuffled = [rows[3], rows[0], rows[5], rows[1], rows[0], rows[4], rows[2], rows[5]]
    archive = write_archive(tmp_path / "A", frame_rows=shuffled)
    report = import_archive(archive, store)
    assert report.duplicates_dropped == 2 and report.frames_added == 6
    assert any(f.endswith("frames.csv") for f in report.unsorted_files)
    index = store.frame_index("camera")
    np.testing.assert_array_equal(index.time_us, T0_US + np.arange(6) * 100_000)
    np.testing.assert_array_equal(store.read_frame("camera", 1), frame_pixels(1))
    assert store.event_counts()["import"]["duplicates"] == 1


def test_read_archive_table_keeps_first_of_duplicates_and_reports_lines(tmp_path):
    path = tmp_path / "lvdt.csv"
    path.write_text("time,displacement_mm\n2026-06-01T08:00:02Z,2\n2026-06-01T08:00:01Z,1\n"
                    "2026-06-01T08:00:02Z,9\n\n")
    table = read_archive_table(path, {"displacement_mm": float})
    np.testing.assert_array_equal(table.columns["displacement_mm"], [1.0, 2.0])
    np.testing.assert_array_equal(table.lines, [3, 2])
    assert table.duplicates_dropped == 1 and table.was_unsorted


def test_unreadable_and_missing_frames_are_recorded_and_skipped(tmp_path, store):
    archive = write_archive(tmp_path / "A")
    (archive / "frames/0001.png").write_bytes(b"not a png at all")
    (archive / "frames/0004.png").unlink()
    report = import_archive(archive, store)
    assert report.frames_added == 6 and report.unreadable == 2
    index = store.frame_index("camera")
    assert index.status.tolist() == [0, FrameStatus.UNREADABLE, 0, 0, FrameStatus.UNREADABLE, 0]
    assert not store.read_frame("camera", 1).any()                     # no pixels for it
    np.testing.assert_array_equal(store.read_frame("camera", 2), frame_pixels(2))
    messages = [e["message"] for e in store.events() if e["kind"] == "unreadable"]
    assert len(messages) == 2 and "0001.png" in messages[0] and "not found" in messages[1]


def test_importing_twice_adds_nothing(archive, store):
    import_archive(archive, store)
    bytes_before = store.disk_bytes()
    again = import_archive(archive, CampaignStore.open(store.path, "a"))
    assert (again.frames_added, again.tilt_added, again.lvdt_added) == (0, 0, 0)
    assert again.frames_skipped_existing == 6 and again.samples_skipped_existing == 18
    assert len(store.frame_index("camera")) == 6
    assert len(store.read_series("tilt")) == 12
    assert store.disk_bytes() - bytes_before < 20_000        # only the events log grew


@pytest.mark.parametrize("ext", ["png", "tiff"])
def test_16_bit_frames_keep_their_values(tmp_path, store, ext):
    archive = write_archive(tmp_path / "A", n_frames=3, dtype=np.uint16, ext=ext)
    import_archive(archive, store)
    frame = store.read_frame("camera", 2)
    assert frame.dtype == np.uint16 and frame.max() > 255
    np.testing.assert_array_equal(frame, frame_pixels(2, np.uint16))


@pytest.mark.parametrize("file, text, expected", [
    ("frames.csv", "time,capture,file\n" + "2026-06-01T08:00:00Z,0,frames/0000.png\n" * 5
     + "yesterday,0,frames/0001.png\n", r"frames\.csv:7: bad time 'yesterday'"),
    ("frames.csv", "time,capture,file\n2026-06-01T08:00:00Z,first,frames/0000.png\n",
     r"frames\.csv:2: bad capture 'first'"),
    ("frames.csv", "time,file\n2026-06-01T08:00:00Z,frames/0000.png\n", r"frames\.csv:1: header lacks column\(s\) capture"),
    ("frames.csv", "time,capture,file\n2026-06-01T08:00:00Z,0\n", r"frames\.csv:2: expected 3 fields, got 2"),
    ("tilt.csv", "time,tilt_x_deg,tilt_y_deg\n2026-06-01T08:00:00Z,0.1,\n", r"tilt\.csv:2: bad tilt_y_deg ''"),
    ("lvdt.csv", "time,displacement_mm\n2026-06-01T08:00:00Z,1.0\n2026-06-01T08:00:00,2.0\n",
     r"lvdt\.csv:3: bad time"),
    ("campaign.yaml", "name: [unclosed\n", r"campaign\.yaml"),
    ("campaign.yaml", CAMPAIGN.replace("width: 64", "widht: 64"), r"campaign\.yaml:3: camera\.width"),
])
def test_malformed_archive_names_file_and_line_and_writes_nothing(tmp_path, store, file, text, expected):
    archive = write_archive(tmp_path / "A")
    (archive / file).write_text(text)
    with pytest.raises(ArchiveError, match=expected):
        import_archive(archive, store)
    assert store.sections() == [] and store.events() == [] and store.campaign_yaml() is None


@pytest.mark.parametrize("missing", ["frames.csv", "campaign.yaml", "tilt.csv"])
def test_missing_archive_files_are_errors(tmp_path, store, missing):
    archive = write_archive(tmp_path / "A")
    (archive / missing).unlink()
    with pytest.raises(ArchiveError, match=missing.replace(".", r"\.")):
        check_archive(archive)
    assert store.sections() == []


def test_frames_of_another_size_than_the_campaign_camera_are_an_error(tmp_path, store):
    archive = write_archive(tmp_path / "A")
    (archive / "campaign.yaml").write_text(CAMPAIGN.replace("width: 64", "width: 640"))
    with pytest.raises(ArchiveError, match=r"frames\.csv:2: frames/0000\.png is 64x48 but .* 640x48"):
        import_archive(archive, store)
    assert store.sections() == []


def test_lvdt_is_optional(tmp_path, store):
    report = import_archive(write_archive(tmp_path / "A", lvdt=False), store)
    assert report.lvdt_added == 0 and "lvdt" not in store.sections()


def test_interrupted_import_leaves_whole_rows_and_resumes(tmp_path, store):
    archive = write_archive(tmp_path / "A", n_frames=12)

    def stop_after_8(done: int, total: int) -> None:
        if done >= 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        import_archive(archive, store, progress=stop_after_8)
    index = store.frame_index("camera")
    assert len(index) == 8
    np.testing.assert_array_equal(store.read_frame("camera", 7), frame_pixels(7))
    report = import_archive(archive, CampaignStore.open(store.path, "a"))
    assert report.frames_added == 4 and report.frames_skipped_existing == 8
    assert store.frame_index("camera").source.tolist() == [f"frames/{i:04d}.png" for i in range(12)]


IMPORTER = """
import sys
from pipeline.acquisition import import_archive
from stores import CampaignStore
store = CampaignStore.create(sys.argv[2])
import_archive(sys.argv[1], store, progress=lambda done, total: print(done, flush=True))
"""


def test_sigkilled_import_resumes_to_the_same_store(tmp_path):
    from tests.conftest import sigkill_after

    archive = write_archive(tmp_path / "A", n_frames=40)
    path = str(tmp_path / "killed.zarr")
    sigkill_after(["-c", IMPORTER, str(archive), path], rows=12)
    store = CampaignStore.open(path, "a")
    n = len(store.frame_index("camera"))
    assert 12 <= n < 40
    for i in range(n):
        np.testing.assert_array_equal(store.read_frame("camera", i), frame_pixels(i))
    report = import_archive(archive, store)
    assert report.frames_added == 40 - n and report.frames_skipped_existing == n
    index = store.frame_index("camera")
    np.testing.assert_array_equal(index.time_us, T0_US + np.arange(40) * 100_000 + 7)
    np.testing.assert_array_equal(store.read_frame("camera", 39), frame_pixels(39))
