"""The field stage on a gang of two Ray actors joining jax.distributed over gloo (a real local
Ray): the job trains as one data-parallel group whose replicas end identical, and fits as the
single-process field does."""

import numpy as np
import pytest
import ray

from pipeline.config import resolve
from pipeline.dataset import load_dataset
from pipeline.errors import ConfigError
from pipeline.sdf_training import psnr
from tests.workers.test_job_driver import SETTINGS, start_local_ray, write_sphere_dataset
from workers.directory_store import DirectoryStore
from workers.field_gang import train_as_gang
from workers.job_driver import run_job, upload_source
from workers.stage_graph import METHODS

TO_FIELD = METHODS["bakedsdf"][:3]  # ingest, poses, field


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    start_local_ray()
    yield
    ray.shutdown()


def test_two_field_processes_train_one_identical_field(tmp_path):
    dataset = write_sphere_dataset(tmp_path / "sphere")
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "gang", dataset)
    # 100 steps: each one a gloo all-reduce between the two processes.
    config = resolve("tiny", assignments=[*SETTINGS, "field.processes=2", "field.steps=100"])
    result = run_job(store.url, "gang", config, stages=TO_FIELD)
    assert result.status == "succeeded", result.error
    figures = result.figures["field"]
    assert figures["processes"] == 2 and figures["devices"] == 2
    assert figures["replicas_identical"] is True
    assert [h for h in figures["curve"]["step"]] == [50, 100]  # rank 0's reports
    data = load_dataset(dataset, config.data)
    grey = np.mean([psnr(np.full_like(data.images[i], 0.5), data.images[i]) for i in data.test])
    assert figures["heldout_psnr"] > grey + 6.0, (figures["heldout_psnr"], grey)
    assert (store.root / "jobs" / "gang" / "field" / "params.npz").is_file()


def test_a_batch_that_does_not_divide_over_the_processes_is_refused(tmp_path):
    config = resolve("tiny", assignments=["field.processes=3", "field.batch_rays=256"])
    with pytest.raises(ConfigError, match="must divide over field.processes"):
        train_as_gang("file:///nowhere", "job", config, print)
