"""Hostile input is refused with a FormatError, never expanded, fetched or crashed on.

Each input is small, so every test is fast by construction; none asserts on timing. "Nothing
was fetched" is shown with a real TCP listener on 127.0.0.1 that must see no connection, and
with a secret file whose content must not appear anywhere in what the parser produced.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from lxml import etree

from taskkb.errors import FormatError
from taskkb.formats import FormatLimits, read_file, read_text
from taskkb.formats.safexml import _parser, parse_xml

TREE = '<root><BehaviorTree ID="T"><Sequence><A/></Sequence></BehaviorTree></root>'


@pytest.fixture
def listener() -> Iterator[socket.socket]:
    """A TCP server on 127.0.0.1 nobody should ever connect to."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.setblocking(False)
    yield srv
    srv.close()


def connections(srv: socket.socket) -> int:
    count = 0
    while True:
        try:
            conn, _ = srv.accept()
        except BlockingIOError:
            return count
        conn.close()
        count += 1


def refused(data: str | bytes, match: str, **kw: object) -> FormatError:
    with pytest.raises(FormatError) as info:
        read_text(data, source="evil.xml", **kw)
    err = info.value
    assert match in err.reason, err.reason
    assert "\n" not in str(err)
    assert str(err).startswith("evil.xml")
    return err


@pytest.fixture
def secret(tmp_path: Path) -> Path:
    path = tmp_path / "secret.txt"
    path.write_text("TOPSECRET-4711", encoding="utf-8")
    return path


def test_xxe_file_entity_is_refused_and_not_read(secret: Path) -> None:
    evil = (f'<?xml version="1.0"?>\n<!DOCTYPE root [<!ENTITY x SYSTEM "file://{secret}">]>\n'
            '<root><BehaviorTree ID="T"><A p="&x;"/></BehaviorTree></root>')
    err = refused(evil, "DOCTYPE (DTD) is not allowed")
    assert err.line == 2
    assert "TOPSECRET" not in str(err)
    # Even past the DOCTYPE gate, the hardened parser does not read the file: it refuses the
    # entity in an attribute and leaves it unexpanded in content.
    with pytest.raises(etree.XMLSyntaxError, match="external entity"):
        etree.fromstring(evil.encode(), _parser())
    in_text = evil.replace('<A p="&x;"/>', "<A>&x;</A>")
    root = etree.fromstring(in_text.encode(), _parser())
    assert b"TOPSECRET" not in etree.tostring(root)
    assert "TOPSECRET" not in "".join(root.itertext())


def test_xxe_http_entity_and_external_dtd_fetch_nothing(listener: socket.socket) -> None:
    port = listener.getsockname()[1]
    url = f"http://127.0.0.1:{port}/x"
    entity = (f'<!DOCTYPE root [<!ENTITY x SYSTEM "{url}">]>'
              '<root><BehaviorTree ID="T"><A p="&x;"/></BehaviorTree></root>')
    external_dtd = f'<!DOCTYPE root SYSTEM "{url}.dtd"><root/>'
    param = f'<!DOCTYPE root [<!ENTITY % p SYSTEM "{url}.ent"> %p;]><root/>'
    for evil in (entity, external_dtd, param):
        refused(evil, "DOCTYPE")
        # The raw hardened parser, DOCTYPE gate bypassed: it may parse or complain, not fetch.
        with contextlib.suppress(etree.XMLSyntaxError):
            etree.fromstring(evil.encode(), _parser())
    assert connections(listener) == 0


def test_xinclude_is_not_processed(listener: socket.socket, secret: Path) -> None:
    port = listener.getsockname()[1]
    for href in (f"file://{secret}", f"http://127.0.0.1:{port}/x.xml"):
        evil = ('<root xmlns:xi="http://www.w3.org/2001/XInclude"><BehaviorTree ID="T">'
                f'<xi:include href="{href}" parse="text"/></BehaviorTree></root>')
        err = refused(evil, "namespaced element")
        assert "TOPSECRET" not in str(err)
    assert connections(listener) == 0


