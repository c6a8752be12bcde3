"""Progress bars on stderr: tqdm's, behind the small interface arpctl's loops use.

On a terminal the bar redraws at most 10 times a second. On a non-terminal stderr (CI logs,
`2> log`, an ablation cell's log) it prints a whole line every `log_every` seconds instead of
carriage-return redraws, so logs stay readable.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class _Lines:
    """A file for tqdm that turns each carriage-return redraw into a line of its own."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


class Progress:
    """`with Progress(total, "train") as bar: bar.update(1, loss=0.1)`.

    `set(**postfix)` changes the fields shown after the bar; `refresh(**postfix)` redraws (elapsed
    time, postfix) without counting progress, for long waits; `n` may be assigned to count work
    done before (a resumed run). Redraws are rate-limited: 0.1 s on a terminal, else `log_every`.
    """

    def __init__(self, total: int | None, desc: str = "", unit: str = "it",
                 stream=None, log_every: float = 10.0, enabled: bool = True):
        stream = stream or sys.stderr
        tty = hasattr(stream, "isatty") and stream.isatty()
        self.postfix: dict[str, object] = {}
        # miniters=0: every update (even of 0) redraws once the interval has passed. smoothing=0: the
        # rate is the run's average; tqdm's moving average over redraws counts each refresh of a long
        # wait as a step of no work, which made an ablation of 16-minute cells read 10 s/cell.
        # position=0 off a terminal: a log of whole lines has no rows to move between, and tqdm would
        # otherwise give a bar opened beside another one a lower row and write cursor-up escapes
        self._bar = tqdm(total=total or None, desc=desc or None, unit=unit, file=stream if tty else _Lines(stream),
                         disable=not enabled, mininterval=0.1 if tty else log_every, miniters=0, smoothing=0,
                         dynamic_ncols=tty, ascii=None if tty else True, position=None if tty else 0)

    @property
    def n(self) -> int:
        return self._bar.n

    @n.setter
    def n(self, value: int) -> None:
        # counted as done before this bar started: not part of its rate
        self._bar.n = self._bar.last_print_n = self._bar.initial = value

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set(self, **postfix) -> None:
        self.postfix.update(postfix)
        self._bar.set_postfix_str(" ".join(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                                           for key, value in self.postfix.items()), refresh=False)

    def update(self, n: int = 1, **postfix) -> None:
        if postfix:
            self.set(**postfix)
        self._bar.update(n)

    def refresh(self, **postfix) -> None:
        """Redraw (elapsed time, postfix) without counting progress: for long waits."""
        self.update(0, **postfix)

    def close(self) -> None:
        self._bar.close()
