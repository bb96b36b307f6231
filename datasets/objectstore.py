"""Store roots on S3-compatible object stores: the filesystem, and the create that commits a manifest.

A root is a local path (or ``file://`` URI) or ``s3://bucket/prefix``. The endpoint of an S3 root is
``?endpoint_override=HOST:PORT[&scheme=http]`` in the URI, else ``$AWS_ENDPOINT_URL``, else AWS;
credentials and region come from the usual AWS environment variables and files. Reads and data-file
writes go through ``pyarrow.fs.S3FileSystem``; the one write that must not overwrite, a version's
manifest, is a ``PutObject`` with ``If-None-Match: *`` (boto3, the ``s3`` extra), which S3 and
compatible servers refuse with 412 when the key exists, so two publishers on different hosts cannot
both create one version.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.fs as pafs

from safelane.core.errors import SafelaneError, first_line

CONNECT_TIMEOUT_S = 5.0
"""Seconds to wait for a connection to the object store before a call fails."""
REQUEST_TIMEOUT_S = 60.0
"""Seconds a single request may take."""
RETRIES = 3
"""Attempts of a failing request (an unreachable endpoint fails after these, in seconds, not minutes)."""
DEADLINE_S = 30.0
"""Most seconds one call to the object store may take in all (a listing, a small read or write), its
retries included. The client's own timeouts only notice silence: a server that trickles a few bytes a
second keeps every one of them happy and a 5 KB manifest takes minutes."""
MIN_RATE_BPS = 256 << 10
"""Slowest transfer that still counts as one: a read or write of N bytes may take ``DEADLINE_S +
N / MIN_RATE_BPS`` seconds (a 40 MB data file, three minutes)."""

STUCK = threading.Event()
"""Set once a call outlived its deadline: its thread is still inside the client, so the command ends
with ``os._exit`` after its error line (:func:`exit_if_stuck`) rather than wait for it at shutdown."""


class ObjectStoreError(SafelaneError):
    """The object store cannot be reached or refused a request."""


@dataclass(frozen=True)
class S3Root:
    """Where an ``s3://`` store lives."""

    bucket: str
    """The bucket."""
    prefix: str
    """Key prefix of the store inside the bucket (no leading or trailing slash; may be empty)."""
    endpoint: str | None
    """``scheme://host:port`` of an S3-compatible server; None means AWS (or ``$AWS_ENDPOINT_URL``)."""

    @property
    def uri(self) -> str:
        """``s3://bucket/prefix``."""
        return f"s3://{self.bucket}/{self.prefix}".rstrip("/")


def open_root(root: str) -> tuple[pafs.FileSystem, str, S3Root | None]:
    """The filesystem, the root path inside it, and the S3 location of a store root.

    Raises:
        ObjectStoreError: an unsupported scheme or a malformed ``s3://`` URI.
    """
    if "://" not in root or root.startswith("file://"):
        path = urllib.parse.urlparse(root).path if root.startswith("file://") else root
        return pafs.LocalFileSystem(), str(Path(path).resolve()), None
    scheme = root.split("://", 1)[0]
    if scheme != "s3":
        raise ObjectStoreError(f"unsupported store URI scheme {scheme!r} in {root} (use a local path or "
                               "s3://bucket/prefix)")
    location = parse_s3(root)
    fs = pafs.S3FileSystem(endpoint_override=_host(location.endpoint), scheme=_scheme(location.endpoint),
                           region=_region(location), connect_timeout=CONNECT_TIMEOUT_S,
                           request_timeout=REQUEST_TIMEOUT_S,
                           retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=RETRIES))
    return fs, f"{location.bucket}/{location.prefix}".rstrip("/"), location


