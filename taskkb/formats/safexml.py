"""Hardened XML loading: bytes in, an lxml element out, or one clear :class:`FormatError`.

Everything that reaches lxml has passed these checks first:

* size: at most ``limits.max_bytes`` bytes (files are read with a bounded ``read``);
* encoding: UTF-8 (optionally with a BOM), or a declared US-ASCII / ISO-8859-1; the bytes are
  decoded strictly with the declared encoding first, so a declaration that lies is caught;
  UTF-16/32 and NUL bytes are refused (BehaviorTree.CPP's tinyxml2 reads UTF-8 only);
* no DTD at all: a ``<!DOCTYPE`` in the prolog is refused before parsing, so there is no
  entity to expand (billion laughs) and no external entity or DTD to fetch (XXE).

Comments are read as BehaviorTree.CPP's tinyxml2 reads them: a comment runs from ``<!--`` to
the first ``-->``, and ``--`` inside it (which XML 1.0, and so libxml2, forbids) is accepted.
:func:`relax_comments` makes such comments well-formed before lxml sees the bytes, in one
linear pass that changes only ``-`` bytes inside comments into spaces (same length, same
lines; CDATA sections and processing instructions are skipped whole). Comments are dropped
by the parser anyway; the stored source text keeps them as written. Likewise tinyxml2 reads
a ``<`` inside an attribute value: when libxml2 refuses one, :func:`escape_lt_in_attributes`
writes each such ``<`` as ``&lt;`` and the text is parsed again (same value, same lines).

lxml then parses with ``resolve_entities=False, no_network=True, load_dtd=False,
dtd_validation=False, huge_tree=False`` (libxml2's own depth and text-size limits stay on), and
XInclude is never processed. The tree's depth is checked against ``limits.max_depth``.
"""

from __future__ import annotations

import os
import re
import stat
import threading

from lxml import etree

from taskkb.errors import FormatError
from taskkb.formats import DEFAULT_LIMITS, FormatLimits

# Encodings whose bytes we can check strictly before lxml decodes them the same way.
_ENCODINGS = {
    "utf-8": "utf-8",
    "utf8": "utf-8",
    "us-ascii": "ascii",
    "ascii": "ascii",
    "iso-8859-1": "latin-1",
    "iso8859-1": "latin-1",
    "latin-1": "latin-1",
    "latin1": "latin-1",
}
_DECL = re.compile(rb"^(?:\xef\xbb\xbf)?<\?xml\s[^>]*?\?>", re.DOTALL)
_DECL_ENCODING = re.compile(rb"""\sencoding\s*=\s*(["'])([A-Za-z0-9._:-]*)\1""")
_BOMS = (
    (b"\x00\x00\xfe\xff", "UTF-32"),
    (b"\xff\xfe\x00\x00", "UTF-32"),
    (b"\xfe\xff", "UTF-16"),
    (b"\xff\xfe", "UTF-16"),
)


def one_line(text: str, limit: int = 160) -> str:
    """Collapse white space and shorten, so that an error stays on one line."""
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


def _line_of(data: bytes, offset: int) -> int:
    return data.count(b"\n", 0, offset) + 1


def read_bounded(path: str | os.PathLike[str], limits: FormatLimits = DEFAULT_LIMITS) -> bytes:
    """The bytes of a regular file of at most ``limits.max_bytes`` bytes, else FormatError.

    Anything but a regular file is refused before it is opened (opening a FIFO, a socket or
    a terminal has effects of its own). The file is then opened non-blocking and checked
    again on what was opened, and read with plain ``os.read`` calls: no Python file object.
    """
    source = str(path)
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise FormatError("not a regular file", source)
        fd = os.open(path, os.O_RDONLY | _O_NONBLOCK | _O_NOCTTY | _O_CLOEXEC)
    except FileNotFoundError:
        raise FormatError("no such file", source) from None
    except OSError as exc:
        raise FormatError(f"cannot read: {exc.strerror or exc}", source) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # replaced between the two looks
            raise FormatError("not a regular file", source)
        if st.st_size > limits.max_bytes:
            raise FormatError(
                f"file is {st.st_size} bytes, more than the limit of {limits.max_bytes}",
                source,
            )
        # Ask for what the file holds and one byte more (not the limit: a 16 MiB buffer per
        # small file is what made reads slow); a file that grew meanwhile is read on up to
        # the limit.
        parts: list[bytes] = []
        total = 0
        ask = st.st_size + 1
        while total <= limits.max_bytes:
            block = os.read(fd, min(ask, limits.max_bytes + 1 - total))
            if not block:
                break
            parts.append(block)
            total += len(block)
            ask = _READ_ON  # EOF expected; a file that grew is read on in blocks
    except OSError as exc:
        raise FormatError(f"cannot read: {exc.strerror or exc}", source) from None
    finally:
        os.close(fd)
    data = parts[0] if len(parts) == 1 else b"".join(parts)  # b"" for an empty file
    if len(data) > limits.max_bytes:
        raise FormatError(f"file is larger than the limit of {limits.max_bytes} bytes", source)
    return data


