"""The job's trained field asked for colours at mesh points, whichever method trained it.

BakedSDF's SDF field (pipeline/field_colour.py) and BOG's opacity grid
(pipeline/opacity_colour.py) both answer `surface(points, dirs)` (the field's colour of surface
points seen along unit directions: the evaluation's "mesh with the field's own appearance") and
`head_on(vertices, faces)` (each vertex seen straight on: the appearance fit's diffuse start).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from pipeline import field_colour, opacity_colour
from pipeline.config import ReconstructionConfig
from workers.artifact_store import ArtifactStore
from workers.stages.grid import load_trained_field
from workers.stages.opacity_field import load_opacity_field


@dataclass(frozen=True)
class FieldColours:
    surface: Callable[[np.ndarray, np.ndarray], np.ndarray]
    head_on: Callable[[np.ndarray, np.ndarray], np.ndarray]


def load_field_colours(
    store: ArtifactStore, job_id: str, config: ReconstructionConfig
) -> FieldColours:
    if config.method == "bog":
        params, _, specs, _ = load_opacity_field(store, job_id, config)

        def head_on(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
            normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
            return opacity_colour.head_on_colour(params, specs.field, vertices, normals)

        return FieldColours(
            lambda p, d: opacity_colour.surface_colour(params, specs.field, p, d), head_on
        )
    params, specs, _ = load_trained_field(store, job_id, config)
    return FieldColours(
        lambda p, d: field_colour.surface_colour(params, specs, p, d),
        lambda vertices, _: field_colour.head_on_colour(params, specs, vertices),
    )
