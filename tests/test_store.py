"""CampaignStore: layout readable by xarray, exact times, commit protocol, crash recovery."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pytest
import xarray as xr
import zarr

from pipeline.core import Detections, FrameIndex, FrameStatus, Series, UserError, config_hash
from stores import CampaignStore, StoreError, StoreNotFoundError
from tests.conftest import sigkill_after

T0_US = 1_780_300_800_000_000          # 2026-06-01T08:00:00Z
YAML = "name: test\ncamera: {width: 64, height: 48}\n"


def noisy_frames(n: int, seed: int = 0, dtype=np.uint8) -> np.ndarray:
    hi = 255 if dtype == np.uint8 else 4095
    return np.random.default_rng(seed).integers(1, hi, (n, 48, 64), dtype=dtype)


@pytest.fixture
def store(tmp_path) -> CampaignStore:
    return CampaignStore.create(tmp_path / "c.zarr", campaign_yaml=YAML)


def open_group(store: CampaignStore, group: str) -> xr.Dataset:
    return xr.open_zarr(store.path, group=group, consolidated=False)


def test_frames_round_trip_and_index(store):
    frames = noisy_frames(5)
    times = T0_US + np.arange(5) * 100_001
    idx = store.append_frames("camera", frames[:3], times[:3], capture=0, status=FrameStatus.OK)
    idx2 = store.append_frames("camera", frames[3:], times[3:], capture=[1, 1],
                               status=[FrameStatus.OK, FrameStatus.UNREADABLE],
                               camera_time_us=[times[3] - 5, times[4] - 5])
    assert list(idx) == [0, 1, 2] and list(idx2) == [3, 4]
    np.testing.assert_array_equal(store.read_frame("camera", 4), frames[4])
    np.testing.assert_array_equal(store.read_frames("camera", [1, 3]), frames[[1, 3]])
    index = store.frame_index("camera")
    assert isinstance(index, FrameIndex) and index.section == "camera" and len(index) == 5
    np.testing.assert_array_equal(index.time_us, times)
    np.testing.assert_array_equal(index.capture, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(index.status, [0, 0, 0, 0, FrameStatus.UNREADABLE])
    np.testing.assert_array_equal(index.camera_time_us, [-1, -1, -1, times[3] - 5, times[4] - 5])
    np.testing.assert_array_equal(index.captures(), [0, 1])
    assert index.source.tolist() == [""] * 5
    with pytest.raises(IndexError):
        store.read_frame("camera", 5)


def test_frames_reject_wrong_shape_and_dtype(store):
    store.append_frames("camera", noisy_frames(1), T0_US, 0, 0)
    with pytest.raises(ValueError, match="48, 64"):
        store.append_frames("camera", np.zeros((1, 40, 64), np.uint8), T0_US, 0, 0)
    with pytest.raises(ValueError):
        store.append_frames("camera", noisy_frames(1, dtype=np.uint16), T0_US, 0, 0)
    with pytest.raises(ValueError):
        store.append_frames("camera", np.zeros((2, 48, 64), np.float32), T0_US, 0, 0)
    with pytest.raises(ValueError, match="camera section"):
        store.append_series("camera", [T0_US], {"tilt_x_deg": [0.0]})
    store.append_series("tilt", [T0_US], {"tilt_x_deg": [0.0]})
    with pytest.raises(ValueError, match="series section"):
        store.append_frames("tilt", noisy_frames(1), T0_US, 0, 0)


def test_one_chunk_per_frame_zstd1_and_16bit(tmp_path):
    store = CampaignStore.create(tmp_path / "c.zarr")
    frames = noisy_frames(2, dtype=np.uint16)
    store.append_frames("camera", frames, T0_US + np.arange(2), 0, 0)
    arr = zarr.open_group(store.path, mode="r")["raw/camera/frames"]
    assert arr.chunks == (1, 48, 64) and arr.dtype == np.uint16
    (codec,) = arr.compressors
    assert type(codec).__name__ == "ZstdCodec" and codec.level == 1
    np.testing.assert_array_equal(store.read_frame("camera", 1), frames[1])


def test_xarray_reads_every_group_with_units_names_and_dims(store):
    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    store.append_series("tilt", T0_US + np.arange(3), {"tilt_x_deg": np.zeros(3), "tilt_y_deg": np.ones(3),
                                                     "temperature_c": np.full(3, 21.0)})
    store.append_series("lvdt", T0_US + np.arange(3), {"displacement_mm": np.zeros(3)})
    store.append_detections([0, 1], T0_US + np.arange(2), 0, ["moving", "stationary"],
                            np.zeros((2, 2, 20, 2)), np.zeros((2, 2)), np.zeros((2, 2)))
    store.log_event("tilt", "timeout", "no line within 1 s")
    expected = {"raw/camera": ("frames", ("frame", "y", "x")), "raw/tilt": ("tilt_x_deg", ("time",)),
                "raw/lvdt": ("displacement_mm", ("time",)),
                "detections": ("corners_px", ("frame", "target", "corner", "xy")),
                "events": ("message", ("event",))}
    for group, (var, dims) in expected.items():
        ds = open_group(store, group)
        assert ds[var].dims == dims, group
        for name, v in ds.variables.items():
            units = v.attrs.get("units") or v.encoding.get("units")
            assert units and v.attrs.get("long_name"), f"{group}/{name}"
        assert ds.attrs["package"] == "hivbdm" and len(ds.attrs["config_hash"]) == 16
        assert ds.attrs["created"].endswith("Z") and ds.attrs["package_version"]
    assert list(open_group(store, "detections").target.values) == ["moving", "stationary"]
    assert store.sections() == ["camera", "lvdt", "tilt"]


def test_sub_second_times_round_trip_exactly_through_xarray(store):
    first = T0_US + np.array([0, 1, 999_999])
    later = T0_US + 86_400_000_000 + np.array([3, 100_007, 123_457])   # appended a day later
    store.append_series("tilt", first, {"tilt_x_deg": np.zeros(3), "tilt_y_deg": np.zeros(3)})
    store.append_series("tilt", later, {"tilt_x_deg": np.ones(3), "tilt_y_deg": np.ones(3)})
    store.append_frames("camera", noisy_frames(3), later, 0, 0, camera_time_us=[later[0], -1, later[2]])
    decoded = open_group(store, "raw/tilt").time.values
    assert decoded.dtype.kind == "M"
    np.testing.assert_array_equal(decoded.astype("datetime64[us]").astype(np.int64),
                                  np.concatenate([first, later]))
    cam = open_group(store, "raw/camera")
    np.testing.assert_array_equal(cam.time.values.astype("datetime64[us]").astype(np.int64), later)
    assert np.isnat(cam.camera_time.values[1]) and not np.isnat(cam.camera_time.values[2])


def test_series_window_missing_and_new_variables(store):
    t = T0_US + np.arange(10) * 100_000
    store.append_series("tilt", t[:5], {"tilt_x_deg": np.arange(5.0), "tilt_y_deg": np.zeros(5),
                                        "temperature_c": np.full(5, 20.0)})
    store.append_series("tilt", t[5:], {"tilt_x_deg": np.arange(5.0, 10.0), "tilt_y_deg": np.zeros(5)})
    got = store.read_series("tilt", t[3], t[7])
    assert isinstance(got, Series) and got.section == "tilt" and len(got) == 4
    assert got.units == {"tilt_x_deg": "deg", "tilt_y_deg": "deg", "temperature_c": "degC"}
    assert "tilt_x_deg" in got and "wind" not in got
    np.testing.assert_array_equal(got.time_us, t[3:7])                   # half-open window
    np.testing.assert_array_equal(got.variables["tilt_x_deg"], [3, 4, 5, 6])
    np.testing.assert_array_equal(np.isnan(got.variables["temperature_c"]), [False, False, True, True])
    store.append_series("thermo", t[:2], {"air_c": [20.5, 20.6]})
    store.append_series("thermo", t[2:4], {"air_c": [20.7, 20.8], "wind": [1.0, 2.0]},
                        variables={"wind": ("m s-1", "wind speed")})
    thermo = store.read_series("thermo")
    np.testing.assert_array_equal(np.isnan(thermo.variables["wind"]), [True, True, False, False])
    assert thermo.units == {"air_c": "degC", "wind": "m s-1"}
    assert len(store.read_series("thermo", t[9], t[9] + 1)) == 0
    assert store.series_variables("thermo")["wind"] == ("m s-1", "wind speed")
    assert store.series_variables("thermo")["air_c"][0] == "degC"
    with pytest.raises(ValueError, match="units"):
        store.append_series("thermo", t[:1], {"mystery": [1.0]})


def test_unsorted_series_window_still_correct(store):
    t = T0_US + np.array([5, 1, 3, 9])
    store.append_series("lvdt", t, {"displacement_mm": [5.0, 1.0, 3.0, 9.0]})
    got = store.read_series("lvdt", T0_US + 2, T0_US + 6)
    assert sorted(got.variables["displacement_mm"].tolist()) == [3.0, 5.0]


def test_reader_sees_rows_appended_after_it_opened(store):
    reader = CampaignStore.open(store.path, "r")
    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    assert len(reader.frame_index()) == 2
    store.append_frames("camera", noisy_frames(3, seed=1), T0_US + 10 + np.arange(3), 1, 0)
    assert len(reader.frame_index()) == 5
    np.testing.assert_array_equal(reader.read_frame("camera", 4), noisy_frames(3, seed=1)[2])
    with pytest.raises(PermissionError):
        reader.append_frames("camera", noisy_frames(1), T0_US, 0, 0)


def test_reader_ignores_uncommitted_rows_and_append_open_truncates(store):
    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    # a writer that died after writing data but before committing:
    group = zarr.open_group(store.path, path="raw/camera", mode="r+")
    for name in ("frames", "time", "capture", "status", "camera_time", "source"):
        arr = group[name]
        arr.resize((3,) + arr.shape[1:])
    group["frames"][2] = 7
    assert len(CampaignStore.open(store.path, "r").frame_index()) == 2
    assert open_group(store, "raw/camera").sizes["frame"] == 3                # plain xarray: the tail
    assert CampaignStore.open(store.path, "r").dataset("raw/camera").sizes["frame"] == 2
    reopened = CampaignStore.open(store.path, "a")
    assert zarr.open_group(store.path, mode="r")["raw/camera/frames"].shape[0] == 2
    assert reopened.event_counts()["camera"]["truncated"] == 1
    assert list(reopened.append_frames("camera", noisy_frames(1, 5), T0_US + 9, 1, 0)) == [2]
    np.testing.assert_array_equal(reopened.read_frame("camera", 2), noisy_frames(1, 5)[0])


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from stores import CampaignStore, StoreError
    store = CampaignStore.create(sys.argv[1])
    i = 0
    while True:
        n = 1 + i % 3
        frames = np.stack([np.random.default_rng(i + k).integers(1, 256, (240, 320), dtype=np.uint8)
                           for k in range(n)])
        store.append_frames("camera", frames, 1_780_300_800_000_000 + np.arange(i, i + n), 0, 0)
        store.append_series("tilt", 1_780_300_800_000_000 + np.arange(i, i + n),
                            {"tilt_x_deg": np.arange(i, i + n) * 1.0, "tilt_y_deg": np.zeros(n)})
        i += n
        print(i, flush=True)
""")


