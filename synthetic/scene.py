"""The scene: the cell, the spheres, the drive, the camera and the effects a synthetic run simulates and renders.

Scenes are TOML files (``configs/scenes/``) read into the frozen :class:`Scene`; every key is required, so a scene
file (or the file it ``extends``) says everything about the run. Units: millimetres, seconds, hertz.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pipeline.config import bounded, build, defaults_folder, merge, parse_overrides, read_toml, to_mapping, to_toml

STANDARD_GRAVITY_MM_S2 = 9806.65
DENSEST_PACKING = math.pi / (2.0 * math.sqrt(3.0))
"""Area fraction of the triangular packing of equal disks, π/(2√3) ≈ 0.9069."""
BUMP_DIAMETERS = (0.3, 0.8)
"""Range of the bumpy wall's bump diameters, in units of D."""
BUMP_SPACING = (0.8, 1.6)
"""Range of the distance between neighbouring bump centres along the wall, in units of D."""
DENSEST_START = 0.85
"""The densest filling fraction for which the simulator builds a disordered, overlap-free start."""


@dataclass(frozen=True)
class Cell:
    """The circular cell: inner radius R of the annulus, and the gap between the glass plates in diameters.

    ``wall = "smooth"`` is the paper's steel annulus: a polygon of ``wall_segments`` sides inscribed in the circle
    of radius R. A smooth curved wall templates hexagonal rows along itself; in a cell only a few tens of diameters
    across, the grains it seeds meet in the camera window. ``wall = "bumpy"`` lines the circle with fixed bumps
    (centres on the circle, diameters drawn uniformly in [0.3, 0.8] D, centre spacing in [0.8, 1.6] D, a smooth wall
    behind them at R + 0.4 D) so that a small cell crystallizes from the bulk, as the centre of the paper's cell
    does; the area open to the spheres stays within about 1 % of πR².
    """

    radius_mm: float = bounded(gt=0)
    gap_diameters: float = bounded(ge=1.0, le=2.0)
    wall: Literal["smooth", "bumpy"]
    wall_restitution: float = bounded(ge=0, le=1)
    wall_segments: int = bounded(ge=64)


@dataclass(frozen=True)
class Particles:
    """The spheres. ``phi`` is the paper's filling fraction φ = N (D / 2R)²; ``polydispersity`` is the relative
    standard deviation of the diameter (0 for the paper's monodisperse steel balls)."""

    diameter_mm: float = bounded(gt=0)
    phi: float = bounded(gt=0)
    polydispersity: float = bounded(ge=0, le=0.2)
    density_kg_m3: float = bounded(gt=0)
    restitution: float = bounded(gt=0, le=1)
    friction: float = bounded(ge=0)


@dataclass(frozen=True)
class Drive:
    """Sinusoidal vertical vibration at ``frequency_hz`` and Γ = A (2πf)² / g, felt in the plane through the rough
    plate as an Ornstein–Uhlenbeck velocity bath.

    The plate's velocity amplitude is v_p = Γ g / (2π f) (0.125 m/s at 50 Hz and Γ = 4). The bath drives each
    velocity component towards a Gaussian of standard deviation ``kick_fraction`` · v_p with relaxation time
    ``memory_cycles`` / f: the rough plate re-randomizes a sphere's horizontal velocity about once per cycle.
    """

    frequency_hz: float = bounded(gt=0)
    gamma: float = bounded(gt=0)
    kick_fraction: float = bounded(gt=0)
    memory_cycles: float = bounded(gt=0)


