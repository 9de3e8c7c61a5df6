"""The ordered thread map behind frame-parallel stages."""

from __future__ import annotations

import threading
import time

import pytest

from pipeline.parallel import ordered_map


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_results_come_in_the_order_of_the_items(workers):
    def slow_for_even(item):
        time.sleep(0.002 if item % 2 == 0 else 0.0)
        return item * item, threading.get_ident()

    results = list(ordered_map(slow_for_even, range(40), workers))
    assert [value for value, _ in results] == [i * i for i in range(40)]
    if workers > 1:
        assert len({ident for _, ident in results}) > 1


def test_items_drawn_before_a_failure_are_delivered_then_the_failure_raised():
    def items():
        yield from range(5)
        raise OSError("the movie ends")

    delivered = []
    with pytest.raises(OSError, match="the movie ends"):
        for value in ordered_map(lambda item: item + 100, items(), workers=2):
            delivered.append(value)
    assert delivered == [100, 101, 102, 103, 104]


def test_at_most_lookahead_times_workers_batches_are_in_flight():
    drawn = []

    def items():
        for index in range(100):
            drawn.append(index)
            yield index

    consumed = 0
    for _ in ordered_map(lambda item: item, items(), workers=2, lookahead=2, batch=3):
        consumed += 1
        assert len(drawn) - consumed <= (2 * 2 + 1) * 3
    assert consumed == 100


def test_the_workers_see_the_caller_s_context_variables():
    """As the caller would: a Dask task's threads find their worker through one."""
    import contextvars

    movie = contextvars.ContextVar("movie")
    movie.set("phi_0.7000")

    def seen_from_a_thread(item):
        time.sleep(0.002)
        return movie.get(None), threading.get_ident()

    seen = list(ordered_map(seen_from_a_thread, range(12), 2, batch=1))
    assert all(value == "phi_0.7000" for value, _ in seen) and len({ident for _, ident in seen}) > 1
