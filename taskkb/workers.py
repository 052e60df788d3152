"""What every forked worker process of taskkb does first: die with its parent, leave Ctrl-C
to it, and yield the CPU to it (an ingest's file preparation, a lexical build's analysis)."""

from __future__ import annotations

import contextlib
import os
import signal
import time

_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_WATCH_PARENT_S = 0.5


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def tie_to_parent(parent: int, niceness: int = 5) -> None:
    """Set up a forked worker whose parent's pid is ``parent``.

    * The worker dies with its parent: killed (``kill -9``) or crashed, the parent cannot stop
      its pool, and a worker waiting for work would wait forever. The kernel sends it SIGKILL
      when its parent goes (``PR_SET_PDEATHSIG``); where that is refused (a seccomp sandbox),
      a thread watches the parent instead.
    * Ctrl-C is the parent's to handle (it stops the pool and reports, in one line): the
      worker ignores SIGINT, so that it prints no traceback of its own.
    * The worker runs ``niceness`` below the parent, whose part is the critical path.
    """
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        watched_by_kernel = libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
    except (OSError, AttributeError):
        watched_by_kernel = False
    if os.getppid() != parent:  # the parent went before the line above: go too
        os._exit(1)
    if not watched_by_kernel:
        import threading

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(_WATCH_PARENT_S)
            os._exit(1)

        threading.Thread(target=watch, name="taskkb-parent-watch", daemon=True).start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(niceness)


__all__ = ["tie_to_parent", "usable_cpus"]
