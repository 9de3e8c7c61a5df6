"""Progress bars for long stages: tqdm on a terminal, nothing otherwise."""

from __future__ import annotations

import sys
from typing import Any


def progress(iterable: Any = None, *, total: int | None = None, desc: str = "", quiet: bool = False) -> Any:
    """A tqdm progress bar on standard error, shown only on a terminal and never with ``quiet``."""
    from tqdm import tqdm

    disable = quiet or not sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, disable=disable, leave=False, unit="frame", dynamic_ncols=True)


class NoProgress:
    """Stands in for a progress bar when none is wanted: a context manager whose ``update`` does nothing."""

    def __init__(self, total: int | None = None, desc: str = "") -> None:
        self.total = total

    def __enter__(self) -> NoProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int = 1) -> None:
        return None
