"""Datasets and maps on object storage (`s3://bucket/prefix`): the URL layer, the S3 client, conditional
writes and the lease lock. Plain paths and `file://` URLs stay local paths (`is_url`, `local_path`).

S3 has no rename and no lock, so the folder guarantees are built from conditional requests (boto3; SeaweedFS,
MinIO and AWS honour them): an object is created with `If-None-Match: *` (412 if it exists) and replaced
with `If-Match: <ETag read>` (412 if anyone replaced it since). The manifest is the single commit point
(`commit`); the lock (`LeaseLock`) is an object holding owner, host and a lease its holder renews.

Credentials and endpoint come from the standard AWS chain (environment, profile, `AWS_ENDPOINT_URL`), or a
`storage_options` mapping in s3fs's spelling (`key`, `secret`, `token`, `endpoint_url`, `client_kwargs`);
nothing of them is ever written into a manifest, a report or a message.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import os
import re
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from allocgen.storage.atomic import fault_point

log = logging.getLogger("allocgen.objectstore")

URL_RE = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://(.*)$")
BUCKET_RE = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")
MAX_KEY = 1024
BLOCK = 8 << 20
LEASE_SECONDS = float(os.environ.get("ALLOCGEN_S3_LEASE", "60"))  # a lock not renewed this long is stale


class ObjectStoreError(Exception):
    """A bucket problem, one line naming the URL; `usage` (exit 2): the location or the access is wrong."""

    usage = False


class StoreAccessError(ObjectStoreError):
    """No such bucket, credentials refused, no permission, no connection: the command cannot start (exit 2)."""

    usage = True


class CommitConflict(ObjectStoreError):
    """The manifest changed since this build read it: another build committed first; nothing was listed (exit 1)."""


class LockHeld(ObjectStoreError):
    """Another build holds the prefix's lock and renews its lease (exit 2, like a busy dataset folder)."""

    usage = True


def is_url(path: Any) -> bool:
    """True for an object-storage URL (s3://...); plain paths and file:// URLs are local."""
    if not isinstance(path, str):
        return False
    m = URL_RE.match(path)
    return bool(m) and m.group(1).lower() != "file"


def local_path(path: str | os.PathLike) -> Path:
    """A local path for a plain path or a file:// URL."""
    text = os.fspath(path)
    return Path(text[len("file://"):]) if text.startswith("file://") else Path(text)


@dataclass(frozen=True)
class Location:
    """A bucket and a key prefix (no leading or trailing slash, no `.`/`..` segment)."""

    bucket: str
    prefix: str

    @property
    def url(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}" if self.prefix else f"s3://{self.bucket}"

    def key(self, rel: str) -> str:
        return f"{self.prefix}/{rel}" if self.prefix else rel


def parse_url(url: str) -> Location:
    """The bucket and prefix of `s3://bucket/prefix`; StoreAccessError (exit 2) for anything else."""
    m = URL_RE.match(url)
    if not m or m.group(1).lower() not in ("s3", "s3a"):
        scheme = m.group(1) if m else ""
        raise StoreAccessError(f"{url}: unsupported URL scheme {scheme!r}: expected s3://bucket/prefix")
    bucket, _, prefix = m.group(2).partition("/")
    if not BUCKET_RE.match(bucket):
        raise StoreAccessError(f"{url}: {bucket!r} is not a bucket name (3-63 lower-case letters, digits, '.', '-')")
    prefix = prefix.strip("/")
    parts = prefix.split("/") if prefix else []
    if any(p in ("", ".", "..") for p in parts) or "\\" in prefix or "\x00" in prefix or len(prefix) > MAX_KEY // 2:
        raise StoreAccessError(f"{url}: the prefix may not hold empty, '.' or '..' segments, backslashes or NUL")
    return Location(bucket, prefix)


def key_problem(rel: Any) -> str | None:
    """Why `rel` (a key relative to the dataset prefix, read from a manifest) may not be used, or None:
    confined like paths on disk (storage.paths), under shards/, no absolute key, no `..`, `.` or empty segment."""
    if not isinstance(rel, str):
        return f"key is a {type(rel).__name__}, not a string"
    if not rel or len(rel) > MAX_KEY or "\x00" in rel or "\\" in rel or any(ord(c) < 32 for c in rel):
        return "empty key, too long, or a NUL, control character or backslash in it"
    if rel.startswith("/"):
        return "absolute key"
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return "key contains '..', '.' or an empty segment"
    if len(parts) < 2 or parts[0] != "shards":
        return "key not under shards/"
    return None


