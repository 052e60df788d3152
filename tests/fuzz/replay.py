"""Replay a corpus through a harness, outside libFuzzer, and report line coverage.

``python tests/fuzz/replay.py xml DIR [DIR...]`` runs ``fuzz_xml.test_one_input`` on every
file of the directories (a crash stops it with the traceback) and prints, per module of
taskkb the harness reaches, the lines executed out of the lines of its function bodies (from
the code objects, stdlib only: no coverage package needed).
"""

from __future__ import annotations

import importlib.util
import inspect
import sys
import types
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODULES = {
    "xml": ("taskkb/formats/btcpp.py", "taskkb/formats/safexml.py",
            "taskkb/formats/btcpp_writer.py"),
    "json": ("taskkb/formats/jsonfmt.py", "taskkb/formats/safexml.py", "taskkb/tree.py"),
    "tick": ("taskkb/ticking/__init__.py", "taskkb/ticking/core.py",
             "taskkb/ticking/leaves.py", "taskkb/ticking/controls.py",
             "taskkb/ticking/decorators.py", "taskkb/ticking/dispatch.py"),
}


def code_lines(path: Path) -> set[int]:
    """Line numbers of the module's function bodies (what runs at import is left out)."""
    def walk(code: types.CodeType) -> set[int]:
        lines: set[int] = set()
        if code.co_flags & inspect.CO_OPTIMIZED:  # a function, not a module or class body
            lines = {line for _, _, line in code.co_lines() if line is not None}
        for const in code.co_consts:
            if isinstance(const, types.CodeType):
                lines |= walk(const)
        return lines

    return walk(compile(path.read_text(encoding="utf-8"), str(path), "exec"))


def main(argv: list[str]) -> int:
    target, folders = argv[1], argv[2:]
    spec = importlib.util.spec_from_file_location(f"fuzz_{target}", HERE / f"fuzz_{target}.py")
    assert spec is not None and spec.loader is not None
    harness = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(harness)
    repo = HERE.parents[1]
    wanted = {str((repo / m).resolve()) for m in MODULES[target]}
    hit: dict[str, set[int]] = {m: set() for m in wanted}

    def tracer(frame: types.FrameType, event: str, arg: object):
        name = frame.f_code.co_filename
        if name not in wanted:
            return None
        hit[name].add(frame.f_lineno)

        def local(frame: types.FrameType, event: str, arg: object):
            if event == "line":
                hit[name].add(frame.f_lineno)
            return local

        return local

    files = sorted(p for folder in folders for p in Path(folder).iterdir() if p.is_file())
    sys.settrace(tracer)
    try:
        for path in files:
            harness.test_one_input(path.read_bytes())
    finally:
        sys.settrace(None)
    print(f"{len(files)} inputs replayed, no crash")
    for module in MODULES[target]:
        full = str((repo / module).resolve())
        lines = code_lines(Path(full))
        done = len(hit[full] & lines)
        print(f"{module}: {done}/{len(lines)} lines ({100 * done / len(lines):.0f}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
