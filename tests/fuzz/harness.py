"""What every harness shares: its command line (libFuzzer's, with bounds by default), the
seed corpus built at run time, and the one exception an input may raise.

``python tests/fuzz/fuzz_<target>.py [libFuzzer args] [corpus dirs]``: without a corpus
directory the seeds are built into ``$TASKKB_FUZZ_WORK`` (else a temporary directory) and
fuzzing starts from them; without ``-timeout`` / ``-rss_limit_mb`` an input gets 10 s and
the process 2048 MB, and the mutations use the dictionary of the format (``*.dict``):
"crash" is any exception but ``FormatError``, a time-out, or more
memory than that. Crash files go to the work directory (``-artifact_prefix``), never to
the working directory.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULTS = {"-timeout": "10", "-rss_limit_mb": "2048", "-max_len": "262144"}


def arguments(argv: list[str], target: str) -> list[str]:
    """libFuzzer's arguments with the bounds and the seed corpus filled in."""
    import seeds

    args = list(argv)
    flags = {a.split("=", 1)[0] for a in args[1:] if a.startswith("-")}
    for flag, value in DEFAULTS.items():
        if flag not in flags:
            args.append(f"{flag}={value}")
    dictionary = HERE / ("json.dict" if target == "json" else "btcpp.dict")
    if "-dict" not in flags:
        args.append(f"-dict={dictionary}")
    work = Path(os.environ.get("TASKKB_FUZZ_WORK") or tempfile.mkdtemp(prefix="taskkb-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    if "-artifact_prefix" not in flags:
        args.append(f"-artifact_prefix={work}/{target}-")
    corpus = [a for a in args[1:] if not a.startswith("-")]
    if not corpus:
        args.append(str(seeds.build(target, work)))
    return args


def main(target: str, test_one_input: Callable[[bytes], None]) -> None:
    """Run libFuzzer over ``test_one_input``."""
    import atheris

    atheris.Setup(arguments(sys.argv, target), test_one_input)
    atheris.Fuzz()