def bounded(what: str, call: Callable[[], Any], size_bytes: int = 0) -> Any:
    """``call()`` within ``DEADLINE_S + size_bytes / MIN_RATE_BPS`` seconds, else ObjectStoreError.

    The call runs on a daemon thread (the client cannot be interrupted); one that outlives its deadline
    is left there and :data:`STUCK` is set. Its exception, if it ends in time, is raised here.
    """
    limit = DEADLINE_S + size_bytes / MIN_RATE_BPS
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = call()
        except BaseException as exc:  # handed to the caller's thread
            box["error"] = exc

    thread = threading.Thread(target=run, name="safelane-store-call", daemon=True)
    thread.start()
    thread.join(limit)
    if thread.is_alive():
        STUCK.set()
        raise ObjectStoreError(f"{what}: no complete reply within {limit:.0f} s (a stalled or trickling "
                               "connection to the object store)")
    if "error" in box:
        raise box["error"]
    return box.get("value")


def exit_if_stuck(code: int) -> None:
    """End the process now with ``code`` if a store call outlived its deadline (:data:`STUCK`).

    Its thread is blocked inside the S3 client; interpreter shutdown would wait on it or finalize the
    client under it. Output is flushed first; nothing is half-written (a version exists only once its
    manifest does).
    """
    if STUCK.is_set():
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code)


class BoundedFileSystem:
    """A ``pyarrow.fs`` filesystem whose every call ends within its deadline (:func:`bounded`).

    Only the methods the store uses: metadata calls and moves as they are; input files read through a
    bounded reader (each read within its deadline, sized by the bytes asked for); output streams
    buffered and written in one bounded upload when closed.

    Args:
        fs: the S3 filesystem.
        uri: the store's URI, for messages.
    """

    def __init__(self, fs: pafs.FileSystem, uri: str) -> None:
        self.fs, self.uri = fs, uri

    def __getattr__(self, name: str) -> Any:
        method = getattr(self.fs, name)
        if not callable(method):
            return method
        return lambda *args, **kwargs: bounded(f"{self.uri}: {name}", lambda: method(*args, **kwargs))

    def open_input_file(self, path: str) -> pa.NativeFile:
        """A reader of ``path`` whose reads are bounded (a ``pyarrow.PythonFile``)."""
        raw = bounded(f"{self.uri}: open {path}", lambda: self.fs.open_input_file(path))
        return pa.PythonFile(_BoundedReader(raw, f"{self.uri}: read {path}"), mode="r")

    def open_input_stream(self, path: str) -> pa.NativeFile:
        """Like :meth:`open_input_file` (the store reads streams sequentially)."""
        return self.open_input_file(path)

    def open_output_stream(self, path: str) -> pa.NativeFile:
        """A buffer uploaded to ``path`` in one bounded call when it is closed."""
        return pa.PythonFile(_BoundedUpload(self, path), mode="w")


class _BoundedReader:
    """A file-like view of an S3 input file; each call bounded by the bytes it moves."""

    def __init__(self, raw: pa.NativeFile, what: str) -> None:
        self.raw, self.what, self.closed = raw, what, False

    def read(self, n: int = -1) -> bytes:
        size = self.raw.size() - self.raw.tell() if n is None or n < 0 else n
        return bounded(self.what, lambda: self.raw.read(None if n is None or n < 0 else n), size)

    def readinto(self, buffer) -> int:
        data = self.read(len(buffer))
        buffer[:len(data)] = data
        return len(data)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()

    def size(self) -> int:
        return self.raw.size()

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            with contextlib.suppress(Exception):
                self.raw.close()


class _BoundedUpload:
    """A file-like buffer whose bytes go to the object store in one bounded upload at close."""

    def __init__(self, fs: BoundedFileSystem, path: str) -> None:
        self.fs, self.path, self.parts, self.closed = fs, path, [], False

    def write(self, data) -> int:
        self.parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def tell(self) -> int:
        return sum(map(len, self.parts))

    def seekable(self) -> bool:
        return False

    def readable(self) -> bool:
        return False

    def writable(self) -> bool:
        return True

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        data = b"".join(self.parts)

        def upload() -> None:
            with self.fs.fs.open_output_stream(self.path) as fh:
                fh.write(data)

        bounded(f"{self.fs.uri}: write {self.path}", upload, len(data))


