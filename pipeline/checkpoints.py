"""Checkpoints of training state: a pytree of arrays to bytes and back.

The bytes are a NumPy `.npz` of the pytree's leaves in flattening order, plus the step; restoring
needs a template pytree of the same structure (a freshly initialised state), so nothing but
arrays is ever unpickled. Where the bytes go is the caller's business: `CheckpointSink` is the
interface training uses; `DirectorySink` keeps them in a folder, and workers/ stores them in the
artifact store.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Protocol

import jax
import numpy as np

from pipeline.data_parallel import host_value


class CheckpointSink(Protocol):
    """Where training saves checkpoints and finds the latest one."""

    def save(self, step: int, data: bytes) -> None: ...

    def latest(self) -> tuple[int, bytes] | None: ...


def to_bytes(state, step: int) -> bytes:
    """Serialise a pytree of arrays and its step."""
    leaves = jax.tree_util.tree_leaves(state)
    buffer = io.BytesIO()
    arrays = {f"leaf_{i:05d}": host_value(leaf) for i, leaf in enumerate(leaves)}
    np.savez(buffer, step=np.int64(step), **arrays)
    return buffer.getvalue()


def from_bytes(template, data: bytes):
    """(step, state): the arrays of `data` in the structure of `template`."""
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        leaves, treedef = jax.tree_util.tree_flatten(template)
        restored = [archive[f"leaf_{i:05d}"] for i in range(len(leaves))]
        step = int(archive["step"])
    for got, want in zip(restored, leaves, strict=True):
        if got.shape != np.shape(want):
            raise ValueError(f"checkpoint leaf shape {got.shape} does not match {np.shape(want)}")
    return step, jax.tree_util.tree_unflatten(treedef, restored)


class DirectorySink:
    """Checkpoints as `step_<N>.npz` files in a folder; only the newest `keep` are kept."""

    def __init__(self, folder: Path, keep: int = 2):
        self.folder = Path(folder)
        self.keep = keep

    def save(self, step: int, data: bytes) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        temporary = self.folder / f".step_{step:09d}.tmp"
        temporary.write_bytes(data)
        os.replace(temporary, self.folder / f"step_{step:09d}.npz")  # never a partial file
        for old in self._files()[: -self.keep]:
            old.unlink()

    def latest(self) -> tuple[int, bytes] | None:
        files = self._files()
        if not files:
            return None
        return int(files[-1].stem.split("_")[1]), files[-1].read_bytes()

    def _files(self) -> list[Path]:
        return sorted(self.folder.glob("step_*.npz")) if self.folder.exists() else []