@pytest.mark.parametrize("delay_s", [0.0, 0.013, 0.037])
def test_sigkilled_writer_leaves_only_whole_committed_frames(tmp_path, delay_s):
    path = str(tmp_path / "killed.zarr")
    sigkill_after(["-c", WRITER, path], rows=6, delay_s=delay_s)
    store = CampaignStore.open(path, "a")
    index = store.frame_index()
    n = len(index)
    assert n >= 6
    np.testing.assert_array_equal(index.time_us, 1_780_300_800_000_000 + np.arange(n))
    frames = store.read_frames("camera", range(n))
    for i in range(n):
        expected = np.random.default_rng(i).integers(1, 256, (240, 320), dtype=np.uint8)
        np.testing.assert_array_equal(frames[i], expected)       # never fill values (zeros)
    tilt = store.read_series("tilt")
    np.testing.assert_array_equal(tilt.variables["tilt_x_deg"], np.arange(len(tilt)))
    raw = zarr.open_group(path, mode="r")
    assert raw["raw/camera/frames"].shape[0] == n == raw["raw/camera/time"].shape[0]
    assert xr.open_zarr(path, group="raw/camera", consolidated=False).sizes["frame"] == n


def test_detections_append_read_clear(store):
    corners = np.random.default_rng(2).normal(300, 50, (3, 2, 20, 2))
    corners[1, 0, 5:] = np.nan
    store.append_detections([4, 5, 6], T0_US + np.arange(3), [1, 1, 1], ["moving", "stationary"],
                            corners, [[0, 0], [FrameStatus.PARTIAL, 0], [0, 0]], np.full((3, 2), 0.02))
    det = store.read_detections()
    assert isinstance(det, Detections) and len(det) == 3
    assert det.targets == ("moving", "stationary") and det.camera_section == "camera"
    np.testing.assert_array_equal(det.time_us, T0_US + np.arange(3))
    np.testing.assert_array_equal(det.capture, [1, 1, 1])
    assert det.residual_px.shape == (3, 2) and det.residual_px.dtype == np.float32
    np.testing.assert_array_equal(det.frame, [4, 5, 6])
    np.testing.assert_allclose(det.corners_px, corners.astype(np.float32), equal_nan=True)
    assert det.status[1, 0] == FrameStatus.PARTIAL and det.corners_px.dtype == np.float32
    with pytest.raises(ValueError, match="targets"):
        store.append_detections([7], T0_US, 2, ["stationary", "moving"], corners[:1], [[0, 0]], [[0, 0]])
    store.clear_detections()
    assert store.read_detections() is None


