"""The driven quasi-2D layer, simulated with pymunk (Chipmunk2D), and its ground truth at the camera's frame rate.

Model
-----
* Spheres of diameter D move in the horizontal plane of a circular cell (a polygon of ``cell.wall_segments``
  static segments inscribed in the circle of radius R). Sphere–sphere and sphere–wall collisions are inelastic,
  with the scene's restitution coefficients; Chipmunk multiplies the two shapes' elasticities (and frictions), so
  each sphere carries √e and the wall e_wall / √e.
* The rough vibrating plate is an Ornstein–Uhlenbeck bath on every velocity component. It kicks every
  ``run.kick_interval`` = k physics steps (a fraction of a millisecond, against τ = 20 ms) with the exact
  discretization v ← a v + σ √(1 − a²) ξ, a = exp(−k Δt / τ) (Gillespie, Phys. Rev. E 54, 2084 (1996)), with σ
  and τ from the drive (:class:`synthetic.scene.Drive`). Energy injected by the bath balances the energy lost in
  collisions and to the bath's drag: the granular temperature settles below σ².
* ``effects.out_of_plane``: each sphere also has a height z of its centre in the gap, on one of
  :data:`HEIGHT_LEVELS` levels from D/2 to gap − D/2, hopping between neighbouring levels as the bath carries it.
  Two spheres touch when their centres are D apart in 3D, i.e. at the in-plane distance √(D² − Δz²) (down to
  0.8 D in a 1.6 D gap); Chipmunk resolves those contacts itself (see :class:`DrivenLayer`). In-plane momentum is
  exchanged along the line of centres in the plane; the vertical motion is the hops' alone.
* Units inside pymunk are mm and ms, so that Chipmunk's per-second ``collision_bias`` stays representable at
  time steps of tens of microseconds; everything outside this module is in mm and s.

Reproducibility: one ``numpy.random.Generator`` from the scene's seed makes every random draw, and pymunk runs
single-threaded, so the same scene gives bit-identical truth on the same machine and library versions.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import pymunk
import pymunk.batch as batch
from scipy.spatial import cKDTree

from pipeline.errors import InputError
from pipeline.progress import NoProgress
from synthetic.scene import BUMP_DIAMETERS, BUMP_SPACING, Scene
from synthetic.start import START_PHI, disordered_start, lattice_start, start_scale

MS_PER_S = 1000.0
HEIGHT_LEVELS = 4
"""Heights a sphere can take in the gap with out-of-plane motion: D/2 to gap − D/2 in equal steps (0.2 D for the
paper's 1.6 D gap, in-plane contact distances 1, 0.980, 0.917 and 0.800 D)."""
WALL_CATEGORY, SEES_WALL = 1 << 30, 1 << 31
"""Shape-filter bits for out-of-plane motion: the wall is in WALL_CATEGORY and sees SEES_WALL; a sphere's circle
for its own level is in SEES_WALL and sees WALL_CATEGORY, so two such circles never meet through these bits."""
CONTACT_SLOP = 1e-4
"""Overlap Chipmunk leaves uncorrected, as a fraction of D."""
FREEZING_ONSET = 0.68
"""Filling fraction (a dense fluid, below the hard-disk liquid–hexatic coexistence at 0.700) above which the start
is compressed slowly."""
OVERLAP_CORRECTION_PER_STEP = 0.5
"""Fraction of an overlap that Chipmunk's bias velocity removes in one step."""


class NotSteadyError(RuntimeError):
    """The granular temperature did not become steady within ``run.equilibration_max_s``."""


@dataclass(frozen=True)
class Simulation:
    """What :func:`simulate` returns.

    Attributes
    ----------
    truth
        One row per recorded particle and frame: ``frame, particle, x, y`` (px in the camera window),
        ``x_mm, y_mm`` (mm from the cell's centre), ``vx_mm_s, vy_mm_s``, ``diameter_mm`` and, with out-of-plane
        motion, ``z`` (height of the centre above the bottom plate, mm).
    temperature_mm2_s2
        Granular temperature T = ½⟨|v − V|²⟩ over all spheres, V the mean velocity, at each recorded frame.
    mean_velocity_mm_s
        V at each recorded frame, shape (frames, 2).
    equilibration_temperature_mm2_s2
        T at each frame of the equilibration, compression excluded.
    equilibration_s
        Time from the end of compression until the temperature was steady.
    start_positions_mm
        Every sphere's position, shape (N, 2), at the end of the quick compression: a fluid at
        φ = min(φ, :data:`FREEZING_ONSET`), the disordered start from which the layer is slowly brought to φ.
    attrs
        Run-file attributes describing the run.
    """

    truth: pd.DataFrame
    temperature_mm2_s2: np.ndarray
    mean_velocity_mm_s: np.ndarray
    equilibration_temperature_mm2_s2: np.ndarray
    equilibration_s: float
    start_positions_mm: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)