@dataclass(frozen=True)
class Camera:
    """The camera: its field of view (a rectangle of the cell, in mm, centred at ``center_mm`` from the cell's
    centre), its sensor in pixels (square pixels), frame rate and exposure, and how it digitizes.

    ``gain_dn_per_e`` converts photo-electrons to digital numbers; ``bit_depth`` 12 and 16 are stored in 16-bit
    words.
    ``look`` picks the particle model of :mod:`synthetic.optics`; ``supersample`` is the number of samples per pixel
    and axis with which the model is integrated over each pixel's area (the renderer's accuracy knob).
    """

    fps: float = bounded(gt=0)
    window_mm: tuple[float, float] = bounded(gt=0)
    center_mm: tuple[float, float]
    sensor_px: tuple[int, int] = bounded(ge=8)
    exposure_s: float = bounded(gt=0)
    bit_depth: Literal[8, 12, 16]
    gain_dn_per_e: float = bounded(gt=0)
    look: Literal["disk", "gaussian", "specular"]
    supersample: int = bounded(ge=1, le=32)


@dataclass(frozen=True)
class Optics:
    """What the camera sees, in photo-electrons per pixel and exposure.

    * ``particle_e``: peak signal of a sphere; ``background_e``: the plate's level.
    * ``disk`` look, the ideal particle of the authors' lab, [1 − tanh((r − D/2)/w)]/2 with w = ``edge_width_px``.
    * ``gaussian`` look: exp(−r²/2s²) with s = ``spot_sigma_diameters`` · D, transparent (adds to the plate).
    * ``specular`` look, a polished sphere under a ring light at ``light_angle_deg`` θ from the camera axis: an opaque
      sphere of ``diffuse_fraction`` brightness, dark beyond 0.7 of its radius, with the light's reflection, a ring
      of radius (D/2) sin(θ/2) and width ``highlight_width_px``.
    * ``illumination`` effect: brightness changes linearly by ``gradient`` (relative) from the window's left edge to
      its right edge and drops by ``vignetting`` (relative) at the corners, quadratically in the distance from the
      centre.
    * ``background`` effect: a static texture of relative contrast ``texture_contrast`` (standard deviation) and
      correlation length ``texture_scale_mm``, like the sand-blasted plate.
    * ``read_noise_e``: standard deviation of the read noise.
    * ``out_of_plane`` effect: apparent diameter and brightness change by ``depth_size_per_mm`` and
      ``depth_brightness_per_mm`` (relative, per mm of height above the gap's middle).
    * ``motion_blur`` effect: the exposure is integrated over ``blur_samples`` instants.
    """

    particle_e: float = bounded(gt=0)
    background_e: float = bounded(ge=0)
    read_noise_e: float = bounded(ge=0)
    edge_width_px: float = bounded(gt=0)
    spot_sigma_diameters: float = bounded(gt=0, le=1)
    light_angle_deg: float = bounded(ge=0, lt=180)
    highlight_width_px: float = bounded(gt=0)
    diffuse_fraction: float = bounded(ge=0, le=1)
    gradient: float = bounded(ge=-1, le=1)
    vignetting: float = bounded(ge=0, lt=1)
    texture_contrast: float = bounded(ge=0, lt=1)
    texture_scale_mm: float = bounded(gt=0)
    depth_size_per_mm: float = bounded(gt=-1, lt=1)
    depth_brightness_per_mm: float = bounded(gt=-1, lt=1)
    blur_samples: int = bounded(ge=2, le=64)


@dataclass(frozen=True)
class Run:
    """How long and how finely to simulate.

    ``substeps`` physics steps per camera frame set the accuracy (overlap) and the cost; the bath kicks every
    ``kick_interval`` steps (its statistics are exact for any interval). ``start = "lattice"`` starts the spheres at
    full size on a perfect triangular lattice (:func:`synthetic.start.lattice_start`); the default ``"disordered"``
    start is compressed
    from a dilute random packing to a dense fluid over ``compression_s``, then, above φ = 0.68, at
    ``freezing_rate_per_s`` (see :func:`synthetic.simulate.compression_schedule`); then the layer runs until its
    granular temperature is steady: the mean over the last ``steady_window_s`` differs from the mean over the window
    before by less than ``steady_tolerance`` (relative), after at least ``equilibration_min_s`` and at most
    ``equilibration_max_s``. ``record`` keeps the spheres that can appear in the camera window (centre within one
    diameter of it) or every sphere in the cell.
    """

    frames: int = bounded(ge=1)
    start: Literal["disordered", "lattice"]
    substeps: int = bounded(ge=1)
    solver_iterations: int = bounded(ge=1)
    kick_interval: int = bounded(ge=1)
    compression_s: float = bounded(ge=0)
    freezing_rate_per_s: float = bounded(gt=0)
    equilibration_min_s: float = bounded(ge=0)
    equilibration_max_s: float = bounded(gt=0)
    steady_window_s: float = bounded(gt=0)
    steady_tolerance: float = bounded(gt=0, lt=1)
    record: Literal["window", "cell"]


