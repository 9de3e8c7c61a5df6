"""What the compiled kernels are compiled with.

An integer constant passed to a kernel from another kernel is a numpy integer (``np.int64``), not a Python one:
numba types a Python literal as that one value and compiles the kernel once more for it, seconds of a fresh
install's first run for a kernel such as :func:`pipeline.detect.edge_fit.fit_edges`.
"""

FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
"""LLVM's fast-math flags without ``reassoc``, for numba's ``fastmath=`` (a set, as numba requires).

Reassociation lets LLVM vectorize a sum in an order of its own choosing. With it, the fast fit compiled in a fresh
process and the same fit loaded from numba's cache summed a sphere's annulus in different orders (numba links a copy
of a kernel into each kernel that calls it, and the two processes likely ran different copies): positions differed in
their last bits, and a detection resumed in another process was not the uninterrupted one bit for bit. Without it
every sum is taken in the order the source gives, whichever copy runs; the fast method's fit pays for it in time (the
bench report's detection rows)."""
