"""Campaign stores on S3 (any endpoint): the fsspec store, the access probe, the writer lease.

Credentials and endpoint come from botocore's standard chain: ``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION`` (or ``~/.aws``). They are
never passed through hivbdm's own objects (no repr, attr, event or log line holds them).

**The writer lease.** S3 has no file locks, so a store at ``s3://bucket/p/campaign`` is held by
one writing process at a time through the object ``s3://bucket/p/campaign.hivbdm-lease``
(beside the store, so Zarr never sees it), a small JSON record (owner, host, pid, expiry):

- take: ``PUT`` with ``If-None-Match: *`` (S3 creates it only if absent: one winner);
- renew: a daemon thread rewrites it every ``LEASE_TTL_S / 3`` with ``If-Match: <its ETag>``
  (a compare-and-swap: it fails if anyone else replaced it);
- release: ``DELETE`` with ``If-Match`` at exit;
- a lease past its expiry, or one of a process on this host that is dead (pid and start time),
  is taken over with ``PUT If-Match: <the ETag read>``: of two processes taking over the same
  stale lease, one wins. Anything else is a refusal naming the holder.

A writer that could not renew for ``LEASE_TTL_S`` stops writing (``check`` raises). It assumes
clocks within a few seconds of each other (NTP) and does not fence a writer frozen for longer
than the TTL between its check and its write (S3 offers no fencing token).
"""

from __future__ import annotations

import atexit
import json
import logging
import os
import socket
import threading
import time
import uuid

log = logging.getLogger("hivbdm.store")
LEASE_SUFFIX = ".hivbdm-lease"
LEASE_TTL_S = 30.0
_REGISTRY: dict[str, WriterLease] = {}
_GUARD = threading.Lock()


def is_s3(path: str) -> bool:
    return str(path).startswith(("s3://", "s3a://"))


def filesystem(probe: bool = False):
    """A (synchronous) s3fs filesystem with :func:`storage_options`; ImportError names the
    extra to install. ``probe``: one attempt, 5 s to connect (a wrong endpoint is said at once;
    the store's own filesystem keeps s3fs's and botocore's retries)."""
    try:
        import s3fs
    except ImportError:
        raise ImportError("s3:// stores need s3fs: pip install 'hivbdm[s3]'") from None
    if probe:
        fs = s3fs.S3FileSystem(config_kwargs={
            "connect_timeout": 5, "read_timeout": 10, "retries": {"max_attempts": 1}},
            **storage_options())
        fs.retries = 1
        return fs
    return s3fs.S3FileSystem(**storage_options())


def storage_options() -> dict:
    """s3fs options: endpoint and region from the environment (keys are left to botocore),
    no listings cache (a reader must see groups and versions created since it last looked)."""
    opts: dict = {"use_listings_cache": False}
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint:
        opts["endpoint_url"] = endpoint
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region:
        opts["client_kwargs"] = {"region_name": region}
    return opts


def split_url(url: str) -> tuple[str, str]:
    """``s3://bucket/a/b`` → ("bucket", "a/b")."""
    rest = url.split("://", 1)[1].strip("/")
    bucket, _, key = rest.partition("/")
    return bucket, key


def _error_code(exc: BaseException) -> str:
    response = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code", ""))


def describe_failure(exc: BaseException) -> str:
    """What failed, in words, for an exception from s3fs/botocore (no secret in it)."""
    name = type(exc).__name__
    code = _error_code(exc)
    text = str(exc)
    if name == "NoCredentialsError" or "Unable to locate credentials" in text:
        return "no credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY)"
    if name in ("EndpointConnectionError", "ConnectTimeoutError", "ClientConnectorError") \
            or "Could not connect" in text or "Cannot connect" in text:
        where = os.environ.get("AWS_ENDPOINT_URL") or "the default AWS endpoint"
        return f"cannot reach the endpoint {where}"
    if code in ("NoSuchBucket", "404") or isinstance(exc, FileNotFoundError):
        return "no such bucket"
    if code in ("InvalidAccessKeyId", "SignatureDoesNotMatch", "AccessDenied", "403",
                "InvalidToken", "ExpiredToken") or isinstance(exc, PermissionError):
        return f"credentials refused ({code or name})"
    return f"{name}: {code or text.splitlines()[0] if text else name}"


def probe(url: str) -> str | None:
    """None when the bucket of ``url`` answers with these credentials, else what failed."""
    bucket, _ = split_url(url)
    if not bucket:
        return "no bucket in the URL"
    try:
        filesystem(probe=True).call_s3("head_bucket", Bucket=bucket)
    except Exception as exc:  # noqa: BLE001 - every failure becomes one line for the user
        return describe_failure(exc)
    return None


def prefix_has_objects(fs, url: str) -> bool:
    bucket, key = split_url(url)
    out = fs.call_s3("list_objects_v2", Bucket=bucket, Prefix=key.rstrip("/") + "/", MaxKeys=1)
    return bool(out.get("KeyCount", 0))


# ---- the writer lease --------------------------------------------------------------------

class LeaseRefused(Exception):
    """Another live writer holds the store (message: who, until when)."""


def _boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id") as fh:
            return fh.read().strip()
    except OSError:
        return ""


def _process_start(pid: int) -> float | None:
    import psutil

    try:
        return psutil.Process(pid).create_time()
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None


