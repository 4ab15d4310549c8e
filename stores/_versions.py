"""Result versions and the atomic "current" pointer (docs/architecture.md, "Result versions").

Each processing run writes ``results/<method>.<version>`` (``v0001``, ``v0002``...), a group
that is immutable once its commit record is written. ``results/<method>`` is the current
version, kept readable by plain ``xarray.open_zarr(store, group="results/<method>")`` at every
moment of a write:

A plain reader reads the group's ``zarr.json`` (consolidated metadata) once, then the chunks
by path. Any scheme that replaces what a path points at (a symlink swap, a directory rename)
lets a reader that opened version A read B's chunks under A's shapes. So the current group
holds three **slots** of chunk keys that never collide, one per Zarr v3 chunk key encoding
(``c/0`` default "/", ``c.0`` default ".", ``0`` v2 "."). A new current version fills a slot
that neither the current nor the previous record uses, and that has not been current for
``READER_GRACE_S``; then one atomic write of the group's ``zarr.json`` (the commit record,
consolidated metadata naming that slot's encoding) switches readers over. A reader holding the
previous record keeps reading its slot, untouched, for at least the grace time.

On a LocalStore the slot's chunk files are hard links to the version's (no second copy on
disk: ``CampaignStore.disk_bytes`` counts an inode once); on other stores they are copies.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import re
import time

from zarr.core.buffer import default_buffer_prototype
from zarr.core.group import ConsolidatedMetadata
from zarr.core.metadata.io import save_metadata
from zarr.core.metadata.v3 import ArrayV3Metadata
from zarr.core.sync import sync as zarr_sync
from zarr.storage import LocalStore, StorePath, WrapperStore

from pipeline.core import host_time_us
from stores import _protocol as P

VERSION_SEP = "."                        # results/<method>.<version>: Zarr v3's portable set
VERSION_RE = re.compile(r"^v(\d{4,})$")
READER_GRACE_S = 10.0                    # a slot is refilled only this long after it was current
SLOT_ENCODINGS = (
    {"name": "default", "configuration": {"separator": "/"}},
    {"name": "default", "configuration": {"separator": "."}},
    {"name": "v2", "configuration": {"separator": "."}},
)


def version_id(seq: int) -> str:
    return f"v{seq:04d}"


def version_path(method: str, version: str) -> str:
    return f"results/{method}{VERSION_SEP}{version}"


def split_name(child: str) -> tuple[str, str | None]:
    """``graph.v0003`` → ("graph", "v0003"); ``graph`` → ("graph", None)."""
    method, sep, version = child.rpartition(VERSION_SEP)
    if sep and VERSION_RE.match(version):
        return method, version
    return child, None


def list_versions(store, method: str | None = None) -> list[tuple[str, str]]:
    """(method, version) of every version group's folder, committed or not, oldest first: from
    one listing of ``results``, without opening any group."""

    async def run() -> list[str]:
        try:
            return [k async for k in store.list_dir("results")]
        except FileNotFoundError:
            return []

    found = [split_name(child) for child in zarr_sync(run())]
    return sorted(((m, v) for m, v in found if v is not None and method in (None, m)),
                  key=lambda mv: (mv[0], int(mv[1][1:])))


class HeldRecord(WrapperStore):
    """``store`` with one key, a version group's ``zarr.json``, held in memory until
    :meth:`release` writes it once.

    A version is written through this wrapper: its arrays and chunks go to the store, the group's
    own metadata and then its commit record stay here. Until the release a plain reader finds no
    group at that path (``xarray.open_zarr`` and ``zarr.open_group`` say it does not exist), never
    a half-written one, also after ``kill -9`` of the writer on a store that cannot rename (S3);
    the folder a killed writer leaves has no ``zarr.json`` and is dropped by the next write.
    """

    def __init__(self, store, key: str = "", _held: dict | None = None) -> None:
        super().__init__(store)
        self.key = key
        self._held = {} if _held is None else _held      # shared with read-only copies

    def _with_store(self, store):
        return type(self)(store, self.key, self._held)

    async def get(self, key, prototype, byte_range=None):
        if key == self.key and "value" in self._held:
            return prototype.buffer.from_bytes(self._held["value"].to_bytes())
        return await self._store.get(key, prototype, byte_range)

    async def exists(self, key: str) -> bool:
        return (key == self.key and "value" in self._held) or await self._store.exists(key)

    async def set(self, key: str, value) -> None:
        if key == self.key:
            self._held["value"] = value
        else:
            await self._store.set(key, value)

    async def set_if_not_exists(self, key: str, value) -> None:
        if key != self.key:
            await self._store.set_if_not_exists(key, value)
        elif "value" not in self._held and not await self._store.exists(key):
            self._held["value"] = value

    async def _set_many(self, values) -> None:
        for key, value in values:
            await self.set(key, value)

    async def delete(self, key: str) -> None:
        if key == self.key:
            self._held.pop("value", None)
        await self._store.delete(key)

    def release(self) -> None:
        """Write the held ``zarr.json`` (the commit record) to the store: one write."""
        zarr_sync(self._store.set(self.key, self._held["value"]))


def read_attrs(store, gpath: str) -> dict | None:
    """A group's attributes from its zarr.json alone (None when it has none yet)."""

    async def run():
        return await store.get(f"{gpath}/zarr.json", prototype=default_buffer_prototype())

    buf = zarr_sync(run())
    return None if buf is None else json.loads(buf.to_bytes()).get("attributes", {})


def delete_group(store, gpath: str) -> None:
    """Delete a (version) group and everything under it, also one a crash left without its
    zarr.json."""
    zarr_sync(store.delete_dir(gpath))


