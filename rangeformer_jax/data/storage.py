"""One path layer for local files and object storage (`gs://`, `s3://`).

    root = storage.path("gs://bucket/semantickitti")   # or a local path
    scans = sorted((root / "sequences" / "00" / "velodyne").glob("*.bin"))
    points = storage.fromfile(scans[0], np.float32)

`path` returns a `pathlib.Path` for a local path, so local files are read exactly as
before (`np.fromfile`, `open`), and a `URLPath` for a URL: the subset of pathlib's API
the readers and writers use, on fsspec (gcsfs, s3fs). Endpoints come from the standard
environment variables: STORAGE_EMULATOR_HOST for GCS (an emulator: no credentials are
sent), AWS_ENDPOINT_URL_S3 or AWS_ENDPOINT_URL for S3 (credentials as boto3 finds them).

Errors of a URL are one line naming it (`StorageError`): a bucket that does
not exist, credentials refused, an endpoint that does not answer. A missing object is a
`FileNotFoundError` naming the URL, as for a local file. Object stores write an object
whole or not at all, so `write_bytes` is atomic on a URL as `os.replace` makes it locally.
Object stores have no folders: `mkdir` only checks that the bucket exists (it never
creates one: a mistyped bucket name is an error, not a new bucket).
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import os
import pathlib
import posixpath
import shutil
import socket
import stat as stat_lib
import tempfile
import urllib.parse
from collections.abc import Iterator
from typing import Any

import numpy as np

SCHEMES = ("gs", "s3")
# Seconds to wait for an endpoint's TCP handshake before calling it unreachable; the
# libraries' own retries would otherwise take minutes to give up.
CONNECT_TIMEOUT_S = 5.0


class StorageError(ValueError):
    """An object-storage URL that cannot be used; the message names it and why (an
    expected error: launch.py prints it as one line)."""


def is_url(p: Any) -> bool:
    if isinstance(p, URLPath):
        return True
    if isinstance(p, (pathlib.PurePath, bytes)) or p is None:
        return False
    s = str(p)
    return any(s.startswith(f"{scheme}://") for scheme in SCHEMES)


def path(p: str | os.PathLike | URLPath) -> pathlib.Path | URLPath:
    """A `URLPath` for a gs:// or s3:// URL, a `pathlib.Path` for anything else."""
    if isinstance(p, (URLPath, pathlib.Path)):
        return p
    return URLPath(str(p)) if is_url(p) else pathlib.Path(p)


def join(base, *parts) -> pathlib.Path | URLPath:
    out = path(base)
    for part in parts:
        out = out / part
    return out


# ----------------------------------------------------------------------------- endpoints


def endpoint(scheme: str) -> str | None:
    """The endpoint URL the environment sets for `scheme`, or None (the provider's)."""
    if scheme == "gs":
        host = os.environ.get("STORAGE_EMULATOR_HOST", "")
        if host in ("", "default"):
            return None
        return host if "://" in host else f"http://{host}"
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None


def _default_endpoint(scheme: str) -> str:
    return "https://storage.googleapis.com" if scheme == "gs" else "https://s3.amazonaws.com"


@functools.lru_cache(maxsize=16)
def _reachable(url: str) -> str | None:
    """None when `url`'s host accepts a TCP connection, else why not (cached: a run
    checks each endpoint once)."""
    parsed = urllib.parse.urlparse(url)
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    try:
        socket.create_connection((parsed.hostname, port), CONNECT_TIMEOUT_S).close()
    except OSError as e:
        return f"{type(e).__name__}: {e.strerror or e}"
    return None


@functools.lru_cache(maxsize=16)
def _filesystem(scheme: str, endpoint_url: str | None):
    import fsspec

    if scheme == "gs":
        if endpoint_url is not None:
            # gcsfs's plain filesystem: an emulator has no storage-control API, for which
            # the default one's bucket-type probe would wait a minute per bucket.
            from gcsfs.core import GCSFileSystem

            return GCSFileSystem(token="anon", endpoint_url=endpoint_url)
        return fsspec.filesystem("gs")
    config = {"connect_timeout": CONNECT_TIMEOUT_S, "retries": {"max_attempts": 3}}
    client = {"endpoint_url": endpoint_url} if endpoint_url else {}
    return fsspec.filesystem("s3", config_kwargs=config, client_kwargs=client)


