"""Exact signed distances of simple solids (negative inside), for tests and benchmarks.

Each is a small picklable callable: points [n, 3] float32 -> distances [n] float32, so a Ray
task can take it as an argument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 1.0

    def __call__(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, np.float32) - np.asarray(self.centre, np.float32)
        return (np.sqrt(np.einsum("ni,ni->n", d, d)) - np.float32(self.radius)).astype(np.float32)


@dataclass(frozen=True)
class Torus:
    """A ring of tube radius `minor` around a circle of radius `major` in the xy-plane."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    major: float = 1.0
    minor: float = 0.3

    def __call__(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, np.float32) - np.asarray(self.centre, np.float32)
        ring = np.hypot(d[:, 0], d[:, 1]) - np.float32(self.major)
        return (np.hypot(ring, d[:, 2]) - np.float32(self.minor)).astype(np.float32)


@dataclass(frozen=True)
class BumpySphere:
    """A sphere with a sinusoidal relief of `amplitude` and `frequency` (radians per unit): not
    an exact distance but a bound on it, |grad| <= 1 + amplitude * frequency * sqrt(3), so block
    skipping stays safe while that stays below the grid's Lipschitz bound. A mesh with detail
    at every scale, for simplification benchmarks."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 1.0
    amplitude: float = 0.05
    frequency: float = 10.0

    def __call__(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, np.float32) - np.asarray(self.centre, np.float32)
        relief = np.prod(np.sin(np.float32(self.frequency) * d), axis=1)
        radial = np.sqrt(np.einsum("ni,ni->n", d, d)) - np.float32(self.radius)
        return (radial - np.float32(self.amplitude) * relief).astype(np.float32)
