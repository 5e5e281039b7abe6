"""A reconstructed mesh scored against the true one: Chamfer distance, thin-structure recall,
floaters.

Terms: `truth` is a `TrueSurface`, the scene's true triangle mesh with the ids of its thin faces
(rods and wires, which a field must resolve below a pixel); its `box` [2, 3] is the mesh's
bounding box padded by `BOX_PAD` of its size on every side, and `diagonal` that box's diagonal.
The reconstruction (`vertices` [V, 3], `faces` [F, 3]) is in the truth's frame and units.

An unbounded scene's mesh also holds the background (a sky baked onto the contracted far shell),
which no true surface explains; only reconstructed faces whose centroid lies in the box are
scored, and the share of those outside is reported as `background_faces`. Then:
- accuracy: mean distance from points on the scored faces to the true surface;
  completeness: mean distance from points on the true surface to the reconstruction;
  Chamfer: their mean. All three as fractions of `diagonal`.
- thin recall: the share of points on the true thin faces within `tolerance` of the scored
  faces (the issues' "within 2 voxels").
- floaters: the share of scored faces whose centroid is farther than `FLOATER_DISTANCE` of the
  diagonal from the true surface.
Points are drawn uniformly by area with one seed, and distances are exact
(pipeline/mesh_distance.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from pipeline.errors import InputError
from pipeline.mesh_distance import point_to_mesh, sample_surface

BOX_PAD = 0.02  # of the box's size per side: surfaces on the box's faces (the ground) count
FLOATER_DISTANCE = 0.05  # of the diagonal: a face this far from any true surface is a floater
THIN_POINTS = 50_000  # points drawn on the true thin faces for a thin recall


@dataclass(frozen=True)
class TrueSurface:
    """The true mesh of a scene and which of its faces are thin structures."""

    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    thin_faces: np.ndarray  # [T] int64 ids into faces

    @property
    def box(self) -> np.ndarray:
        """[2, 3] the mesh's bounds padded by BOX_PAD of their size on every side."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        pad = BOX_PAD * (hi - lo)
        return np.stack([lo - pad, hi + pad])

    @property
    def diagonal(self) -> float:
        lo, hi = self.box
        return float(np.linalg.norm(hi - lo))


def read_sample_truth(folder: Path) -> TrueSurface:
    """The truth `kiln sample` writes beside its photos (`mesh.ply`, `thin_faces.npy`)."""
    folder = Path(folder)
    missing = [n for n in ("mesh.ply", "thin_faces.npy") if not (folder / n).is_file()]
    if missing:
        raise InputError(
            f"{folder} has no {' or '.join(missing)}: point it at a folder `kiln sample` wrote"
        )
    mesh = trimesh.load(folder / "mesh.ply", process=False, force="mesh")
    thin = np.load(folder / "thin_faces.npy").astype(np.int64)
    return TrueSurface(
        np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), thin
    )


def faces_in_box(vertices: np.ndarray, faces: np.ndarray, box: np.ndarray) -> np.ndarray:
    """[F] bool: the faces whose centroid lies in `box` [2, 3]."""
    centroids = vertices[faces].mean(axis=1)
    return np.all((centroids >= box[0]) & (centroids <= box[1]), axis=1)


def chamfer(
    vertices: np.ndarray, faces: np.ndarray, truth: TrueSurface, points: int, seed: int = 0
) -> dict:
    """Accuracy, completeness and Chamfer distance (fractions of the diagonal) of the faces in
    the box, from `points` samples on each surface."""
    scored = faces[faces_in_box(vertices, faces, truth.box)]
    if not len(scored):
        raise ValueError("no face of the reconstruction lies in the true surface's box")
    accuracy = point_to_mesh(
        sample_surface(vertices, scored, points, seed), truth.vertices, truth.faces
    )
    on_truth = sample_surface(truth.vertices, truth.faces, points, seed)
    completeness = point_to_mesh(on_truth, vertices, scored)
    accuracy, completeness = accuracy.mean() / truth.diagonal, completeness.mean() / truth.diagonal
    return {
        "accuracy": float(accuracy),
        "completeness": float(completeness),
        "chamfer": float(0.5 * (accuracy + completeness)),
    }


def thin_points(truth: TrueSurface, count: int = THIN_POINTS, seed: int = 0) -> np.ndarray:
    """`count` points [count, 3] drawn uniformly by area on the true thin faces: the points
    every thin recall (of a mesh here, of a field's voxels in occupancy_recall) scores."""
    if not len(truth.thin_faces):
        raise ValueError("the true surface has no thin faces to recall")
    return sample_surface(truth.vertices, truth.faces[truth.thin_faces], count, seed)


def thin_recall(
    vertices: np.ndarray,
    faces: np.ndarray,
    truth: TrueSurface,
    tolerance: float,
    points: int = THIN_POINTS,
    seed: int = 0,
) -> float:
    """The share of `points` samples on the true thin faces within `tolerance` (scene units)
    of the reconstruction's faces in the box. (The far background's faces are huge, which
    would make every exact distance query visit most of them.)"""
    on_thin = thin_points(truth, points, seed)
    scored = faces[faces_in_box(vertices, faces, truth.box)]
    distance = point_to_mesh(on_thin, vertices, scored, upper_bound=2 * tolerance)
    return float(np.mean(distance <= tolerance))


def floaters(
    vertices: np.ndarray, faces: np.ndarray, truth: TrueSurface, sampled: int, seed: int = 0
) -> dict:
    """The share of faces in the box farther than FLOATER_DISTANCE of the diagonal from the true
    surface (from at most `sampled` of them, drawn without replacement), and the share of all
    faces outside the box (`background_faces`)."""
    inside = faces_in_box(vertices, faces, truth.box)
    scored = faces[inside]
    if len(scored) > sampled:
        scored = scored[np.random.default_rng(seed).choice(len(scored), sampled, replace=False)]
    far = FLOATER_DISTANCE * truth.diagonal
    centroids = vertices[scored].mean(axis=1)
    distance = point_to_mesh(centroids, truth.vertices, truth.faces, upper_bound=2 * far)
    return {
        "floater_faces": float(np.mean(distance > far)),
        "faces_in_box": int(inside.sum()),
        "background_faces": float(1.0 - inside.mean()),
    }


def score_geometry(
    vertices: np.ndarray,
    faces: np.ndarray,
    truth: TrueSurface,
    voxel: float,
    points: int = 200_000,
    thin_count: int = THIN_POINTS,
    seed: int = 0,
) -> dict:
    """Every figure above for one reconstruction; thin recall within 2 voxels of `voxel`
    (scene units, the size of a cell of the grid the mesh came from)."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    figures = {"faces": int(len(faces)), "diagonal": truth.diagonal, "voxel": float(voxel)}
    figures |= chamfer(vertices, faces, truth, points, seed)
    figures["thin_recall_2_voxels"] = thin_recall(
        vertices, faces, truth, 2 * voxel, thin_count, seed
    )
    figures |= floaters(vertices, faces, truth, points, seed)
    return figures
