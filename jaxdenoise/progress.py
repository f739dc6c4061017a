"""The progress bar of tracing, fitting and training: tqdm's, with extra fields as its postfix."""

from __future__ import annotations

from tqdm.auto import tqdm

__all__ = ["Progress"]


class Progress(tqdm):
    """A tqdm bar over ``total`` units of work, shown once the work has taken ``delay`` s
    (in a notebook, tqdm's widget). ``update(n, **info)`` advances and shows extra fields
    (a loss, say); ``quiet=True`` shows nothing. Use as a context manager."""

    def __init__(self, total: float, desc: str = "", *, quiet: bool = False,
                 delay: float = 1.0, stream=None):
        super().__init__(total=total, desc=desc, disable=quiet, delay=delay, file=stream,
                         dynamic_ncols=True)

    def update(self, n: float = 1, **info):
        if info and not self.disable:
            self.set_postfix(info, refresh=False)
        return super().update(n)
