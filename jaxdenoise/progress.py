"""A minimal progress bar on stderr (no dependency), shared by tracing, fitting and training."""

from __future__ import annotations

import sys
import time


class Progress:
    """Progress over ``total`` units of work, shown only once the work has taken ``delay`` s.

    Use as a context manager; call ``update(n, **info)`` to advance and show extra fields
    (a loss, say). ``quiet=True`` shows nothing.
    """

    def __init__(self, total: float, desc: str = "", *, quiet: bool = False,
                 delay: float = 1.0, stream=None):
        self.total, self.desc, self.quiet, self.delay = total, desc, quiet, delay
        self.stream = stream or sys.stderr
        self.done = 0.0
        self.info: dict = {}
        self.start = time.perf_counter()
        self._last = 0.0
        self._shown = False

    def update(self, n: float = 1, **info) -> None:
        self.done += n
        self.info.update(info)
        now = time.perf_counter()
        if not self.quiet and now - self.start >= self.delay and (now - self._last > 0.2
                                                                  or self.done >= self.total):
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = min(1.0, self.done / self.total) if self.total else 1.0
        elapsed = now - self.start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(frac * 24)
        extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in self.info.items())
        self.stream.write(f"\r{self.desc} [{bar:<24}] {100 * frac:5.1f}% "
                          f"{elapsed:6.1f}s eta {eta:5.1f}s {extra}")
        self.stream.flush()
        self._shown = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._shown:
            self._draw(time.perf_counter())
            self.stream.write("\n")
            self.stream.flush()
        return False