@dataclass(frozen=True)
class ObjectInfo:
    """One object under the prefix: its key relative to the prefix, size, ETag and user metadata."""

    rel: str
    size: int
    etag: str
    metadata: dict[str, str]


def _boto_options(storage_options: dict[str, Any] | None) -> dict[str, Any]:
    """boto3 client arguments from s3fs-style storage_options (key/secret/token/endpoint_url/client_kwargs)."""
    so = dict(storage_options or {})
    kw: dict[str, Any] = dict(so.pop("client_kwargs", {}) or {})
    for src, dst in (("key", "aws_access_key_id"), ("secret", "aws_secret_access_key"), ("token", "aws_session_token"),
                     ("endpoint_url", "endpoint_url"), ("region_name", "region_name")):
        if so.get(src) is not None:
            kw[dst] = so.pop(src)
    unknown = sorted(set(so) - {"anon", "profile"})
    if unknown:
        raise StoreAccessError(f"storage_options: unknown key(s) {', '.join(unknown)} "
                               "(expected key, secret, token, endpoint_url, region_name, client_kwargs, profile)")
    if so.get("profile"):
        kw["profile"] = so["profile"]
    return kw


_clients: dict[tuple[int, str], tuple[float, Any]] = {}  # key -> (made at, client)
_clients_lock = threading.Lock()
CLIENT_SECONDS = 300.0  # a client is remade after this: credentials read from a file are read again
MAX_CLIENTS = 8


def _forget_clients() -> None:  # in a forked child: the parent's clients (and a lock another thread held) are not its
    global _clients_lock
    _clients.clear()
    _clients_lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_clients)


def _client_for(options: dict[str, Any]) -> Any:
    """This process's boto3 client for these options and AWS_* environment, made at most every CLIENT_SECONDS (a
    client costs ~0.1 CPU-s to make, a worker used several per shard; boto3's clients are thread-safe; the
    credentials of a file or profile are read when it is made). Made anew after a fork."""
    aws = sorted((k, v) for k, v in os.environ.items() if k.startswith("AWS_"))
    key = (os.getpid(), json.dumps([options, aws], sort_keys=True, default=str))
    now = time.monotonic()
    with _clients_lock:
        if key in _clients and now - _clients[key][0] < CLIENT_SECONDS:
            return _clients[key][1]
        import boto3
        from botocore.config import Config

        # their lines are not for the user, and at DEBUG botocore logs every request's headers, session token
        # included: never below WARNING, --debug or not
        for name in ("botocore", "boto3", "s3transfer", "urllib3"):
            logging.getLogger(name).setLevel(logging.WARNING)
        kw = dict(options)
        session = boto3.session.Session(profile_name=kw.pop("profile")) if "profile" in kw else boto3.session.Session()
        # retries: AWS_MAX_ATTEMPTS / AWS_RETRY_MODE as the AWS chain reads them, else 4 attempts, "standard"
        chain = os.environ.get("AWS_MAX_ATTEMPTS") or os.environ.get("AWS_RETRY_MODE")
        retries = {} if chain else {"retries": {"max_attempts": 4, "mode": "standard"}}
        config = Config(**retries, connect_timeout=10, read_timeout=60,
                        request_checksum_calculation="when_required", response_checksum_validation="when_required")
        kw.setdefault("region_name", session.region_name or "us-east-1")
        client = session.client("s3", config=config, **kw)
        _clients.pop(key, None)
        while len(_clients) >= MAX_CLIENTS:  # the oldest first (insertion order)
            _clients.pop(next(iter(_clients)))
        _clients[key] = (now, client)
        return client