def check_bytes(data: bytes, source: str, limits: FormatLimits) -> None:
    """Size, NUL bytes and UTF-16/32 checks shared by the XML and JSON readers."""
    if len(data) > limits.max_bytes:
        raise FormatError(
            f"input is {len(data)} bytes, more than the limit of {limits.max_bytes}", source
        )
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise FormatError(f"{name} text is not supported: save the file as UTF-8", source, 1)
    nul = data.find(b"\x00")
    if nul >= 0:
        raise FormatError(
            f"NUL byte at offset {nul}: binary data, or UTF-16/UTF-32 text (only UTF-8 is read)",
            source,
            _line_of(data, nul),
        )


def decode_strict(data: bytes, encoding: str, label: str, source: str) -> str:
    """Decode or raise a FormatError naming the first bad byte and its line."""
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        bad = data[exc.start : exc.start + 1].hex()
        raise FormatError(
            f"not valid {label}: byte 0x{bad} at offset {exc.start}",
            source,
            _line_of(data, exc.start),
        ) from None


def _declared_encoding(data: bytes, source: str) -> tuple[str, str]:
    """(Python codec, label) for the bytes, from the XML declaration; UTF-8 by default."""
    decl = _DECL.match(data[:1024])
    if not decl:
        return "utf-8", "UTF-8"
    enc = _DECL_ENCODING.search(decl.group(0))
    if not enc:
        return "utf-8", "UTF-8"
    label = enc.group(2).decode("ascii", "replace")
    codec = _ENCODINGS.get(label.lower())
    if codec is None:
        raise FormatError(
            f"declared encoding {label!r} is not supported (UTF-8, US-ASCII or ISO-8859-1)",
            source,
            1,
        )
    if data.startswith(b"\xef\xbb\xbf") and codec != "utf-8":
        raise FormatError(f"declared encoding {label!r} but the file starts with a UTF-8 BOM",
                          source, 1)
    return codec, label


def _skip_prolog(text: str, source: str) -> None:
    """Refuse a DOCTYPE (any DTD) in the prolog, before lxml sees it."""
    i = 1 if text.startswith("\ufeff") else 0
    n = len(text)
    while i < n:
        ch = text[i]
        if ch in " \t\r\n":
            i += 1
            continue
        if text.startswith("<?", i):
            end = text.find("?>", i + 2)
            if end < 0:
                return  # lxml reports the syntax error
            i = end + 2
        elif text.startswith("<!--", i):
            end = text.find("-->", i + 4)
            if end < 0:
                return
            i = end + 3
        elif text.startswith("<!", i):
            if text[i + 2 : i + 9].upper() == "DOCTYPE":
                raise FormatError(
                    "a DOCTYPE (DTD) is not allowed: entities and external DTDs are refused",
                    source,
                    text.count("\n", 0, i) + 1,
                )
            return
        else:
            return


# What can hold a "<!--" that does not open a comment: CDATA sections and processing
# instructions (an attribute value cannot hold "<" in well-formed XML, and a DOCTYPE is refused).
_MARKUP = re.compile(rb"<!--|<!\[CDATA\[|<\?")
_MARKUP_END = {b"<!--": b"-->", b"<![CDATA[": b"]]>", b"<?": b"?>"}