def filesystem(scheme: str):
    """The fsspec filesystem of `scheme` at the environment's endpoint, after checking
    that the endpoint answers (`StorageError` naming it otherwise)."""
    ep = endpoint(scheme)
    why = _reachable(ep or _default_endpoint(scheme))
    if why is not None:
        raise StorageError(f"{scheme}:// endpoint {ep or _default_endpoint(scheme)} "
                           f"unreachable ({why})")  # fmt: skip
    return _filesystem(scheme, ep)


def _describe(url: str, err: Exception) -> str:
    """Why an operation on `url` failed, in a few words."""
    text = f"{type(err).__name__}: {err}".replace("\n", " ")
    low = text.lower()
    if any(
        s in low
        for s in (
            "403",
            "401",
            "accessdenied",
            "access denied",
            "forbidden",
            "invalidaccesskeyid",
            "signaturedoesnotmatch",
            "permission",
        )
    ):
        return f"{url}: access denied (credentials refused): {text[:200]}"  # fmt: skip
    if "nosuchbucket" in low or "bucket does not exist" in low:
        return f"{url}: bucket {bucket_url(url)} does not exist"
    return f"{url}: {text[:300]}"


@contextlib.contextmanager
def _errors(url: str):
    """Library exceptions on `url` as a StorageError (one line naming it); a missing
    object stays a FileNotFoundError, with the URL, unless its bucket is missing."""
    try:
        yield
    except (StorageError, IsADirectoryError, NotADirectoryError, FileExistsError):
        raise
    except FileNotFoundError as e:
        if not _bucket_exists(url):
            raise StorageError(f"{url}: bucket {bucket_url(url)} does not exist") from None
        raise FileNotFoundError(f"{url}: no such object") from e
    except Exception as e:  # noqa: BLE001 - gcsfs / botocore raise many types
        raise StorageError(_describe(url, e)) from None


def bucket_url(url: str) -> str:
    scheme, rest = str(url).split("://", 1)
    return f"{scheme}://{rest.split('/', 1)[0]}"


def _bucket_exists(url: str) -> bool:
    scheme, rest = str(url).split("://", 1)
    bucket = rest.split("/", 1)[0]
    fs = filesystem(scheme)
    try:
        if scheme == "s3":
            fs.call_s3("head_bucket", Bucket=bucket)
            return True
        fs.ls(bucket)
        return True
    except FileNotFoundError:
        return False
    except Exception as e:  # noqa: BLE001 - see _errors
        raise StorageError(_describe(bucket_url(url), e)) from None


def check_bucket(p) -> None:
    """A StorageError when `p` is a URL whose bucket does not exist; nothing otherwise."""
    if is_url(p) and not _bucket_exists(str(p)):
        raise StorageError(f"{p}: bucket {bucket_url(str(p))} does not exist")


# ----------------------------------------------------------------------------- URLPath


