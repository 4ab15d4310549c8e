"""`CampaignStore`: the Zarr v3 campaign store and its commit protocol (docs/architecture.md).

Every appendable group (``raw/<section>``, ``detections``, ``events``) carries an attribute
``committed``: the number of whole rows. Writers write the data, then advance ``committed``
in the group's commit record (its zarr.json with consolidated metadata cut to ``committed``
rows: one write, atomic per key on LocalStore, so plain xarray/zarr readers of the group see
exactly the committed rows; stores/_protocol.py); readers read only ``[:committed]``;
opening with mode ``"a"`` truncates arrays to ``committed``, dropping the tail a crash
left. Readers reopen groups on every call because an open zarr array handle does not see
appends. Each write holds its group's writer lock (stores/_locks.py), so threads and local
processes may share a store: the acquisition engine appending frames while a processing
flow writes detections and both log events; recovery never cuts a live writer's tail.
"""

from __future__ import annotations

import json
import logging
import os
import uuid

import numpy as np
import zarr
import zarr.errors
from zarr.storage import LocalStore

from pipeline.core import (
    COLOR_FILTERS,
    Detections,
    FrameIndex,
    FrameStatus,
    Series,
    UserError,
    config_hash,
    flag_attrs,
    host_time_us,
    redact,
)
from stores import _layout as L
from stores import _protocol as P
from stores import _s3 as S3
from stores import _versions as V
from stores._locks import GroupLocks

log = logging.getLogger("hivbdm.store")


class StoreError(UserError, ValueError):
    """A path that is not a usable campaign store (a user error: one line, exit 2)."""


class StoreNotFoundError(StoreError, FileNotFoundError):
    """No campaign store at the path given."""


class CorruptFrameError(ValueError):
    """Committed frames whose chunk fails its checksum (or cannot be decoded): never pixels."""

    def __init__(self, section: str, frames: list[int], reason: str):
        super().__init__(f"raw/{section}: frame(s) {frames} unreadable: {reason}")
        self.section, self.frames, self.reason = section, frames, reason


