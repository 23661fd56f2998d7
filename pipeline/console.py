"""One place for console output: logging with stage names and progress bars on long loops.
Under CI=true progress bars are off and only warnings and one-line stage messages print."""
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


def progress(iterable=None, total=None, desc: str = "", unit: str = "it", **kw):
    """A tqdm progress bar on stderr, disabled under CI=true or when stderr is not a terminal
    (unless BTF_PROGRESS=1)."""
    from tqdm import tqdm

    show = os.environ.get("BTF_PROGRESS") == "1" or (not quiet() and sys.stderr.isatty())
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=not show,
                dynamic_ncols=True, leave=False, **kw)