def holder_is_gone(record: dict, now_s: float) -> bool:
    """A lease record that may be taken over: expired, or held by a process of this host
    (same boot) that no longer runs."""
    if float(record.get("expires_s", 0)) < now_s:
        return True
    if record.get("host") != socket.gethostname() or record.get("boot") != _boot_id():
        return False
    started = _process_start(int(record.get("pid", -1)))
    return started is None or abs(started - float(record.get("pid_start_s", 0))) > 1.0


def _precondition_failed(exc: BaseException) -> bool:
    """A conditional write that lost (s3fs translates S3's 412 into FileExistsError)."""
    if isinstance(exc, FileExistsError):
        return True
    return _error_code(exc) in ("PreconditionFailed", "412", "ConditionalRequestConflict", "409")


class WriterLease:
    """This process's lease on one S3 store (one per store URL and process: ``acquire``)."""

    def __init__(self, fs, url: str, ttl_s: float = LEASE_TTL_S):
        self.fs, self.url, self.ttl_s = fs, url, ttl_s
        self.bucket, key = split_url(url)
        self.key = key.rstrip("/") + LEASE_SUFFIX
        self.owner = uuid.uuid4().hex
        self.etag: str | None = None
        self.renewed_s = 0.0
        self.lost: str | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    def _record(self) -> bytes:
        now = time.time()
        return json.dumps({"owner": self.owner, "host": socket.gethostname(), "boot": _boot_id(),
                           "pid": os.getpid(), "pid_start_s": _process_start(os.getpid()),
                           "renewed_s": now, "expires_s": now + self.ttl_s}).encode()

    def _put(self, **condition) -> str:
        out = self.fs.call_s3("put_object", Bucket=self.bucket, Key=self.key, Body=self._record(),
                              ContentType="application/json", **condition)
        return out["ETag"]

    def _get(self) -> tuple[bytes, str]:
        """The lease record and its ETag, from one GET."""
        from fsspec.asyn import sync

        async def run():
            out = await self.fs._call_s3("get_object", Bucket=self.bucket, Key=self.key)
            async with out["Body"] as body:
                return await body.read(), out["ETag"]

        return sync(self.fs.loop, run)

    def take(self) -> None:
        """Take the lease or raise LeaseRefused naming its holder."""
        try:
            self.etag = self._put(IfNoneMatch="*")
        except Exception as exc:
            if not _precondition_failed(exc):
                raise
            self._take_over()
        self.renewed_s = time.monotonic()
        threading.Thread(target=self._renew_loop, name=f"lease {self.key}", daemon=True).start()

    def _take_over(self) -> None:
        try:
            body, etag = self._get()
        except Exception as exc:
            if _error_code(exc) not in ("NoSuchKey", "404") and not isinstance(exc, FileNotFoundError):
                raise
            self.etag = self._put(IfNoneMatch="*")
            return
        record = json.loads(body)
        if not holder_is_gone(record, time.time()):
            left = float(record.get("expires_s", 0)) - time.time()
            raise LeaseRefused(f"another writer holds it (host {record.get('host')} pid "
                               f"{record.get('pid')}, lease renewed for {left:.0f} s more); "
                               f"retry when it has finished")
        try:
            self.etag = self._put(IfMatch=etag)
        except Exception as exc:
            if _precondition_failed(exc):
                raise LeaseRefused("another writer took it over just now") from None
            raise

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.ttl_s / 3):
            with self._lock:
                if self.lost or self.etag is None:
                    return
                try:
                    self.etag = self._put(IfMatch=self.etag)
                    self.renewed_s = time.monotonic()
                except Exception as exc:  # noqa: BLE001 - a network blip: retried next period
                    if _precondition_failed(exc):
                        self.lost = "the writer lease was taken over by another writer"

    def check(self) -> str | None:
        """None while the lease is ours and fresh, else why not (writes must stop)."""
        if self.lost is None and self.etag is None:
            return "the store was closed for writing in this process"
        if self.lost is None and time.monotonic() - self.renewed_s > self.ttl_s:
            self.lost = f"the writer lease could not be renewed for {self.ttl_s:.0f} s"
        return self.lost

    def release(self) -> None:
        self._stop.set()
        with self._lock:
            if self.etag is None or self.lost:
                return
            try:
                self.fs.call_s3("delete_object", Bucket=self.bucket, Key=self.key,
                                IfMatch=self.etag)
            except Exception as exc:  # noqa: BLE001 - at exit; it expires anyway
                log.info("lease %s not released (%s); it expires in %.0f s", self.key,
                         type(exc).__name__, self.ttl_s)
            self.etag = None


def acquire(fs, url: str) -> WriterLease:
    """This process's lease on ``url``, taken on the first call (LeaseRefused if held)."""
    url = url.rstrip("/")
    with _GUARD:
        lease = _REGISTRY.get(url)
        if lease is not None and lease.check() is None:
            return lease
        lease = WriterLease(fs, url)
        lease.take()
        _REGISTRY[url] = lease
        return lease


def release(url: str) -> None:
    """Release this process's lease on ``url`` (``CampaignStore.close``)."""
    with _GUARD:
        lease = _REGISTRY.pop(url.rstrip("/"), None)
    if lease is not None:
        lease.release()


def release_all() -> None:
    """Release every lease this process holds (at exit; tests)."""
    with _GUARD:
        leases = list(_REGISTRY.values())
        _REGISTRY.clear()
    for lease in leases:
        lease.release()


atexit.register(release_all)
