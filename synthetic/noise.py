"""Counter-based normal deviates for the camera's pixel noise, computed where they are used.

Pixel pair k of a frame with key K (64 bits, from the scene's seed and the frame's index; k = y ⌈W/2⌉ + x for
row y) takes its deviates from one SplitMix64 output (Steele, Lea & Flood, OOPSLA 2014; the finalizer of
Stafford's "Mix13"):

    h = mix(K + (k + 1) · 0x9E3779B97F4A7C15),

whose upper 32 bits give u₁ = (h₃₂ + ½) 2⁻³² in (0, 1) and 24 further bits u₂ in [0, 1). The Box–Muller transform
(Box & Muller, Ann. Math. Stat. 29, 610 (1958)) turns them into two independent standard normal deviates,

    z₀ = ρ cos 2πu₂,   z₁ = ρ sin 2πu₂,   ρ = √(−2 ln u₁),

used for columns x and x + ⌈W/2⌉ of row y, so every pixel's deviate is a pure function of (K, row,
column): frames are the same whatever thread renders them and in whatever order. ln, sin and cos are evaluated with
single-precision polynomials (errors below 2e-6 absolute, tested; no library calls), so the compiler vectorizes the
whole loop; with u₁ ≥ 2⁻³³ the largest |z| is 6.8 (a deviate beyond it has probability 1e-11).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic


@intrinsic
def _float_bits(typingctx, value):  # pragma: no cover - compiled
    """The bits of a float32 as an int32 (a bit cast; no conversion)."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.int32(types.float32), codegen


@intrinsic
def _bits_float(typingctx, value):  # pragma: no cover - compiled
    """The float32 whose bits are an int32."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


_S = tuple(np.float32((-1) ** n / math.factorial(2 * n + 1)) for n in range(8))
"""Taylor coefficients of sin θ / θ in θ², to θ¹⁴."""
_C = tuple(np.float32((-1) ** n / math.factorial(2 * n)) for n in range(9))
"""Taylor coefficients of cos θ in θ², to θ¹⁶."""
_SQRT_HALF_BITS = 0x3F3504F3  # float32 bits of √½: mantissas are reduced into [√½, √2)


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy", inline="always")
def log_unit(x):  # pragma: no cover - compiled
    """ln x for a positive, normal float32 x: x = 2ᵉ m with m in [√½, √2), ln m = 2 atanh s, s = (m − 1)/(m + 1),
    by its series to s⁹ (|s| ≤ 0.172, truncation below 1e-9)."""
    bits = np.int64(_float_bits(x))
    exponent = (bits - _SQRT_HALF_BITS) >> 23
    mantissa = _bits_float(np.int32(bits - (exponent << 23)))
    s = (mantissa - np.float32(1.0)) / (mantissa + np.float32(1.0))
    s2 = s * s
    series = np.float32(2.0) + s2 * (
        np.float32(2.0 / 3.0) + s2 * (np.float32(2.0 / 5.0) + s2 * (np.float32(2.0 / 7.0) + s2 * np.float32(2.0 / 9.0)))
    )
    return np.float32(exponent) * np.float32(math.log(2.0)) + s * series


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy", inline="always")
def sincos_turn(u):  # pragma: no cover - compiled
    """sin 2πu and cos 2πu for u in [0, 1): Taylor series of sin θ and cos θ to θ¹⁵ and θ¹⁶ on θ = 2π(u − ½) in
    [−π, π) (truncation below 1.5e-7), negated (2πu = θ + π)."""
    theta = np.float32(2.0 * math.pi) * (u - np.float32(0.5))
    t2 = theta * theta
    sine = theta * (
        _S[0] + t2 * (_S[1] + t2 * (_S[2] + t2 * (_S[3] + t2 * (_S[4] + t2 * (_S[5] + t2 * (_S[6] + t2 * _S[7]))))))
    )
    cosine = _C[0] + t2 * (
        _C[1] + t2 * (_C[2] + t2 * (_C[3] + t2 * (_C[4] + t2 * (_C[5] + t2 * (_C[6] + t2 * (_C[7] + t2 * _C[8]))))))
    )
    return -sine, -cosine


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy", inline="always")
def normal_pair(key, counter):  # pragma: no cover - compiled
    """Two independent standard normal deviates (float32) for one counter under one key (see the module)."""
    h = key + np.uint64(counter + 1) * np.uint64(0x9E3779B97F4A7C15)
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h = h ^ (h >> np.uint64(31))
    u1 = (np.float32(np.int64(h >> np.uint64(32))) + np.float32(0.5)) * np.float32(2.0**-32)
    u2 = np.float32(np.int64(h >> np.uint64(8)) & 0xFFFFFF) * np.float32(2.0**-24)
    radius = np.sqrt(np.float32(-2.0) * log_unit(u1))
    sine, cosine = sincos_turn(u2)
    return radius * cosine, radius * sine


@numba.njit(nogil=True, cache=True, fastmath=True, error_model="numpy")
def fill_normal(key, out):  # pragma: no cover - compiled
    """Fill a float32 image with the standard normal deviates the camera draws for its pixels under ``key``: pair
    x of row y (counter y ⌈W/2⌉ + x) feeds columns x and ⌈W/2⌉ + x; an odd row's middle column takes the first
    deviate of the row's last counter."""
    height, width = out.shape
    pairs = width // 2
    half = width - pairs
    for y in range(height):
        # Row halves as separate views: with both stores into one array the loop is not vectorized.
        left = out[y, :pairs]
        right = out[y, half:]
        for x in range(pairs):
            left[x], right[x] = normal_pair(key, y * half + x)
        if half > pairs:
            out[y, pairs] = normal_pair(key, y * half + pairs)[0]