@dataclass(frozen=True)
class Effects:
    """The physical and optical effects the scene simulates and renders; an effect that is off costs nothing.

    ``out_of_plane`` is simulated (heights in the gap) and rendered (size, brightness, occlusion); the others are
    the camera's: ``motion_blur``, ``illumination``, ``background``, ``shot_noise`` (Poisson), ``read_noise``
    (Gaussian), ``quantization`` (rounding to whole digital numbers) and ``saturation`` (clipping at the bit depth's
    largest value). Frames without quantization or saturation are floating point, stored only in ``.h5`` movies.
    """

    out_of_plane: bool
    motion_blur: bool
    illumination: bool
    background: bool
    shot_noise: bool
    read_noise: bool
    quantization: bool
    saturation: bool


@dataclass(frozen=True)
class Scene:
    """A whole synthetic scene. Build it with :func:`load_scene`."""

    name: str
    seed: int = bounded(ge=0)
    cell: Cell
    particles: Particles
    drive: Drive
    camera: Camera
    optics: Optics
    run: Run
    effects: Effects

    # Derived quantities -------------------------------------------------------------------------------------------
    @property
    def n_particles(self) -> int:
        """N = round(φ (2R / D)²), the paper's definition of the filling fraction inverted."""
        return round(self.particles.phi * (2.0 * self.cell.radius_mm / self.particles.diameter_mm) ** 2)

    @property
    def wall_radius_mm(self) -> float:
        """Radius of the circle inscribed in the smooth wall's polygon: no sphere's outline gets farther out."""
        radius = self.cell.radius_mm
        if self.cell.wall == "bumpy":
            radius += BUMP_DIAMETERS[1] / 2.0 * self.particles.diameter_mm
        return radius * math.cos(math.pi / self.cell.wall_segments)

    @property
    def mm_per_px(self) -> float:
        return self.camera.window_mm[0] / self.camera.sensor_px[0]

    @property
    def diameter_px(self) -> float:
        return self.particles.diameter_mm / self.mm_per_px

    @property
    def plate_velocity_mm_s(self) -> float:
        """v_p = Γ g / (2π f), the plate's velocity amplitude."""
        return self.drive.gamma * STANDARD_GRAVITY_MM_S2 / (2.0 * math.pi * self.drive.frequency_hz)

    @property
    def bath_sigma_mm_s(self) -> float:
        """Standard deviation of each velocity component that the bath alone would give a free sphere."""
        return self.drive.kick_fraction * self.plate_velocity_mm_s

    @property
    def bath_relaxation_s(self) -> float:
        return self.drive.memory_cycles / self.drive.frequency_hz

    @property
    def time_step_s(self) -> float:
        return 1.0 / (self.camera.fps * self.run.substeps)

    @property
    def window_origin_mm(self) -> tuple[float, float]:
        """Cell coordinates of the window's top-left corner (the outer edge of pixel (0, 0))."""
        return (
            self.camera.center_mm[0] - self.camera.window_mm[0] / 2.0,
            self.camera.center_mm[1] - self.camera.window_mm[1] / 2.0,
        )

    def problems(self) -> Iterator[tuple[str, str]]:
        """Cross-field rules, checked when the scene is loaded."""
        phi = self.particles.phi
        if phi >= DENSEST_PACKING:
            yield "particles.phi", f"{phi:g} is not below π/(2√3) = {DENSEST_PACKING:.4f}, the densest packing of disks"
        elif phi > DENSEST_START:
            yield "particles.phi", f"{phi:g} is above {DENSEST_START}, the densest disordered start the simulator makes"
        if self.n_particles < 1:
            yield "particles.phi", f"{phi:g} puts no sphere in the cell (N rounds to 0)"
        if self.particles.diameter_mm * self.cell.gap_diameters >= 2.0 * self.cell.radius_mm:
            yield "cell.radius_mm", "the cell must be wider than one sphere"
        width, height = self.camera.window_mm
        cx, cy = self.camera.center_mm
        corner = math.hypot(abs(cx) + width / 2.0, abs(cy) + height / 2.0)
        if corner > self.cell.radius_mm:
            yield (
                "camera.window_mm",
                f"the window reaches {corner:.3g} mm from the cell's centre, outside the cell (radius "
                f"{self.cell.radius_mm:g} mm)",
            )
        sensor_x, sensor_y = self.camera.sensor_px
        if not math.isclose(width / sensor_x, height / sensor_y, rel_tol=1e-9):
            yield (
                "camera.sensor_px",
                f"pixels must be square: {width:g}/{sensor_x} mm differs from {height:g}/{sensor_y} mm",
            )
        if self.effects.out_of_plane and self.particles.polydispersity > 0:
            yield "effects.out_of_plane", "works with monodisperse spheres only (set particles.polydispersity = 0)"
        if self.camera.exposure_s > 1.0 / self.camera.fps:
            yield "camera.exposure_s", f"{self.camera.exposure_s:g} s is longer than a frame (1/fps)"
        run = self.run
        if run.equilibration_min_s > run.equilibration_max_s:
            yield "run.equilibration_min_s", "must not exceed run.equilibration_max_s"
        if 2.0 * run.steady_window_s > run.equilibration_max_s:
            yield "run.steady_window_s", "two windows must fit in run.equilibration_max_s"

    def to_toml(self) -> str:
        """The full scene as TOML text: loading it gives this scene back."""
        return to_toml(to_mapping(self))


