"""How text is kept in the store: UTF-8, compressed with Zstandard, and named by SHA-256.

Measured on the generated corpus (docs/performance.md, "How to keep the text"): level 3
leaves 0.37–0.43 of a task's canonical JSON and source at about 20 µs per task, where zlib
leaves 0.35–0.39 at about 120 µs. The frames carry their content size, so unpacking needs
no limit guess; a row that does not unpack is reported as a corrupt store, never a crash.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from taskkb.errors import TaskKBError

LEVEL = 3
_local = threading.local()  # compressor objects are not safe to share between threads


def _codecs():
    import zstandard

    pair = getattr(_local, "codecs", None)
    if pair is None:
        pair = _local.codecs = (zstandard.ZstdCompressor(level=LEVEL),
                                zstandard.ZstdDecompressor())
    return pair


def pack(text: str) -> bytes:
    """``text`` compressed, as stored."""
    return _codecs()[0].compress(text.encode("utf-8"))


def pack_utf8(raw: bytes) -> bytes:
    """:func:`pack` of the text whose UTF-8 bytes are ``raw`` (when they are at hand)."""
    return _codecs()[0].compress(raw)


@dataclass(frozen=True, slots=True)
class PackedText:
    """A source text with its content address, size and stored form, made where the text
    is read (an ingest's worker processes) rather than by the process that writes."""

    text: str
    hash: str  # text_hash(text)
    size: int  # bytes of its UTF-8
    data: bytes  # pack(text)

    @classmethod
    def of(cls, text: str) -> PackedText:
        import hashlib

        raw = text.encode("utf-8")
        return cls(text, hashlib.sha256(raw).hexdigest(), len(raw), pack_utf8(raw))


def unpack(data: bytes | memoryview) -> str:
    """The text of :func:`pack`'s bytes."""
    import zstandard

    try:
        return _codecs()[1].decompress(bytes(data)).decode("utf-8")
    except (zstandard.ZstdError, UnicodeDecodeError) as exc:
        raise TaskKBError(f"corrupt text in the store: {exc}") from None


def text_hash(text: str) -> str:
    """SHA-256 (hex) of the UTF-8 text: a source's content address."""
    import hashlib

    return hashlib.sha256(text.encode("utf-8")).hexdigest()