def relax_comments(raw: bytes) -> bytes:
    """The bytes with every comment made acceptable to libxml2, as tinyxml2 reads it.

    tinyxml2 ends a comment at the first ``-->`` and allows ``--`` (and a last ``-``) inside
    it; XML 1.0 does not. Each ``-`` that follows another ``-`` in a comment's text, and a
    ``-`` that ends it, becomes a space: the length, the lines and the columns stay, and
    nothing outside comments changes. Linear: each part of the text is looked at once. An
    unclosed comment, CDATA section or PI ends the pass (lxml reports it). The delimiters
    are ASCII, so this holds for UTF-8, US-ASCII and ISO-8859-1 bytes alike.
    """
    if b"<!--" not in raw:
        return raw
    pieces: list[bytes] = []
    done = 0  # raw[:done] is in pieces
    pos = 0
    search = _MARKUP.search
    while True:
        m = search(raw, pos)
        if m is None:
            break
        opener = m.group(0)
        start = m.end()
        end = raw.find(_MARKUP_END[opener], start)
        if end < 0:
            break
        if opener == b"<!--":
            body = raw[start:end]
            if b"--" in body or body.endswith(b"-"):
                pieces.append(raw[done:start])
                pieces.append(_relaxed(body))
                done = end
        pos = end + len(_MARKUP_END[opener])
    if not pieces:
        return raw
    pieces.append(raw[done:])
    return b"".join(pieces)


_HYPHEN_RUN = re.compile(rb"-{2,}")


def _relaxed(body: bytes) -> bytes:
    """A comment's text with no ``--`` and no last ``-`` (runs keep their first ``-``)."""
    out = _HYPHEN_RUN.sub(lambda m: b"-" + b" " * (len(m.group(0)) - 1), body)
    return out[:-1] + b" " if out.endswith(b"-") else out


# A start tag's name, then one attribute at a time (anchored matches: linear, no backtracking).
_TAG_NAME = re.compile(rb"[^\s/>!?<]+")
_ATTRIBUTE = re.compile(rb"""\s+[^\s=/>]+\s*=\s*("[^"]*"|'[^']*')""")
_TAG_CLOSE = re.compile(rb"\s*/?>")
_UNESCAPED_LT = "Unescaped '<' not allowed in attributes values"


def escape_lt_in_attributes(raw: bytes) -> bytes:
    """The bytes with each ``<`` inside a quoted attribute value written ``&lt;``.

    tinyxml2 reads an attribute value up to its closing quote, ``<`` included; XML 1.0 (and
    libxml2) requires ``&lt;``. So the value read is the same ``<``. One pass over the markup:
    comments, CDATA sections and PIs are skipped whole; a start tag that is not a name and
    quoted attributes ends the pass there (lxml reports what is wrong). Lines do not change
    (columns after such a ``<`` move by three).
    """
    pieces: list[bytes] = []
    done = pos = 0
    n = len(raw)
    while True:
        at = raw.find(b"<", pos)
        if at < 0 or at + 1 >= n:
            break
        closer = next((end for opener, end in _MARKUP_END.items()
                       if raw.startswith(opener, at)), None)
        if closer is not None:
            end = raw.find(closer, at + 2)
            if end < 0:
                break
            pos = end + len(closer)
            continue
        if raw[at + 1] in b"/!":  # an end tag (or a DOCTYPE, refused before this)
            pos = at + 2
            continue
        name = _TAG_NAME.match(raw, at + 1)
        if name is None:
            break
        pos = name.end()
        while (attr := _ATTRIBUTE.match(raw, pos)) is not None:
            value_start, value_end = attr.span(1)
            if b"<" in raw[value_start:value_end]:
                pieces.append(raw[done:value_start])
                pieces.append(raw[value_start:value_end].replace(b"<", b"&lt;"))
                done = value_end
            pos = attr.end()
        close = _TAG_CLOSE.match(raw, pos)
        if close is None:
            break
        pos = close.end()
    if not pieces:
        return raw
    pieces.append(raw[done:])
    return b"".join(pieces)


_PARSERS = threading.local()


def _parser() -> etree.XMLParser:
    """This thread's hardened parser (made once: making one costs a fifth of a parse;
    lxml parsers may be reused, not shared between threads)."""
    parser = getattr(_PARSERS, "parser", None)
    if parser is None:
        parser = _PARSERS.parser = _new_parser()
    return parser


def _new_parser() -> etree.XMLParser:
    return etree.XMLParser(
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_comments=True,
        remove_pis=True,
        remove_blank_text=True,  # white space between elements: a third of the parse time
        collect_ids=False,
    )


_READ_ON = 65536
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_O_NOCTTY = getattr(os, "O_NOCTTY", 0)
_LXML_LOCATION = re.compile(r",\s*line \d+, column \d+\s*$")


