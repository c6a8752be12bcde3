"""A dependency-free progress bar on stderr with rate and ETA."""

from __future__ import annotations

import sys
import time


def _fmt_seconds(s: float) -> str:
    s = int(max(s, 0))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


class Progress:
    """`with Progress(total, "train") as bar: bar.update(1, loss=0.1)`.

    Redraws at most 10 times a second; on a non-terminal stderr it prints a line every
    `log_every` seconds instead, so logs of CI runs stay readable.
    """

    def __init__(self, total: int | None, desc: str = "", unit: str = "it",
                 stream=None, log_every: float = 10.0, enabled: bool = True):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.log_every = log_every
        self.n = 0
        self.postfix: dict[str, object] = {}
        self.start = time.monotonic()
        self._last_draw = 0.0

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set(self, **postfix) -> None:
        self.postfix.update(postfix)

    def update(self, n: int = 1, **postfix) -> None:
        self.n += n
        self.postfix.update(postfix)
        now = time.monotonic()
        interval = 0.1 if self.tty else self.log_every
        if now - self._last_draw >= interval or (self.total and self.n >= self.total):
            self._draw(now)

    def refresh(self, **postfix) -> None:
        """Redraw (elapsed time, ETA, postfix) without counting progress: for long waits."""
        self.update(0, **postfix)

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        elapsed = now - self.start
        rate = self.n / elapsed if elapsed > 0 else 0.0
        parts = [self.desc] if self.desc else []
        if self.total:
            frac = min(self.n / self.total, 1.0)
            filled = int(frac * 20)
            eta = (self.total - self.n) / rate if rate > 0 else 0.0
            parts.append(f"{frac:4.0%} |{'#' * filled}{'.' * (20 - filled)}| {self.n}/{self.total}")
            parts.append(f"[{_fmt_seconds(elapsed)}<{_fmt_seconds(eta)}, {rate:.2f} {self.unit}/s]")
        else:
            parts.append(f"{self.n} {self.unit} [{_fmt_seconds(elapsed)}, {rate:.2f} {self.unit}/s]")
        for key, value in self.postfix.items():
            parts.append(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}")
        return " ".join(parts)

    def _draw(self, now: float) -> None:
        if not self.enabled:
            return
        self._last_draw = now
        text = self.line(now)
        if self.tty:
            self.stream.write("\r\x1b[2K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\x1b[2K" + self.line() + "\n")
        elif self.n and time.monotonic() - self._last_draw > 0.5:
            self.stream.write(self.line() + "\n")
        self.stream.flush()
