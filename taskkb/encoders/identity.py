"""Model identity (name, dimension, weight checksum) and the on-disk checksum cache.

Also the guard used before a model is fetched over the network (gensim-data, TF Hub): it
fails fast with a ``ModelError`` when the host cannot be resolved, and bounds every socket
operation of the download with a timeout.

The checksum rule (also in docs/models.md):

* one weight file: the SHA-256 hex digest of its bytes (what ``sha256sum FILE`` prints);
* several files: the SHA-256 hex digest of their ``sha256sum``-style manifest, i.e. of the
  text ``"<sha256>  <name>\\n"`` for each file in the model's fixed order (a SavedModel
  directory: every regular file, sorted by its path relative to the directory).

Hashing the 84 MB default model on every CLI start would cost ~0.2 s, so per-file digests
are cached in ``checksums.json`` under ``platformdirs.user_cache_dir("taskkb")``, or under
``$TASKKB_CACHE_DIR`` when set. An entry is keyed by the file's absolute path and is only
trusted while its size and ``st_mtime_ns`` still match; anything malformed is ignored. The
cache is plain JSON and is never unpickled.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import threading
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taskkb.errors import ModelError

CACHE_ENV = "TASKKB_CACHE_DIR"
OFFLINE_ENV = "TASKKB_OFFLINE"
NET_TIMEOUT_ENV = "TASKKB_NET_TIMEOUT"
DEFAULT_NET_TIMEOUT = 10.0
CACHE_FILE = "checksums.json"
_CACHE_VERSION = 1
_MAX_ENTRIES = 512
_HEX64 = re.compile(r"[0-9a-f]{64}")


@dataclass(frozen=True)
class ModelIdentity:
    """What produced a vector: recorded with every stored vector."""

    name: str
    dim: int
    checksum: str

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict with the keys ``name``, ``dim`` and ``checksum``."""
        return {"name": self.name, "dim": self.dim, "checksum": self.checksum}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelIdentity:
        """The inverse of :meth:`as_dict`; a malformed dict raises ``ModelError``."""
        try:
            name, dim, checksum = data["name"], data["dim"], data["checksum"]
        except (KeyError, TypeError) as exc:
            raise ModelError(f"malformed model identity: {data!r}") from exc
        if not isinstance(name, str) or not isinstance(checksum, str) or type(dim) is not int:
            raise ModelError(f"malformed model identity: {data!r}")
        return cls(name, dim, checksum)


def cache_dir() -> Path:
    """The taskkb cache directory: ``$TASKKB_CACHE_DIR`` or the platform's user cache dir."""
    override = os.environ.get(CACHE_ENV)
    if override:
        return Path(override).expanduser()
    from taskkb.location import user_dir

    return user_dir("cache")


def write_cache_file(path: Path, parts: Iterable[bytes], prefix: str) -> None:
    """Replace the cache file ``path`` by the bytes of ``parts``, atomically (a temporary
    file beside it, then a rename); an unwritable cache directory is silently skipped."""
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                for part in parts:
                    fh.write(part)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    except OSError:
        pass


def _read_cache(path: Path) -> dict[str, dict[str, Any]]:
    """The valid entries of the cache file; a missing or corrupt file yields ``{}``."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != _CACHE_VERSION:
        return {}
    files = data.get("files")
    if not isinstance(files, dict):
        return {}
    good: dict[str, dict[str, Any]] = {}
    for key, entry in files.items():
        if (
            isinstance(entry, dict)
            and type(entry.get("size")) is int
            and type(entry.get("mtime_ns")) is int
            and isinstance(entry.get("sha256"), str)
            and _HEX64.fullmatch(entry["sha256"])
        ):
            good[key] = entry
    return good


def _write_cache(path: Path, entries: dict[str, dict[str, Any]]) -> None:
    """Atomically replace the cache file; an unwritable cache dir is silently skipped."""
    if len(entries) > _MAX_ENTRIES:  # keep the newest insertions
        entries = dict(list(entries.items())[-_MAX_ENTRIES:])
    text = json.dumps({"version": _CACHE_VERSION, "files": entries}, indent=0)
    write_cache_file(path, [text.encode("utf-8")], ".checksums-")


def _hash_file(path: Path) -> str:
    import hashlib  # (here: a process that finds every checksum cached loads no OpenSSL)

    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 hex of one file, served from the cache while (path, size, mtime_ns) match."""
    return file_sha256_many([path])[0]


def file_sha256_many(paths: Iterable[str | os.PathLike[str]]) -> list[str]:
    """SHA-256 hex of each file, reading and writing the cache file at most once."""
    cache_path = cache_dir() / CACHE_FILE
    entries = _read_cache(cache_path)
    digests, dirty = _file_digests(paths, entries)
    if dirty:
        _write_cache(cache_path, entries)
    return digests


