"""The fuzz harnesses in CI: each one runs for a few seconds in its own process (atheris,
coverage-guided, seeded from the real corpora when present and the bundled corpus), with
the harness's bounds (10 s per input, 2048 MB), and must exit 0: no exception but
``FormatError``, no time-out, no memory blow-up. Every crash input found so far
(tests/fuzz/crashes/<target>/) is replayed by the harness itself first.

The long runs (1M inputs and more) are in docs/reliability.md.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

FUZZ = Path(__file__).resolve().parent / "fuzz"
TARGETS = ("xml", "json", "tick")
SECONDS = 12  # per harness: the three stay under a minute with their seeds


def _crash_files(target: str) -> list[Path]:
    folder = FUZZ / "crashes" / target
    return sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []


@pytest.mark.slow
@pytest.mark.parametrize("target", TARGETS)
def test_harness_runs_clean(target: str, tmp_path: Path) -> None:
    env = {**os.environ, "TASKKB_FUZZ_WORK": str(tmp_path)}
    proc = subprocess.run(
        [sys.executable, str(FUZZ / f"fuzz_{target}.py"), f"-max_total_time={SECONDS}",
         "-print_final_stats=1"],
        capture_output=True, text=True, timeout=SECONDS * 10, env=env, cwd=tmp_path,
        check=False,
    )
    tail = proc.stderr[-3000:]
    assert proc.returncode == 0, tail
    assert "stat::number_of_executed_units" in proc.stderr, tail
    runs = int(proc.stderr.split("stat::number_of_executed_units:")[1].split()[0])
    seeds = len(list((tmp_path / f"seeds-{target}").iterdir()))
    assert runs >= seeds  # every seed was run (and mutations after them, time allowing)
    assert not list(tmp_path.glob(f"{target}-crash-*"))


def _harness(target: str):
    spec = importlib.util.spec_from_file_location(f"fuzz_{target}", FUZZ / f"fuzz_{target}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("target", TARGETS)
def test_crash_inputs_found_by_fuzzing_stay_fixed(target: str) -> None:
    files = _crash_files(target)
    if not files:
        pytest.skip(f"no crash input recorded for {target}")
    one_input = _harness(target).test_one_input
    for path in files:
        one_input(path.read_bytes())  # raises (the test fails) if the crash is back
