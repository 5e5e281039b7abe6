"""Data parallelism for field training: one mesh axis "data" over every device of every process.

Each device holds a slice of the ray batch and a replica of the parameters; the loss is the mean
over the global batch, so the gradient XLA computes (with the all-reduce it inserts) is the
gradient of one big batch, and every replica applies the same update. Nothing in the step
function knows about devices: `jit` with these shardings does the partitioning.

Across processes (one per machine, the orchestration layer launches them), `init_process` joins
`jax.distributed`; on CPU the collectives run over gloo, which makes this testable with two
processes on one machine. Each process contributes its own rows of the batch
(`global_batch`), and the parameters start identical on every process because they come from
the same seed.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "data"


def init_process(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the job's `jax.distributed` group (call before any other JAX work).

    CPU collectives go over gloo; the setting is inert on GPUs, where NCCL is used.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )


def barrier(name: str, timeout_s: float = 600.0) -> None:
    """Wait until every process of the group has reached `name` (a no-op in one process).

    This goes through the coordination service, not a collective: gloo builds its communicator
    at the first collective and waits only 30 s there for the other ranks.
    """
    from jax._src import distributed  # the client JAX's own checkpointing barriers use

    client = distributed.global_state.client
    if client is not None and jax.process_count() > 1:
        client.wait_at_barrier(f"{name}-{next(_BARRIERS)}", timeout_in_ms=int(timeout_s * 1000))


_BARRIERS = itertools.count()  # every process passes the same barriers in the same order


def compile_together(jitted, *args):
    """`jitted` compiled ahead for `args`, returned once every process has compiled it.

    Gloo builds its communicator at the first collective and fails the step if the other ranks
    are not there within 30 s; on a busy machine one process can finish compiling a training
    step that much later than another. So each compiles first, then they meet at a barrier.
    """
    compiled = jitted.lower(*args).compile()
    barrier("kiln-compiled")
    return compiled


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: every device of every process)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree, mesh: Mesh):
    """Place a pytree (identical on every process) replicated on every device of the mesh."""
    sharding = replicated(mesh)

    def place(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(place, tree)


def global_batch(local_tree, mesh: Mesh):
    """This process's rows of the batch (leading axis) assembled into the global batch.

    With one process it is simply the batch, split over the local devices.
    """
    sharding = batch_sharding(mesh)
    return jax.tree_util.tree_map(
        lambda leaf: jax.make_array_from_process_local_data(sharding, np.asarray(leaf)),
        local_tree,
    )


def host_value(leaf) -> np.ndarray:
    """A (replicated) array's value on the host; across processes, this process's replica."""
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
        return np.asarray(leaf.addressable_data(0))
    return np.asarray(leaf)