def results_dataset(n: int) -> xr.Dataset:
    times = (T0_US + np.arange(n) * 600_000_123).astype("datetime64[us]")
    attrs = {"units": "mm", "long_name": "displacement"}
    return xr.Dataset(
        {"dx_mm": ("capture", np.linspace(0, 1, n), attrs), "sx_mm": ("capture", np.full(n, np.nan), attrs)},
        coords={"capture": ("capture", np.arange(n), {"long_name": "capture index"}),
                "time": ("capture", times, {"long_name": "capture time"})})


def test_results_replace_whole_and_carry_provenance(store):
    store.write_results("target", results_dataset(4))
    store.write_results("target", results_dataset(2))
    store.write_results("graph", results_dataset(3))
    assert store.methods() == ["graph", "target"]
    ds = store.read_results("target")
    assert ds.sizes["capture"] == 2 and ds.attrs["method"] == "target"
    assert ds.attrs["config_hash"] == store.config_hash() and ds.attrs["package"] == "hivbdm"
    np.testing.assert_array_equal(ds.time.values.astype("datetime64[us]"),
                                  results_dataset(2).time.values)
    direct = xr.open_zarr(store.path, group="results/graph", consolidated=False)
    assert direct.dx_mm.attrs["units"] == "mm" and direct.capture.attrs["units"] == "1"
    assert store.read_results("tilt") is None
    edited = store.read_results("graph")
    edited["dx_mm"] = edited.dx_mm + 1.0
    edited["dx_mm"].attrs.update(units="mm", long_name="displacement")
    store.write_results("graph", edited)                      # a re-read dataset writes back
    np.testing.assert_allclose(store.read_results("graph").dx_mm, results_dataset(3).dx_mm + 1.0)
    bad = results_dataset(2)
    bad["dy_mm"] = ("capture", np.zeros(2))
    with pytest.raises(ValueError, match="dy_mm"):
        store.write_results("stationary", bad)


