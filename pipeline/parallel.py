"""Frame-parallel work on threads: the compiled kernels release the GIL, so threads use every core."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

Item = TypeVar("Item")
Result = TypeVar("Result")


def default_workers() -> int:
    """One thread per core."""
    return os.cpu_count() or 1


def ordered_map(
    function: Callable[[Item], Result], items: Iterable[Item], workers: int | None = None, lookahead: int = 2
) -> Iterator[Result]:
    """``function`` of each item on ``workers`` threads, yielded in the order of ``items``.

    Items are drawn from ``items`` in the calling thread (a movie decodes there, beside the workers) and at most
    ``lookahead`` × ``workers`` are in flight, so memory stays bounded. If drawing an item raises, the results of
    the items drawn before it are yielded first, then the error is raised.
    """
    workers = workers or default_workers()
    if workers == 1:
        for item in items:
            yield function(item)
        return
    source = iter(items)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        while True:
            try:
                item = next(source)
            except StopIteration:
                break
            except Exception:
                while pending:
                    yield pending.popleft().result()
                raise
            pending.append(pool.submit(function, item))
            if len(pending) > lookahead * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