def scene_path(path: str | os.PathLike[str]) -> Path:
    """A scene file: ``path`` itself, or, where no such file exists, the scene of that name shipped with grainpipe
    (``small`` or ``small.toml`` is ``configs/scenes/small.toml``, ``hard/dim`` is ``configs/scenes/hard/dim.toml``),
    so that an installed grainpipe runs its scenes from any folder."""
    path = Path(path)
    if path.exists() or path.is_absolute():
        return path
    shipped = defaults_folder() / "scenes" / path
    for candidate in (shipped, shipped.with_name(shipped.name + ".toml")):
        if candidate.is_file():
            return candidate
    return path


def scene_mapping(
    path: str | os.PathLike[str],
    config: str | os.PathLike[str] | None = None,
    overrides: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The scene's TOML mapping: the file, then ``config`` merged on top, then ``extra``, then ``--set`` overrides."""
    data = read_toml(scene_path(path))
    if config is not None:
        data = merge(data, read_toml(config))
    if extra:
        data = merge(data, extra)
    return merge(data, parse_overrides(overrides))


def load_scene(
    path: str | os.PathLike[str],
    config: str | os.PathLike[str] | None = None,
    overrides: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
) -> Scene:
    """Read and validate a scene file.

    Parameters
    ----------
    path
        The scene TOML file (it may ``extends`` another).
    config
        An optional TOML file whose keys override the scene's.
    overrides
        ``key=value`` strings (the CLI's ``--set``), applied last.
    extra
        A nested mapping applied before the overrides (the CLI's ``--phi``, ``--frames``, ``--seed``).

    Raises
    ------
    InputError
        Naming the scene file and the key, for any unknown key, wrong type or impossible value.
    """
    data = scene_mapping(path, config, overrides, extra)
    data.setdefault("name", Path(path).stem)
    return build(Scene, data, source=path)
