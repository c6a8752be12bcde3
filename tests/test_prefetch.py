"""prefetched(): a producer thread ahead of its consumer, in order, errors and early stops included."""

import threading
import time

import pytest

from arpctl.util.prefetch import prefetched


def test_items_in_order_while_the_producer_runs_ahead():
    made = []

    def produce():
        for i in range(6):
            made.append(i)
            yield i

    out = []
    for item in prefetched(produce(), depth=2):
        if item == 0:
            time.sleep(0.2)          # the consumer is slow: the producer has made more meanwhile
            assert len(made) >= 3
        out.append(item)
    assert out == list(range(6))


def test_a_producer_error_is_raised_in_the_consumer_at_its_place():
    def produce():
        yield 1
        raise ValueError("bad bag")

    got = []
    with pytest.raises(ValueError, match="bad bag"):
        for item in prefetched(produce()):
            got.append(item)
    assert got == [1]


def test_stopping_early_stops_the_producer():
    before = threading.active_count()

    def produce():
        i = 0
        while True:
            yield i
            i += 1

    for item in prefetched(produce(), depth=1):
        if item == 3:
            break
    time.sleep(0.05)
    assert threading.active_count() == before