def parse_xml(
    data: bytes | str, source: str, limits: FormatLimits = DEFAULT_LIMITS
) -> etree._Element:
    """Parse XML text safely and return its document element (comments and PIs removed)."""
    if isinstance(data, str):
        # A str carries no byte encoding: drop a declared one, then read it as UTF-8.
        raw = data.encode("utf-8", "surrogatepass")
        decl = _DECL.match(raw[:1024])
        if decl:
            raw = _DECL_ENCODING.sub(b"", decl.group(0)) + raw[decl.end() :]
    else:
        raw = bytes(data)
    check_bytes(raw, source, limits)
    codec, label = _declared_encoding(raw, source)
    text = decode_strict(raw, codec, label, source)
    if not text.strip():
        raise FormatError("empty file: not XML", source)
    _skip_prolog(text, source)
    try:
        relaxed = relax_comments(raw)
        try:
            root = etree.fromstring(relaxed, _parser())
        except etree.XMLSyntaxError as first:
            # tinyxml2 reads a "<" in an attribute value; read it too (only then: the
            # common case pays nothing).
            if _UNESCAPED_LT not in (first.msg or ""):
                raise
            escaped = escape_lt_in_attributes(relaxed)
            if escaped is relaxed:
                raise
            root = etree.fromstring(escaped, _parser())
    except etree.XMLSyntaxError as exc:
        msg = one_line(_LXML_LOCATION.sub("", exc.msg or "syntax error"))
        if "Excessive depth" in msg:
            msg = "XML nested too deeply (libxml2 refuses more than 255 levels)"
        elif "Start tag expected" in msg or "Document is empty" in msg:
            msg = f"not XML ({msg})"
        else:
            msg = f"malformed XML: {msg}"
        raise FormatError(msg, source, exc.lineno or None) from None
    except (ValueError, MemoryError) as exc:  # lxml raises ValueError on a few encodings
        raise FormatError(f"malformed XML: {exc}", source) from None
    docinfo = root.getroottree().docinfo
    if docinfo.internalDTD is not None or docinfo.externalDTD is not None:
        raise FormatError("a DOCTYPE (DTD) is not allowed", source, 1)
    _check_depth(root, source, limits, raw.count(b"<"))
    return root


LIBXML2_MAX_DEPTH = 256  # libxml2's own nesting limit when huge_tree is off


def _check_depth(root: etree._Element, source: str, limits: FormatLimits,
                 most: int | None = None) -> None:
    """Element nesting and element count within limits (iterative: no recursion).

    ``most`` bounds the element count from above (the number of ``<`` in the text)."""
    if limits.max_depth >= LIBXML2_MAX_DEPTH:
        # libxml2 already refused anything deeper (without huge_tree it stops at 256
        # levels): only the count is left to check, at C speed.
        if most is not None and most <= limits.max_nodes:
            return  # cannot hold more elements than it has "<"
        count = sum(1 for _ in root.iter())
        if count > limits.max_nodes:
            raise FormatError(
                f"more than {limits.max_nodes} elements (the node limit)", source, None
            )
        return
    count = 0
    stack: list[tuple[etree._Element, int]] = [(root, 1)]
    while stack:
        el, depth = stack.pop()
        count += 1
        if depth > limits.max_depth:
            raise FormatError(
                f"XML nested deeper than the limit of {limits.max_depth} levels",
                source,
                el.sourceline,
            )
        if count > limits.max_nodes:
            raise FormatError(
                f"more than {limits.max_nodes} elements (the node limit)", source, el.sourceline
            )
        stack.extend((child, depth + 1) for child in el)


def read_xml_file(path: str | os.PathLike[str], limits: FormatLimits = DEFAULT_LIMITS
                  ) -> etree._Element:
    """Read and parse one XML file safely."""
    return parse_xml(read_bounded(path, limits), str(path), limits)


def sniff(data: bytes) -> str | None:
    """``"xml"``, ``"json"`` or ``None`` from the first significant character."""
    head = data[:4096].lstrip(b"\xef\xbb\xbf").lstrip()
    if head.startswith(b"<"):
        return "xml"
    if head.startswith((b"{", b"[")):
        return "json"
    return None


__all__ = [
    "DEFAULT_LIMITS",
    "FormatLimits",
    "check_bytes",
    "decode_strict",
    "escape_lt_in_attributes",
    "parse_xml",
    "read_bounded",
    "read_xml_file",
    "relax_comments",
    "sniff",
]