class DrivenLayer:
    """A pymunk space holding the cell and the spheres, advanced one physics step at a time with the bath.

    The bath reads and writes all velocities through pymunk's batch API in one call each, so a kick costs a few
    vectorized numpy operations, whatever the number of spheres; it acts every ``run.kick_interval`` steps with
    the exact update over that interval, so its statistics do not depend on the interval.

    With out-of-plane motion each sphere sits on one of :data:`HEIGHT_LEVELS` heights in the gap and carries one
    circle per level of a possible partner; shape filters let only the circle of sphere A meant for B's level meet
    the circle of B meant for A's level, and both have the radius √(D² − Δz²) / 2, so every pair touches at its 3D
    contact distance with no per-contact Python callback. Heights hop between neighbouring levels once per frame
    (:meth:`hop_heights`).

    Parameters
    ----------
    scene
        The scene (cell, particles, drive, run, effects).
    positions_mm
        Initial centres, shape (N, 2), mm from the cell's centre; they must not overlap at ``scale``.
    diameters_mm
        Diameters, shape (N,).
    rng
        The scene's random generator; the layer draws from it at every step.
    scale
        Initial factor on every radius (compression grows it to 1 with :meth:`set_scale`).
    """

    def __init__(
        self,
        scene: Scene,
        positions_mm: np.ndarray,
        diameters_mm: np.ndarray,
        rng: np.random.Generator,
        scale: float = 1.0,
    ) -> None:
        self.scene = scene
        self.rng = rng
        self.n = len(diameters_mm)
        self.diameters_mm = np.asarray(diameters_mm, dtype=np.float64)
        self.scale = scale
        self.dt_ms = scene.time_step_s * MS_PER_S
        tau_ms = scene.bath_relaxation_s * MS_PER_S
        self.kick_interval = scene.run.kick_interval
        self.decay = math.exp(-self.kick_interval * self.dt_ms / tau_ms)
        sigma_mm_ms = scene.bath_sigma_mm_s / MS_PER_S
        self.kick_scale = sigma_mm_ms * math.sqrt(1.0 - self.decay**2)
        self.steps_taken = 0

        space = pymunk.Space()
        space.iterations = scene.run.solver_iterations
        space.collision_slop = CONTACT_SLOP * float(self.diameters_mm.mean())
        # Chipmunk removes the fraction 1 - bias**dt of an overlap per step; bias is "per time unit" (ms here).
        space.collision_bias = (1.0 - OVERLAP_CORRECTION_PER_STEP) ** (1.0 / self.dt_ms)
        self.space = space

        self.out_of_plane = scene.effects.out_of_plane
        if self.out_of_plane:
            diameter = scene.particles.diameter_mm
            self.heights_mm = height_levels_mm(scene)
            rise = self.heights_mm[:, None] - self.heights_mm[None, :]
            self.contact_mm = np.sqrt(diameter**2 - rise**2)  # in-plane contact distance between two levels
            self.level = rng.integers(0, HEIGHT_LEVELS, self.n)
            spacing = self.heights_mm[1] - self.heights_mm[0]
            self.hop_probability = (
                0.5 * min(1.0, scene.bath_sigma_mm_s / scene.camera.fps / spacing) if spacing else 0.0
            )
        partners = HEIGHT_LEVELS if self.out_of_plane else 1

        sphere_elasticity = math.sqrt(scene.particles.restitution)
        sphere_friction = math.sqrt(scene.particles.friction)
        mass_scale = scene.particles.density_kg_m3 * 1e-6  # kg/m³ → mg/mm³
        self.bodies: list[pymunk.Body] = []
        self.shapes: list[list[pymunk.Circle]] = []
        for position, diameter in zip(positions_mm, self.diameters_mm, strict=True):
            mass = mass_scale * math.pi * diameter**3 / 6.0
            body = pymunk.Body(mass, pymunk.moment_for_circle(mass, 0.0, diameter / 2.0))
            body.position = (float(position[0]), float(position[1]))
            circles = [pymunk.Circle(body, diameter * scale / 2.0) for _ in range(partners)]
            for circle in circles:
                circle.elasticity = sphere_elasticity
                circle.friction = sphere_friction
            space.add(body, *circles)
            self.bodies.append(body)
            self.shapes.append(circles)
        if self.out_of_plane:
            for index in range(self.n):
                self._place(index, int(self.level[index]))

        wall_elasticity = scene.cell.wall_restitution / sphere_elasticity
        for shape in cell_wall(scene, space.static_body, rng):
            shape.elasticity = wall_elasticity
            shape.friction = 0.0
            if self.out_of_plane:
                shape.filter = pymunk.ShapeFilter(categories=WALL_CATEGORY, mask=SEES_WALL)
            space.add(shape)

        self._check_body_order()
        self.spin = scene.particles.friction > 0.0
        self.fields = batch.BodyFields.VELOCITY | (
            batch.BodyFields.ANGULAR_VELOCITY if self.spin else batch.BodyFields(0)
        )
        self.stride = 3 if self.spin else 2
        self._read = batch.Buffer()
        self._write_array = np.zeros((self.n_records, self.stride))
        self._write = batch.Buffer()
        self._write.set_float_buf(self._write_array)
        self._state_fields = batch.BodyFields.POSITION | batch.BodyFields.VELOCITY
        self._state = batch.Buffer()

        velocities = rng.standard_normal((self.n, 2)) * sigma_mm_ms
        for body, velocity in zip(self.bodies, velocities, strict=True):
            body.velocity = (float(velocity[0]), float(velocity[1]))

    def _check_body_order(self) -> None:
        ids = batch.Buffer()
        batch.get_space_bodies(self.space, batch.BodyFields.BODY_ID, ids)
        native = np.frombuffer(ids.int_buf(), dtype=np.uintp)
        expected = np.array([body.id for body in self.bodies], dtype=np.uintp)
        if len(native) < self.n or not np.array_equal(native[: self.n], expected):
            raise RuntimeError("pymunk's batch order does not list the spheres first, in the order they were added")
        self.n_records = len(native)

    def _place(self, index: int, level: int) -> None:
        """Put sphere ``index`` on height ``level``: its circle for partner level l gets radius contact(level, l)/2
        and a filter that meets only the partner's circle for this level."""
        for partner, circle in enumerate(self.shapes[index]):
            circle.unsafe_set_radius(self.contact_mm[level, partner] * self.scale / 2.0)
            own = 1 << (level * HEIGHT_LEVELS + partner)
            other = 1 << (partner * HEIGHT_LEVELS + level)
            if partner == level:
                own, other = own | SEES_WALL, other | WALL_CATEGORY
            circle.filter = pymunk.ShapeFilter(categories=own, mask=other)
        self.level[index] = level

    @property
    def z_mm(self) -> np.ndarray:
        """Height of every sphere's centre above the bottom plate (mm); out-of-plane motion only."""
        return self.heights_mm[self.level]

    def set_scale(self, scale: float) -> None:
        """Set every sphere's collision radii to ``scale`` times their full size (compression)."""
        self.scale = scale
        if self.out_of_plane:
            for index in range(self.n):
                self._place(index, int(self.level[index]))
            return
        for circles, diameter in zip(self.shapes, self.diameters_mm, strict=True):
            circles[0].unsafe_set_radius(diameter * scale / 2.0)

    def kick(self) -> None:
        """The bath's kick on every velocity: the exact Ornstein–Uhlenbeck update over ``run.kick_interval`` steps."""
        self._read.clear()
        batch.get_space_bodies(self.space, self.fields, self._read)
        current = np.frombuffer(self._read.float_buf(), dtype=np.float64).reshape(self.n_records, self.stride)
        noise = self.rng.standard_normal((self.n, 2))
        write = self._write_array
        np.multiply(current[: self.n, :2], self.decay, out=write[: self.n, :2])
        write[: self.n, :2] += self.kick_scale * noise
        if self.spin:
            np.multiply(current[: self.n, 2], self.decay, out=write[: self.n, 2])
        batch.set_space_bodies(self.space, self.fields, self._write)

    def step(self) -> None:
        """One physics step: ``Space.step``, preceded by the bath's kick on every ``run.kick_interval``-th step."""
        if self.steps_taken % self.kick_interval == 0:
            self.kick()
        self.steps_taken += 1
        self.space.step(self.dt_ms)

    def advance(self, steps: int) -> None:
        for _ in range(steps):
            self.step()

    def advance_frame(self) -> None:
        """One camera frame: ``run.substeps`` physics steps, then, with out-of-plane motion, the height hops."""
        self.advance(self.scene.run.substeps)
        if self.out_of_plane:
            self.hop_heights()

    def hop_heights(self) -> None:
        """Move spheres one height level up or down, each with probability p = ½ min(1, σ Δt / Δz).

        σ Δt is how far the bath carries a sphere in one frame and Δz the level spacing, so a sphere crosses the gap
        in a few frames, as a sphere bouncing between the plates does. A hop that would put the sphere closer than
        its new 3D contact distance to a neighbour is refused; of two neighbours hopping at once, the one with the
        higher index stays.
        """
        draw = self.rng.random(self.n)
        target = self.level + (draw < self.hop_probability) - (draw > 1.0 - self.hop_probability)
        moving = (target != self.level) & (target >= 0) & (target < HEIGHT_LEVELS)
        if not moving.any():
            return
        positions, _ = self.state()
        pairs = cKDTree(positions).query_pairs(self.contact_mm.max() * self.scale, output_type="ndarray")
        first, second = pairs[:, 0], pairs[:, 1]
        moving[second[moving[first] & moving[second]]] = False  # of two neighbours, the lower index goes first
        level = np.where(moving, target, self.level)
        distance = np.linalg.norm(positions[first] - positions[second], axis=1)
        clash = distance < self.contact_mm[level[first], level[second]] * self.scale
        blocked = np.zeros(self.n, dtype=bool)
        blocked[first[clash]] = True
        blocked[second[clash]] = True
        for index in np.flatnonzero(moving & ~blocked):
            self._place(int(index), int(target[index]))

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (mm) and velocities (mm/s) of every sphere, each of shape (N, 2), as new arrays."""
        self._state.clear()
        batch.get_space_bodies(self.space, self._state_fields, self._state)
        records = np.frombuffer(self._state.float_buf(), dtype=np.float64).reshape(self.n_records, 4)
        return records[: self.n, 0:2].copy(), records[: self.n, 2:4] * MS_PER_S


def height_levels_mm(scene: Scene) -> np.ndarray:
    """The :data:`HEIGHT_LEVELS` heights (mm above the bottom plate) a sphere's centre takes with out-of-plane
    motion: D/2 to gap − D/2 in equal steps."""
    diameter = scene.particles.diameter_mm
    return np.linspace(diameter / 2.0, scene.cell.gap_diameters * diameter - diameter / 2.0, HEIGHT_LEVELS)


def cell_wall(scene: Scene, static_body: pymunk.Body, rng: np.random.Generator) -> list[pymunk.Shape]:
    """The cell's wall as static pymunk shapes: the polygon of ``cell.wall_segments`` sides inscribed in the circle
    of radius :attr:`Scene.wall_radius_mm` / cos(π/n), plus, for ``cell.wall = "bumpy"``, the bumps on the circle of
    radius R (drawn from ``rng``; see :class:`synthetic.scene.Cell`)."""
    outer = scene.wall_radius_mm / math.cos(math.pi / scene.cell.wall_segments)
    corners = np.linspace(0.0, 2.0 * np.pi, scene.cell.wall_segments + 1)
    shapes: list[pymunk.Shape] = [
        pymunk.Segment(
            static_body,
            (outer * math.cos(start), outer * math.sin(start)),
            (outer * math.cos(end), outer * math.sin(end)),
            0.0,
        )
        for start, end in itertools.pairwise(corners)
    ]
    if scene.cell.wall == "bumpy":
        diameter, radius = scene.particles.diameter_mm, scene.cell.radius_mm
        angle = 0.0
        while True:
            bump = diameter * rng.uniform(*BUMP_DIAMETERS) / 2.0
            shapes.append(pymunk.Circle(static_body, bump, offset=(radius * math.cos(angle), radius * math.sin(angle))))
            angle += diameter * rng.uniform(*BUMP_SPACING) / radius
            if angle > 2.0 * math.pi - diameter * BUMP_SPACING[0] / radius:
                break
    return shapes


def granular_temperature(velocities_mm_s: np.ndarray) -> tuple[float, np.ndarray]:
    """T = ½⟨|v − V|²⟩ in (mm/s)² and the mean velocity V (mm/s) of a set of velocities of shape (N, 2)."""
    mean = velocities_mm_s.mean(axis=0)
    fluctuation = velocities_mm_s - mean
    return 0.5 * float(np.mean(np.einsum("ij,ij->i", fluctuation, fluctuation))), mean


def pair_overlaps(positions_mm: np.ndarray, diameters_mm: np.ndarray, z_mm: np.ndarray | None = None) -> np.ndarray:
    """Overlap (mm) of every pair of spheres closer than contact.

    Contact is at (d_i + d_j) / 2 in the plane, or, with heights ``z_mm``, at the in-plane distance
    √(((d_i + d_j)/2)² − Δz²) at which the spheres touch in 3D.
    """
    if len(positions_mm) < 2:
        return np.zeros(0)
    reach = float(diameters_mm.max())
    pairs = cKDTree(positions_mm).query_pairs(reach, output_type="ndarray")
    first, second = pairs[:, 0], pairs[:, 1]
    distance = np.linalg.norm(positions_mm[first] - positions_mm[second], axis=1)
    contact = (diameters_mm[first] + diameters_mm[second]) / 2.0
    if z_mm is not None:
        contact = np.sqrt(np.maximum(contact**2 - (z_mm[first] - z_mm[second]) ** 2, 0.0))
    overlap = contact - distance
    return overlap[overlap > 0]


def steady_change(temperatures: np.ndarray, window: int) -> float:
    """Relative change of the mean temperature between the last ``window`` frames and the ``window`` before."""
    if len(temperatures) < 2 * window:
        return math.inf
    last = temperatures[-window:].mean()
    before = temperatures[-2 * window : -window].mean()
    return abs(last - before) / max(0.5 * (last + before), np.finfo(float).tiny)


def compression_schedule(scene: Scene) -> list[tuple[float, bool]]:
    """The filling fraction to hold during each compression frame, and whether that frame ends the quick stage.

    The quick stage grows the spheres from the dilute start (:data:`synthetic.start.START_PHI`) to
    min(φ, :data:`FREEZING_ONSET`) linearly in φ over ``run.compression_s``; above the onset of freezing the layer is
    compressed at ``run.freezing_rate_per_s`` (φ per second), slowly enough that a crystal grows from few nuclei
    rather than many, as in the experiment, where φ rises one added sphere at a time.
    """
    target, fps = scene.particles.phi, scene.camera.fps
    start = min(START_PHI, target)
    if start >= target:
        return []
    fluid = min(target, FREEZING_ONSET)
    quick = max(1, math.ceil(scene.run.compression_s * fps))
    schedule = [(start + (fluid - start) * (k + 1) / quick, k == quick - 1) for k in range(quick)]
    if target > fluid:
        slow = max(1, math.ceil((target - fluid) / scene.run.freezing_rate_per_s * fps))
        schedule += [(fluid + (target - fluid) * (k + 1) / slow, False) for k in range(slow)]
    return schedule


def draw_diameters(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    """Each sphere's diameter: D, or D (1 + p ξ) with ξ standard normal clipped to ±2 when polydisperse."""
    n, diameter, spread = scene.n_particles, scene.particles.diameter_mm, scene.particles.polydispersity
    if spread == 0.0:
        return np.full(n, diameter)
    return diameter * (1.0 + spread * np.clip(rng.standard_normal(n), -2.0, 2.0))


