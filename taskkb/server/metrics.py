"""Request counts and latencies per route, for ``GET /api/metrics``.

Percentiles are over the last :data:`WINDOW` requests of each route (a ring buffer), so the
numbers describe the server now, in bounded memory.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

WINDOW = 4096


@dataclass
class _Route:
    count: int = 0
    errors: int = 0
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW))


class Metrics:
    """Thread-safe counters: one :meth:`record` per request."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._routes: dict[str, _Route] = {}

    def record(self, route: str, seconds: float, status: int) -> None:
        """Count one request (``status`` >= 400 is an error)."""
        with self._lock:
            r = self._routes.setdefault(route, _Route())
            r.count += 1
            if status >= 400:
                r.errors += 1
            r.latencies.append(seconds * 1000.0)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        """``{route: {count, errors, p50_ms, p99_ms}}``."""
        with self._lock:
            items = [(name, r.count, r.errors, sorted(r.latencies))
                     for name, r in self._routes.items()]
        return {name: {"count": count, "errors": errors,
                       "p50_ms": _percentile(lat, 0.50), "p99_ms": _percentile(lat, 0.99)}
                for name, count, errors, lat in sorted(items)}


def _percentile(ordered: list[float], q: float) -> float | None:
    """The nearest-rank percentile of sorted values (None for none)."""
    if not ordered:
        return None
    rank = max(1, math.ceil(round(q * len(ordered), 9)))  # round: 0.99 * 100 is 99.0000...1
    return round(ordered[min(rank, len(ordered)) - 1], 3)
