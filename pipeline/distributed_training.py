"""The function each process of a multi-process (multi-machine) field training runs.

One process per machine joins `jax.distributed` (data_parallel.init_process); all of them build
the same mesh over every device, start from the same parameters (same seed), and feed their own
rows of each batch. The orchestration layer launches these processes (as Ray actors); tests and
`kiln bench field` launch them as plain subprocesses on 127.0.0.1 (`launch_local`).

`train_on_batches` runs the jitted step over explicit batches, which is what lets a test compare
two processes, each with half of every batch, against one process with the whole batches.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pipeline import data_parallel


def train_on_batches(config, batches: list, seed: int = 0, mesh=None, step_seconds=None):
    """Params after one step per batch (RayBatch of numpy arrays: this process's rows).

    If `step_seconds` is a list, each step's wall time (synchronised) is appended to it.
    """
    import jax

    from pipeline.sdf_training import build_specs, init_state, make_optimizer, make_train_step

    specs = build_specs(config, background=(1.0, 1.0, 1.0))
    optimizer = make_optimizer(config)
    state = init_state(jax.random.PRNGKey(seed), specs, optimizer)
    mesh = mesh if mesh is not None else data_parallel.data_mesh()
    state = data_parallel.replicate(state, mesh)
    step_fn = make_train_step(specs, config, optimizer, mesh)
    root = jax.random.PRNGKey(seed + 1)
    first_start = time.perf_counter()  # the first step's time includes compiling it
    if batches and jax.process_count() > 1:  # the processes meet before the first all-reduce
        first = data_parallel.global_batch(batches[0], mesh)
        step_fn = data_parallel.compile_together(step_fn, state, first, root)
    for index, batch in enumerate(batches):
        start = first_start if index == 0 else time.perf_counter()
        state, metrics = step_fn(
            state, data_parallel.global_batch(batch, mesh), jax.random.fold_in(root, index)
        )
        if step_seconds is not None:
            jax.block_until_ready(metrics)
            step_seconds.append(time.perf_counter() - start)
    return jax.tree_util.tree_map(data_parallel.host_value, state["params"]), specs


def run_process(args: argparse.Namespace) -> dict:
    """Join the group, train on this process's rows of the saved batches, save the params."""
    if args.num_processes > 1:
        data_parallel.init_process(args.coordinator, args.num_processes, args.process_id)
    import jax

    from pipeline.checkpoints import to_bytes
    from pipeline.config import FieldConfig
    from pipeline.ray_batches import RayBatch

    config = FieldConfig.model_validate_json(Path(args.config).read_text())
    with np.load(args.batches) as data:
        rows = data["origins"].shape[1] // args.num_processes
        own = slice(args.process_id * rows, (args.process_id + 1) * rows)
        batches = [
            RayBatch(data["origins"][i, own], data["dirs"][i, own], data["rgb"][i, own])
            for i in range(data["origins"].shape[0])
        ]
    step_seconds: list[float] = []
    params, _ = train_on_batches(config, batches, seed=args.seed, step_seconds=step_seconds)
    if args.out:
        Path(args.out).write_bytes(to_bytes(params, len(batches)))
    return {
        "process": args.process_id,
        "devices": jax.device_count(),
        "device_kind": jax.devices()[0].device_kind,
        "step_seconds": step_seconds,  # the first includes compilation
        "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }


def launch_local(
    processes: int,
    devices: int,
    config_path: Path,
    batches_path: Path,
    out_dir: Path | None = None,
    timeout_s: float = 900,
    programs: dict[int, list[str]] | None = None,
) -> list[dict]:
    """Run `processes` training processes on 127.0.0.1, each with `devices` XLA CPU devices
    (GPUs where there are some), and return each one's report. With `out_dir`, process i
    writes its final params to `out_dir / f"params_{i}.npz"`. `programs` maps a rank to
    another program run with the same arguments (a wrapper around this module's `main`);
    the others run `-m pipeline.distributed_training`."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    procs = []
    for i in range(processes):
        program = (programs or {}).get(i, ["-m", "pipeline.distributed_training"])
        command = [
            sys.executable,
            *program,
            "--num-processes",
            str(processes),
            "--process-id",
            str(i),
            "--coordinator",
            f"127.0.0.1:{port}",
            "--config",
            str(config_path),
            "--batches",
            str(batches_path),
        ]
        if out_dir is not None:
            command += ["--out", str(Path(out_dir) / f"params_{i}.npz")]
        procs.append(
            subprocess.Popen(
                command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    reports = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=timeout_s)
            if proc.returncode != 0:
                raise RuntimeError(f"training process failed: {err[-3000:]}")
            reports.append(json.loads(out.strip().splitlines()[-1]))
    finally:  # one failed or timed out: the others would wait for it forever
        for proc in procs:
            proc.kill()
    return reports


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--coordinator", default="127.0.0.1:12355")
    parser.add_argument("--num-processes", type=int, default=1)
    parser.add_argument("--process-id", type=int, default=0)
    parser.add_argument("--config", required=True, help="FieldConfig as JSON")
    parser.add_argument("--batches", required=True, help=".npz of origins, dirs, rgb [S, R, 3]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="where to write the final params (checkpoint bytes)")
    print(json.dumps(run_process(parser.parse_args(argv))), flush=True)


if __name__ == "__main__":
    main()
