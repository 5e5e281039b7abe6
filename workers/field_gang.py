"""BakedSDF's field trained by a gang of Ray actors joining `jax.distributed`, one per machine.

`train_as_gang(store_url, job_id, config, progress)` runs `config.field.processes` processes:
a placement group of that many bundles (SPREAD: one per node where there are as many nodes),
one `FieldProcess` actor in each, all of a node's GPUs per actor where the cluster has GPUs,
one CPU otherwise. Rank 0's node address is the coordinator. Every actor loads the job's
dataset, joins the group (gloo collectives on CPU) and runs `sdf_training.train_sdf_field` with
a mesh over every device of every process: each samples its share of each batch from its own
copy of the pixels, and the gradients are averaged inside the jitted step
(`field_training.train_field`). Rank 0 reports progress and writes the checkpoints; every
process resumes from the same last one. The group and its actors are removed at the end, also
on failure; a lost actor (its node died) is a `TransientError`, so the stage is retried and
resumes from the last checkpoint.
"""

from __future__ import annotations

import hashlib
import socket
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import ray
from ray.exceptions import GetTimeoutError, RayActorError
from ray.util.placement_group import placement_group, remove_placement_group
from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

from pipeline.config import ReconstructionConfig
from pipeline.errors import ConfigError, TransientError

PLACEMENT_TIMEOUT_S = 300.0


@ray.remote(max_restarts=0)
class FieldProcess:
    """One process of the gang (a fresh worker: `jax.distributed` must come before any JAX)."""

    def coordinator_address(self) -> str:
        """`ip:port` on this node for the group's coordinator (rank 0's)."""
        with socket.socket() as probe:
            probe.bind(("", 0))
            port = probe.getsockname()[1]
        return f"{ray.util.get_node_ip_address()}:{port}"

    def train(
        self,
        coordinator: str,
        rank: int,
        count: int,
        store_url: str,
        job_id: str,
        config: ReconstructionConfig,
        progress: Any,
    ) -> dict[str, Any]:
        from pipeline import data_parallel

        data_parallel.init_process(coordinator, count, rank)
        import jax

        from workers.artifact_store import open_store
        from workers.stages.field import load_job_dataset, train_on

        store = open_store(store_url)
        with tempfile.TemporaryDirectory(prefix="kiln-field-") as tmp:
            dataset, background = load_job_dataset(store, job_id, config, Path(tmp))
        try:
            report = progress if rank == 0 else None
            mesh = data_parallel.data_mesh()
            result = train_on(store, job_id, config, dataset, background, report, mesh)
            params = jax.tree_util.tree_map(data_parallel.host_value, result.params)
            devices = jax.device_count()
        finally:
            jax.distributed.shutdown()
        return {
            "params": params if rank == 0 else None,
            "digest": params_digest(params),
            "history": result.history,
            "resumed_from": result.resumed_from,
            "seconds": result.seconds,
            "devices": devices,
        }


def params_digest(params) -> str:
    """sha256 over a parameter tree's leaves: equal replicas have equal digests."""
    import jax

    digest = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(params):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    return digest.hexdigest()


def train_as_gang(
    store_url: str, job_id: str, config: ReconstructionConfig, progress
) -> dict[str, Any]:
    """Train the job's field on `config.field.processes` actors; rank 0's report, with every
    process's parameter digest (`digests`) and the devices of the whole group."""
    count = config.field.processes
    if config.field.batch_rays % count:
        raise ConfigError(
            f"field.batch_rays ({config.field.batch_rays}) must divide over "
            f"field.processes ({count})"
        )
    bundle = {"CPU": 1.0, **({"GPU": float(gpus)} if (gpus := _gpus_per_node()) else {})}
    group = placement_group([bundle] * count, strategy="SPREAD")
    actors = []
    try:
        try:
            ray.get(group.ready(), timeout=PLACEMENT_TIMEOUT_S)
        except GetTimeoutError:
            raise ConfigError(
                f"the cluster cannot place {count} field processes of {bundle} each within "
                f"{PLACEMENT_TIMEOUT_S:.0f} s: lower field.processes or add nodes"
            ) from None
        actors = [
            FieldProcess.options(
                num_cpus=bundle["CPU"],
                num_gpus=bundle.get("GPU", 0.0),
                scheduling_strategy=PlacementGroupSchedulingStrategy(group, rank),
            ).remote()
            for rank in range(count)
        ]
        coordinator = ray.get(actors[0].coordinator_address.remote())
        runs = [
            actor.train.remote(coordinator, rank, count, store_url, job_id, config, progress)
            for rank, actor in enumerate(actors)
        ]
        try:
            reports = ray.get(runs)
        except RayActorError as err:
            raise TransientError(f"a field process was lost: {err}") from err
    finally:
        for actor in actors:
            ray.kill(actor)
        remove_placement_group(group)
    return {**reports[0], "digests": [r["digest"] for r in reports], "processes": count}


def _gpus_per_node() -> int:
    """GPUs each gang actor takes: the fewest any GPU node of the cluster has (0: none)."""
    counts = [int(n["Resources"].get("GPU", 0)) for n in ray.nodes() if n.get("Alive")]
    return min((c for c in counts if c > 0), default=0)
