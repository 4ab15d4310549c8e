"""The commit protocol on zarr groups: write rows, then advance ``committed``; truncate tails.

Plain functions on ``zarr.Group`` objects, used by :class:`stores.CampaignStore`.
Multi-array writes and reads go to zarr's event loop in one trip (``asyncio.gather``).
"""

from __future__ import annotations

import asyncio

import numpy as np
import zarr
import zarr.errors
from zarr.core.sync import sync as zarr_sync
from zarr.storage import FsspecStore, LocalStore

from stores import _layout as L

APPENDABLE_ROW_DIMS = {"camera": "frame", "series": "time", "detections": "frame", "events": "event"}


def make_store(path: str, read_only: bool):
    """A LocalStore for a plain path or ``file://`` URL, an FsspecStore for other URLs."""
    path = path.removeprefix("file://")
    if "://" in path:
        return FsspecStore.from_url(path, read_only=read_only)
    return LocalStore(path, read_only=read_only)


def open_group(store, path: str = "", mode: str = "r"):
    """The group at ``path``, or None when it does not exist."""
    try:
        return zarr.open_group(store=store, path=path, mode=mode, zarr_format=3)
    except (FileNotFoundError, zarr.errors.NodeNotFoundError, KeyError):
        return None


def strings(values) -> np.ndarray:
    """A fixed-width str array from zarr's variable-length strings (numpy StringDType)."""
    return np.array(list(values), dtype=str) if len(values) else np.zeros(0, str)


def committed_rows(group) -> int:
    return int(group.attrs.get("committed", 0))


def row_arrays(group):
    """The arrays of an appendable group that grow along its row dimension."""
    row_dim = group.attrs.get("row_dim")
    for name, arr in group.arrays():
        if arr.metadata.dimension_names and arr.metadata.dimension_names[0] == row_dim:
            yield name, arr


def truncate(group) -> int:
    """Cut every row array of ``group`` back to its committed length; return rows dropped.

    An array shorter than ``committed`` cannot come from the protocol; it is grown with its
    fill value rather than cutting the other arrays' committed rows.
    """
    committed = committed_rows(group)
    dropped = 0
    for _, arr in row_arrays(group):
        if arr.shape[0] != committed:
            dropped = max(dropped, arr.shape[0] - committed)
            arr.resize((committed,) + arr.shape[1:])
    return dropped


def append_rows(group, rows: dict[str, np.ndarray], attrs: dict | None = None) -> int:
    """Write ``rows`` after the committed rows of ``group``, then commit; return the first row.

    All arrays are resized and written concurrently in one trip to zarr's event loop;
    the commit (one attribute write) follows only once every write has finished. Resizing to
    ``committed + n`` also cuts or overwrites any uncommitted tail.
    """
    start = committed_rows(group)
    n = len(next(iter(rows.values())))

    async def grow_and_write(name: str, data: np.ndarray) -> None:
        arr = await group._async_group.getitem(name)
        await arr.resize((start + n,) + arr.shape[1:])
        await arr.setitem(slice(start, start + n), data)

    async def write_all() -> None:
        await asyncio.gather(*(grow_and_write(k, v) for k, v in rows.items()))

    zarr_sync(write_all())
    group.update_attributes({"committed": start + n, **(attrs or {})})
    return start


def read_rows(group, names, rows) -> dict[str, np.ndarray]:
    """``array[rows]`` of each named array of ``group``, read concurrently in one trip."""
    return read_rows_and_attrs(group, names, rows)[0]


def read_rows_and_attrs(group, names, rows) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """``array[rows]`` and the attributes of each named array, read concurrently in one trip
    (the attributes come with the array metadata the read opens anyway)."""

    async def read(name: str):
        arr = await group._async_group.getitem(name)
        return await arr.getitem(rows), dict(arr.metadata.attributes)

    async def read_all():
        return await asyncio.gather(*(read(k) for k in names))

    got = zarr_sync(read_all())
    return ({k: data for k, (data, _) in zip(names, got)},
            {k: attrs for k, (_, attrs) in zip(names, got)})


def require_kind(group, gpath: str, kind: str) -> None:
    """Frames go to camera sections and samples to series sections, never the other way."""
    if group.attrs.get("kind") != kind:
        raise ValueError(f"{gpath} is a {group.attrs.get('kind')} section, not {kind}")


def create(group, name, shape, dtype, attrs, dims, chunks=None, fill_value=0, compressors="auto"):
    """One array of the layout: ``dimension_names``, CF attributes, explicit chunks and fill."""
    if np.dtype(dtype).kind == "U" or dtype is str:
        return group.create_array(name, shape=shape, dtype=str, chunks=chunks or (L.ROW_CHUNK,),
                                  attributes=attrs, dimension_names=dims)
    return group.create_array(name, shape=shape, dtype=dtype, attributes=attrs, dimension_names=dims,
                              chunks=chunks or (L.ROW_CHUNK,) + tuple(shape[1:]),
                              fill_value=fill_value, compressors=compressors)
