"""Small exact helpers the tests use before the metrics stage exists."""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay


def global_psi6(positions: np.ndarray, inside: np.ndarray) -> float:
    """|ψ6| = |(1/M) Σ_i (1/N_i) Σ_j exp(6iθ_ij)| over the M particles flagged ``inside``, with Delaunay (Voronoi)
    neighbours taken from all ``positions`` (Reis, Ingale & Shattuck, PRL 96, 258001 (2006))."""
    triangulation = Delaunay(positions)
    start, neighbours = triangulation.vertex_neighbor_vertices
    local = []
    for index in np.flatnonzero(inside):
        around = neighbours[start[index] : start[index + 1]]
        offset = positions[around] - positions[index]
        local.append(np.exp(6j * np.arctan2(offset[:, 1], offset[:, 0])).mean())
    return float(abs(np.mean(local)))