def parse_s3(uri: str) -> S3Root:
    """The bucket, prefix and endpoint of ``s3://bucket/prefix[?endpoint_override=H:P&scheme=http]``."""
    parts = urllib.parse.urlparse(uri)
    if not parts.netloc:
        raise ObjectStoreError(f"{uri}: an s3:// store needs a bucket (s3://bucket/prefix)")
    query = urllib.parse.parse_qs(parts.query)
    unknown = set(query) - {"endpoint_override", "scheme"}
    if unknown:
        raise ObjectStoreError(f"{uri}: unknown option {sorted(unknown)[0]!r} (endpoint_override, scheme)")
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or None
    if "endpoint_override" in query:
        endpoint = f"{query.get('scheme', ['https'])[0]}://{query['endpoint_override'][0]}"
    return S3Root(parts.netloc, parts.path.strip("/"), endpoint)


def _region(location: S3Root) -> str:
    """The region from the environment; on AWS without one, the bucket's own (asked of AWS)."""
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION")
    if region:
        return region
    if location.endpoint is None:
        try:
            return pafs.resolve_s3_region(location.bucket)
        except OSError as exc:
            raise ObjectStoreError(f"{location.uri}: cannot find the bucket's region ({first_line(exc)})") \
                from None
    return "us-east-1"


def _host(endpoint: str | None) -> str | None:
    return None if endpoint is None else urllib.parse.urlparse(endpoint).netloc


def _scheme(endpoint: str | None) -> str:
    return "https" if endpoint is None else urllib.parse.urlparse(endpoint).scheme or "https"


def create_exclusive(location: S3Root, key: str, data: bytes) -> bool:
    """Put ``data`` at ``key`` (a full ``bucket/...`` path) unless it exists; False if another writer's does.

    Idempotent under retries: the client retries a request whose reply was lost, and the retry of a
    create that did succeed meets its own object (412). So a refused create reads the object back and
    counts as done when it holds exactly ``data``; so does a create whose every attempt failed (no reply
    at all) if the object is there with ``data``.

    Raises:
        ObjectStoreError: the store refused for another reason (no bucket, no access, unreachable).
    """
    client, errors = _client(location)
    bucket, _, name = key.partition("/")
    try:
        client.put_object(Bucket=bucket, Key=name, Body=data, IfNoneMatch="*")
        return True
    except errors.ClientError as exc:
        code = exc.response.get("Error", {}).get("Code", "")
        if code in ("PreconditionFailed", "ConditionalRequestConflict") or \
                exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") == 412:
            return _holds(client, errors, bucket, name, data) is True
        raise ObjectStoreError(f"{location.uri}: {code or 'error'}: "
                               f"{exc.response.get('Error', {}).get('Message', exc)}") from None
    except errors.BotoCoreError as exc:
        if _holds(client, errors, bucket, name, data) is True:   # it landed; only the replies were lost
            return True
        raise ObjectStoreError(f"{location.uri}: {exc}") from None


def _client(location: S3Root):
    """A boto3 S3 client for ``location`` (bounded timeouts and retries) and botocore's exceptions."""
    try:
        import boto3
        import botocore.exceptions as errors
        from botocore.config import Config
    except ImportError:
        raise ObjectStoreError("publishing to an s3:// store needs boto3 (pip install 'safelane[s3]')") \
            from None
    client = boto3.client("s3", endpoint_url=location.endpoint, config=Config(
        connect_timeout=CONNECT_TIMEOUT_S, read_timeout=REQUEST_TIMEOUT_S,
        retries={"max_attempts": RETRIES, "mode": "standard"}))
    return client, errors


def _holds(client, errors, bucket: str, name: str, data: bytes) -> bool | None:
    """Whether the object holds exactly ``data`` (None: it could not be read)."""
    try:
        body = client.get_object(Bucket=bucket, Key=name)["Body"]
        return body.read(len(data) + 1) == data
    except errors.ClientError as exc:
        return False if exc.response.get("Error", {}).get("Code", "") in ("NoSuchKey", "404") else None
    except errors.BotoCoreError:
        return None