def start_layer(scene: Scene, rng: np.random.Generator) -> DrivenLayer:
    """The layer at its start, inside the smooth wall or the bumps' inner edge, diameters drawn: disordered,
    positions relaxed at the dilute packing's scale (:func:`synthetic.start.disordered_start`), or on a perfect
    triangular lattice at full size (``run.start = "lattice"``, :func:`synthetic.start.lattice_start`).

    Raises
    ------
    InputError
        For a lattice that cannot hold the scene's spheres without overlap.
    """
    diameters = draw_diameters(scene, rng)
    inner = scene.wall_radius_mm
    if scene.cell.wall == "bumpy":
        inner = min(inner, scene.cell.radius_mm - BUMP_DIAMETERS[1] / 2.0 * scene.particles.diameter_mm)
    if scene.run.start == "lattice":
        try:
            positions = lattice_start(inner, diameters)
        except ValueError as error:
            raise InputError("particles.phi", f"{scene.particles.phi:g} cannot start as a lattice: {error}") from None
        return DrivenLayer(scene, positions, diameters, rng, scale=1.0)
    scale = start_scale(scene.particles.phi)
    positions = disordered_start(inner, diameters * scale, rng)
    return DrivenLayer(scene, positions, diameters, rng, scale=scale)


def simulate(scene: Scene, progress: Callable[..., Any] | None = None) -> Simulation:
    """Simulate the scene from a disordered start and record the steady state at the camera's frame rate.

    Parameters
    ----------
    scene
        The validated scene.
    progress
        Optional ``tqdm``-like factory, called as ``progress(total=..., desc=...)``; the bar it returns is used
        as a context manager and advanced with ``update(1)`` once per frame.

    Returns
    -------
    Simulation
        Ground truth, temperatures and run attributes.

    Raises
    ------
    NotSteadyError
        If the granular temperature does not settle within ``run.equilibration_max_s``.
    """
    layer = start_layer(scene, np.random.default_rng(scene.seed))
    diameters = layer.diameters_mm

    fps = scene.camera.fps
    min_frames = math.ceil(scene.run.equilibration_min_s * fps)
    max_frames = math.ceil(scene.run.equilibration_max_s * fps)
    window = max(1, math.ceil(scene.run.steady_window_s * fps))
    bar = progress or NoProgress

    schedule = compression_schedule(scene) if scene.run.start == "disordered" else []
    with bar(total=len(schedule), desc="compress") as ticker:
        for phi, in_fluid in schedule:
            layer.set_scale(math.sqrt(phi / scene.particles.phi))
            layer.advance_frame()
            if in_fluid:
                start, _ = layer.state()
            ticker.update(1)
    if layer.scale != 1.0:
        layer.set_scale(1.0)
    if not any(in_fluid for _, in_fluid in schedule):
        start, _ = layer.state()

    temperatures: list[float] = []
    change = math.inf
    with bar(total=max_frames, desc="equilibrate") as ticker:
        while True:
            layer.advance_frame()
            temperatures.append(granular_temperature(layer.state()[1])[0])
            ticker.update(1)
            if len(temperatures) >= min_frames:
                change = steady_change(np.asarray(temperatures), window)
                if change < scene.run.steady_tolerance:
                    break
            if len(temperatures) >= max_frames:
                raise NotSteadyError(
                    f"granular temperature not steady after {scene.run.equilibration_max_s:g} s "
                    f"(last change {100 * change:.1f} %, tolerance {100 * scene.run.steady_tolerance:g} %)"
                )

    recorder = _Recorder(scene, diameters, layer)
    with bar(total=scene.run.frames, desc="record") as ticker:
        for frame in range(scene.run.frames):
            layer.advance_frame()
            recorder.record(frame)
            ticker.update(1)

    truth = recorder.table()
    temperature = np.asarray(recorder.temperatures)
    attrs = {
        "fps": fps,
        "mm_per_px": scene.mm_per_px,
        "diameter_px": scene.diameter_px,
        "diameter_mm": scene.particles.diameter_mm,
        "phi": scene.particles.phi,
        "n_particles": scene.n_particles,
        "cell_radius_mm": scene.cell.radius_mm,
        "window_mm": list(scene.camera.window_mm),
        "window_center_mm": list(scene.camera.center_mm),
        "sensor_px": list(scene.camera.sensor_px),
        "seed": scene.seed,
        "time_step_s": scene.time_step_s,
        "bath_sigma_mm_s": scene.bath_sigma_mm_s,
        "equilibration_s": len(temperatures) / fps,
        "granular_temperature_mm2_s2": float(temperature.mean()),
        "out_of_plane": scene.effects.out_of_plane,
    }
    return Simulation(
        truth=truth,
        temperature_mm2_s2=temperature,
        mean_velocity_mm_s=np.asarray(recorder.mean_velocities).reshape(-1, 2),
        equilibration_temperature_mm2_s2=np.asarray(temperatures),
        equilibration_s=len(temperatures) / fps,
        start_positions_mm=start,
        attrs=attrs,
    )


