"""The driven layer's start: disordered and overlap-free (the default), or a perfect triangular lattice.

Positions are drawn uniformly in the cell, so no lattice is inherited, and relaxed at a reduced diameter (a dilute
packing) by removing overlaps pair by pair. The simulation then compresses the spheres to their full size while the
bath keeps them moving (a Lubachevsky–Stillinger-style growth, Lubachevsky & Stillinger, J. Stat. Phys. 60, 561
(1990)), which reaches any filling fraction up to :data:`synthetic.scene.DENSEST_START` without overlaps.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

START_PHI = 0.45
"""Filling fraction of the dilute packing that is relaxed before compression starts."""


def start_scale(phi: float) -> float:
    """The factor on the diameters at which the start is relaxed: the packing has φ = min(phi, START_PHI)."""
    return float(min(1.0, np.sqrt(START_PHI / phi)))


def disordered_start(
    wall_radius: float,
    diameters: np.ndarray,
    rng: np.random.Generator,
    tolerance: float = 1e-3,
    max_sweeps: int = 10_000,
) -> np.ndarray:
    """Random positions in a disk with no two disks overlapping by more than ``tolerance`` of the mean diameter.

    Parameters
    ----------
    wall_radius
        Radius of the disk that holds the spheres' outlines (mm); centres stay within ``wall_radius - d_i / 2``.
    diameters
        Diameter of each disk (mm), shape (N,). Their area fraction must be well below jamming (≲ 0.6).
    rng
        The scene's random generator.
    tolerance
        Largest overlap left, as a fraction of the mean diameter.
    max_sweeps
        Upper bound on relaxation sweeps.

    Returns
    -------
    numpy.ndarray
        Positions, shape (N, 2), in mm from the disk's centre.

    Notes
    -----
    Each sweep moves both disks of every overlapping pair apart along their line of centres, each by 0.275 of the
    overlap (a damped Jacobi projection step: a disk pushed by several neighbours at once must not overshoot), then
    pulls disks back inside the wall.
    """
    n = len(diameters)
    radii = diameters / 2.0
    limit = wall_radius - radii
    if np.any(limit <= 0):
        raise ValueError("a sphere is wider than the cell")
    radius = np.sqrt(rng.random(n)) * limit
    angle = rng.random(n) * 2.0 * np.pi
    positions = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    if n == 1:
        return positions
    reach = float(diameters.max())
    allowed = tolerance * float(diameters.mean())
    for _ in range(max_sweeps):
        pairs = cKDTree(positions).query_pairs(reach, output_type="ndarray")
        first, second = pairs[:, 0], pairs[:, 1]
        offset = positions[first] - positions[second]
        distance = np.sqrt(np.einsum("ij,ij->i", offset, offset))
        overlap = radii[first] + radii[second] - distance
        touching = overlap > 0
        worst = overlap.max(initial=0.0)
        centre_distance = np.hypot(positions[:, 0], positions[:, 1])
        worst = max(worst, float(np.max(centre_distance - limit)))
        if worst <= allowed:
            return positions
        first, second, offset = first[touching], second[touching], offset[touching]
        distance, overlap = distance[touching], overlap[touching]
        # Coincident centres get an arbitrary but reproducible direction.
        normal = np.divide(
            offset, distance[:, None], out=np.tile([1.0, 0.0], (len(distance), 1)), where=distance[:, None] > 0
        )
        push = normal * (0.275 * overlap)[:, None]
        shift = np.zeros_like(positions)
        np.add.at(shift, first, push)
        np.add.at(shift, second, -push)
        positions += shift
        centre_distance = np.hypot(positions[:, 0], positions[:, 1])
        outside = centre_distance > limit
        positions[outside] *= (limit[outside] / centre_distance[outside])[:, None]
    raise RuntimeError(f"no overlap-free start after {max_sweeps} sweeps (worst overlap {worst:.3g} mm)")


def lattice_start(wall_radius: float, diameters: np.ndarray) -> np.ndarray:
    """The N sites of a perfect triangular lattice nearest the cell's centre, its spacing the largest at which N
    sites fit with every outline inside the wall.

    Parameters
    ----------
    wall_radius
        Radius of the disk that holds the spheres' outlines (mm).
    diameters
        Diameter of each sphere (mm), shape (N,).

    Returns
    -------
    numpy.ndarray
        Positions, shape (N, 2), in mm from the cell's centre; sphere k on the k-th site from the centre.

    Raises
    ------
    ValueError
        If the spacing that fits N sites is below the largest diameter (the spheres would overlap).
    """
    count = len(diameters)
    reach = wall_radius - float(diameters.max()) / 2.0

    def sites(spacing: float) -> np.ndarray:
        size = int(reach / spacing) + 2
        rows, columns = np.mgrid[-size : size + 1, -size : size + 1]
        x = spacing * (columns + 0.5 * (rows % 2))
        y = spacing * np.sqrt(3.0) / 2.0 * rows
        points = np.column_stack([x.ravel(), y.ravel()])
        distance = np.hypot(points[:, 0], points[:, 1])
        return points[distance <= reach][np.argsort(distance[distance <= reach], kind="stable")]

    low, high = float(diameters.max()) * 0.5, 2.0 * reach
    for _ in range(60):  # bisection on the spacing: the number of sites that fit falls as it grows
        middle = 0.5 * (low + high)
        low, high = (middle, high) if len(sites(middle)) >= count else (low, middle)
    if low < float(diameters.max()):
        raise ValueError(
            f"{count} spheres on a triangular lattice in the cell would be {low:.4g} mm apart, closer than their "
            f"diameter {float(diameters.max()):.4g} mm"
        )
    return sites(low)[:count]