class URLPath:
    """A gs:// or s3:// object or prefix, with the part of pathlib's API the readers and
    writers use. Pure parts (name, parent, /) cost nothing; the others are requests."""

    __slots__ = ("scheme", "key")

    def __init__(self, url: str):
        scheme, sep, rest = str(url).partition("://")
        if not sep or scheme not in SCHEMES:
            raise ValueError(f"{url!r} is not a {' / '.join(SCHEMES)} URL")
        key = posixpath.normpath(rest.strip("/")) if rest.strip("/") else ""
        if not key:
            raise StorageError(f"{url}: no bucket in the URL")
        self.scheme, self.key = scheme, key

    # pure parts
    def __str__(self) -> str:
        return f"{self.scheme}://{self.key}"

    def __repr__(self) -> str:
        return f"URLPath({str(self)!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, URLPath) and str(self) == str(other)

    def __lt__(self, other) -> bool:
        return str(self) < str(other)

    def __hash__(self) -> int:
        return hash(str(self))

    def __truediv__(self, part) -> URLPath:
        return URLPath(f"{self}/{part}")

    @property
    def name(self) -> str:
        return posixpath.basename(self.key)

    @property
    def stem(self) -> str:
        return pathlib.PurePosixPath(self.name).stem

    @property
    def suffix(self) -> str:
        return pathlib.PurePosixPath(self.name).suffix

    @property
    def parent(self) -> URLPath:
        head = posixpath.dirname(self.key)
        return URLPath(f"{self.scheme}://{head}") if head else self

    def with_name(self, name: str) -> URLPath:
        return self.parent / name

    def with_suffix(self, suffix: str) -> URLPath:
        return self.with_name(str(pathlib.PurePosixPath(self.name).with_suffix(suffix)))

    def absolute(self) -> URLPath:
        return self

    resolve = expanduser = absolute

    # requests
    @property
    def fs(self):
        return filesystem(self.scheme)

    def exists(self) -> bool:
        with _errors(str(self)):
            return bool(self.fs.exists(self.key))

    def is_file(self) -> bool:
        with _errors(str(self)):
            return bool(self.fs.isfile(self.key))

    def is_dir(self) -> bool:
        with _errors(str(self)):
            return bool(self.fs.isdir(self.key))

    def stat(self) -> os.stat_result:
        with _errors(str(self)):
            info = self.fs.info(self.key)
        if info.get("type") == "directory":
            raise IsADirectoryError(f"{self}: a prefix, not an object")
        size = int(info["size"])
        return os.stat_result((0o100644, 0, 0, 1, 0, 0, size, 0, 0, 0))

    def iterdir(self) -> Iterator[URLPath]:
        with _errors(str(self)):
            keys = self.fs.ls(self.key, detail=False)
        for k in sorted(keys):
            if k.rstrip("/") != self.key:
                yield URLPath(f"{self.scheme}://{k.rstrip('/')}")

    def glob(self, pattern: str) -> Iterator[URLPath]:
        with _errors(str(self)):
            keys = self.fs.glob(f"{self.key}/{pattern}")
        for k in sorted(keys):
            yield URLPath(f"{self.scheme}://{k}")

    def rglob(self, pattern: str) -> Iterator[URLPath]:
        """Objects (not prefixes) under this prefix whose name matches `pattern`."""
        with _errors(str(self)):
            keys = self.fs.find(self.key)
        for k in sorted(keys):
            if fnmatch.fnmatch(posixpath.basename(k), pattern):
                yield URLPath(f"{self.scheme}://{k}")

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        del parents, exist_ok  # no folders in object storage; the bucket must exist
        check_bucket(self)

    def read_bytes(self, one_request: bool = False) -> bytes:
        """The object's bytes; `one_request`: a single GET (s3fs otherwise asks for the
        size first, to split a large object's download into concurrent ranges)."""
        kw = {"max_concurrency": 1} if one_request and self.scheme == "s3" else {}
        with _errors(str(self)):
            return self.fs.cat_file(self.key, **kw)

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_bytes(self, data: bytes) -> int:
        with _errors(str(self)):
            self.fs.pipe_file(self.key, bytes(data))
        return len(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> int:
        return self.write_bytes(text.encode(encoding))

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            with _errors(str(self)):
                self.fs.rm_file(self.key)
        except FileNotFoundError:
            if not missing_ok:
                raise

    def rmtree(self) -> None:
        with _errors(str(self)):
            if self.fs.exists(self.key):
                self.fs.rm(self.key, recursive=True)


# ----------------------------------------------------------------------------- functions


def fromfile(p, dtype) -> np.ndarray:
    """`np.fromfile` of a local file (unchanged speed), the object's bytes of a URL."""
    p = path(p)
    if isinstance(p, URLPath):
        return np.frombuffer(p.read_bytes(), dtype=dtype).copy()
    return np.fromfile(p, dtype=dtype)


class PartialRecordError(ValueError):
    """A file whose size is not a whole number of records (`nbytes`, `record`)."""

    def __init__(self, nbytes: int, record: int):
        super().__init__(f"{nbytes} bytes is not a multiple of {record}")
        self.nbytes, self.record = nbytes, record


def read_records(p, dtype, record: int) -> np.ndarray:
    """The file at `p` as a flat `dtype` array, its size checked to be a multiple of
    `record` bytes first (PartialRecordError; FileNotFoundError / IsADirectoryError when
    there is no such file). Locally a stat, then `np.fromfile`; on a URL one request for
    the object's bytes, whose length is checked: no metadata request, which a process
    without the listing cache (a loader's worker) would pay per file."""
    p = path(p)
    if isinstance(p, URLPath):
        data = p.read_bytes(one_request=True)
        if len(data) % record:
            raise PartialRecordError(len(data), record)
        return np.frombuffer(data, dtype=dtype).copy()
    nbytes = size(p)
    if nbytes % record:
        raise PartialRecordError(nbytes, record)
    return np.fromfile(p, dtype=dtype)


def tofile(array: np.ndarray, p) -> None:
    """`array.tofile` locally (unchanged speed), one upload of its bytes on a URL."""
    p = path(p)
    if isinstance(p, URLPath):
        p.write_bytes(np.ascontiguousarray(array).tobytes())
    else:
        array.tofile(p)


def size(p) -> int:
    """Bytes of a file or object (FileNotFoundError when there is none, IsADirectoryError
    for a folder)."""
    p = path(p)
    st = p.stat()
    if not isinstance(p, URLPath) and not stat_lib.S_ISREG(st.st_mode):
        raise IsADirectoryError(f"{p}: not a file")
    return st.st_size


def sizes(folders) -> dict[str, int]:
    """{str(path): bytes} of the files directly in each folder: one listing per folder,
    the folders listed in parallel (no request per file on a bucket). A missing folder
    lists nothing."""
    from concurrent.futures import ThreadPoolExecutor

    def one(folder) -> dict[str, int]:
        folder = path(folder)
        if isinstance(folder, URLPath):
            with _errors(str(folder)):
                try:
                    entries = folder.fs.ls(folder.key, detail=True)
                except FileNotFoundError:
                    return {}
            return {f"{folder.scheme}://{e['name'].rstrip('/')}": int(e.get("size") or 0)
                    for e in entries if e.get("type") == "file"}  # fmt: skip
        try:
            with os.scandir(folder) as it:
                return {str(folder / e.name): e.stat().st_size for e in it if e.is_file()}
        except FileNotFoundError:
            return {}

    out: dict[str, int] = {}
    with ThreadPoolExecutor(max_workers=8) as pool:
        for d in pool.map(one, sorted(folders, key=str)):
            out.update(d)
    return out


def write_bytes(p, data: bytes) -> None:
    """The whole of `data` at `p` or nothing: locally a temporary file renamed over it,
    on a URL one upload (an object appears complete or not at all)."""
    p = path(p)
    if isinstance(p, URLPath):
        p.write_bytes(data)
        return
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, p)