class _Recorder:
    """Collects the truth rows of each recorded frame and the per-frame temperature."""

    def __init__(self, scene: Scene, diameters: np.ndarray, layer: DrivenLayer) -> None:
        self.layer = layer
        self.diameters = diameters
        self.origin = np.asarray(scene.window_origin_mm)
        self.mm_per_px = scene.mm_per_px
        self.everything = scene.run.record == "cell"
        margin = float(diameters.max())
        self.low = self.origin - margin
        self.high = self.origin + np.asarray(scene.camera.window_mm) + margin
        self.rows: list[dict[str, np.ndarray]] = []
        self.temperatures: list[float] = []
        self.mean_velocities: list[np.ndarray] = []

    def record(self, frame: int) -> None:
        positions, velocities = self.layer.state()
        temperature, mean = granular_temperature(velocities)
        self.temperatures.append(temperature)
        self.mean_velocities.append(mean)
        if self.everything:
            keep = np.arange(len(positions))
        else:
            inside = np.all((positions >= self.low) & (positions <= self.high), axis=1)
            keep = np.flatnonzero(inside)
        pixels = (positions[keep] - self.origin) / self.mm_per_px - 0.5
        row = {
            "frame": np.full(len(keep), frame, dtype=np.int64),
            "particle": keep.astype(np.int64),
            "x": pixels[:, 0],
            "y": pixels[:, 1],
            "x_mm": positions[keep, 0],
            "y_mm": positions[keep, 1],
            "vx_mm_s": velocities[keep, 0],
            "vy_mm_s": velocities[keep, 1],
            "diameter_mm": self.diameters[keep],
        }
        if self.layer.out_of_plane:
            row["z"] = self.layer.z_mm[keep]
        self.rows.append(row)

    def table(self) -> pd.DataFrame:
        columns = self.rows[0].keys()
        return pd.DataFrame({name: np.concatenate([row[name] for row in self.rows]) for name in columns})
