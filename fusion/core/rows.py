"""A table of float rows that grows one row at a time (no IO)."""

from __future__ import annotations

import numpy as np


class GrowingRows:
    """Rows appended one at a time into one array, with amortised appends (the array doubles when full). A row
    is ``parts`` side by side, each a number (width 1) or a vector of its width; :meth:`columns` gives each
    part's column back (a 1-D array for a number), and ``a[:n]`` is the table itself."""

    def __init__(self, widths: tuple[int, ...], capacity: int = 256) -> None:
        ends = np.cumsum(widths)
        self._parts = [slice(int(e - w), int(e)) for w, e in zip(widths, ends)]
        self._widths = tuple(widths)
        self.a = np.empty((capacity, int(ends[-1])))
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def append(self, *parts) -> None:
        if self.n == len(self.a):
            self.a = np.concatenate([self.a, np.empty_like(self.a)])
        row = self.a[self.n]
        for s, p in zip(self._parts, parts):
            row[s] = p
        self.n += 1

    def drop_before(self, t: float) -> None:
        """Drop the rows whose first column (a time, increasing) is before ``t``."""
        k = int(np.searchsorted(self.a[: self.n, 0], t))
        if k > 0:
            self.a[: self.n - k] = self.a[k: self.n]
            self.n -= k

    def columns(self) -> list[np.ndarray]:
        """Each part's values over the rows (copies)."""
        v = self.a[: self.n]
        return [v[:, s.start].copy() if w == 1 else v[:, s].copy() for s, w in zip(self._parts, self._widths)]