def slot_of_key(rel: str) -> int | None:
    """The slot a key inside an array of the current group belongs to (None: its zarr.json)."""
    if rel == "zarr.json":
        return None
    if rel.startswith("c/"):
        return 0
    return 1 if rel.startswith("c.") else 2


def _chunk_coords(rel: str) -> tuple[int, ...]:
    """Chunk coordinates of a version array's key (default encoding, "/": ``c/1/0``)."""
    return tuple(int(p) for p in rel.removeprefix("c/").split("/")) if rel != "c" else ()


def _in_slot(meta: ArrayV3Metadata, slot: int) -> ArrayV3Metadata:
    if not meta.shape:
        raise ValueError("result variables need a dimension (a 0-d array has one chunk key in "
                         "two encodings)")
    return ArrayV3Metadata.from_dict({**meta.to_dict(), "chunk_key_encoding": SLOT_ENCODINGS[slot]})


def choose_slot(slots: list, now_us: int, grace_s: float) -> tuple[int, float]:
    """The slot to fill and how long to wait before touching it: an unused one, else the one
    out of use longest (never the current one, marked ``retired_us`` None)."""
    free = [i for i, s in enumerate(slots) if s is None]
    if free:
        return free[0], 0.0
    retired = [(s["retired_us"], i) for i, s in enumerate(slots) if s["retired_us"] is not None]
    since_us, slot = min(retired)
    return slot, max(0.0, grace_s - (now_us - since_us) / 1e6)


def slot_table(cur) -> list[dict | None]:
    """The current group's slots: ``{version, retired_us}`` (None: never used; ``retired_us``
    None: the current one). A group written before versions holds its chunks in slot 0."""
    if cur is None:
        return [None] * len(SLOT_ENCODINGS)
    if "slots" not in cur.attrs:
        return [{"version": cur.attrs.get("version"), "retired_us": None}, None, None]
    return [dict(s) if s else None for s in cur.attrs["slots"]]


def make_current(store, method: str, version: str, grace_s: float = READER_GRACE_S) -> dict:
    """Point ``results/<method>`` at the committed ``version`` (see the module docstring);
    the caller holds the method's writer lock. Returns the new record's attributes."""
    cur_path, src_path = f"results/{method}", version_path(method, version)
    src = P.open_group(store, src_path)
    cur = P.open_group(store, cur_path)
    old_members: set[str] = set()
    if cur is not None and cur.metadata.consolidated_metadata is not None:
        old_members = set(cur.metadata.consolidated_metadata.metadata)
    slots = slot_table(cur)
    slot, wait_s = choose_slot(slots, host_time_us(), grace_s)
    if wait_s > 0:
        time.sleep(wait_s)

    async def run() -> dict:
        arrays = {k: a async for k, a in src._async_group.arrays()}
        members = {k: _in_slot(a.metadata, slot) for k, a in arrays.items()}
        present = await _list_dir(store, cur_path)
        await asyncio.gather(*(_clear_slot(store, f"{cur_path}/{name}", slot) for name in present))
        await asyncio.gather(*(_fill_slot(store, f"{src_path}/{k}", f"{cur_path}/{k}", members[k])
                               for k in arrays))
        now = host_time_us()
        for s in slots:
            if s is not None and s["retired_us"] is None:
                s["retired_us"] = now
        slots[slot] = {"version": version, "retired_us": None}
        attrs = {**src.attrs, "version": version, "slots": slots,
                 "last_seq": max(int(VERSION_RE.match(version).group(1)),
                                 int(cur.attrs.get("last_seq", 0)) if cur is not None else 0)}
        record = dataclasses.replace(src.metadata, attributes=attrs,
                                     consolidated_metadata=ConsolidatedMetadata(metadata=members))
        await save_metadata(StorePath(store, cur_path), record)
        stale = [n for n in present if n not in members and n not in old_members]
        await asyncio.gather(*(_delete_prefix(store, f"{cur_path}/{n}/") for n in stale))
        return attrs

    return zarr_sync(run())


async def _list_dir(store, path: str) -> list[str]:
    return [k async for k in store.list_dir(path) if k != "zarr.json"]


async def _keys(store, prefix: str) -> list[str]:
    return [k async for k in store.list_prefix(prefix)]


async def _delete_prefix(store, prefix: str) -> None:
    await asyncio.gather(*(store.delete(k) for k in await _keys(store, prefix)))


async def _clear_slot(store, array_path: str, slot: int) -> None:
    """Delete the chunk keys of ``slot`` in one array of the current group."""
    keys = await _keys(store, array_path + "/")
    await asyncio.gather(*(store.delete(k) for k in keys
                           if slot_of_key(k[len(array_path) + 1:]) == slot))


async def _fill_slot(store, src_array: str, dst_array: str, meta: ArrayV3Metadata) -> None:
    """Link (LocalStore) or copy the version array's chunks under the slot's keys, then write
    the array's own zarr.json (for readers that skip consolidated metadata)."""
    keys = [k for k in await _keys(store, src_array + "/") if k != f"{src_array}/zarr.json"]
    local = isinstance(store, LocalStore)
    proto = default_buffer_prototype()

    async def one(key: str) -> None:
        dst = f"{dst_array}/{meta.encode_chunk_key(_chunk_coords(key[len(src_array) + 1:]))}"
        if local:
            target = os.path.join(store.root, dst)
            os.makedirs(os.path.dirname(target), exist_ok=True)
            os.link(os.path.join(store.root, key), target)
        else:
            await store.set(dst, await store.get(key, prototype=proto))

    await asyncio.gather(*(one(k) for k in keys))
    await save_metadata(StorePath(store, dst_array), meta)
