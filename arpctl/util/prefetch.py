"""Run a producer ahead of its consumer: `for item in prefetched(items, depth=2)`.

The producer (an iterator) runs in a background thread and keeps up to `depth` items ready, so
its work (reading a bag, decoding frames) overlaps the consumer's (encoding video). Items come
out in order; an exception in the producer is raised in the consumer at that point; when the
consumer stops early (an error, Ctrl-C), the producer is told to stop at its next item, and
waited for a few seconds at most (it is a daemon thread: a long read never holds up an exit).
"""

from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")
_DONE = object()


def prefetched(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry) -> bool:
        while not stop.is_set():
            try:
                ready.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((_DONE, None))
        except BaseException as err:  # noqa: BLE001 - handed to the consumer, which raises it
            put((_DONE, err))

    thread = threading.Thread(target=produce, name="arpctl-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            try:
                item, err = ready.get(timeout=0.1)  # a timeout keeps Ctrl-C responsive
            except queue.Empty:
                continue
            if err is not None:
                raise err
            if item is _DONE:
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5.0)