def test_billion_laughs_is_refused_not_expanded() -> None:
    ents = '<!ENTITY l0 "lol">' + "".join(
        f'<!ENTITY l{i} "{("&l" + str(i - 1) + ";") * 10}">' for i in range(1, 10))
    evil = f'<?xml version="1.0"?><!DOCTYPE root [{ents}]><root><A x="&l9;"/></root>'
    refused(evil, "DOCTYPE (DTD) is not allowed")


def test_any_dtd_is_refused_even_harmless() -> None:
    refused('<!-- hi --><!DOCTYPE root><root/>', "DOCTYPE")
    refused('<!DOCTYPE root [<!ELEMENT root ANY>]>' + TREE, "DOCTYPE")


def test_double_hyphen_comments_do_not_open_a_way_around_the_checks() -> None:
    """Comments with ``--`` are read (as BehaviorTree.CPP does); DTDs, entities and the
    limits hold all the same, before, inside or after such comments."""
    laughs = '<!ENTITY a "lol"><!ENTITY b "&a;&a;&a;">'
    refused(f'<!-- a -- b --><!DOCTYPE root [{laughs}]><root/>', "DOCTYPE")
    refused(f'<!-- a -- b -- --><!DOCTYPE root [{laughs}]>' + TREE, "DOCTYPE")
    refused('<root><!-- -- --><BehaviorTree ID="T"><A x="&a;"/></BehaviorTree></root>',
            "Entity 'a' not defined")
    deep = ('<root><!-- -- --><BehaviorTree ID="T">' + "<Sequence>" * 20 + "<A/>"
            + "</Sequence>" * 20 + "</BehaviorTree></root>")
    refused(deep, "deeper than the limit", limits=FormatLimits(max_depth=10))
    big = '<root><!-- ' + "-- " * 400 + '--><BehaviorTree ID="T"><A/></BehaviorTree></root>'
    refused(big, "more than the limit", limits=FormatLimits(max_bytes=1000))


def test_undefined_entity_is_malformed() -> None:
    refused('<root><BehaviorTree ID="T"><A x="&nope;"/></BehaviorTree></root>',
            "Entity 'nope' not defined")


def nested(depth: int) -> str:
    """A tree whose top node is ``depth`` levels deep (XML nesting depth + 2)."""
    return ('<root><BehaviorTree ID="T">' + "<Sequence>" * (depth - 1) + "<A/>"
            + "</Sequence>" * (depth - 1) + "</BehaviorTree></root>")


def test_depth_limit_is_a_parameter() -> None:
    assert read_text(nested(30)).trees[0].root.depth() == 30
    refused(nested(30), "nested deeper than the limit of 20", limits=FormatLimits(max_depth=20))


def test_libxml2_depth_limit_is_reported_not_crashed() -> None:
    refused(nested(5000), "nested too deeply", limits=FormatLimits(max_depth=10_000))
    refused(nested(300), "nested")


def test_size_limit_on_text_and_file(tmp_path: Path) -> None:
    big = TREE.replace("<A/>", "<A/>" * 200)
    refused(big, "more than the limit of 500", limits=FormatLimits(max_bytes=500))
    path = tmp_path / "big.xml"
    path.write_text(big)
    with pytest.raises(FormatError, match="more than the limit of 500") as info:
        read_file(path, FormatLimits(max_bytes=500))
    assert info.value.source == str(path)
    assert len(read_file(path).trees[0].root.children) == 200


def test_node_count_limit() -> None:
    refused(TREE.replace("<A/>", "<A/>" * 50), "more than 20 elements",
            limits=FormatLimits(max_nodes=20))


