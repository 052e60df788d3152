"""Uploads: a multipart body read under limits while it streams, and archives unpacked in
memory without letting a member escape.

Limits (:class:`UploadLimits`) are checked as the bytes arrive: the whole body, each file,
the number of files and of form fields; past one, the request ends with 413 before the rest
is read. An archive (``.tar``, ``.tar.gz``/``.tgz``, ``.zip``) is unpacked in memory, never
on disk, and refused as a whole (400) when a member is an absolute path, goes up with
``..``, is a link, a device or a FIFO, or when it has too many members or unpacks to too
many bytes (a zip bomb: sizes are counted as members are read, not taken from headers).
Nothing here names a server-side path: an uploaded file's name is a label only.
"""

from __future__ import annotations

import io
import posixpath
import stat
import tarfile
import zipfile
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from taskkb.errors import TaskKBError
from taskkb.formats import DEFAULT_MAX_BYTES

if TYPE_CHECKING:
    from starlette.requests import Request

TREE_SUFFIXES = (".xml", ".json")
ARCHIVE_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".zip")


class TooLarge(Exception):
    """An upload over a limit: answered with 413."""


@dataclass(frozen=True)
class UploadLimits:
    """Bounds of one upload request.

    Attributes:
        max_total: bytes of the whole request body.
        max_file: bytes of one file (uploaded, or unpacked from an archive).
        max_files: files in one request, and members of one archive.
        max_unpacked: bytes an archive may unpack to, all members together.
        max_field: bytes of one plain form field.
        max_fields: plain form fields.
    """

    max_total: int = 64 * 1024 * 1024
    max_file: int = DEFAULT_MAX_BYTES
    max_files: int = 2_000
    max_unpacked: int = 256 * 1024 * 1024
    max_field: int = 64 * 1024
    max_fields: int = 32


@dataclass
class Part:
    """One part of a multipart body."""

    name: str
    filename: str | None
    data: bytearray = field(default_factory=bytearray)


@dataclass
class Form:
    """A parsed multipart body: plain fields and files (name, label, bytes)."""

    fields: dict[str, str]
    files: list[tuple[str, str, bytes]]


