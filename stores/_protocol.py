"""The commit protocol on zarr groups: write rows, then one commit record; truncate tails.

Plain functions on ``zarr.Group`` objects, used by :class:`stores.CampaignStore`.
Multi-array writes and reads go to zarr's event loop in one trip (``asyncio.gather``).

The commit record of a group is its own ``zarr.json``, written once per commit (one atomic
key replace on LocalStore): the group attributes (``committed`` and the writer's others) and
consolidated metadata holding every child array's metadata, row arrays cut to ``committed``
rows. Plain readers (``xarray.open_zarr(..., group=g)``, ``zarr.open_group(..., path=g)``) use
that consolidated metadata, so they see exactly the committed rows whatever the arrays' own
``zarr.json`` (grown before the commit) say. hivbdm itself opens groups without consolidated
metadata (it must see arrays created since the last commit) and reads ``[:committed]``.
"""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import zarr
import zarr.errors
from zarr.core.group import ConsolidatedMetadata, GroupMetadata
from zarr.core.metadata.io import save_metadata
from zarr.core.sync import sync as zarr_sync
from zarr.storage import FsspecStore, LocalStore, StorePath

from stores import _layout as L
from stores import _s3 as S3

APPENDABLE_ROW_DIMS = {"camera": "frame", "series": "time", "detections": "frame", "events": "event"}


def make_store(path: str, read_only: bool):
    """A LocalStore for a plain path or ``file://`` URL, an FsspecStore for other URLs
    (``s3://`` with the endpoint and region of the environment, stores/_s3.py)."""
    path = path.removeprefix("file://")
    if S3.is_s3(path):
        return FsspecStore.from_url(path, storage_options=S3.storage_options(),
                                    read_only=read_only)
    if "://" in path:
        return FsspecStore.from_url(path, read_only=read_only)
    return LocalStore(path, read_only=read_only)


def open_group(store, path: str = "", mode: str = "r"):
    """The group at ``path``, or None when it does not exist."""
    try:
        return zarr.open_group(store=store, path=path, mode=mode, zarr_format=3,
                               use_consolidated=False)
    except (FileNotFoundError, zarr.errors.NodeNotFoundError, KeyError):
        return None


def create_group(store, path: str, attributes: dict):
    """A new empty group at ``path`` (what a crash left there is deleted first) whose first
    ``zarr.json`` already holds an empty commit record: consolidated metadata with no members.
    A plain reader that opens the group while its arrays are being created, or after a crash
    there, sees an empty group, never half-created arrays."""
    async def run() -> None:
        where = StorePath(store, path)
        await where.delete_dir()
        await save_metadata(where, GroupMetadata(
            attributes=attributes, consolidated_metadata=ConsolidatedMetadata(metadata={})))

    zarr_sync(run())
    return open_group(store, path, "r+")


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


async def _save_commit(agroup, attrs: dict, arrays: dict, committed: int | None) -> None:
    """Write ``agroup``'s zarr.json once: ``attrs`` merged into its attributes and consolidated
    metadata of ``arrays`` (name → AsyncArray), row arrays shown with ``committed`` rows."""
    row_dim = agroup.metadata.attributes.get("row_dim")
    members = {}
    for name, arr in sorted(arrays.items()):
        meta = arr.metadata
        dims = meta.dimension_names
        if committed is not None and dims and dims[0] == row_dim:
            meta = meta.update_shape((committed,) + tuple(meta.shape[1:]))
        members[name] = meta
    agroup.metadata.attributes.update(attrs)      # the caller's group handle sees the commit too
    record = dataclasses.replace(agroup.metadata,
                                 consolidated_metadata=ConsolidatedMetadata(metadata=members))
    await save_metadata(agroup.store_path, record)


def commit(group, attrs: dict | None = None) -> None:
    """Write the commit record of ``group`` for its arrays as they stand (``committed`` from
    ``attrs`` or the group's attributes); used at creation, after truncation and for results."""
    agroup = group._async_group

    async def run() -> None:
        arrays = {k: a async for k, a in agroup.arrays()}
        committed = (attrs or {}).get("committed", agroup.metadata.attributes.get("committed"))
        await _save_commit(agroup, attrs or {}, arrays, None if committed is None else int(committed))

    zarr_sync(run())


def truncate(group) -> int:
    """Cut every row array of ``group`` back to its committed length; return rows dropped.

    An array shorter than ``committed`` cannot come from the protocol; it is grown with its
    fill value rather than cutting the other arrays' committed rows. The commit record is
    rewritten (a store written before commit records existed gets one).
    """
    committed = committed_rows(group)
    dropped = 0
    for _, arr in row_arrays(group):
        if arr.shape[0] != committed:
            dropped = max(dropped, arr.shape[0] - committed)
            arr.resize((committed,) + arr.shape[1:])
    commit(group)
    return dropped


def append_rows(group, rows: dict[str, np.ndarray], attrs: dict | None = None) -> int:
    """Write ``rows`` after the committed rows of ``group``, then commit; return the first row.

    All arrays are resized and written concurrently in one trip to zarr's event loop;
    the commit (the group's zarr.json: ``committed`` and consolidated metadata, one write)
    follows only once every write has finished. Resizing to ``committed + n`` also cuts or
    overwrites any uncommitted tail.
    """
    start = committed_rows(group)
    n = len(next(iter(rows.values())))
    agroup = group._async_group

    async def grow_and_write(arr, data: np.ndarray) -> None:
        await arr.resize((start + n,) + arr.shape[1:])
        await arr.setitem(slice(start, start + n), data)

    async def write_all() -> None:
        arrays = {k: a async for k, a in agroup.arrays()}
        missing = rows.keys() - arrays.keys()
        if missing:
            raise KeyError(f"{group.path}: no arrays {sorted(missing)}")
        await asyncio.gather(*(grow_and_write(arrays[k], v) for k, v in rows.items()))
        await _save_commit(agroup, {"committed": start + n, **(attrs or {})}, arrays, start + n)

    zarr_sync(write_all())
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
