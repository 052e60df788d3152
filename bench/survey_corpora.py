"""Survey ../shared/corpora with taskkb's readers; print the counts and write them into
docs/formats.md (between the ``survey`` markers).

Usage: ``python bench/survey_corpora.py [--corpora DIR] [--doc docs/formats.md] [--no-write]``

Per folder: files, files read, files rejected, trees, nodes (sub-trees expanded), trees whose
XML and JSON round trips give the same content hash, unresolved sub-tree references, files
with includes that could not be followed; and the rejected files grouped by reason.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from taskkb.errors import FormatError  # noqa: E402
from taskkb.formats import Document, read_file, read_text, write_json, write_xml  # noqa: E402

BEGIN = "<!-- survey:begin (written by bench/survey_corpora.py; do not edit by hand) -->"
END = "<!-- survey:end -->"
FOLDERS = ("ghzouli-btcpp", "nav2/humble", "nav2/jazzy", "btcpp-samples", "groot-samples")


@dataclass
class Stats:
    files: int = 0
    read: int = 0
    trees: int = 0
    sizes: list[int] = field(default_factory=list)
    roundtrip: int = 0
    unresolved: int = 0
    missing_includes: int = 0
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (file, error)


def folder_of(path: Path, corpora: Path) -> str:
    rel = path.relative_to(corpora).as_posix()
    for folder in FOLDERS:
        if rel.startswith(folder + "/"):
            return folder
    return rel.split("/", 1)[0]


def reason_class(reason: str) -> str:
    """A rejection reason with its particulars (names, numbers, paths) blanked."""
    text = re.sub(r"\(included from [^)]*\)", "(included)", reason)
    text = re.sub(r"'[^']{2,}'", "'…'", text)
    text = re.sub(r"\b\d+\b", "N", text)
    text = re.sub(r"<\{[^}]*\}(\w+)>", r"<\1>", text)
    return re.sub(r"(Opening and ending tag mismatch|Double hyphen within comment).*", r"\1",
                  text)


def roundtrips(doc: Document) -> int:
    ok = 0
    for tree in doc.trees:
        xml_back = read_text(write_xml(tree), source="rt", fmt="xml").tree(tree.id)
        json_back = read_text(write_json(tree), source="rt", fmt="json").trees[0]
        ok += xml_back.content_hash == tree.content_hash == json_back.content_hash
    return ok


def survey(corpora: Path) -> dict[str, Stats]:
    stats: dict[str, Stats] = defaultdict(Stats)
    for path in sorted(corpora.rglob("*")):
        if not path.is_file() or path.name == "README.md":
            continue
        s = stats[folder_of(path, corpora)]
        s.files += 1
        try:
            doc = read_file(path)
        except FormatError as exc:
            s.rejected.append((path.relative_to(corpora).as_posix(), exc.reason))
            continue
        s.read += 1
        s.trees += len(doc.trees)
        s.sizes.extend(t.root.size() for t in doc.trees)
        s.roundtrip += roundtrips(doc)
        s.unresolved += len(doc.unresolved)
        s.missing_includes += bool(doc.missing_includes)
    return dict(stats)


def render(stats: dict[str, Stats]) -> str:
    order = [f for f in FOLDERS if f in stats] + sorted(set(stats) - set(FOLDERS))
    total = Stats()
    for s in stats.values():
        total.files += s.files
        total.read += s.read
        total.trees += s.trees
        total.sizes += s.sizes
        total.roundtrip += s.roundtrip
        total.unresolved += s.unresolved
        total.missing_includes += s.missing_includes
        total.rejected += s.rejected
    lines = [
        "| folder | files | read | rejected | trees | nodes | nodes/tree median (max) "
        "| round trip exact | unresolved refs | files with missing includes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, s in [*((f, stats[f]) for f in order), ("**all**", total)]:
        med = f"{statistics.median(s.sizes):g} ({max(s.sizes)})" if s.sizes else "-"
        lines.append(
            f"| {name} | {s.files} | {s.read} | {len(s.rejected)} | {s.trees} | {sum(s.sizes)}"
            f" | {med} | {s.roundtrip}/{s.trees} | {s.unresolved} | {s.missing_includes} |"
        )
    lines += ["", "Rejected files, by reason:", ""]
    groups: dict[str, list[str]] = defaultdict(list)
    for file, reason in total.rejected:
        groups[reason_class(reason)].append(file)
    for reason, files in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        names = ", ".join(f"`{f.split('/')[-1]}`" for f in files)
        lines.append(f"- {len(files)} × {reason}: {names}")
    return "\n".join(lines)


def write_doc(doc: Path, table: str) -> None:
    text = doc.read_text(encoding="utf-8") if doc.exists() else "# Formats\n"
    block = f"{BEGIN}\n{table}\n{END}"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## Corpus survey\n\n" + block + "\n"
    doc.write_text(text, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpora", type=Path, default=ROOT.parent / "shared" / "corpora")
    parser.add_argument("--doc", type=Path, default=ROOT / "docs" / "formats.md")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if not args.corpora.is_dir():
        print(f"corpora not found at {args.corpora}", file=sys.stderr)
        return 1
    stats = survey(args.corpora)
    table = render(stats)
    print(table)
    print("\nreason counts (unblanked):", file=sys.stderr)
    for reason, n in Counter(r for s in stats.values() for _, r in s.rejected).most_common():
        print(f"  {n:3d}  {reason}", file=sys.stderr)
    if not args.no_write:
        write_doc(args.doc, table)
        print(f"\nwritten into {args.doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
