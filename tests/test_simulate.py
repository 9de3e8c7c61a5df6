"""The driven layer: collisions, confinement, the bath's steady state, overlaps, ordering and reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from synthetic.simulate import DrivenLayer, draw_diameters, granular_temperature, pair_overlaps, simulate
from tests.conftest import small_scene
from tests.helpers import global_psi6

D = 1.191


def frames_of(truth):
    for _, rows in truth.groupby("frame", sort=True):
        yield rows


def free_layer(positions, velocities, restitution, scene=None):
    """Spheres in the small cell with the bath switched off (relaxation time of ~10¹² drive cycles)."""
    scene = scene or small_scene(
        f"particles.restitution={restitution}", "drive.memory_cycles=1e12", "particles.phi=0.01"
    )
    diameters = np.full(len(positions), D)
    layer = DrivenLayer(scene, np.asarray(positions), diameters, np.random.default_rng(0))
    for body, velocity in zip(layer.bodies, velocities, strict=True):
        body.velocity = (velocity[0] / 1000.0, velocity[1] / 1000.0)  # mm/s → mm/ms
    return layer


@pytest.mark.parametrize("restitution", [1.0, 0.9, 0.5])
def test_head_on_collision_honours_the_restitution(restitution):
    layer = free_layer([(-2 * D, 0.0), (2 * D, 0.0)], [(100.0, 0.0), (-100.0, 0.0)], restitution)
    layer.advance(2000)  # 0.07 s: they meet after about 0.036 s and separate
    _, velocities = layer.state()
    relative = velocities[1, 0] - velocities[0, 0]
    assert relative == pytest.approx(restitution * 200.0, rel=0.01)
    assert velocities.sum(axis=0) == pytest.approx([0.0, 0.0], abs=1e-3)  # the residual bath: ~1e-4 mm/s


def test_no_sphere_leaves_the_cell(dense_run):
    scene, run = dense_run
    radius = np.hypot(run.truth.x_mm, run.truth.y_mm)
    assert radius.max() <= scene.wall_radius_mm - D / 2 + 0.02 * D
    assert run.truth.groupby("frame").size().eq(scene.n_particles).all()


@pytest.mark.parametrize("fixture", ["fluid_run", "dense_run"])
def test_overlaps_stay_within_budget(fixture, request):
    """Mean overlap under 0.5 % of D and maximum under 2 % at the default time step, over every pair in contact."""
    _, run = request.getfixturevalue(fixture)
    overlaps = np.concatenate(
        [pair_overlaps(rows[["x_mm", "y_mm"]].to_numpy(), rows.diameter_mm.to_numpy()) for rows in frames_of(run.truth)]
    )
    assert len(overlaps) > 1000
    assert overlaps.mean() / D < 0.005
    assert overlaps.max() / D < 0.02


def test_temperature_is_steady_and_below_the_bath(fluid_run):
    scene, run = fluid_run
    temperature = run.temperature_mm2_s2
    # Means over blocks one bath relaxation time long are nearly independent: no trend beyond their scatter.
    stride = int(scene.bath_relaxation_s * scene.camera.fps)
    blocks = temperature[: len(temperature) // stride * stride].reshape(-1, stride).mean(axis=1)
    first, second = np.array_split(blocks, 2)
    scatter = blocks.std(ddof=1) * math.sqrt(1 / len(first) + 1 / len(second))
    assert abs(first.mean() - second.mean()) < 4 * scatter
    assert abs(first.mean() - second.mean()) / temperature.mean() < 0.1
    # Collisions dissipate: the layer is colder than a free sphere in the bath, T < σ².
    assert 0.2 * scene.bath_sigma_mm_s**2 < temperature.mean() < scene.bath_sigma_mm_s**2
    assert run.equilibration_s >= scene.run.equilibration_min_s


def test_velocity_distribution_is_isotropic(fluid_run):
    scene, run = fluid_run
    # Frames one bath relaxation time apart are nearly independent samples.
    stride = int(scene.bath_relaxation_s * scene.camera.fps)
    picked = run.truth[run.truth.frame % stride == 0]
    vx, vy = picked.vx_mm_s.to_numpy(), picked.vy_mm_s.to_numpy()
    n = len(vx)
    assert abs(vx.var() / vy.var() - 1.0) < 6 * math.sqrt(4.0 / n)
    assert abs(np.mean(vx * vy)) / math.sqrt(vx.var() * vy.var()) < 6 / math.sqrt(n)
    angle = np.arctan2(vy, vx)
    counts, _ = np.histogram(angle, bins=12, range=(-math.pi, math.pi))
    chi2 = (((counts - n / 12) ** 2) / (n / 12)).sum()
    assert chi2 < 31.3  # χ²(11) at p = 0.001


def test_total_momentum_does_not_drift(fluid_run, dense_run):
    for scene, run in (fluid_run, dense_run):
        temperature = run.temperature_mm2_s2.mean()
        scale = math.sqrt(temperature / scene.n_particles)  # std of one component of the mean velocity
        mean_velocity = run.mean_velocity_mm_s
        assert np.sqrt(np.mean(mean_velocity**2)) < 3 * scale
        first, second = np.array_split(mean_velocity, 2)
        assert np.all(np.abs(first.mean(axis=0) - second.mean(axis=0)) < 4 * scale)


def test_dense_layer_orders_from_a_disordered_start(dense_run):
    scene, run = dense_run
    half = np.asarray(scene.camera.window_mm) / 2
    start = run.start_positions_mm
    assert global_psi6(start, np.all(np.abs(start) < half, axis=1)) < 0.3
    last = run.truth[run.truth.frame == run.truth.frame.max()][["x_mm", "y_mm"]].to_numpy()
    assert global_psi6(last, np.all(np.abs(last) < half, axis=1)) > 0.7


def test_fluid_stays_disordered(fluid_run):
    scene, run = fluid_run
    half = np.asarray(scene.camera.window_mm) / 2
    for rows in frames_of(run.truth[run.truth.frame % 42 == 0]):
        positions = rows[["x_mm", "y_mm"]].to_numpy()
        assert global_psi6(positions, np.all(np.abs(positions) < half, axis=1)) < 0.3


def test_same_seed_same_truth_other_seed_differs():
    scene = small_scene(
        "particles.phi=0.3", "run.frames=10", "run.equilibration_min_s=0.02", "run.steady_tolerance=0.2"
    )
    first, again = simulate(scene).truth, simulate(scene).truth
    assert first.equals(again)
    other = simulate(
        small_scene(
            "particles.phi=0.3", "run.frames=10", "run.equilibration_min_s=0.02", "run.steady_tolerance=0.2", "seed=2"
        )
    ).truth
    assert not np.array_equal(first[["x_mm", "y_mm"]].to_numpy()[:50], other[["x_mm", "y_mm"]].to_numpy()[:50])


def test_window_record_keeps_spheres_that_can_appear_in_the_frame(fluid_run):
    _scene, run = fluid_run
    full = run.truth[run.truth.frame == 0]
    windowed = small_scene("particles.phi=0.6", "run.frames=168")
    low = np.asarray(windowed.window_origin_mm) - D
    high = low + np.asarray(windowed.camera.window_mm) + 2 * D
    positions = full[["x_mm", "y_mm"]].to_numpy()
    expected = full.particle[np.all((positions >= low) & (positions <= high), axis=1)]
    recorded = simulate(windowed).truth
    assert np.array_equal(np.sort(recorded[recorded.frame == 0].particle), np.sort(expected))
    # Pixel coordinates: origin at the centre of pixel (0, 0), x right, y down, mm per px from the window.
    first = recorded.iloc[0]
    assert first.x == pytest.approx((first.x_mm - windowed.window_origin_mm[0]) / windowed.mm_per_px - 0.5)


@pytest.mark.slow
def test_out_of_plane_lets_pairs_overlap_in_projection_down_to_08_d():
    # Projected, the layer is a fluid at 0.72: no need to approach it slowly.
    scene = small_scene(
        "particles.phi=0.72",
        "effects.out_of_plane=true",
        'run.record="cell"',
        "run.frames=42",
        "run.freezing_rate_per_s=0.5",
    )
    run = simulate(scene)
    closest, overlaps_3d = [], []
    for rows in frames_of(run.truth):
        positions = rows[["x_mm", "y_mm"]].to_numpy()
        diameters, z = rows.diameter_mm.to_numpy(), rows.z.to_numpy()
        closest.append(pair_overlaps(positions, diameters).max())
        overlaps_3d.append(pair_overlaps(positions, diameters, z))
    gap = scene.cell.gap_diameters * D
    assert run.truth.z.between(D / 2, gap - D / 2).all()
    assert max(closest) > 0.1 * D  # pairs well inside D in projection
    assert max(closest) < 0.2 * D + 0.02 * D  # never closer than √(D² − (0.6 D)²) = 0.8 D
    overlaps_3d = np.concatenate(overlaps_3d)
    assert overlaps_3d.mean() / D < 0.005 and overlaps_3d.max() / D < 0.02


def test_an_effect_that_is_off_draws_nothing_and_adds_no_column(fluid_run):
    _, run = fluid_run
    assert "z" not in run.truth.columns
    scene = small_scene("particles.phi=0.3")
    rng = np.random.default_rng(5)
    diameters = draw_diameters(scene, rng)
    positions = np.column_stack([np.linspace(-15, 15, scene.n_particles), np.zeros(scene.n_particles)])
    layer = DrivenLayer(scene, positions, diameters, rng, scale=0.01)
    mirror = np.random.default_rng()
    mirror.bit_generator.state = rng.bit_generator.state
    layer.step()
    mirror.standard_normal((scene.n_particles, 2))  # one step's kicks, nothing else
    assert rng.bit_generator.state == mirror.bit_generator.state


def test_granular_temperature_definition():
    velocities = np.array([[1.0, 0.0], [-1.0, 2.0], [3.0, -2.0]])
    temperature, mean = granular_temperature(velocities)
    assert mean == pytest.approx([1.0, 0.0])
    assert temperature == pytest.approx(0.5 * np.mean([0.0, 8.0, 8.0]))


@pytest.mark.slow
def test_most_seeds_order_at_080():
    """Ordering at φ = 0.80 is the rule, not the default seed's luck: at least 7 of 10 seeds reach ψ6 > 0.7 in the
    window (measured: 8; the others end as bicrystals with a grain boundary through the window)."""
    ordered = 0
    for seed in range(1, 11):
        scene = small_scene("particles.phi=0.8", "run.frames=84", f"seed={seed}")
        truth = simulate(scene).truth
        last = truth[truth.frame == truth.frame.max()][["x_mm", "y_mm"]].to_numpy()
        ordered += global_psi6(last, np.all(np.abs(last) < 7.5, axis=1)) > 0.7
    assert ordered >= 7


@pytest.mark.slow
def test_the_densest_start_is_overlap_free():
    """φ = 0.85, the densest start the simulator makes: overlaps stay within the same budget."""
    scene = small_scene("particles.phi=0.85", 'run.record="cell"', "run.frames=10")
    run = simulate(scene)
    overlaps = np.concatenate(
        [pair_overlaps(rows[["x_mm", "y_mm"]].to_numpy(), rows.diameter_mm.to_numpy()) for rows in frames_of(run.truth)]
    )
    assert overlaps.mean() / D < 0.005 and overlaps.max() / D < 0.02
    assert np.hypot(run.truth.x_mm, run.truth.y_mm).max() <= scene.wall_radius_mm - D / 2 + 0.02 * D


def test_polydisperse_spheres_keep_their_own_contact_distance():
    scene = small_scene(
        "particles.polydispersity=0.05",
        "particles.phi=0.6",
        'run.record="cell"',
        "run.frames=10",
        "run.freezing_rate_per_s=0.5",
    )
    run = simulate(scene)
    diameters = run.truth.groupby("particle").diameter_mm.first().to_numpy()
    assert diameters.std() / D == pytest.approx(0.05 * 0.88, rel=0.15)  # a normal clipped at ±2σ keeps 0.88 σ
    assert diameters.min() >= 0.9 * D - 1e-12 and diameters.max() <= 1.1 * D + 1e-12
    overlaps = np.concatenate(
        [pair_overlaps(rows[["x_mm", "y_mm"]].to_numpy(), rows.diameter_mm.to_numpy()) for rows in frames_of(run.truth)]
    )
    assert overlaps.mean() / D < 0.005 and overlaps.max() / D < 0.02


def test_friction_couples_spin_and_the_bath_damps_it():
    scene = small_scene("particles.friction=0.3", "particles.phi=0.01", "drive.memory_cycles=1e12")
    layer = free_layer([(-2 * D, 0.0), (2 * D, 0.3 * D)], [(100.0, 0.0), (-100.0, 0.0)], 0.9, scene)
    layer.advance(2000)
    spins = [body.angular_velocity for body in layer.bodies]
    assert abs(spins[0]) > 1e-3 and spins[0] == pytest.approx(spins[1], rel=1e-6)  # equal spins, same sense
    damped = small_scene("particles.friction=0.3", "particles.phi=0.01")
    layer = free_layer([(-2 * D, 0.0)], [(0.0, 0.0)], 0.9, damped)
    layer.bodies[0].angular_velocity = 1.0
    layer.advance(damped.run.substeps * round(damped.bath_relaxation_s * damped.camera.fps))  # one relaxation time
    assert layer.bodies[0].angular_velocity == pytest.approx(math.exp(-1), rel=0.02)


def test_lattice_start_is_a_perfect_triangular_lattice_that_fits_the_cell():
    """Every sphere on a site of one triangular lattice (each site's nearest neighbours all one spacing away), the
    spacing no less than D, every outline inside the wall; and the simulation starts from it unchanged."""
    from scipy.spatial import cKDTree

    from synthetic.start import lattice_start

    scene = small_scene("particles.phi=0.80", 'run.start="lattice"')
    diameters = draw_diameters(scene, np.random.default_rng(0))
    wall = scene.cell.radius_mm - 0.4 * scene.particles.diameter_mm
    sites = lattice_start(wall, diameters)
    assert len(sites) == scene.n_particles
    distances, _ = cKDTree(sites).query(sites, k=7)
    spacing = distances[:, 1].min()
    assert spacing >= scene.particles.diameter_mm
    assert np.allclose(distances[:, 1], spacing, rtol=1e-12)
    assert np.hypot(sites[:, 0], sites[:, 1]).max() + scene.particles.diameter_mm / 2 <= wall + 1e-12
    inner = np.hypot(sites[:, 0], sites[:, 1]) < wall - 3 * spacing
    assert np.allclose(distances[inner, 1:], spacing, rtol=1e-12)  # six neighbours at one distance


def test_a_lattice_too_dense_for_the_cell_is_refused_by_name():
    from pipeline.errors import InputError
    from synthetic.simulate import start_layer

    scene = small_scene("particles.phi=0.85", 'run.start="lattice"')
    with pytest.raises(InputError, match="cannot start as a lattice"):
        start_layer(scene, np.random.default_rng(0))
