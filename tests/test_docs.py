"""The documentation's runnable example runs, and says what it claims."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quickstart_example_runs(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "examples" / "quickstart.py"),
         str(tmp_path / "kb.sqlite")],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "stored 30, duplicates 0"
    ranked = [line for line in lines if line.startswith("  1. ")]
    assert len(ranked) == 3


def test_readme_opens_with_the_two_command_lines() -> None:
    text = (ROOT / "README.md").read_text()
    block = text.split("```")[1].splitlines()
    commands = [line for line in block[1:] if line.strip()]
    assert len(commands) == 2
    assert commands[0].startswith("pip install . && taskkb ")
    assert "ingest corpus" in commands[0] and " similar " in commands[0]
    assert commands[1].startswith('pip install ".[test]"') and "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "README.md" in ci