def test_events_counted_per_section_and_kind(store):
    store.log_event("tilt", "timeout", "no line", time_us=T0_US)
    store.log_event("tilt", "timeout", "no line again")
    store.log_event("camera", "unreadable", "frames/3.png")
    assert store.event_counts() == {"tilt": {"timeout": 2}, "camera": {"unreadable": 1}}
    events = store.events()
    assert [e["kind"] for e in events] == ["timeout", "timeout", "unreadable"]
    assert events[0]["time_us"] == T0_US and events[2]["message"] == "frames/3.png"
    assert [e["message"] for e in store.events(section="tilt")] == ["no line", "no line again"]
    assert [e["message"] for e in store.events(last=1)] == ["frames/3.png"]
    assert [e["message"] for e in store.events(kind="timeout", last=1)] == ["no line again"]
    assert store.events(section="lvdt") == []


def test_store_import_does_not_pull_heavy_optional_libraries():
    # the archive import reads images with OpenCV; neither it nor the store needs xarray
    code = ("import sys, stores, pipeline.acquisition; "
            "print(sorted(m for m in ('xarray', 'prefect', 'gtsam', 'gi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_campaign_yaml_provenance_and_reopen(tmp_path):
    path = tmp_path / "c.zarr"
    store = CampaignStore.create(path, campaign_yaml=YAML)
    first_hash = store.config_hash()
    assert CampaignStore.open(path).campaign_yaml() == YAML
    with pytest.raises(FileExistsError):
        CampaignStore.create(path, exist_ok=False)
    again = CampaignStore.create(path, campaign_yaml=YAML + "reference_capture: 1\n")
    assert again.campaign_yaml().endswith("reference_capture: 1\n")
    assert again.config_hash() != first_hash and store.config_hash() == again.config_hash()
    assert again.event_counts()["store"]["config_changed"] == 1
    assert again.config_hash() == config_hash(again.campaign_yaml())
    with pytest.raises(FileNotFoundError):
        CampaignStore.open(tmp_path / "absent.zarr")
    with pytest.raises(StoreNotFoundError):         # a user error, one line in the CLI
        CampaignStore.open(tmp_path / "absent.zarr")
    assert issubclass(StoreNotFoundError, UserError) and issubclass(StoreError, UserError)
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w")
    with pytest.raises(StoreError, match="not a hivbdm"):
        CampaignStore.open(tmp_path / "plain.zarr")
    with pytest.raises(StoreError, match="not a hivbdm"):
        CampaignStore.create(tmp_path / "plain.zarr")
    folder = tmp_path / "ARCHIVE"
    folder.mkdir()
    (folder / "frames.csv").write_text("time,capture,file\n")
    with pytest.raises(StoreError, match="refusing"):
        CampaignStore.create(folder)
    assert (folder / "frames.csv").read_text() == "time,capture,file\n"
    (tmp_path / "empty").mkdir()
    assert CampaignStore.create(tmp_path / "empty").sections() == []


def test_memory_url_store():
    url = f"memory://hivbdm-{uuid.uuid4().hex}/c.zarr"
    store = CampaignStore.create(url, campaign_yaml=YAML)
    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    store.append_series("tilt", T0_US + np.arange(2), {"tilt_x_deg": [0.1, 0.2], "tilt_y_deg": [0, 0]})
    reader = CampaignStore.open(url)
    np.testing.assert_array_equal(reader.read_frame("camera", 1), noisy_frames(2)[1])
    assert reader.disk_bytes() > 0 and reader.campaign_yaml() == YAML
    ds = xr.open_zarr(store._store, group="raw/tilt", consolidated=False)
    np.testing.assert_array_equal(ds.tilt_x_deg.values, [0.1, 0.2])


def test_disk_bytes_grows_with_frames(store):
    before = store.disk_bytes()
    store.append_frames("camera", noisy_frames(4), T0_US + np.arange(4), 0, 0)
    assert store.disk_bytes() - before > 4 * 48 * 64 * 0.5     # noisy frames barely compress


HOLDER = textwrap.dedent("""
    import sys, time
    from stores._locks import GroupLocks
    with GroupLocks("holder", sys.argv[1]).hold("raw/camera"):
        print("locked", flush=True)
        time.sleep(float(sys.argv[2]))
""")


def test_recovery_spares_a_group_whose_writer_is_alive(store):
    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    group = zarr.open_group(store.path, path="raw/camera", mode="r+")
    group["time"].resize((3,))                       # a tail being written right now
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, store.path, "30"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        CampaignStore.open(store.path, "a")
        assert zarr.open_group(store.path, mode="r")["raw/camera/time"].shape == (3,)
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    CampaignStore.open(store.path, "a")              # the writer died: now its tail goes
    assert zarr.open_group(store.path, mode="r")["raw/camera/time"].shape == (2,)


LOGGER = textwrap.dedent("""
    import sys
    from stores import CampaignStore
    store = CampaignStore.open(sys.argv[1], "a")
    for i in range(25):
        store.log_event(sys.argv[2], "tick", f"{sys.argv[2]} {i}")
        store.append_series(sys.argv[2], [i], {"value_mm": [float(i)]})
""")


def test_processes_logging_events_concurrently_lose_nothing(store):
    procs = [subprocess.Popen([sys.executable, "-c", LOGGER, store.path, name]) for name in ("a", "b")]
    assert [p.wait(timeout=60) for p in procs] == [0, 0]
    events = store.events()
    assert len(events) == 50
    assert store.event_counts() == {"a": {"tick": 25}, "b": {"tick": 25}}
    for name in ("a", "b"):
        assert [e["message"] for e in events if e["section"] == name] == [f"{name} {i}" for i in range(25)]
        np.testing.assert_array_equal(store.read_series(name).variables["value_mm"], np.arange(25.0))


def test_group_half_created_by_a_crash_is_ignored_then_recreated(store):
    half = zarr.open_group(store.path, path="raw/camera", mode="w",
                           attributes={"row_dim": "frame", "kind": "camera"})
    half.create_array("time", shape=(0,), dtype="int64", dimension_names=["frame"])
    assert store.sections() == [] and len(store.frame_index()) == 0
    assert list(store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)) == [0, 1]
    assert store.sections() == ["camera"]
    np.testing.assert_array_equal(store.read_frame("camera", 1), noisy_frames(2)[1])


