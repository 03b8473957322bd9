"""Progress on stderr that behaves: a tqdm bar on a terminal, one plain line per interval
when stderr is a file or a pipe (no carriage-return frames in logs; runs shorter than one
interval print nothing), nothing when disabled.

Library code opens ``with bar("convert kitti", total, "object", enabled=progress) as b:
b.update(n)``; whoever calls it says whether to show progress (the CLI's ``--quiet`` passes
``progress=False`` down to the function that opens the bar).
"""

from __future__ import annotations

import sys
import time

_PLURAL: dict[str, str] = {}  # irregular plurals of the units in use (none yet)
INTERVAL_S = 10.0  # between plain lines on a non-terminal


def _fmt_s(s: float) -> str:
    m, s = divmod(int(s), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:d}:{s:02d}"


class Bar:
    """A progress counter; see the module docstring. ``update(n)`` adds n; thread-safe
    enough for the one driver thread that reports."""

    def __init__(self, desc: str, total: int | None = None, unit: str = "it", enabled: bool = True, initial: int = 0):
        self.desc, self.total, self.unit, self.n = desc, total, unit, initial
        self.enabled = enabled
        self._tqdm = None
        self._t0 = self._last = time.monotonic()
        self._n0 = initial
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm  # a terminal's bar only: every command imports this module

            tqdm.monitor_interval = 0  # no monitor thread: a single-threaded driver may fork its pool
            self._tqdm = tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                              mininterval=0.5)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._tqdm is not None:
            self._tqdm.update(n)
        elif self.enabled and time.monotonic() - self._last >= INTERVAL_S:
            self._line()

    def _line(self) -> None:
        self._last = now = time.monotonic()
        rate = (self.n - self._n0) / max(now - self._t0, 1e-9)
        count = self.n if self.total is None else self.total
        of = f" of {self.total}" if self.total is not None else ""
        pct = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        unit = self.unit if count == 1 else _PLURAL.get(self.unit, self.unit + "s")
        print(f"{self.desc}: {self.n}{of} {unit}{pct}, {rate:.1f} {self.unit}/s, {_fmt_s(now - self._t0)}",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None
        elif self.enabled and self._last != self._t0:  # a long run that logged: end with the totals
            self._line()
        self.enabled = False

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def bar(desc: str, total: int | None = None, unit: str = "it", enabled: bool = True, initial: int = 0) -> Bar:
    return Bar(desc, total, unit, enabled, initial)
