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
    codec, checksum = arr.compressors              # zstd-1, then the chunk's CRC32C
    assert type(codec).__name__ == "ZstdCodec" and codec.level == 1
    assert type(checksum).__name__ == "Crc32cCodec"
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
    group = zarr.open_group(store.path, path="raw/camera", mode="r+", use_consolidated=False)
    for name in ("frames", "time", "capture", "status", "camera_time", "source"):
        arr = group[name]
        arr.resize((3,) + arr.shape[1:])
    group["frames"][2] = 7
    assert len(CampaignStore.open(store.path, "r").frame_index()) == 2
    assert open_group(store, "raw/camera").sizes["frame"] == 3    # xarray, consolidated=False: the tail
    with pytest.warns(RuntimeWarning, match="consolidated"):     # the root is not consolidated
        assert xr.open_zarr(store.path, group="raw/camera").sizes["frame"] == 2    # plain: the record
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


def test_results_written_before_versions_still_read_and_move_on(store):
    """A store from before result versions: a plain results/graph group (to_zarr + commit
    record). It reads as before; the next write is a version and takes another chunk slot."""
    from stores import _protocol as P

    old = results_dataset(3)
    old.to_zarr(store.path, group="results/graph", mode="w", zarr_format=3, consolidated=False)
    P.commit(P.open_group(P.make_store(store.path, False), "results/graph", "r+"), {"committed": 3})
    assert store.methods() == ["graph"] and store.current_version("graph") is None
    np.testing.assert_allclose(store.read_results("graph").dx_mm, old.dx_mm)
    assert store.result_versions("graph") == []
    new = results_dataset(5)
    new["dx_mm"] = new.dx_mm + 7.0
    new["dx_mm"].attrs.update(units="mm", long_name="displacement")
    assert store.write_results("graph", new) == "v0001"
    plain = xr.open_zarr(store.path, group="results/graph").load()
    np.testing.assert_allclose(plain.dx_mm, new.dx_mm)
    assert [v["current"] for v in store.result_versions("graph")] == [True]
    with pytest.raises(ValueError, match="must not contain"):
        store.write_results("my.method", new)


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
    group = zarr.open_group(store.path, path="raw/camera", mode="r+", use_consolidated=False)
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


# ---- plain readers (issue 12): consolidated metadata of each group is its commit record ----

PLAIN_WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from stores import CampaignStore
    T0 = 1_780_300_800_000_000
    store = CampaignStore.create(sys.argv[1])
    tilt = len(store.read_series("tilt")) if "tilt" in store.sections() else 0
    cam = len(store.frame_index("camera"))
    det = 0 if store.read_detections() is None else len(store.read_detections().frame)
    print(tilt, cam, det, flush=True)
    while True:
        n = 7
        store.append_series("tilt", T0 + np.arange(tilt, tilt + n),
                            {"tilt_x_deg": np.arange(tilt, tilt + n) * 1.0, "tilt_y_deg": np.zeros(n)})
        tilt += n
        print(tilt, cam, det, flush=True)
        frames = (np.arange(cam, cam + 2) % 251).astype(np.uint8)[:, None, None] * np.ones((1, 48, 64), np.uint8)
        store.append_frames("camera", frames, T0 + np.arange(cam, cam + 2), 0, 0)
        cam += 2
        print(tilt, cam, det, flush=True)
        store.append_detections(np.arange(det, det + 3), T0 + np.arange(det, det + 3), 0, ["a", "b"],
                                np.full((3, 2, 4, 2), 1.5), np.zeros((3, 2)), np.zeros((3, 2)))
        det += 3
        print(tilt, cam, det, flush=True)
        time.sleep(0.2)       # ~15 commits/s: the store (each poll reads every row) stays small