def test_bad_new_variable_writes_nothing(store):
    with pytest.raises(ValueError, match="mystery"):
        store.append_series("thermo", [T0_US], {"mystery": [1.0]})
    assert store.sections() == []
    store.append_series("thermo", [T0_US], {"air_c": [20.0]})
    with pytest.raises(ValueError, match="mystery"):
        store.append_series("thermo", [T0_US + 1], {"air_c": [21.0], "mystery": [1.0]})
    np.testing.assert_array_equal(store.read_series("thermo").variables["air_c"], [20.0])


def test_colour_frames_record_their_bayer_pattern(tmp_path):
    """A colour camera's mosaics keep their pattern (attrs, as xarray sees it); mono stays
    None; a batch of another pattern is refused, never mixed into one group."""
    store = CampaignStore.create(tmp_path / "c.zarr")
    store.append_frames("camera", noisy_frames(2), [1, 2], 0, 0, color_filter="RGGB")
    store.append_frames("camera", noisy_frames(1), [3], 1, 0, color_filter="RGGB")
    assert store.color_filter("camera") == "RGGB"
    assert CampaignStore.open(tmp_path / "c.zarr").color_filter("camera") == "RGGB"
    with pytest.raises(ValueError, match="RGGB, got mono"):
        store.append_frames("camera", noisy_frames(1), [4], 2, 0)
    with pytest.raises(ValueError, match="RGGB, got BGGR"):
        store.append_frames("camera", noisy_frames(1), [4], 2, 0, color_filter="BGGR")
    assert len(store.frame_index("camera")) == 3
    assert open_group(store, "raw/camera").attrs["color_filter"] == "RGGB"
    store.append_frames("mono", noisy_frames(1), [1], 0, 0)
    assert store.color_filter("mono") is None and store.color_filter("absent") is None
    with pytest.raises(ValueError, match="unknown colour filter"):
        store.append_frames("bad", noisy_frames(1), [1], 0, 0, color_filter="RGB")