def test_subtree_expansion_bomb_is_bounded() -> None:
    # T0 -> T1 twice -> ... : 2**25 nodes once expanded; refused from the memoized sizes.
    trees = "".join(
        f'<BehaviorTree ID="T{i}"><Sequence><SubTree ID="T{i + 1}"/><SubTree ID="T{i + 1}"/>'
        "</Sequence></BehaviorTree>" for i in range(25))
    last = '<BehaviorTree ID="T25"><A/></BehaviorTree>'
    evil = f'<root main_tree_to_execute="T0">{trees}{last}</root>'
    refused(evil, "nodes once its sub-trees are expanded (the node limit)")


def test_subtree_chain_deeper_than_the_limit() -> None:
    trees = "".join(f'<BehaviorTree ID="T{i}"><SubTree ID="T{i + 1}"/></BehaviorTree>'
                    for i in range(400))
    last = '<BehaviorTree ID="T400"><A/></BehaviorTree>'
    evil = f'<root main_tree_to_execute="T0">{trees}{last}</root>'
    refused(evil, "deeper than the limit of 256 levels")


def test_bad_utf8_and_lying_declarations() -> None:
    err = refused(b'<root>\n<BehaviorTree ID="caf\xe9"><A/></BehaviorTree></root>',
                  "not valid UTF-8: byte 0xe9")
    assert err.line == 2
    refused(b'<?xml version="1.0" encoding="US-ASCII"?><root><A x="\xc3\xa9"/></root>',
            "not valid US-ASCII")
    refused(b'<?xml version="1.0" encoding="UTF-16"?><root/>', "'UTF-16' is not supported")
    refused(b'<?xml version="1.0" encoding="Shift_JIS"?><root/>', "is not supported")
    refused(b"\xff\xfe<\x00r\x00", "UTF-16 text is not supported")
    refused("<root/>".encode("utf-32"), "UTF-32 text is not supported")


def test_latin1_declaration_is_honoured() -> None:
    text = ('<?xml version="1.0" encoding="ISO-8859-1"?><root><BehaviorTree ID="T">'
            '<A say="caf\xe9"/></BehaviorTree></root>').encode("latin-1")
    assert read_text(text).trees[0].root.port("say") == "café"


def test_nul_bytes_are_refused() -> None:
    err = refused(b'<root>\n\n<A x="\x00"/></root>', "NUL byte")
    assert err.line == 3


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "empty file"),
        (b"   \n ", "empty file"),
        (b"hello world", "neither XML nor JSON"),
        (b"\x89PNG\r\n\x1a\n", "neither XML nor JSON"),
        (b"<root><BehaviorTree ID='T'><A></BehaviorTree></root>", "malformed XML"),
        (b"<root/><root/>", "malformed XML"),
        (b"<not closed", "malformed XML"),
        (b"<root>\x01</root>", "malformed XML"),
        (b"<?xml version='1.0'?>just text", "not XML"),
    ],
)
def test_non_xml_is_refused(data: bytes, match: str) -> None:
    refused(data, match)


def test_include_cannot_read_arbitrary_junk(tmp_path: Path, secret: Path) -> None:
    (tmp_path / "junk.xml").write_bytes(b"\x7fELF\x00\x01binary")
    for target, match in (
        (str(secret), "not XML"),
        ("junk.xml", "NUL byte"),
        ("/dev/zero", "not a regular file"),
        (str(tmp_path), "not a regular file"),
    ):
        top = tmp_path / "top.xml"
        top.write_text(f'<root><include path="{target}"/>'
                       '<BehaviorTree ID="T"><A/></BehaviorTree></root>')
        with pytest.raises(FormatError) as info:
            read_file(top)
        assert match in info.value.reason
        assert "included from" in info.value.reason
        assert "TOPSECRET" not in str(info.value)


def test_include_obeys_the_size_limit(tmp_path: Path) -> None:
    (tmp_path / "big.xml").write_text(TREE.replace("<A/>", "<A/>" * 500))
    top = tmp_path / "top.xml"
    top.write_text('<root><include path="big.xml"/><BehaviorTree ID="X"><A/></BehaviorTree></root>')
    with pytest.raises(FormatError, match="more than the limit of 1000"):
        read_file(top, FormatLimits(max_bytes=1000))


