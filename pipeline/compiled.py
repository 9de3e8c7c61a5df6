"""What the compiled kernels are compiled with."""

FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
"""LLVM's fast-math flags without ``reassoc``, for numba's ``fastmath=`` (a set, as numba requires).

Reassociation lets LLVM vectorize a sum in an order of its own choosing, and numba compiles a kernel again inside each
kernel that calls it: the fit compiled in a fresh process and the fit loaded from numba's cache then summed a sphere's
annulus in different orders, their positions differed by 10⁻¹⁴ px, and a detection resumed in another process was not
the uninterrupted one bit for bit. Without it every sum is taken in the order the source gives, whichever copy runs;
the fast method's fit pays for it in time (the bench report's detection rows)."""
