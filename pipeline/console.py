"""One place for console output: logging with stage names and progress on long loops (a bar on a
terminal, a line every few seconds otherwise). Under CI=true only warnings, one-line stage
messages and a progress line every 30 s of a long loop print."""
from __future__ import annotations

import logging
import os
import sys

_CONFIGURED = False


def quiet() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


class _BarSafeHandler(logging.Handler):
    """Writes each record on stderr through tqdm: an open progress bar is cleared, the line is
    written whole, and the bar is drawn again below it, so a line never lands inside a bar."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
            from tqdm import tqdm

            tqdm.write(msg, file=sys.stderr)
        except Exception:
            self.handleError(record)


def _configure() -> None:
    global _CONFIGURED
    if _CONFIGURED:
        return
    handler = _BarSafeHandler()
    handler.setFormatter(logging.Formatter("[%(name)s] %(message)s"))
    root = logging.getLogger("btf")
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    root.propagate = False
    _CONFIGURED = True


def get_logger(name: str) -> logging.Logger:
    """Logger 'btf.<name>', printing '[btf.<name>] message' on stderr."""
    _configure()
    return logging.getLogger(f"btf.{name}")


# Progress without a terminal (piped through tee, a log file, CI): a line on the stage's logger
# every few seconds with done/total, the rate and the time left, instead of a bar that would
# print nothing. The first line comes early (a short stage still shows that it moves); under
# CI=true lines come only every CI_EVERY_S, so short loops (the tests') print none.
FIRST_LINE_S = 2.0
EVERY_S = 10.0
CI_EVERY_S = 30.0


def si_text(x: float) -> str:
    """3 significant digits with k, M or G: 7.17k, 1.23M."""
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= div:
            return f"{x / div:.3g}{suffix}"
    return f"{x:.3g}" if x != int(x) else f"{int(x)}"


def duration_text(seconds: float) -> str:
    """12s, 3m05s, 1h02m."""
    seconds = int(round(seconds))
    m, s = divmod(seconds, 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class LineProgress:
    """The part of tqdm's interface the stages use (iteration, update, set_postfix_str, close,
    a context manager), printing lines instead of a bar:
    `[btf.synth] synth leather: 1.23M/4.1M samples (30%), 95.2k samples/s, 30s left`."""

    def __init__(self, iterable=None, total=None, desc: str = "", unit: str = "it",
                 initial: int = 0, name: str | None = None, first: float = FIRST_LINE_S,
                 every: float = EVERY_S, final: bool = True, clock=None, **_ignored):
        import time

        self.iterable, self.desc, self.unit = iterable, desc, unit
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.n, self.start_n = total, initial, initial
        self.postfix = ""
        self._clock = clock or time.perf_counter
        self._t0 = self._clock()
        self._next = self._t0 + first
        self._every = every
        self._final = final
        self._printed = self._closed = False
        self._log = get_logger(name or (desc.split()[0] if desc else "progress"))

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def update(self, n: int = 1) -> None:
        self.n += n
        now = self._clock()
        if now >= self._next:
            self._next = now + self._every
            self._printed = True
            self._log.info(self.line(now))

    def line(self, now: float) -> str:
        el = max(now - self._t0, 1e-9)
        rate = (self.n - self.start_n) / el
        done = f"{si_text(self.n)}/{si_text(self.total)}" if self.total else si_text(self.n)
        parts = [f"{done} {self.unit}s" + (f" ({100 * self.n / self.total:.0f}%)" if self.total else "")]
        parts.append(f"{si_text(rate)} {self.unit}s/s")
        if self.total and rate > 0:
            parts.append(f"{duration_text(max(self.total - self.n, 0) / rate)} left")
        if self.postfix:
            parts.append(self.postfix)
        return f"{self.desc}: " + ", ".join(parts)

    def close(self) -> None:
        """A last line with the loop's count and time, unless it printed one already or runs
        under CI (where short loops stay silent)."""
        if self._closed:
            return
        self._closed = True
        if not self._printed and self._final:
            now = self._clock()
            self._log.info(f"{self.desc}: {si_text(self.n)} {self.unit}s in "
                           f"{max(now - self._t0, 0):.1f} s")


def progress(iterable=None, total=None, desc: str = "", unit: str = "it", name: str | None = None,
             **kw):
    """A tqdm progress bar on stderr when it is a terminal (or BTF_PROGRESS=1); otherwise
    (piped, a log file, CI) a LineProgress on the logger `name` (default: desc's first word),
    which prints a line with done/total, rate and time left every few seconds."""
    from tqdm import tqdm

    show = os.environ.get("BTF_PROGRESS") == "1" or (not quiet() and sys.stderr.isatty())
    if not show:
        every = CI_EVERY_S if quiet() else EVERY_S
        return LineProgress(iterable, total=total, desc=desc, unit=unit, name=name,
                            first=every if quiet() else FIRST_LINE_S, every=every,
                            final=not quiet(), **kw)
    return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False,
                **kw)
