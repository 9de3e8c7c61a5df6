"""The camera's counter-based normal deviates: their distribution, their independence, the polynomial functions
behind them, and the layout the camera's digitizer shares with them."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy import stats

from synthetic.noise import fill_normal, log_unit, sincos_turn
from synthetic.render import Camera, FrameInput
from tests.conftest import small_scene


@pytest.fixture(scope="module")
def deviates():
    image = np.empty((2000, 2000), dtype=np.float32)
    fill_normal(np.uint64(20261215), image)
    return image


def test_deviates_follow_the_standard_normal(deviates):
    z = deviates.ravel().astype(np.float64)
    count = z.size
    assert abs(z.mean()) < 5 / math.sqrt(count)
    assert abs(z.var() - 1.0) < 5 * math.sqrt(2.0 / count)
    assert abs(stats.skew(z)) < 5 * math.sqrt(6.0 / count)
    assert abs(stats.kurtosis(z)) < 5 * math.sqrt(24.0 / count)
    assert stats.kstest(z[::4], "norm").pvalue > 1e-3
    for beyond in (2.0, 3.0, 4.0):
        expected = 2.0 * stats.norm.sf(beyond)
        observed = np.mean(np.abs(z) > beyond)
        assert abs(observed - expected) < 5 * math.sqrt(expected / count)


def test_deviates_are_independent_between_pixels(deviates):
    limit = 5 / math.sqrt(deviates.size / 2)
    half = deviates.shape[1] // 2
    pairs = (deviates[:, :half], deviates[:, half:])  # the two deviates of one Box–Muller pair
    neighbours = (deviates[:, :-1], deviates[:, 1:])
    rows = (deviates[:-1], deviates[1:])
    for a, b in (pairs, neighbours, rows):
        a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
        assert abs(np.corrcoef(a, b)[0, 1]) < limit
        assert abs(np.corrcoef(a * a, b * b)[0, 1]) < limit  # uncorrelated squares too: not merely orthogonal


def test_keys_give_independent_frames_and_the_same_key_the_same_frame():
    first, again, other = (np.empty((256, 255), dtype=np.float32) for _ in range(3))
    fill_normal(np.uint64(1), first)
    fill_normal(np.uint64(1), again)
    fill_normal(np.uint64(2), other)
    assert np.array_equal(first, again)
    assert abs(np.corrcoef(first.ravel(), other.ravel())[0, 1]) < 5 / math.sqrt(first.size)
    assert np.all(np.isfinite(first)) and first.std() == pytest.approx(1.0, abs=0.02)  # odd width: middle column


@numba.njit
def _evaluate(values):  # pragma: no cover - compiled
    out = np.empty((values.size, 3), dtype=np.float32)
    for i in range(values.size):
        out[i, 0] = log_unit(values[i])
        out[i, 1], out[i, 2] = sincos_turn(values[i])
    return out


def test_log_sin_and_cos_polynomials_are_accurate():
    u = np.random.default_rng(5).random(10**6).astype(np.float32)
    u = np.concatenate([u[u > 0], np.float32([2.0**-33, 0.5, 0.70710677, 0.7071068, 1.0 - 2.0**-24])])
    values = _evaluate(u)
    exact = u.astype(np.float64)
    assert np.abs(values[:, 0] - np.log(exact)).max() < 2e-6
    assert np.abs(values[:, 1] - np.sin(2 * np.pi * exact)).max() < 2e-6
    assert np.abs(values[:, 2] - np.cos(2 * np.pi * exact)).max() < 2e-6


def test_camera_adds_the_deviates_of_its_frame_key():
    """The digitizer draws the same deviates as fill_normal, pixel for pixel: μ + √(σ_r² + μ) z, times the gain."""
    camera = Camera(small_scene("effects.quantization=false", "effects.saturation=false"))
    expected = camera.expected(FrameInput(*(np.array([100.0, 180.0]),) * 2, np.zeros(2), np.zeros(2)))
    frame_index = 11
    key = np.random.SeedSequence([camera.scene.seed, 2, frame_index]).generate_state(1, dtype=np.uint64)[0]
    z = np.empty(expected.shape, dtype=np.float32)
    fill_normal(key, z)
    read = camera.scene.optics.read_noise_e
    predicted = (expected + np.sqrt(read**2 + expected) * z) * camera.gain
    assert np.allclose(camera.digitize(expected, frame_index), predicted, rtol=1e-5, atol=1e-4)
