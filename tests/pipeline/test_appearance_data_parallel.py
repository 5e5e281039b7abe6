"""Data-parallel appearance fitting (pipeline/pixel_sharding.py): over two devices an update
is the one-device update of the same batch, for each appearance fit, and a whole fit on
two devices learns what one learns. Runs `appearance_devices.py` in a process with two XLA
CPU devices (the device count is fixed when JAX starts)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def report() -> dict:
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
    }
    done = subprocess.run(
        [sys.executable, "-m", "tests.pipeline.appearance_devices"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(x for x in done.stdout.splitlines() if x.startswith("REPORT "))
    return json.loads(line.removeprefix("REPORT "))


def test_the_process_has_two_devices(report):
    assert report["devices"] == 2


@pytest.mark.parametrize("model", ["vertex", "hash_grid", "triplane"])
def test_two_devices_update_as_one_on_the_same_batch(report, model):
    figures = report[model]
    assert figures["moved"] > 1e-2, "three updates must change the parameters"
    # Parameters and Adam's moments (whose size is the gradients': a gradient twice the mean
    # would show there, while Adam's steps are scale-free), relative to each array's largest
    # value. Float sums over the batch run in another order on two devices.
    assert figures["difference"] < 1e-4, figures
    one, two = figures["losses"]
    assert one == pytest.approx(two, rel=1e-5)


def test_a_fit_on_two_devices_learns_what_one_learns(report):
    one, two = report["fit_psnr"]["one"], report["fit_psnr"]["two"]
    assert one > 30 and abs(one - two) < 1.0, report["fit_psnr"]
