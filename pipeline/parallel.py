"""Frame-parallel work on threads: the compiled kernels release the GIL, so threads use every core."""

from __future__ import annotations

import contextvars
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
    function: Callable[[Item], Result],
    items: Iterable[Item],
    workers: int | None = None,
    lookahead: int = 2,
    batch: int = 4,
) -> Iterator[Result]:
    """``function`` of each item on ``workers`` threads, yielded in the order of ``items``.

    Items are drawn from ``items`` in the calling thread (a movie decodes there, beside the workers) and handed to
    the workers ``batch`` at a time: a task per item costs a thread hand-over per frame, which is a noticeable
    part of a fast detector's frame. At most ``lookahead`` × ``workers`` batches are in flight, so memory stays
    bounded. If drawing an item raises, the results of the items drawn before it are yielded first, then the error
    is raised. Each batch runs in a copy of the caller's context variables, as the caller would (a Dask worker finds
    itself through one, :func:`distributed.get_worker`).
    """
    workers = workers or default_workers()
    if workers == 1:
        for item in items:
            yield function(item)
        return

    def run(chunk: list[Item]) -> list[Result]:
        return [function(item) for item in chunk]

    source = iter(items)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque = deque()
        failure: Exception | None = None
        while failure is None:
            chunk: list[Item] = []
            try:
                for _ in range(batch):
                    chunk.append(next(source))
            except StopIteration:
                pass
            except Exception as error:
                failure = error
            if not chunk:
                break
            pending.append(pool.submit(contextvars.copy_context().run, run, chunk))
            if len(chunk) < batch:
                break
            if len(pending) > lookahead * workers:
                yield from pending.popleft().result()
        while pending:
            yield from pending.popleft().result()
        if failure is not None:
            raise failure