class CampaignStore:
    """One campaign's raw data, detections, results and events in a Zarr v3 group."""

    def __init__(self, path: str, store, mode: str):
        self.path = str(path)
        self.mode = mode
        self._store = store
        local = str(store.root) if isinstance(store, LocalStore) else None
        self._locks = GroupLocks(os.path.realpath(local) if local else self.path, local)
        self._lease = None                    # an S3 store open for writing: its writer lease

    @staticmethod
    def _remote_fs(path: str):
        """For an ``s3://`` store, a filesystem whose bucket answered with these credentials
        (else one line naming the URL and what failed); None for other stores."""
        if not S3.is_s3(path):
            return None
        try:
            failure = S3.probe(path)
        except ImportError as exc:
            raise StoreError(f"{redact(path)}: {exc}") from None
        if failure:
            raise StoreError(f"{redact(path)}: {failure}")
        return S3.filesystem()

    @staticmethod
    def _take_lease(fs, path: str) -> S3.WriterLease | None:
        """This process's writer lease on an S3 store (another writer holds it: a refusal)."""
        if fs is None:
            return None
        try:
            return S3.acquire(fs, path)
        except S3.LeaseRefused as exc:
            raise StoreError(f"{redact(path)}: refused to write: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - e.g. no permission to write the lease object
            raise StoreError(f"{redact(path)}: cannot take the writer lease: "
                             f"{S3.describe_failure(exc)}") from None

    # ---- opening -------------------------------------------------------------------------

    @classmethod
    def create(cls, path, *, campaign_yaml: str | None = None, exist_ok: bool = True,
               codec: str = L.DEFAULT_CODEC) -> CampaignStore:
        """Create an empty store (or open an existing one for append when ``exist_ok``)."""
        path = os.fspath(path)
        campaign_yaml = redact(campaign_yaml)         # secrets never reach the attrs
        if codec not in L.CODECS:
            raise ValueError(f"unknown codec {codec!r}; known: {', '.join(L.CODECS)}")
        fs = cls._remote_fs(path)
        store = P.make_store(path, read_only=False)
        if P.open_group(store) is not None:
            if not exist_ok:
                raise FileExistsError(f"campaign store already exists: {path}")
            self = cls.open(path, mode="a")
            if campaign_yaml is not None and campaign_yaml != self.campaign_yaml():
                self.set_campaign_yaml(campaign_yaml)
            return self
        if isinstance(store, LocalStore) and os.path.isdir(path) and os.listdir(path):
            raise StoreError(f"{path}: exists and is not a campaign store (refusing to write into it)")
        if fs is not None and S3.prefix_has_objects(fs, path):
            raise StoreError(f"{redact(path)}: holds objects and is not a campaign store "
                             f"(refusing to write into it)")
        lease = cls._take_lease(fs, path)
        meta = {"format": L.FORMAT, "format_version": L.FORMAT_VERSION, "codec": codec,
                "campaign_yaml": campaign_yaml, **L.provenance(campaign_yaml)}
        root = zarr.open_group(store=store, mode="w-", zarr_format=3, attributes={"hivbdm": meta})
        root.create_group("raw", attributes=L.provenance(campaign_yaml))
        self = cls(path, store, "a")
        self._lease = lease
        return self

    @classmethod
    def open(cls, path, mode: str = "r") -> CampaignStore:
        """Open an existing store; ``"a"`` (append) first truncates uncommitted tails."""
        path = os.fspath(path)
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
        fs = cls._remote_fs(path)
        store = P.make_store(path, read_only=(mode == "r"))
        root = P.open_group(store)
        if root is None:
            raise StoreNotFoundError(f"{redact(path)}: no campaign store there")
        if root.attrs.get("hivbdm", {}).get("format") != L.FORMAT:
            raise StoreError(f"{redact(path)}: a Zarr group but not a hivbdm campaign store")
        self = cls(path, store, mode)
        if mode == "a":
            self._lease = cls._take_lease(fs, path)
            self.recover()
        return self

    def close(self) -> None:
        """Stop writing: on S3, release this process's writer lease (done at exit anyway), so
        another process may write at once; a local store holds nothing between writes."""
        if self._lease is not None:
            S3.release(self.path)
            self._lease = None
        self.mode = "r"

    def recover(self) -> dict[str, int]:
        """Truncate idle appendable groups to their committed rows; return rows dropped per group."""
        self._writable()
        dropped = {}
        for gpath in self._appendable_paths():
            with self._locks.hold(gpath, blocking=False) as idle:
                if idle:                     # a busy lock is a live writer: its tail is in flight
                    dropped[gpath] = P.truncate(P.open_group(self._store, gpath, "r+"))
        dropped = {g: n for g, n in dropped.items() if n}
        for gpath, n in dropped.items():
            self.log_event(gpath.removeprefix("raw/"), "truncated",
                           f"{n} uncommitted row(s) of {gpath} dropped on reopen")
        return dropped

    def _appendable_paths(self) -> list[str]:
        paths = [f"raw/{s}" for s in self.sections()]
        return paths + [p for p in ("detections", "events") if P.open_group(self._store, p) is not None]

    def _writable(self) -> None:
        if self.mode != "a":
            raise PermissionError(f"campaign store {self.path} is open read-only")
        lost = self._lease.check() if self._lease is not None else None
        if lost:
            raise StoreError(f"{redact(self.path)}: stopped writing: {lost}")

    def _group(self, gpath: str, write: bool = False):
        """An appendable group whose layout is complete (it has ``committed``), else None.

        A group left without ``committed`` by a crash during its creation holds no rows;
        writers recreate it. Other groups (``raw``, ``results``) are returned as they are.
        """
        group = P.open_group(self._store, gpath, "r+" if write else "r")
        if group is not None and "row_dim" in group.attrs and "committed" not in group.attrs:
            return None
        return group

    def _root_meta(self) -> dict:
        return dict(P.open_group(self._store).attrs["hivbdm"])

    def _new_group(self, gpath: str, kind: str, attrs: dict | None = None):
        """A fresh appendable group, empty to plain readers (``P.create_group``); its creator
        sets ``committed`` once its arrays exist."""
        meta = {"row_dim": P.APPENDABLE_ROW_DIMS[kind], "kind": kind,
                **L.provenance(self.campaign_yaml()), **(attrs or {})}
        return P.create_group(self._store, gpath, meta)

    # ---- campaign ------------------------------------------------------------------------

    def campaign_yaml(self) -> str | None:
        """The campaign configuration text stored with the data (None if never given)."""
        return self._root_meta().get("campaign_yaml")

    def config_hash(self) -> str:
        return self._root_meta().get("config_hash", "")

    def set_campaign_yaml(self, text: str) -> None:
        """Replace the stored campaign YAML (and its hash); logged as an event when it changes."""
        self._writable()
        text = redact(text)
        with self._locks.hold(""):
            root = P.open_group(self._store, "", "r+")
            meta = dict(root.attrs["hivbdm"])
            changed = meta.get("campaign_yaml") not in (None, text)
            meta.update(campaign_yaml=text, config_hash=config_hash(text))
            root.update_attributes({"hivbdm": meta})
        if changed:
            self.log_event("store", "config_changed", f"campaign YAML replaced ({meta['config_hash']})")

    def sections(self) -> list[str]:
        """Names of the ``raw/<section>`` groups present."""
        raw = self._group("raw")
        return sorted(k for k, g in raw.groups() if "committed" in g.attrs) if raw is not None else []

    def codec(self) -> str:
        return self._root_meta().get("codec", L.DEFAULT_CODEC)

    # ---- camera frames -------------------------------------------------------------------

    def append_frames(self, section: str, frames: np.ndarray, time_us, capture, status,
                      camera_time_us=None, source=None, color_filter: str | None = None) -> range:
        """Append a batch of (n, H, W) uint8|uint16 frames, one chunk each; commit; return indices.

        ``time_us``, ``capture``, ``status`` (FrameStatus), ``camera_time_us`` (-1 unknown) and
        ``source`` (file it came from, '' when live) are scalars or (n,) sequences.
        ``color_filter`` ("RGGB", "GRBG", "GBRG", "BGGR"; None for mono) is the Bayer pattern of
        a colour camera's raw mosaic, recorded when the group is created; a later batch with
        another pattern is refused.
        """
        self._writable()
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
        if frames.ndim != 3 or frames.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"frames must be (n, H, W) uint8 or uint16, got {frames.shape} {frames.dtype}")
        n = frames.shape[0]
        rows = {
            "frames": frames,
            "time": L.as_time_us(time_us, n),
            "capture": L.per_row(capture, n).astype(np.int64),
            "status": L.per_row(status, n).astype(np.int8),
            "camera_time": L.as_time_us(-1 if camera_time_us is None else camera_time_us, n),
            "source": L.per_row("" if source is None else source, n).astype(str),
        }
        gpath = f"raw/{section}"
        with self._locks.hold(gpath):
            group = (self._group(gpath, write=True)
                     or self._create_camera(gpath, frames, color_filter))
            P.require_kind(group, gpath, "camera")
            stored_filter = group.attrs.get("color_filter") or None
            if (color_filter or None) != stored_filter:
                raise ValueError(f"{gpath}: frames are {stored_filter or 'mono'}, got "
                                 f"{color_filter or 'mono'}")
            stored = group["frames"]
            shape, dtype = stored.shape[1:], stored.dtype
            if frames.shape[1:] != shape or frames.dtype != dtype:
                raise ValueError(f"{gpath}: frames are {shape} {dtype}, got {frames.shape[1:]} {frames.dtype}")
            start = P.append_rows(group, rows)
        return range(start, start + n)

    def _create_camera(self, gpath: str, frames: np.ndarray, color_filter: str | None = None):
        """The ``raw/<camera>`` group: frames one chunk per frame, per-frame index arrays."""
        height, width = frames.shape[1:]
        codec = self.codec()
        if color_filter not in COLOR_FILTERS.values():
            raise ValueError(f"{gpath}: unknown colour filter {color_filter!r}")
        group = self._new_group(gpath, "camera", {"codec": codec, "color_filter": color_filter or "",
                                                  "checksum": L.FRAME_CHECKSUM})
        P.create(group, "frames", (0, height, width), frames.dtype,
                {"units": "1", "long_name": "pixel intensity (digital number)"},
                ["frame", "y", "x"], chunks=(1, height, width), compressors=L.frame_codecs(codec))
        P.create(group, "time", (0,), np.int64, L.time_attrs("host time of the frame"), ["frame"])
        P.create(group, "capture", (0,), np.int64, {"units": "1", "long_name": "capture (burst) index"},
                ["frame"])
        P.create(group, "status", (0,), np.int8, flag_attrs(FrameStatus, "frame status"), ["frame"])
        P.create(group, "camera_time", (0,), np.int64,
                {**L.time_attrs("camera timestamp of the frame"), "_FillValue": -1}, ["frame"],
                fill_value=-1)
        P.create(group, "source", (0,), str,
                {"units": "1", "long_name": "file the frame was imported from ('' when acquired)"},
                ["frame"])
        P.commit(group, {"committed": 0})
        return group

    def frame_index(self, section: str = "camera") -> FrameIndex:
        """The committed frames' index: ``time_us, capture, status, camera_time_us, source``."""
        group = self._group(f"raw/{section}")
        if group is None:
            return FrameIndex.empty(section)
        cols = P.read_rows(group, ("time", "capture", "status", "camera_time", "source"),
                          slice(0, P.committed_rows(group)))
        return FrameIndex(section, time_us=cols["time"], capture=cols["capture"],
                          status=cols["status"], camera_time_us=cols["camera_time"],
                          source=P.strings(cols["source"]))

    def color_filter(self, section: str = "camera") -> str | None:
        """The Bayer pattern of ``raw/<section>``'s frames ("RGGB", ...), None for mono (or no
        frames yet)."""
        group = self._group(f"raw/{section}")
        return None if group is None else (group.attrs.get("color_filter") or None)

    def read_frame(self, section: str, index: int) -> np.ndarray:
        """One committed frame (H, W); IndexError past the committed rows."""
        return self.read_frames(section, [index])[0]

    def read_frames(self, section: str, indices) -> np.ndarray:
        """Committed frames (n, H, W) at ``indices``; CorruptFrameError names the frames whose
        chunk fails its checksum or its decompression (no pixels of a damaged chunk are returned)."""
        group = self._group(f"raw/{section}")
        if group is None:
            raise KeyError(f"no camera section raw/{section}")
        n = P.committed_rows(group)
        idx = np.atleast_1d(np.asarray(indices, dtype=np.int64))
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"frame index out of range 0..{n - 1}: {idx.tolist()}")
        frames = group["frames"]
        try:
            return frames.get_orthogonal_selection((idx, slice(None), slice(None)))
        except (ValueError, RuntimeError) as exc:      # checksum mismatch, zstd/blosc errors
            bad = []
            for i in idx.tolist():
                try:
                    frames[i]
                except (ValueError, RuntimeError):
                    bad.append(i)
            if not bad:
                raise
            raise CorruptFrameError(section, bad, f"{type(exc).__name__}: {exc}") from exc

    # ---- time series ---------------------------------------------------------------------

    def append_series(self, section: str, time_us, values: dict[str, np.ndarray],
                      variables: dict[str, tuple[str, str]] | None = None) -> int:
        """Append samples to ``raw/<section>``; commit; return the number of samples added.

        ``variables`` gives (units, long_name) for names not built in or implied by a suffix
        (``_mm``, ``_deg``, ...). A float variable missing from a batch is stored as NaN; a new
        variable is added with NaN for earlier samples.
        """
        self._writable()
        t = L.as_time_us(time_us)
        n = len(t)
        if n == 0:
            return 0
        gpath = f"raw/{section}"
        with self._locks.hold(gpath):
            group = self._group(gpath, write=True)
            if group is not None:
                P.require_kind(group, gpath, "series")
            arrays = {k: a for k, a in group.arrays() if k != "time"} if group is not None else {}
            new_attrs = {k: L.variable_attrs(k, variables) for k in values if k not in arrays}
            if group is None:
                group = self._new_group(gpath, "series", {"monotonic": True})
                P.create(group, "time", (0,), np.int64, L.time_attrs("sample time"), ["time"],
                        chunks=(L.SERIES_CHUNK,))
            rows = {"time": t}
            committed = P.committed_rows(group)
            for name in sorted(arrays.keys() | values.keys()):
                if name not in arrays:
                    arrays[name] = self._add_series_variable(group, name, np.asarray(values[name]),
                                                             new_attrs[name], committed)
                dtype = arrays[name].dtype
                if name in values:
                    rows[name] = L.per_row(values[name], n).astype(dtype, casting="same_kind")
                elif dtype.kind == "f":
                    rows[name] = np.full(n, np.nan, dtype)
                else:
                    raise ValueError(f"{gpath}: batch lacks integer variable {name!r}")
            last = group.attrs.get("last_time_us")
            monotonic = (bool(group.attrs.get("monotonic", True)) and bool(np.all(np.diff(t) >= 0))
                         and (last is None or committed == 0 or int(last) <= int(t[0])))
            P.append_rows(group, rows, {"monotonic": monotonic, "last_time_us": int(t[-1])})
        return n

    @staticmethod
    def _add_series_variable(group, name, sample, attrs, committed):
        """A new (time,) variable; rows before it existed are NaN."""
        dtype = sample.dtype if sample.dtype.kind in "fiub" else np.dtype(np.float64)
        if sample.dtype.kind in "iub" and committed:
            dtype = np.dtype(np.float64)       # earlier rows need NaN
        fill = np.nan if dtype.kind == "f" else 0
        return P.create(group, name, (committed,), dtype, attrs, ["time"],
                       chunks=(L.SERIES_CHUNK,), fill_value=fill)

    def read_series(self, section: str, t0_us: int | None = None,
                    t1_us: int | None = None) -> Series:
        """Committed samples with ``t0_us <= time_us < t1_us``: ``time_us``, each variable and
        its units."""
        group = self._group(f"raw/{section}")
        if group is None:
            raise KeyError(f"no series section raw/{section}")
        n = P.committed_rows(group)
        t = P.read_rows(group, ("time",), slice(0, n))["time"]
        if group.attrs.get("monotonic", False):
            lo = 0 if t0_us is None else int(np.searchsorted(t, t0_us, "left"))
            hi = n if t1_us is None else int(np.searchsorted(t, t1_us, "left"))
            keep = np.arange(lo, hi)
        else:
            mask = np.ones(n, bool)
            if t0_us is not None:
                mask &= t >= t0_us
            if t1_us is not None:
                mask &= t < t1_us
            keep = np.flatnonzero(mask)
        lo, hi = (int(keep[0]), int(keep[-1]) + 1) if len(keep) else (0, 0)
        names = [k for k in group.array_keys() if k != "time"]
        cols, attrs = P.read_rows_and_attrs(group, names, slice(lo, hi))
        return Series(section, time_us=t[keep], variables={k: v[keep - lo] for k, v in cols.items()},
                      units={k: str(a.get("units", "")) for k, a in attrs.items()})

    def committed_rows(self, section: str) -> int:
        """How many rows ``raw/<section>`` has committed (0 when it does not exist): a cheap
        read of its commit record, for watching a sensor without reading its data."""
        group = self._group(f"raw/{section}")
        return 0 if group is None else P.committed_rows(group)

    def series_variables(self, section: str) -> dict[str, tuple[str, str]]:
        """(units, long_name) of each variable of ``raw/<section>``."""
        group = self._group(f"raw/{section}")
        if group is None:
            return {}
        return {k: (a.attrs.get("units", ""), a.attrs.get("long_name", ""))
                for k, a in group.arrays() if k != "time"}

    # ---- detections ----------------------------------------------------------------------

    def append_detections(self, frame: np.ndarray, time_us, capture, targets: list[str],
                          corners_px: np.ndarray, status: np.ndarray, residual_px: np.ndarray,
                          camera_section: str = "camera", detector_version: str | None = None) -> None:
        """Append one row per frame: corners (n, T, K, 2) px NaN where missing, status (n, T).
        ``detector_version`` is recorded when the group is created (see ``detector_version``)."""
        self._writable()
        frame = np.atleast_1d(np.asarray(frame, dtype=np.int64))
        n = len(frame)
        corners = np.asarray(corners_px, dtype=np.float32).reshape(n, len(targets), -1, 2)
        rows = {
            "frame": frame,
            "time": L.as_time_us(time_us, n),
            "capture": L.per_row(capture, n).astype(np.int64),
            "corners_px": corners,
            "status": np.asarray(status, dtype=np.int8).reshape(n, len(targets)),
            "residual_px": np.asarray(residual_px, dtype=np.float32).reshape(n, len(targets)),
        }
        with self._locks.hold("detections"):
            group = self._group("detections", write=True)
            if group is None:
                group = self._create_detections(list(targets), corners.shape[2], camera_section,
                                                detector_version)
            stored = list(group.attrs["targets"])
            if stored != list(targets) or group["corners_px"].shape[2] != corners.shape[2]:
                raise ValueError(f"detections hold targets {stored} with {group['corners_px'].shape[2]}"
                                 f" corners; got {list(targets)} with {corners.shape[2]}")
            P.append_rows(group, rows)

    def _create_detections(self, targets: list[str], n_corners: int, camera_section: str,
                           detector_version: str | None = None):
        group = self._new_group("detections", "detections",
                                {"targets": targets, "camera_section": camera_section,
                                 "detector_version": detector_version or ""})
        n_t = len(targets)
        P.create(group, "frame", (0,), np.int64,
                {"units": "1", "long_name": f"frame index into raw/{camera_section}"}, ["frame"])
        P.create(group, "time", (0,), np.int64, L.time_attrs("host time of the frame"), ["frame"])
        P.create(group, "capture", (0,), np.int64, {"units": "1", "long_name": "capture (burst) index"},
                ["frame"])
        P.create(group, "corners_px", (0, n_t, n_corners, 2), np.float32,
                {"units": "pixel", "long_name": "checkerboard corners in canonical order (x, y)"},
                ["frame", "target", "corner", "xy"], chunks=(L.DETECTION_CHUNK, n_t, n_corners, 2),
                fill_value=np.nan)
        P.create(group, "status", (0, n_t), np.int8, flag_attrs(FrameStatus, "detection status"),
                ["frame", "target"], chunks=(L.ROW_CHUNK, n_t))
        P.create(group, "residual_px", (0, n_t), np.float32,
                {"units": "pixel", "long_name": "RMS reprojection residual of the board fit"},
                ["frame", "target"], chunks=(L.ROW_CHUNK, n_t), fill_value=np.nan)
        names = group.create_array("target", shape=(n_t,), dtype=str, dimension_names=["target"],
                                   attributes={"units": "1", "long_name": "target name"})
        names[:] = np.asarray(targets, dtype=str)
        P.commit(group, {"committed": 0})
        return group

    def read_detections(self, captures=None) -> Detections | None:
        """Committed detections, or None when there are none; with ``captures`` (capture
        numbers) only their rows, read span by span: a processing window reads what it solves,
        not the campaign."""
        group = self._group("detections")
        if group is None:
            return None
        names = ("frame", "capture", "corners_px", "status", "residual_px", "time")
        n = P.committed_rows(group)
        if captures is None:
            spans = [(0, n)]
        else:
            capture = P.read_rows(group, ("capture",), slice(0, n))["capture"]
            keep = np.flatnonzero(np.isin(capture, np.asarray(captures, dtype=np.int64)))
            breaks = np.flatnonzero(np.diff(keep) > 1) + 1
            spans = [(int(r[0]), int(r[-1]) + 1) for r in np.split(keep, breaks) if len(r)]
        parts = [P.read_rows(group, names, slice(a, b)) for a, b in spans] or \
            [P.read_rows(group, names, slice(0, 0))]
        cols = {k: np.concatenate([p[k] for p in parts]) for k in names}
        return Detections(tuple(group.attrs["targets"]), frame=cols["frame"], time_us=cols["time"],
                          capture=cols["capture"], corners_px=cols["corners_px"],
                          status=cols["status"], residual_px=cols["residual_px"],
                          camera_section=str(group.attrs.get("camera_section", "camera")))

    def detector_version(self) -> str | None:
        """The detector version the detections were made with ('' before it was recorded; None
        when there are no detections)."""
        group = self._group("detections")
        return None if group is None else str(group.attrs.get("detector_version", ""))

    def detected(self) -> tuple[np.ndarray, np.ndarray]:
        """``frame`` and ``capture`` (N,) of the committed detections (empty when none): what
        is detected, without reading the corners."""
        group = self._group("detections")
        if group is None:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        cols = P.read_rows(group, ("frame", "capture"), slice(0, P.committed_rows(group)))
        return cols["frame"], cols["capture"]

    def clear_detections(self) -> None:
        """Delete all detections (before reprocessing with ``--force``)."""
        self._writable()
        with self._locks.hold("detections"):
            root = P.open_group(self._store, "", "r+")
            if "detections" in root:
                del root["detections"]

    # ---- results ------------------------------------------------------------------------

    def write_results(self, method: str, ds, *, provenance: dict | None = None,
                      current: bool = True, name: str | None = None) -> str:
        """Write ``ds`` (dimension ``capture``) as a new version of ``method``; return its id.

        The version is ``results/<method>.<id>`` (``v0001``...), immutable once its commit
        record is written; with ``current`` it then becomes ``results/<method>`` atomically for
        plain readers (stores/_versions.py). ``provenance`` (JSON-able; a dict value is stored
        as JSON text so NetCDF export keeps it) joins the dataset's attributes, with ``version``,
        ``name`` ('' unnamed), ``kind`` (given, else "named" or "batch"), ``run_id`` (given,
        else a uuid), ``created_us`` and the capture range. Every numeric variable must carry
        ``units`` and ``long_name``; datetime64 variables are written as int64 µs.
        """
        self._writable()
        if V.VERSION_SEP in method or "/" in method or not method:
            raise ValueError(f"result method name {method!r} must not contain "
                             f"{V.VERSION_SEP!r} or '/'")
        ds = self._prepare_results(method, ds)
        n = int(ds.sizes.get("capture", 0))
        captures = ds["capture"].values if "capture" in ds.variables and n else None
        extra = {k: (json.dumps(v, sort_keys=True, default=str) if isinstance(v, dict) else v)
                 for k, v in (provenance or {}).items()}
        ds.attrs.update(extra)
        ds.attrs.update(
            method=method, name=name or "", kind=str(extra.get("kind") or ("named" if name else "batch")),
            run_id=str(extra.get("run_id") or uuid.uuid4().hex), created_us=host_time_us(),
            first_capture=int(captures.min()) if captures is not None else -1,
            last_capture=int(captures.max()) if captures is not None else -1)
        with self._locks.hold(f"results/{method}"):
            self._drop_unfinished_versions(method)
            version = V.version_id(self._last_seq(method) + 1)
            ds.attrs["version"] = version
            vpath = V.version_path(method, version)
            held = V.HeldRecord(self._store, f"{vpath}/zarr.json")   # no group until committed
            ds.to_zarr(held, group=vpath, mode="w-", zarr_format=3, consolidated=False)
            P.commit(P.open_group(held, vpath, "r+"), {"committed": n})
            held.release()
            if current:
                V.make_current(self._store, method, version, self.reader_grace_s)
        return version

    reader_grace_s = V.READER_GRACE_S   # see stores/_versions.py; tests shorten it

    def _prepare_results(self, method: str, ds):
        ds = ds.copy()
        for name, var in ds.variables.items():
            var.encoding = {}                    # e.g. chunks of a dataset read from another store
            if var.dtype.kind == "M":
                var.encoding = {"units": L.TIME_UNITS, "calendar": L.CALENDAR, "dtype": "int64"}
            elif var.dtype.kind in "iu" and name in ds.dims and "units" not in var.attrs:
                var.attrs["units"] = "1"         # an index (capture number) is dimensionless
            if var.dtype.kind in "fiub" and not {"units", "long_name"} <= set(var.attrs):
                raise ValueError(f"results/{method}: variable {name!r} needs 'units' and 'long_name'")
            if not var.dims:
                raise ValueError(f"results/{method}: variable {name!r} has no dimension")
        for key in ("version", "name", "kind", "run_id", "created_us", "first_capture",
                    "last_capture", "slots", "last_seq", "committed"):
            ds.attrs.pop(key, None)              # a re-read version written back is a new one
        for key, value in L.provenance(self.campaign_yaml()).items():
            ds.attrs.setdefault(key, value)
        return ds

    def _last_seq(self, method: str) -> int:
        seqs = [int(v[1:]) for _, v in V.list_versions(self._store, method)]
        cur = V.read_attrs(self._store, f"results/{method}") or {}
        return max(seqs + [int(cur.get("last_seq", 0))])

    def _drop_unfinished_versions(self, method: str) -> None:
        """Version groups a crashed writer left without a commit record (never visible)."""
        for m, version in V.list_versions(self._store, method):
            if "committed" not in (V.read_attrs(self._store, V.version_path(m, version)) or {}):
                V.delete_group(self._store, V.version_path(m, version))

    def current_version(self, method: str) -> str | None:
        """The id of ``results/<method>``'s version (None: no result, or one written before
        versions existed)."""
        cur = self._group(f"results/{method}")
        return None if cur is None or "committed" not in cur.attrs else cur.attrs.get("version")

    def result_versions(self, method: str | None = None) -> list[dict]:
        """Committed versions, by method then age: ``method, version, name, created_us, current,
        first_capture, last_capture, run_id, kind``."""
        currents: dict[str, str | None] = {}
        out = []
        for m, version in V.list_versions(self._store, method):
            a = V.read_attrs(self._store, V.version_path(m, version)) or {}
            if "committed" not in a:
                continue
            if m not in currents:
                currents[m] = self.current_version(m)
            out.append({"method": m, "version": version, "name": a.get("name", ""),
                        "created_us": int(a.get("created_us", 0)), "current": currents[m] == version,
                        "first_capture": int(a.get("first_capture", -1)),
                        "last_capture": int(a.get("last_capture", -1)),
                        "run_id": a.get("run_id", ""), "kind": a.get("kind", "")})
        return out

    def resolve_version(self, method: str, version: str) -> str:
        """A version id from an id (``v0003``, ``3``) or a name (the newest of that name); an
        unknown one is a StoreError naming the versions there are."""
        known = self.result_versions(method)
        text = str(version).strip()
        digits = text[1:] if text[:1] in "vV" else text
        if digits.isdigit():
            vid = V.version_id(int(digits))
            if any(v["version"] == vid for v in known):
                return vid
        named = [v["version"] for v in known if v["name"] and v["name"] == text]
        if named:
            return named[-1]
        have = ", ".join(v["version"] + (f" ({v['name']})" if v["name"] else "") for v in known)
        raise StoreError(f"{self.path}: results/{method} has no version {text!r} "
                         f"(versions: {have or 'none'})")

    def read_results(self, method: str, version: str | None = None):
        """A version of ``method`` (id or name; None: the current one) loaded into memory, or
        None when ``method`` has no current result. An unknown version is a StoreError."""
        import xarray as xr

        if version is not None:
            vpath = V.version_path(method, self.resolve_version(method, version))
            return xr.open_zarr(self._store, group=vpath, consolidated=False).load()
        for _ in range(3):                       # the current version may move (and be pruned)
            cur = self._group(f"results/{method}")
            if cur is None or "committed" not in cur.attrs:
                return None
            gpath = (V.version_path(method, cur.attrs["version"]) if "version" in cur.attrs
                     else f"results/{method}")  # written before versions existed
            try:
                return xr.open_zarr(self._store, group=gpath, consolidated=False).load()
            except (FileNotFoundError, KeyError, zarr.errors.NodeNotFoundError):
                continue
        raise StoreError(f"{self.path}: results/{method} keeps moving; try again")

    def methods(self) -> list[str]:
        """Methods with a current result."""
        results = self._group("results")
        if results is None:
            return []
        return sorted(k for k, g in results.groups()
                      if V.split_name(k)[1] is None and "committed" in g.attrs)

    def prune_results(self, method: str, keep: int) -> list[str]:
        """Delete all but the newest ``keep`` unnamed versions of ``method`` (named versions and
        the current one are never pruned); each deletion is an event (``results``, ``pruned``)
        and a log line. Returns the ids deleted."""
        self._writable()
        if keep < 0:
            raise ValueError(f"keep must be >= 0, got {keep}")
        with self._locks.hold(f"results/{method}"):
            current = self.current_version(method)
            unnamed = [v["version"] for v in self.result_versions(method)
                       if not v["name"] and v["version"] != current]
            doomed = unnamed[:max(0, len(unnamed) - keep)]
            for version in doomed:
                V.delete_group(self._store, V.version_path(method, version))
        if doomed:
            message = (f"{method}: pruned {len(doomed)} version(s) {', '.join(doomed)} "
                       f"(keep_versions {keep}; named and current kept)")
            self.log_event("results", "pruned", message)
            log.info("%s", message)
        return doomed

    # ---- events --------------------------------------------------------------------------

    def log_event(self, section: str, kind: str, message: str, time_us: int | None = None) -> None:
        """Record a fault, a drop or a repair; counted per section and kind."""
        self._writable()

        with self._locks.hold("events"):
            group = self._group("events", write=True) or self._create_events()
            counts = {s: dict(k) for s, k in group.attrs.get("counts", {}).items()}
            counts.setdefault(section, {})
            counts[section][kind] = counts[section].get(kind, 0) + 1
            rows = {"time": L.as_time_us(host_time_us() if time_us is None else time_us, 1),
                    "section": np.array([section]), "kind": np.array([kind]),
                    "message": np.array([redact(message)])}
            P.append_rows(group, rows, {"counts": counts})

    def _create_events(self):
        group = self._new_group("events", "events", {"counts": {}})
        P.create(group, "time", (0,), np.int64, L.time_attrs("time of the event"), ["event"])
        for name, long_name in (("section", "section the event concerns"),
                                ("kind", "kind of event"), ("message", "what happened")):
            P.create(group, name, (0,), str, {"units": "1", "long_name": long_name}, ["event"])
        P.commit(group, {"committed": 0})
        return group

    def events(self, section: str | None = None, kind: str | None = None,
               last: int | None = None) -> list[dict]:
        """Committed events, oldest first: ``time_us, section, kind, message``.

        ``section`` and ``kind`` filter; ``last`` keeps the most recent N (read from the tail
        only when unfiltered, so a long campaign's status stays cheap).
        """
        group = self._group("events")
        if group is None:
            return []
        n = P.committed_rows(group)
        start = max(0, n - last) if last is not None and section is None and kind is None else 0
        cols = P.read_rows(group, ("time", "section", "kind", "message"), slice(start, n))
        cols.update({k: P.strings(cols[k]) for k in ("section", "kind", "message")})
        keep = np.ones(n - start, bool)
        if section is not None:
            keep &= cols["section"] == section
        if kind is not None:
            keep &= cols["kind"] == kind
        rows = np.flatnonzero(keep)[-last:] if last else np.flatnonzero(keep)
        return [{"time_us": int(cols["time"][i]), "section": str(cols["section"][i]),
                 "kind": str(cols["kind"][i]), "message": str(cols["message"][i])} for i in rows]

    def event_counts(self) -> dict[str, dict[str, int]]:
        """Number of events per section and kind."""
        group = self._group("events")
        return {} if group is None else {s: dict(k) for s, k in group.attrs.get("counts", {}).items()}

    # ---- xarray ----------------------------------------------------------------------------

    def dataset(self, group: str):
        """``group`` (``raw/tilt``, ``detections``, ``results/graph``...) as a lazy xarray Dataset,
        cut to its committed rows (plain ``xarray.open_zarr`` also shows an uncommitted tail)."""
        import xarray as xr

        zgroup = self._group(group)
        if zgroup is None:
            raise KeyError(f"{self.path}: no group {group}")
        row_dim, committed = zgroup.attrs.get("row_dim"), zgroup.attrs.get("committed")
        if group.startswith("results/") and "version" in zgroup.attrs and "slots" in zgroup.attrs:
            group = V.version_path(group.removeprefix("results/"), zgroup.attrs["version"])
        ds = xr.open_zarr(self._store, group=group, consolidated=False)
        if row_dim in ds.dims and committed is not None:
            ds = ds.isel({row_dim: slice(0, int(committed))})
        return ds

    # ---- disk ----------------------------------------------------------------------------

    def disk_bytes(self) -> int:
        """Bytes the store occupies (all keys)."""
        if isinstance(self._store, LocalStore):
            seen: dict[tuple[int, int], int] = {}  # the current result's chunks are hard links
            for d, _, fs in os.walk(str(self._store.root)):
                for f in fs:
                    st = os.lstat(os.path.join(d, f))
                    seen[(st.st_dev, st.st_ino)] = st.st_size
            return sum(seen.values())
        from zarr.core.sync import sync as zarr_sync

        return int(zarr_sync(self._store.fs._du(self._store.path)))

    def __repr__(self) -> str:
        return f"CampaignStore({redact(self.path)!r}, mode={self.mode!r})"
