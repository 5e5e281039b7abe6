"""One job's driver as a process of its own: what the service's dispatcher launches.

    python -m workers.job_process --store URL --job ID (--config FILE.json | --config-json JSON)
                                  [--from-stage NAME]

It runs `run_job` (workers/job_driver.py) and writes one JSON object per line on stdout:
`{"event": "progress", "stage", "status", "fraction", "message"}` while the job runs and a last
`{"event": "result", "status", "failed_stage", "error", "error_kind", ...}`. The process is the
unit of cancellation: the dispatcher ends it with SIGTERM (the driver's Ray tasks go with it,
and a later run resumes from the stages that finished). Ray: the cluster at `RAY_ADDRESS` (a Ray
job the dispatcher submitted through the Jobs API gets its cluster's), else a local one. The
exit status is 0 whenever a result line was written, whatever the job's status.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from pipeline.config import ReconstructionConfig


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="run one Kiln job and report as JSON lines")
    parser.add_argument("--store", required=True, help="artifact store URL")
    parser.add_argument("--job", required=True, help="job id")
    config_arg = parser.add_mutually_exclusive_group(required=True)
    config_arg.add_argument("--config", type=Path, help="resolved config (a JSON file)")
    config_arg.add_argument("--config-json", help="resolved config (JSON text)")
    parser.add_argument("--from-stage", help="re-run from this stage on (outputs discarded)")
    args = parser.parse_args(argv)
    # SIGTERM -> KeyboardInterrupt, which run_job turns into cancelling its Ray tasks.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))

    from workers import compile_cache

    compile_cache.enable()  # before JAX: a driver on a cluster did not inherit it
    from workers.job_driver import discard_from, run_job  # Ray and the stages: loaded here

    text = args.config_json if args.config_json is not None else args.config.read_text()
    config = ReconstructionConfig.model_validate_json(text)
    if args.from_stage:
        discard_from(args.store, args.job, config, args.from_stage)
    result = run_job(
        args.store,
        args.job,
        config,
        lambda e: _emit(
            {
                "event": "progress",
                "stage": e.stage,
                "status": e.status,
                "fraction": e.fraction,
                "message": e.message,
            }
        ),
    )
    _emit(
        {
            "event": "result",
            "status": result.status,
            "failed_stage": result.failed_stage,
            "error": result.error,
            "error_kind": result.error_kind,
            "not_built": list(result.not_built),
        }
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