def write_text(p, text: str) -> None:
    write_bytes(p, text.encode("utf-8"))


def makedirs(p) -> None:
    path(p).mkdir(parents=True, exist_ok=True)


def glob(pattern: str) -> list:
    """Files a glob names (`**` recursive), sorted: local or on a URL."""
    if not is_url(pattern):
        import glob as glob_lib

        return sorted(pathlib.Path(p) for p in glob_lib.glob(pattern, recursive=True))
    base = URLPath(pattern)
    with _errors(str(pattern)):
        keys = base.fs.glob(base.key)
    return sorted(URLPath(f"{base.scheme}://{k}") for k in keys)


def upload_tree(local: str | os.PathLike, url: URLPath) -> list[URLPath]:
    """Every file under the local folder `local` to the same names under `url`."""
    local = pathlib.Path(local)
    done = []
    for f in sorted(local.rglob("*")):
        if f.is_file():
            target = url / f.relative_to(local).as_posix()
            target.write_bytes(f.read_bytes())
            done.append(target)
    return done


def download_tree(url: URLPath, local: str | os.PathLike) -> None:
    """Every object under `url` to the same names under the local folder `local`."""
    local = pathlib.Path(local)
    prefix = url.key + "/"
    for obj in url.rglob("*"):
        target = local / obj.key[len(prefix) :]
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(obj.read_bytes())


@contextlib.contextmanager
def local_copy(p) -> Iterator[pathlib.Path]:
    """A local path with the content of `p`: `p` itself when local, else a temporary copy
    of the object (or of every object under the prefix), removed afterwards. For readers
    that need a real file (torch.load, safetensors, yaml)."""
    p = path(p)
    if not isinstance(p, URLPath):
        yield p
        return
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="rangeformer-"))
    try:
        if p.is_file():
            (tmp / p.name).write_bytes(p.read_bytes())
        else:
            download_tree(p, tmp / p.name)
        yield tmp / p.name
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
