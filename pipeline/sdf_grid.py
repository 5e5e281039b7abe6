"""The trained SDF as a plain function of contracted points, for the grid and mesh stages.

`FieldSdf` wraps the field's parameters and static spec into a picklable callable
(points [n, 3] float32 -> f [n] float32, numpy in and out) that a Ray task can take as an
argument. Points go through one jitted function in fixed-size chunks, so each process
compiles once per chunk size.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from pipeline.sdf_field import SdfFieldSpec, sdf_and_features


@partial(jax.jit, static_argnums=1)
def _sdf(params, spec: SdfFieldSpec, z):
    return sdf_and_features(params, spec, z)[0]


class FieldSdf:
    """f of the main field (params["field"] of a trained result) at contracted points."""

    def __init__(self, params: dict, spec: SdfFieldSpec, chunk: int = 1 << 16):
        self.params = jax.tree_util.tree_map(np.asarray, params)
        self.spec = spec
        self.chunk = chunk

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, np.float32).reshape(-1, 3)
        return map_in_chunks(partial(_sdf, self.params, self.spec), points, self.chunk)


def map_in_chunks(fn, inputs: np.ndarray, chunk: int) -> np.ndarray:
    """fn (a jitted [c, 3] -> [c]) over inputs [n, 3] in zero-padded chunks of one size (at
    most `chunk`, a shape_bucket), as float32 [n]."""
    out = np.empty(len(inputs), np.float32)
    chunk = min(chunk, shape_bucket(len(inputs)))
    for begin in range(0, len(inputs), chunk):
        piece = inputs[begin : begin + chunk]
        padded = np.zeros((chunk, 3), inputs.dtype)
        padded[: len(piece)] = piece
        out[begin : begin + len(piece)] = np.asarray(fn(padded))[: len(piece)]
    return out


def shape_bucket(n: int) -> int:
    """The next power of two >= n (>= 256): few distinct shapes, few compilations."""
    return max(256, 1 << max(0, int(n - 1).bit_length()))