def _file_digests(paths: Iterable[str | os.PathLike[str]], entries: dict[str, dict[str, Any]]
                  ) -> tuple[list[str], bool]:
    """Each file's digest from ``entries`` while (path, size, mtime_ns) match, else read
    and put there; and whether ``entries`` changed."""
    digests: list[str] = []
    dirty = False
    for p in paths:
        abspath = Path(p).absolute()
        key = str(abspath)
        try:
            st = abspath.stat()
        except OSError as exc:
            raise ModelError(f"cannot read model file {key}: {exc.strerror}") from exc
        entry = entries.get(key)
        if entry and entry["size"] == st.st_size and entry["mtime_ns"] == st.st_mtime_ns:
            digests.append(entry["sha256"])
            continue
        try:
            digest = _hash_file(abspath)
        except OSError as exc:
            raise ModelError(f"cannot read model file {key}: {exc.strerror}") from exc
        entries.pop(key, None)  # re-insert at the end: newest last
        entries[key] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        digests.append(digest)
        dirty = True
    return digests, dirty


_MANIFEST_KEY = "manifest:"  # a cache key: this prefix and the manifest's text itself


def manifest_checksum(named_files: Sequence[tuple[str, str | os.PathLike[str]]]) -> str:
    """Checksum of a model stored as ``(name, path)`` files, by the rule in the module doc.

    The manifest's own digest is cached too, under the manifest's text (so it is never
    stale): a process that finds everything cached hashes nothing and loads no OpenSSL."""
    if not named_files:
        raise ModelError("a model needs at least one weight file")
    cache_path = cache_dir() / CACHE_FILE
    entries = _read_cache(cache_path)
    digests, dirty = _file_digests((path for _, path in named_files), entries)
    if len(named_files) == 1:
        checksum = digests[0]
    else:
        manifest = "".join(f"{d}  {name}\n"
                           for (name, _), d in zip(named_files, digests, strict=True))
        raw = manifest.encode("utf-8")
        key = _MANIFEST_KEY + manifest
        entry = entries.get(key)
        if entry is not None and entry["size"] == len(raw):
            checksum = entry["sha256"]
        else:
            import hashlib

            checksum = hashlib.sha256(raw).hexdigest()
            entries.pop(key, None)
            entries[key] = {"size": len(raw), "mtime_ns": 0, "sha256": checksum}
            dirty = True
    if dirty:
        _write_cache(cache_path, entries)
    return checksum


def directory_files(root: str | os.PathLike[str]) -> list[tuple[str, Path]]:
    """Every regular file under ``root`` as ``(relative posix path, path)``, sorted by name."""
    base = Path(root)
    found = [
        (p.relative_to(base).as_posix(), p)
        for p in base.rglob("*")
        if p.is_file() and not p.is_symlink()
    ]
    return sorted(found)


def directory_checksum(root: str | os.PathLike[str]) -> str:
    """Checksum of every file in a model directory (e.g. a SavedModel), by the manifest rule."""
    files = directory_files(root)
    if not files:
        raise ModelError(f"model directory {root} holds no files")
    return manifest_checksum(files)


# --- fetching a model over the network ---------------------------------------------------


def net_timeout() -> float:
    """Seconds allowed for a host lookup and for each socket operation of a download."""
    raw = os.environ.get(NET_TIMEOUT_ENV, "")
    try:
        value = float(raw) if raw else DEFAULT_NET_TIMEOUT
    except ValueError:
        value = DEFAULT_NET_TIMEOUT
    return value if value > 0 else DEFAULT_NET_TIMEOUT


def _host_resolves(host: str, timeout: float) -> bool:
    """Whether ``host`` resolves within ``timeout`` s (the lookup runs in a daemon thread)."""
    result: list[bool] = []

    import socket

    def lookup() -> None:
        try:
            socket.getaddrinfo(host, 443, type=socket.SOCK_STREAM)
            result.append(True)
        except (OSError, UnicodeError):
            result.append(False)

    worker = threading.Thread(target=lookup, name=f"taskkb-resolve-{host}", daemon=True)
    worker.start()
    worker.join(timeout)
    return bool(result and result[0])


def require_online(host: str | None, what: str) -> float:
    """Fail fast with a one-line ``ModelError`` unless ``host`` can be reached for ``what``.

    Returns the socket timeout to use for the download. ``TASKKB_OFFLINE=1`` refuses
    without trying the network at all.
    """
    if os.environ.get(OFFLINE_ENV, "").strip().lower() in {"1", "true", "yes", "on"}:
        raise ModelError(f"{what} is not available locally and {OFFLINE_ENV} is set")
    timeout = net_timeout()
    if not host or not _host_resolves(host, timeout):
        raise ModelError(
            f"{what} is not available locally and cannot be downloaded: "
            f"{host or 'its host'} is unreachable (offline?)"
        )
    return timeout


@contextlib.contextmanager
def socket_timeout(seconds: float) -> Iterator[None]:
    """Set the process-wide default socket timeout for the duration of a download."""
    import socket

    old = socket.getdefaulttimeout()
    socket.setdefaulttimeout(seconds)
    try:
        yield
    finally:
        socket.setdefaulttimeout(old)


def one_line(exc: BaseException) -> str:
    """An exception's message squeezed to one line (for wrapping library errors)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."
