"""Data parallelism for appearance fitting: the training pixels split over the devices of a mesh.

Every appearance fit (per-vertex SGs, their hash-grid parameterisation, BOG's volume textures)
samples uniform batches of all training pixels and takes one optimiser step per batch. Here
each device of a 1-D mesh (`data_parallel.data_mesh`, axis "data") holds an equal share of the
pixels, draws its `batch_pixels / devices` rows of every batch from its own share, and renders
them with a replica of the parameters. Each device takes the gradient of its own rows' mean
loss; the `pmean` of those over the mesh (`batch_mean`; equal counts) is the whole batch's
gradient, so every device applies the same update. With a one-device mesh it is plain
fitting, through the same code.

The steps are mapped with `check_vma=False`: JAX's replication typing would instead sum the
devices' gradients of the replicated parameters itself, but on CPU it made the hash-grid step
5.5x slower (445 ms against 80 ms at preview's sizes, one device). Without it, nothing
checks that the outputs declared replicated are: the update must reduce with `batch_mean`
(or gather with `all_gather`) before it changes a parameter, which the tests check by
comparing one device with two on the same batches.

Parameters and optimiser state are placed with `data_parallel.replicate`, as the fields' are.
`ShardedPixels` is a pytree: `data` {name: [D * S, ...]} split over the mesh by rows, `counts`
[D] the real rows of each share (the last share is padded to S rows; pad rows are never drawn).
A step is `shard_map`ped with `in_specs` `(P(), P(), P("data"), P())`: parameters and optimiser
state replicated, the pixels split, the key replicated (each device folds in its index).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pipeline import data_parallel

AXIS = data_parallel.AXIS
REPLICATED = PartitionSpec()
SPLIT = PartitionSpec(AXIS)


class ShardedPixels(NamedTuple):
    data: dict  # {name: [D * S, ...]} rows split over the mesh
    counts: jax.Array  # [D] int32 real rows per share


def single_device_mesh() -> Mesh:
    """The mesh of plain (one-device) fitting: the default device."""
    return data_parallel.data_mesh(jax.devices()[:1])


def shard_pixels(data: dict[str, np.ndarray], mesh: Mesh) -> ShardedPixels:
    """Split every array's rows into `mesh.size` contiguous shares of equal length (the last
    padded by repeating row 0, never drawn) and place them, one share per device."""
    devices = mesh.devices.size
    total = len(next(iter(data.values())))
    if total == 0:
        raise ValueError("no pixels to fit")
    share = -(-total // devices)
    pad = share * devices - total
    sharding = NamedSharding(mesh, SPLIT)

    def place(array: np.ndarray) -> jax.Array:
        array = np.asarray(array)
        if pad:
            array = np.concatenate([array, np.repeat(array[:1], pad, axis=0)])
        return jax.device_put(array, sharding)

    counts = np.full(devices, share, np.int32)
    counts[-1] -= pad
    return ShardedPixels({k: place(v) for k, v in data.items()}, jax.device_put(counts, sharding))


def per_device_batch(batch_pixels: int, mesh: Mesh) -> int:
    """Each device's rows of a batch: `batch_pixels` over the devices, rounded up (a batch
    is then up to `devices - 1` pixels larger than asked)."""
    return -(-batch_pixels // mesh.devices.size)


def local_batch(shards: ShardedPixels, key, size: int) -> dict:
    """Inside `shard_map`: `size` rows drawn uniformly from this device's share."""
    key = jax.random.fold_in(key, jax.lax.axis_index(AXIS))
    index = jax.random.randint(key, (size,), 0, shards.counts[0])
    return {name: value[index] for name, value in shards.data.items()}


def batch_mean(tree):
    """Inside `shard_map`: the whole batch's mean of per-device means over equal counts (a loss,
    or a pytree of gradients)."""
    return jax.lax.pmean(tree, AXIS)


def parallel_fit_step(update: Callable, mesh: Mesh, batch_pixels: int) -> Callable:
    """A jitted `step(params, state, shards, key) -> (params, state, loss, mse)` from
    `update(params, state, batch) -> (params, state, loss, mse)`, the body each device runs on
    its part of the batch (reducing with `batch_mean`); params and state are donated."""
    size = per_device_batch(batch_pixels, mesh)

    def body(params, state, shards: ShardedPixels, key):
        return update(params, state, local_batch(shards, key, size))

    mapped = jax.shard_map(
        body,
        mesh=mesh,
        in_specs=(REPLICATED, REPLICATED, SPLIT, REPLICATED),
        out_specs=REPLICATED,
        check_vma=False,  # see the module docstring
    )
    return jax.jit(mapped, donate_argnums=(0, 1))


def parallel_update(update: Callable, mesh: Mesh) -> Callable:
    """`update` over an explicit batch split over the mesh (rows), jitted: what a step does
    after drawing its batch (tests compare device counts on the same batch with it)."""
    mapped = jax.shard_map(
        update,
        mesh=mesh,
        in_specs=(REPLICATED, REPLICATED, SPLIT),
        out_specs=REPLICATED,
        check_vma=False,
    )
    return jax.jit(mapped)