def label_of(filename: str) -> str:
    """The name an uploaded file is stored under: its last path component (a client's
    directories mean nothing here)."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1].strip()
    return base or "upload"


class _Collector:
    """python-multipart callbacks that keep the parts, checking the limits as data comes."""

    def __init__(self, limits: UploadLimits) -> None:
        self.limits = limits
        self.parts: list[Part] = []
        self._field = b""
        self._value = b""
        self._headers: dict[bytes, bytes] = {}
        self._current: Part | None = None
        self.files = 0
        self.fields = 0

    def on_part_begin(self) -> None:
        self._headers = {}
        self._current = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[self._field.strip().lower()] = self._value.strip()
        self._field, self._value = b"", b""

    def on_headers_finished(self) -> None:
        from python_multipart.multipart import parse_options_header

        _, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        raw = options.get(b"filename")
        filename = raw.decode("utf-8", "replace") if raw is not None else None
        if filename is not None:
            self.files += 1
            if self.files > self.limits.max_files:
                raise TooLarge(f"more than {self.limits.max_files:,} files in one upload")
        else:
            self.fields += 1
            if self.fields > self.limits.max_fields:
                raise TooLarge(f"more than {self.limits.max_fields} form fields")
        self._current = Part(name, filename)
        self.parts.append(self._current)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self._current
        if part is None:
            return
        part.data += data[start:end]
        if part.filename is not None and len(part.data) > self.limits.max_file:
            raise TooLarge(f"{label_of(part.filename)}: over the {self.limits.max_file:,}-byte "
                           "limit of one file")
        if part.filename is None and len(part.data) > self.limits.max_field:
            raise TooLarge(f"form field {part.name!r} over {self.limits.max_field:,} bytes")

    def on_part_end(self) -> None:
        self._current = None


async def read_form(request: Request, limits: UploadLimits) -> Form:
    """The multipart body of a request, read under ``limits`` as it streams (see the module
    doc); :class:`TooLarge` past a limit, :class:`TaskKBError` for a malformed body."""
    from python_multipart import MultipartParser
    from python_multipart.exceptions import MultipartParseError
    from python_multipart.multipart import parse_options_header

    kind, options = parse_options_header(request.headers.get("content-type", ""))
    boundary = options.get(b"boundary")
    if kind != b"multipart/form-data" or not boundary:
        raise TaskKBError("an upload is a multipart/form-data body (e.g. curl -F file=@tree.xml)")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limits.max_total:
        raise TooLarge(f"the upload is over the {limits.max_total:,}-byte limit")
    collector = _Collector(limits)
    callbacks = {name: getattr(collector, name) for name in (
        "on_part_begin", "on_header_field", "on_header_value", "on_header_end",
        "on_headers_finished", "on_part_data", "on_part_end")}
    parser = MultipartParser(boundary, callbacks)  # type: ignore[arg-type]
    total = 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > limits.max_total:
                raise TooLarge(f"the upload is over the {limits.max_total:,}-byte limit")
            parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        raise TaskKBError(f"a malformed multipart body: {exc}") from None
    fields: dict[str, str] = {}
    files: list[tuple[str, str, bytes]] = []
    for part in collector.parts:
        if part.filename is None:
            try:
                fields[part.name] = part.data.decode("utf-8")
            except UnicodeDecodeError:
                raise TaskKBError(f"form field {part.name!r} is not UTF-8") from None
        else:
            files.append((part.name, label_of(part.filename), bytes(part.data)))
    return Form(fields, files)


def is_archive(label: str) -> bool:
    """Whether a file name says tar, tar.gz or zip."""
    return label.lower().endswith(ARCHIVE_SUFFIXES)


def member_name(name: str, archive: str) -> str:
    """An archive member's name, normalised; :class:`TaskKBError` when it would leave the
    archive (absolute, ``..``, a drive letter)."""
    clean = name.replace("\\", "/")
    if clean.startswith("/") or (len(clean) > 1 and clean[1] == ":"):
        raise TaskKBError(f"{archive}: member {name!r} is an absolute path: archive refused")
    parts = [p for p in clean.split("/") if p not in ("", ".")]
    if ".." in parts:
        raise TaskKBError(f"{archive}: member {name!r} goes up with '..': archive refused")
    return posixpath.join(*parts) if parts else ""


def unpack(label: str, data: bytes, limits: UploadLimits) -> list[tuple[str, bytes]]:
    """The tree files of an archive as ``(label/member, bytes)``, in member order (other
    members, such as a README, are skipped); see the module doc for what is refused."""
    lower = label.lower()
    if lower.endswith(".zip"):
        return _unzip(label, data, limits)
    return _untar(label, data, limits)


def _wanted(name: str) -> bool:
    return name.lower().endswith(TREE_SUFFIXES) and posixpath.basename(name) != "manifest.json"


def _untar(label: str, data: bytes, limits: UploadLimits) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    unpacked = 0
    try:
        with tarfile.open(fileobj=io.BytesIO(data), mode="r:*") as tar:
            for count, member in enumerate(tar, start=1):
                if count > limits.max_files:
                    raise TaskKBError(f"{label}: more than {limits.max_files:,} members: "
                                      "archive refused")
                name = member_name(member.name, label)
                if member.isdir():
                    continue
                if not member.isfile():
                    what = ("a link" if member.issym() or member.islnk() else
                            "a FIFO" if member.isfifo() else
                            "a device" if member.isdev() else "not a regular file")
                    raise TaskKBError(f"{label}: member {member.name!r} is {what}: archive "
                                      "refused")
                # Every member counts, read or skipped: skipping one decompresses it too.
                unpacked += member.size
                if unpacked > limits.max_unpacked:
                    raise TaskKBError(f"{label}: unpacks to more than {limits.max_unpacked:,} "
                                      "bytes: archive refused")
                if not _wanted(name):
                    continue
                if member.size > limits.max_file:
                    raise TaskKBError(f"{label}: member {name!r} is over the "
                                      f"{limits.max_file:,}-byte limit of one file")
                fh = tar.extractfile(member)
                body = fh.read(limits.max_file + 1) if fh is not None else b""
                if len(body) > limits.max_file:
                    raise TaskKBError(f"{label}: member {name!r} is over the "
                                      f"{limits.max_file:,}-byte limit of one file")
                out.append((f"{label}:{name}", body))
    except (tarfile.TarError, EOFError, OSError) as exc:
        raise TaskKBError(f"{label}: not a readable tar archive ({exc})") from None
    return out


def _unzip(label: str, data: bytes, limits: UploadLimits) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    unpacked = 0
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            if len(infos) > limits.max_files:
                raise TaskKBError(f"{label}: more than {limits.max_files:,} members: "
                                  "archive refused")
            for info in infos:
                name = member_name(info.filename, label)
                mode = info.external_attr >> 16  # Unix mode, when a Unix zip wrote one
                if info.is_dir():
                    continue
                if stat.S_IFMT(mode) and not stat.S_ISREG(mode):
                    what = "a link" if stat.S_ISLNK(mode) else "not a regular file"
                    raise TaskKBError(f"{label}: member {info.filename!r} is {what}: archive "
                                      "refused")
                if info.flag_bits & 0x1:
                    raise TaskKBError(f"{label}: member {name!r} is encrypted: archive refused")
                if not _wanted(name):
                    continue
                if info.file_size > limits.max_file:
                    raise TaskKBError(f"{label}: member {name!r} is over the "
                                      f"{limits.max_file:,}-byte limit of one file")
                with zf.open(info) as fh:  # sizes counted as read: headers can lie
                    body = fh.read(limits.max_file + 1)
                if len(body) > limits.max_file:
                    raise TaskKBError(f"{label}: member {name!r} is over the "
                                      f"{limits.max_file:,}-byte limit of one file")
                unpacked += len(body)
                if unpacked > limits.max_unpacked:
                    raise TaskKBError(f"{label}: unpacks to more than {limits.max_unpacked:,} "
                                      "bytes: archive refused")
                out.append((f"{label}:{name}", body))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError,
            NotImplementedError) as exc:
        raise TaskKBError(f"{label}: not a readable zip archive ({exc})") from None
    return out
