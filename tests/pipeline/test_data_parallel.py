"""Data parallelism: two gloo processes (and two local devices) train exactly like one.

Each of two processes gets half of the rows of every batch; the result must equal, within float
tolerance, one process trained on the whole batches. The processes are plain subprocesses on
127.0.0.1 (`launch_local`).
"""

import jax
import numpy as np
import pytest

from pipeline.checkpoints import from_bytes
from pipeline.config import preset
from pipeline.distributed_training import launch_local, train_on_batches
from pipeline.ray_batches import RayBatch


def small_config():
    return preset("tiny").field.model_copy(
        update={
            "batch_rays": 64,
            "far": 6.0,
            "proposal_samples": (16,),
            "final_samples": 8,
            "beta_1": (0.01, 0.005),
            "eikonal_points": 0,
            # With eps 1e-15 Adam's first steps are lr * sign(g) even for hash entries whose
            # gradient is rounding noise, whose sign depends on how the batch was split.
            "adam_eps": 1e-8,
        }
    )


def fixed_batches(steps=3, rays=64):
    rng = np.random.default_rng(0)
    origins = np.tile(np.array([0.0, -2.5, 0.3], np.float32), (steps, rays, 1))
    dirs = rng.normal(size=(steps, rays, 3)).astype(np.float32) * 0.2 + [0, 1, 0]
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    rgb = rng.uniform(size=(steps, rays, 3)).astype(np.float32)
    return origins, dirs, rgb


def run_processes(tmp_path, count, devices=1, programs=None):
    config_path = tmp_path / "config.json"
    config_path.write_text(small_config().model_dump_json())
    origins, dirs, rgb = fixed_batches()
    np.savez(tmp_path / "batches.npz", origins=origins, dirs=dirs, rgb=rgb)
    batches = tmp_path / "batches.npz"
    reports = launch_local(count, devices, config_path, batches, tmp_path, 240, programs)
    assert all(report["devices"] == 2 for report in reports)  # two devices in every mesh
    return [(tmp_path / f"params_{i}.npz").read_bytes() for i in range(count)]


@pytest.fixture(scope="module")
def reference():
    origins, dirs, rgb = fixed_batches()
    batches = [RayBatch(origins[i], dirs[i], rgb[i]) for i in range(len(origins))]
    params, _ = train_on_batches(small_config(), batches)
    return params


def assert_same_params(a, b, atol=5e-5):
    """Equal within float tolerance. Reductions over devices sum in another order, and Adam
    divides each entry's step by its own gradient's scale, so a rounding difference in the
    near-zero gradient of a barely touched hash entry can move it by a few 1e-5 (the step
    size itself is about 1e-3 here)."""
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=atol)


@pytest.mark.slow
def test_two_gloo_processes_match_one(tmp_path, reference):
    outputs = run_processes(tmp_path, 2)
    params = [from_bytes(reference, data)[1] for data in outputs]
    assert_same_params(params[0], params[1], atol=0.0)  # identical replicas
    assert_same_params(params[0], reference)  # equal to the single-process run


def test_two_local_devices_match_one(tmp_path, reference):
    (output,) = run_processes(tmp_path, 1, devices=2)
    assert_same_params(from_bytes(reference, output)[1], reference)


LATE_PROCESS = """
import sys, time
import jax
import pipeline.distributed_training as training

train = training.train_on_batches


def late(*args, **kwargs):  # reaches the first step long after rank 0 (still compiling)
    jax.devices()  # the backends start together: each waits for the others' topology
    time.sleep(GLOO_WAIT_S + 5)
    return train(*args, **kwargs)


training.train_on_batches = late
training.main(sys.argv[1:])
"""
GLOO_WAIT_S = 30  # how long gloo's rendezvous at the first collective waits for the others


@pytest.mark.slow
def test_a_process_that_reaches_the_first_step_late_still_trains(tmp_path, reference):
    """One process still compiling (a busy machine) while the other is ready must not fail
    the first all-reduce: the processes meet at a barrier after compiling."""
    script = tmp_path / "late.py"
    script.write_text(LATE_PROCESS.replace("GLOO_WAIT_S", str(GLOO_WAIT_S)))
    outputs = run_processes(tmp_path, 2, programs={1: [str(script)]})
    params = [from_bytes(reference, data)[1] for data in outputs]
    assert_same_params(params[0], params[1], atol=0.0)  # identical replicas
    assert_same_params(params[0], reference)  # equal to the single-process run