def test_fifo_is_not_opened(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.xml"
    os.mkfifo(fifo)
    with pytest.raises(FormatError, match="not a regular file"):
        read_file(fifo)


def test_a_fifo_with_a_waiting_writer_and_a_socket_are_not_opened(tmp_path: Path) -> None:
    """Opening a FIFO would release a writer blocked in open(); a socket cannot be opened."""
    import socket
    import threading

    fifo = tmp_path / "pipe.xml"
    os.mkfifo(fifo)
    opened = threading.Event()

    def writer() -> None:
        fd = os.open(fifo, os.O_WRONLY)  # blocks until someone opens the FIFO to read
        opened.set()
        os.close(fd)

    threading.Thread(target=writer, daemon=True).start()
    with pytest.raises(FormatError, match="not a regular file"):
        read_file(fifo)
    assert not opened.wait(0.3), "the reader opened the FIFO"
    os.close(os.open(fifo, os.O_RDONLY | os.O_NONBLOCK))  # let the writer go
    sock_path = tmp_path / "s.xml"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(sock_path))
        with pytest.raises(FormatError, match="not a regular file"):
            read_file(sock_path)


def test_str_input_with_a_foreign_declaration_is_read_as_text() -> None:
    text = '<?xml version="1.0" encoding="ISO-8859-1"?>' + TREE.replace("<A/>", '<A s="é"/>')
    assert read_text(text).trees[0].root.children[0].port("s") == "é"


def test_parse_xml_directly_refuses_dtd() -> None:
    with pytest.raises(FormatError, match="DOCTYPE"):
        parse_xml(b"<!DOCTYPE r><r/>", "x")


# ----------------------------------------------------------------------------------------
# JSON


def json_refused(data: str | bytes, match: str, **kw: object) -> None:
    with pytest.raises(FormatError) as info:
        read_text(data, source="evil.json", fmt="json", **kw)
    assert match in info.value.reason, info.value.reason
    assert "\n" not in str(info.value)


def test_json_hostile_inputs() -> None:
    json_refused("[" * 100_000 + "]" * 100_000, "nested")
    json_refused(b'{"id": "caf\xe9"}', "not valid UTF-8")
    json_refused(b'{"id": "a\x00"}', "NUL byte")
    json_refused('{"format": "taskkb-tree/1", "id": "T", "root": {"kind": "Action", "id": NaN}}',
                 "NaN is not JSON")
    # found by the fuzzer: 1e999 read as infinity, kept as a name, written back as Infinity
    json_refused('{"format": "taskkb-tree/1", "id": "T", "root": {"kind": "Action", "id": "x",'
                 ' "name": 1e999}}', "1e999 is too large for a float")
    json_refused('{"format": "taskkb-tree/1", "id": "T", "root": {"kind": "Action", "id": "x",'
                 ' "name": 12}}', "name of 'x' must be a string")
    json_refused('{"id": "T", "root": {"kind": "Teleport", "id": "x"}}', "bad node")
    json_refused('{"id": "T"', "malformed JSON")
    json_refused("42", "expected a tree object")
    json_refused("[]", "no tree")
    big = json.dumps({"id": "T", "root": {"kind": "Action", "id": "x" * 2000}})
    json_refused(big, "more than the limit of 1000", limits=FormatLimits(max_bytes=1000))


def test_json_depth_and_node_limits() -> None:
    node: dict[str, object] = {"kind": "Action", "id": "leaf"}
    for _ in range(40):
        node = {"kind": "Sequence", "id": "Sequence", "children": [node]}
    text = json.dumps({"id": "T", "root": node})
    assert read_text(text, fmt="json").trees[0].root.depth() == 41
    json_refused(text, "deeper than the limit of 30", limits=FormatLimits(max_depth=30))
    json_refused(text, "more than 10 nodes", limits=FormatLimits(max_nodes=10))