""")
T0_PLAIN = 1_780_300_800_000_000
PLAIN_GROUPS = {"raw/tilt": ("time", 7), "raw/camera": ("frame", 2), "detections": ("frame", 3)}


def plain_rows(path: str, group: str) -> int:
    """Open ``group`` with plain xarray and plain zarr (default options, no hivbdm); check every
    row variable has the committed length and the rows the writer wrote; return that length."""
    import warnings

    row_dim, _ = PLAIN_GROUPS[group]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # the root has no consolidated metadata
        ds = xr.open_zarr(path, group=group)
    if "committed" not in ds.attrs:          # killed while creating the group: it reads empty
        assert not ds.variables, (group, list(ds.variables))
        return 0
    n = int(ds.attrs["committed"])
    lengths = {k: v.sizes[row_dim] for k, v in ds.variables.items() if row_dim in v.dims}
    assert set(lengths.values()) == {n}, (group, n, lengths)
    zg = zarr.open_group(path, path=group, mode="r")            # a later open: a live writer
    nz = int(zg.attrs["committed"])                               # may have committed since
    assert nz >= n
    assert {k: a.shape[0] for k, a in zg.arrays() if a.metadata.dimension_names[0] == row_dim} \
        == {k: nz for k in lengths}
    want_t = (T0_PLAIN + np.arange(n)).astype("datetime64[us]")
    np.testing.assert_array_equal(ds["time"].values.astype("datetime64[us]"), want_t)
    if group == "raw/tilt":
        np.testing.assert_array_equal(ds["tilt_x_deg"].values, np.arange(n))
    elif group == "raw/camera":
        np.testing.assert_array_equal(ds["frames"].values[:, 0, 0], np.arange(n) % 251)
        assert (ds["frames"].values == ds["frames"].values[:, :1, :1]).all()
    else:
        np.testing.assert_array_equal(ds["frame"].values, np.arange(n))
        assert not np.isnan(ds["corners_px"].values).any()
    return n


@pytest.mark.slow
def test_plain_readers_see_exactly_the_committed_rows_after_each_sigkill(tmp_path):
    import random
    import signal
    import time

    path = str(tmp_path / "plain.zarr")
    rng = random.Random(12)
    for kill in range(18):
        proc = subprocess.Popen([sys.executable, "-c", PLAIN_WRITER, path], stdout=subprocess.PIPE,
                                text=True)
        try:
            proc.stdout.readline()                   # started: the store is open
            time.sleep(rng.uniform(0.0, 0.4))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            lines = proc.stdout.read().split("\n")
        finally:
            proc.kill()
            proc.wait()
            proc.stdout.close()
        reported = [tuple(map(int, ln.split())) for ln in lines if ln.strip()]
        if not reported:
            continue
        for group, done in zip(PLAIN_GROUPS, reported[-1]):
            if done == 0 and not (tmp_path / "plain.zarr" / group).exists():
                continue
            n = plain_rows(path, group)                  # no hivbdm open before this
            batch = PLAIN_GROUPS[group][1]
            assert n in (done, done + batch), (kill, group, n, done)   # + the batch in flight


@pytest.mark.slow
def test_plain_reader_polling_while_a_writer_appends_never_fails(tmp_path):
    import time

    path = str(tmp_path / "plain.zarr")
    proc = subprocess.Popen([sys.executable, "-c", PLAIN_WRITER, path], stdout=subprocess.PIPE,
                            text=True)
    failures, polls = [], 0
    try:
        while proc.stdout.readline().split()[1] == "0":   # until raw/camera has frames
            pass
        deadline = time.monotonic() + 90        # 150 polls: 10-40 s as the machine is loaded
        while polls < 150 and time.monotonic() < deadline:
            for group in ("raw/tilt", "raw/camera"):
                polls += 1
                try:
                    plain_rows(path, group)
                except Exception as exc:                     # noqa: BLE001 - counted
                    failures.append(f"{group}: {type(exc).__name__}: {str(exc)[:200]}")
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    assert polls >= 100 and not failures, (polls, len(failures), failures[:3])


def test_every_group_carries_a_commit_record_plain_readers_use(store):
    import json
    from pathlib import Path

    store.append_frames("camera", noisy_frames(2), T0_US + np.arange(2), 0, 0)
    store.append_series("tilt", T0_US + np.arange(3), {"tilt_x_deg": np.zeros(3)})
    store.append_detections([0, 1], T0_US + np.arange(2), 0, ["a"], np.zeros((2, 1, 4, 2)),
                            np.zeros((2, 1)), np.zeros((2, 1)))
    store.log_event("tilt", "timeout", "no line")
    store.write_results("graph", results_dataset(3))
    import warnings

    rows = {"raw/camera": ("frame", 2), "raw/tilt": ("time", 3), "detections": ("frame", 2),
            "events": ("event", len(store.events())), "results/graph": ("capture", 3)}
    for group, (dim, n) in rows.items():
        record = json.loads((Path(store.path) / group / "zarr.json").read_text())
        assert record["attributes"]["committed"] == n, group
        members = record["consolidated_metadata"]["metadata"]
        assert {k: m["shape"][0] for k, m in members.items() if m["dimension_names"][0] == dim} \
            == {k: n for k, m in members.items() if m["dimension_names"][0] == dim} != {}, group
        zg = zarr.open_group(store.path, path=group, mode="r", use_consolidated=True)  # required
        assert zg.attrs["committed"] == n and zg.metadata.consolidated_metadata is not None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # the root is not consolidated
            assert xr.open_zarr(store.path, group=group).attrs["committed"] == n
    assert zarr.open_group(store.path, path="events", mode="r").attrs["counts"] == {"tilt": {"timeout": 1}}


def test_store_without_commit_records_still_reads_and_gets_them_on_append_open(store):
    import json
    from pathlib import Path

    store.append_series("tilt", T0_US + np.arange(3), {"tilt_x_deg": np.arange(3.0)})
    old = zarr.open_group(store.path, path="raw/tilt", mode="r+", use_consolidated=False)
    old.update_attributes({"note": "written before commit records"})    # drops the record
    zarr_json = Path(store.path) / "raw/tilt/zarr.json"
    assert "consolidated_metadata" not in json.loads(zarr_json.read_text())
    np.testing.assert_array_equal(CampaignStore.open(store.path).read_series("tilt")
                                  .variables["tilt_x_deg"], np.arange(3.0))
    CampaignStore.open(store.path, "a")
    record = json.loads(zarr_json.read_text())
    assert record["consolidated_metadata"]["metadata"]["tilt_x_deg"]["shape"] == [3]
    assert record["attributes"]["committed"] == 3 and record["attributes"]["note"]