class ObjectStore:
    """The objects under one dataset prefix, through boto3. The client is made per process on first use (never
    pickled, remade after a fork), so DataLoader and Dask workers each have their own."""

    def __init__(self, url: str, storage_options: dict[str, Any] | None = None):
        self.loc = parse_url(url)
        self.url = self.loc.url
        self.storage_options = dict(storage_options or {})
        self._options = _boto_options(self.storage_options)
        self._client: Any = None
        self._pid: int | None = None

    def __getstate__(self) -> dict[str, Any]:
        return self.__dict__ | {"_client": None, "_pid": None}

    def __repr__(self) -> str:  # never the storage options: they may hold a secret
        return f"ObjectStore({self.url!r})"

    @property
    def client(self) -> Any:
        if self._client is None or self._pid != os.getpid():
            self._client, self._pid = _client_for(self._options), os.getpid()
        return self._client

    def where(self, rel: str = "") -> str:
        return f"{self.url}/{rel}" if rel else self.url

    @contextmanager
    def errors(self, rel: str = "") -> Iterator[None]:
        """Turn a client failure into one line naming the URL (credentials never shown)."""
        from botocore.exceptions import BotoCoreError, ClientError, NoCredentialsError

        where = self.where(rel)
        try:
            yield
        except ClientError as exc:
            err = exc.response.get("Error", {})
            code, status = str(err.get("Code", "")), exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if code == "NoSuchBucket" or (code == "404" and not rel):
                raise StoreAccessError(f"s3://{self.loc.bucket}: no such bucket") from None
            if code in ("InvalidAccessKeyId", "SignatureDoesNotMatch", "InvalidToken", "ExpiredToken", "AuthorizationHeaderMalformed"):
                raise StoreAccessError(f"{where}: credentials refused ({code}): check AWS_ACCESS_KEY_ID / "
                                       "AWS_SECRET_ACCESS_KEY, the profile or storage_options") from None
            if code in ("AccessDenied", "403", "AllAccessDisabled") or status == 403:
                raise StoreAccessError(f"{where}: access denied: the credentials may not do this here") from None
            raise ObjectStoreError(f"{where}: {code or status}: {err.get('Message', '')}".rstrip(": ")) from None
        except NoCredentialsError:
            raise StoreAccessError(f"{where}: no credentials found (AWS_ACCESS_KEY_ID, a profile or storage_options)") from None
        except BotoCoreError as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise StoreAccessError(f"{where}: {first}") from None

    @staticmethod
    def _precondition(exc: Exception) -> bool:
        from botocore.exceptions import ClientError

        return isinstance(exc, ClientError) and (exc.response.get("Error", {}).get("Code") in (
            "PreconditionFailed", "412", "ConditionalRequestConflict") or
            exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") in (409, 412))

    @staticmethod
    def _missing(exc: Exception) -> bool:
        from botocore.exceptions import ClientError

        return isinstance(exc, ClientError) and exc.response.get("Error", {}).get("Code") in ("NoSuchKey", "404", "NotFound")

    def check_bucket(self) -> None:
        """StoreAccessError (one line) unless the bucket exists and these credentials may list it."""
        with self.errors():
            self.client.list_objects_v2(Bucket=self.loc.bucket, Prefix=self.loc.key(""), MaxKeys=1)

    def head(self, rel: str) -> ObjectInfo | None:
        """The object's size, ETag and metadata, or None if there is none."""
        try:
            with self.errors(rel):
                try:
                    r = self.client.head_object(Bucket=self.loc.bucket, Key=self.loc.key(rel))
                except Exception as exc:
                    if self._missing(exc):
                        return None
                    raise
        except StoreAccessError:
            self.check_bucket()  # a HEAD's 404/403 carries no code: say which it is
            raise
        return ObjectInfo(rel, int(r["ContentLength"]), r["ETag"], dict(r.get("Metadata", {})))

    def read(self, rel: str, limit: int = 64 << 20) -> tuple[bytes, str] | None:
        """(content, ETag) of a small object (at most `limit` bytes), or None if there is none."""
        with self.errors(rel):
            try:
                r = self.client.get_object(Bucket=self.loc.bucket, Key=self.loc.key(rel))
            except Exception as exc:
                if self._missing(exc):
                    return None
                raise
            if int(r["ContentLength"]) > limit:
                raise ObjectStoreError(f"{self.where(rel)}: {r['ContentLength']} bytes, more than {limit} expected")
            return r["Body"].read(), r["ETag"]

    def download(self, rel: str, dest: Path, if_match: str | None = None) -> tuple[str, str, int]:
        """Stream the object into `dest` (created), hashing it: (sha256, ETag, size). `if_match`: only that version."""
        h = hashlib.sha256()
        with self.errors(rel):
            kw = {"IfMatch": if_match} if if_match else {}
            try:
                r = self.client.get_object(Bucket=self.loc.bucket, Key=self.loc.key(rel), **kw)
            except Exception as exc:
                if self._precondition(exc):
                    raise ObjectStoreError(f"{self.where(rel)}: changed since the build was planned (ETag differs)") from None
                if self._missing(exc):
                    raise FileNotFoundError(self.where(rel)) from None
                raise
            n = 0
            with open(dest, "wb") as fh:
                for chunk in r["Body"].iter_chunks(BLOCK):
                    h.update(chunk)
                    fh.write(chunk)
                    n += len(chunk)
        if n != int(r["ContentLength"]):
            raise ObjectStoreError(f"{self.where(rel)}: read {n} bytes, the server announced {r['ContentLength']}")
        return h.hexdigest(), r["ETag"], n

    def put(self, rel: str, data: bytes, *, if_match: str | None = None, create: bool = False,
            metadata: dict[str, str] | None = None) -> str | None:
        """Write an object (create: only if absent; if_match: only over that version); its new ETag, or None when
        the condition failed (someone else wrote first)."""
        kw: dict[str, Any] = {"Metadata": metadata or {},
                              "ChecksumSHA256": base64.b64encode(hashlib.sha256(data).digest()).decode()}
        if create:
            kw["IfNoneMatch"] = "*"
        if if_match:
            kw["IfMatch"] = if_match
        with self.errors(rel):
            try:
                r = self.client.put_object(Bucket=self.loc.bucket, Key=self.loc.key(rel), Body=data, **kw)
            except Exception as exc:
                if self._precondition(exc) and (create or if_match):
                    return None
                raise
        return r["ETag"]

    def upload_verified(self, rel: str, path: Path, sha256: str) -> str:
        """Upload a file (the server checks its SHA-256 on receipt), then read it back and compare with `sha256`:
        only bytes that are verifiably the file's are ever listed. Returns the ETag."""
        size = os.path.getsize(path)
        with open(path, "rb") as fh, self.errors(rel):
            r = self.client.put_object(Bucket=self.loc.bucket, Key=self.loc.key(rel), Body=fh, ContentLength=size,
                                       ChecksumSHA256=base64.b64encode(bytes.fromhex(sha256)).decode(),
                                       Metadata={"sha256": sha256})
        fault_point("object:uploaded")
        h = hashlib.sha256()
        with self.errors(rel):
            g = self.client.get_object(Bucket=self.loc.bucket, Key=self.loc.key(rel), IfMatch=r["ETag"])
            n = 0
            for chunk in g["Body"].iter_chunks(BLOCK):
                h.update(chunk)
                n += len(chunk)
        if n != size or h.hexdigest() != sha256:
            raise ObjectStoreError(f"{self.where(rel)}: uploaded bytes differ from the shard (sha256 {h.hexdigest()}, "
                                   f"{n} bytes; expected {sha256}, {size} bytes)")
        return r["ETag"]

    def delete(self, rel: str) -> None:
        """Delete one object (absent is fine); only ever called for keys this build wrote or staged."""
        with self.errors(rel):
            self.client.delete_object(Bucket=self.loc.bucket, Key=self.loc.key(rel))

    def list(self, sub: str = "") -> list[ObjectInfo]:
        """Every object under prefix/sub (keys relative to the prefix)."""
        out = []
        base = self.loc.key("")
        with self.errors(sub):
            pages = self.client.get_paginator("list_objects_v2").paginate(Bucket=self.loc.bucket, Prefix=self.loc.key(sub))
            for page in pages:
                for o in page.get("Contents", []):
                    out.append(ObjectInfo(o["Key"][len(base):], int(o["Size"]), o["ETag"], {}))
        return out


MANIFEST = "manifest.json"
LOCK = ".lock"


def commit(store: ObjectStore, data: bytes, etag: str | None) -> str:
    """Replace the manifest with `data`: only over the version whose ETag this build read (If-Match), or, with
    etag None, only if there is none yet (If-None-Match: *). CommitConflict if another build committed since."""
    new = store.put(MANIFEST, data, if_match=etag, create=etag is None)
    if new is None:
        raise CommitConflict(f"{store.where(MANIFEST)}: changed by another build since this one read it; "
                             "nothing of this build was listed (its staged shards are cleaned by the next build): rerun")
    return new


def _server_now(store: ObjectStore) -> float:
    """The server's clock (the Date of a cheap request), so a lease does not depend on this machine's clock."""
    from email.utils import parsedate_to_datetime

    with store.errors():
        r = store.client.list_objects_v2(Bucket=store.loc.bucket, Prefix=store.loc.key(LOCK), MaxKeys=1)
    date = r.get("ResponseMetadata", {}).get("HTTPHeaders", {}).get("date")
    return parsedate_to_datetime(date).timestamp() if date else time.time()


class LeaseLock:
    """The prefix's lock: `.lock` created with If-None-Match: * holding owner, host and pid; its holder rewrites it
    (If-Match on its own ETag) every lease/3 s from a thread. A lock whose object was not rewritten for a lease
    (by the server's clock: a killed build) is taken over with If-Match on the stale version, with a warning."""

    def __init__(self, store: ObjectStore, lease: float | None = None):
        self.store = store
        self.lease = float(lease if lease is not None else LEASE_SECONDS)
        self.owner = uuid.uuid4().hex
        self.etag: str | None = None
        self.lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _body(self) -> bytes:
        return json.dumps({"owner": self.owner, "host": socket.gethostname(), "pid": os.getpid(), "lease_seconds": self.lease,
                           "renewed": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}).encode()

    def acquire(self) -> None:
        for _ in range(5):
            self.etag = self.store.put(LOCK, self._body(), create=True)
            if self.etag is not None:
                break
            got = self.store.read(LOCK, limit=1 << 16)
            info = self.store.head(LOCK)
            if got is None or info is None:
                continue  # released meanwhile: try again
            try:
                holder = json.loads(got[0])
                lease = float(holder.get("lease_seconds", self.lease))
            except (ValueError, TypeError, AttributeError):
                holder, lease = {}, self.lease
            with self.store.errors(LOCK):
                modified = self.store.client.head_object(Bucket=self.store.loc.bucket,
                                                         Key=self.store.loc.key(LOCK))["LastModified"].timestamp()
            age = _server_now(self.store) - modified
            who = f"{holder.get('host', '?')} pid {holder.get('pid', '?')}" if isinstance(holder, dict) else "?"
            if age <= lease:
                raise LockHeld(f"{self.store.where(LOCK)}: in use by another build ({who}, lease renewed {age:.0f} s ago); "
                               "wait for it or stop it")
            self.etag = self.store.put(LOCK, self._body(), if_match=got[1])
            if self.etag is not None:
                log.warning("%s: took over the stale lock of %s (not renewed for %.0f s, lease %.0f s: a killed build)",
                            self.store.where(LOCK), who, age, lease)
                break
        else:
            raise LockHeld(f"{self.store.where(LOCK)}: could not take the lock (another build keeps taking it)")
        self._thread = threading.Thread(target=self._renew, name="allocgen-lease", daemon=True)
        self._thread.start()

    def _renew(self) -> None:
        while not self._stop.wait(self.lease / 3):
            try:
                etag = self.store.put(LOCK, self._body(), if_match=self.etag)
            except ObjectStoreError as exc:
                log.warning("%s: lease not renewed: %s", self.store.where(LOCK), exc)
                continue
            if etag is None:
                self.lost = True
                log.error("%s: the lock was taken over by another build; this build cannot commit", self.store.where(LOCK))
                return
            self.etag = etag

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        if self.lost or self.etag is None:
            return
        try:
            with self.store.errors(LOCK):
                self.store.client.delete_object(Bucket=self.store.loc.bucket, Key=self.store.loc.key(LOCK), IfMatch=self.etag)
        except ObjectStoreError as exc:
            log.warning("%s: lock not removed: %s", self.store.where(LOCK), exc)

    def __enter__(self) -> LeaseLock:
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()
