"""What the compiled kernels are compiled with.

An integer constant passed to a kernel from another kernel is a numpy integer (``np.int64``), not a Python one:
numba types a Python literal as that one value and compiles the kernel once more for it, seconds of a fresh
install's first run for a kernel such as :func:`pipeline.detect.edge_fit.fit_edges`.

After an install or an upgrade the kernels are compiled once, a minute or two of the first detection; a user should
know that the wait is not the movie's (:func:`first_compilation`, :data:`COMPILE_NOTE`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
"""LLVM's fast-math flags without ``reassoc``, for numba's ``fastmath=`` (a set, as numba requires).

Reassociation lets LLVM vectorize a sum in an order of its own choosing. With it, the fast fit compiled in a fresh
process and the same fit loaded from numba's cache summed a sphere's annulus in different orders (numba links a copy
of a kernel into each kernel that calls it, and the two processes likely ran different copies): positions differed in
their last bits, and a detection resumed in another process was not the uninterrupted one bit for bit. Without it
every sum is taken in the order the source gives, whichever copy runs; the fast method's fit pays for it in time (the
bench report's detection rows)."""

COMPILE_NOTE = (
    "compiling grainpipe's numerical kernels for this machine, once after installing (a minute or two); later runs "
    "load them from numba's cache"
)
"""What is said when the first of grainpipe's kernels compiles."""


@contextlib.contextmanager
def first_compilation(say: Callable[[], None]) -> Iterator[None]:
    """Within it, call ``say()`` once, when numba compiles the first kernel of a ``pipeline`` module, in whichever
    thread compiles it. Numba's compile event fires only for a real compilation, never for a kernel loaded from its
    cache; numba compiles one kernel at a time, so the events never race."""
    from numba.core import event

    class FirstCompile(event.Listener):
        said = False

        def on_start(self, occurrence: event.Event) -> None:
            if not self.said and occurrence.data["dispatcher"].py_func.__module__.startswith("pipeline."):
                self.said = True
                say()

        def on_end(self, occurrence: event.Event) -> None:
            return None

    with event.install_listener("numba:compile", FirstCompile()):
        yield
