"""`kiln reconstruct`: the whole pipeline on one machine, without the API.

Runs the job driver (workers/job_driver.py) with a directory artifact store rooted at `--out`
and a local Ray (or the cluster at `RAY_ADDRESS`): the job's objects land in
`OUT/jobs/<job id>/`. Running the same command again resumes: complete stages are skipped.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from rich import box
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from pipeline.errors import InputError
from services.cli.console import err_console, error, key_value_table, out_console
from services.cli.options import add_config_options, config_from_args
from workers.stage_timings import HEADERS, format_notes, format_rows

# Stage statuses that end a stage's progress bar without it having run now.
_SETTLED = ("cached", "not run", "blocked")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "reconstruct",
        help="photos to a reconstruction, on this machine (no server)",
        description="Run a reconstruction job on PHOTOS, a folder of photos (ingest and "
        "camera poses with COLMAP run first) or a NeRF dataset folder with a transforms.json "
        "(its cameras are used as they are). Stages run as Ray tasks on a local Ray (or the "
        "cluster at RAY_ADDRESS); the job's artifacts go to OUT/jobs/JOB_ID/ (input/, poses/, "
        "field/, report/timings.json, report/log.txt). Running it again resumes: complete "
        "stages are skipped. Prints the per-stage time table beside the BOG paper's Table 10 "
        "hours, and which outputs the stages not built yet would add.",
    )
    parser.add_argument("photos", type=Path, metavar="PHOTOS", help="folder of photos or dataset")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="artifact folder")
    parser.add_argument(
        "--method", default="bakedsdf", choices=("bakedsdf", "bog"), help="default bakedsdf"
    )
    parser.add_argument(
        "--job-id", metavar="ID", help="job name (default: from the PHOTOS folder's name)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object at the end")
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from workers.artifact_store import open_store
    from workers.job_driver import run_job, upload_source  # loads Ray and JAX: only when run

    config = config_from_args(args, method=args.method)
    job_id = args.job_id or default_job_id(args.photos)
    store = open_store(str(args.out))
    upload_source(store, job_id, args.photos)
    with StageBars(enabled=not args.json) as bars:
        result = run_job(store.url, job_id, config, on_progress=bars.update)
    job_dir = args.out.resolve() / "jobs" / job_id
    if args.json:
        print(json.dumps(summary(result, job_dir)))
    else:
        print_result(result, job_dir)
    return _exit(result, job_dir)


def default_job_id(photos: Path) -> str:
    """A job name from the folder's name: letters, digits, `-` and `_` only."""
    name = Path(photos).resolve().name
    if name in ("images", "photos") and Path(photos).resolve().parent.name:
        name = Path(photos).resolve().parent.name  # `sample/images` -> `sample`
    return re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "job"


class StageBars:
    """One progress bar per stage, fed by the driver's `ProgressEvent`s."""

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.tasks: dict[str, int] = {}
        columns = (
            TextColumn("{task.description:<10}"),
            BarColumn(),
            TaskProgressColumn(),
            TimeElapsedColumn(),
            TextColumn("{task.fields[message]}"),
        )
        self.progress = Progress(*columns, console=err_console, transient=False)

    def __enter__(self) -> StageBars:
        if self.enabled:
            self.progress.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self.progress.stop()

    def update(self, event) -> None:
        if not self.enabled or event.status in ("not built",):
            return
        if event.stage not in self.tasks:
            self.tasks[event.stage] = self.progress.add_task(event.stage, total=1.0, message="")
        task = self.tasks[event.stage]
        if event.status == "running":
            self.progress.update(task, completed=event.fraction, message=event.message)
        elif event.status == "ran":
            self.progress.update(task, completed=1.0, message=f"done in {event.message}")
        else:  # failed, or settled without running
            done = 1.0 if event.status in _SETTLED else None
            self.progress.update(task, completed=done, message=f"{event.status}: {event.message}")
            self.progress.stop_task(task)


def time_table(timings: dict) -> Table:
    """The job's per-stage time table as a rich Table, notes and reference in its caption."""
    table = Table(
        title=f"time per stage ({timings['method']}, preset {timings['preset']})",
        title_justify="left",
        caption="\n".join(format_notes(timings)),
        caption_justify="left",
        box=box.SIMPLE_HEAD,  # columns apart by one space: 78 characters wide
        padding=(0, 0),
        show_edge=False,
    )
    for header in HEADERS:
        numeric = header not in ("stage", "status")
        table.add_column(header, justify="right" if numeric else "left", no_wrap=True)
    rows = format_rows(timings)
    for index, row in enumerate(rows):
        table.add_row(*row, end_section=index == len(rows) - 2)
    return table


def figures_rows(figures: dict) -> dict:
    """The figures worth a line: held-out PSNR first."""
    rows = {}
    field = figures.get("field") or {}
    if field.get("heldout_psnr") is not None:
        rows["held-out PSNR (dB)"] = field["heldout_psnr"]
        rows["held-out views"] = field["heldout_views"]
    if field:
        rows["train PSNR (dB)"] = field["train_psnr"]
        rows["field steps"] = field["steps"]
    poses = figures.get("poses") or {}
    if poses:
        rows["cameras"] = (
            "from transforms.json"
            if poses.get("source") == "transforms.json"
            else f"{poses['num_registered']} of {poses['num_images']} registered (COLMAP)"
        )
    simplified = figures.get("simplify") or {}
    if simplified:
        faces = f"{simplified['faces_in']:,} -> {simplified['faces']:,}"
        rows["mesh faces (baked -> final)"] = faces
        rows["ACMR (FIFO 32)"] = simplified["acmr_32"]
    exported = figures.get("export") or {}
    if exported:
        rows["scene.glb.gz (MB)"] = exported["gz_bytes"] / 1e6
    return rows


QUALITY_ROWS = {
    "field": "field (volume rendering)",
    "mesh_field_colour": "mesh, field's appearance",
    "mesh_realtime": "mesh, real-time appearance",
    "mesh_8bit": "mesh, after 8-bit export",
}


def quality_table(metrics: dict) -> Table:
    """BOG Table 9's rows on the held-out views, from report/metrics.json."""
    views = metrics["heldout_views"]
    table = Table(title=f"held-out quality ({views} views)", title_justify="left")
    for header in ("", "PSNR", "SSIM", "LPIPS"):
        table.add_column(header, justify="left" if not header else "right")
    for key, label in QUALITY_ROWS.items():
        row = metrics["table"][key]
        table.add_row(label, f"{row['psnr']:.2f}", f"{row['ssim']:.3f}", f"{row['lpips']:.3f}")
    return table


def print_result(result, job_dir: Path) -> None:
    out_console.print(time_table(result.timings))
    rows = figures_rows(result.figures)
    if rows:
        out_console.print(key_value_table("figures", rows))
    out_console.print(
        f"job {result.job_id}: {result.status} in {result.timings['run_wall_s']:.1f} s; "
        f"artifacts in {job_dir}"
    )
    metrics = job_dir / "report" / "metrics.json"
    if metrics.is_file() and (loaded := json.loads(metrics.read_text())).get("heldout_views"):
        out_console.print(quality_table(loaded))
    scene = job_dir / "export" / "scene.glb.gz"
    if scene.is_file():
        out_console.print(f"scene: {scene} (glTF 2.0); to look at it: kiln view {job_dir}")
    if result.not_built:
        out_console.print(f"not built yet, so not run: {', '.join(result.not_built)}")
    if result.not_produced:
        out_console.print(f"not produced yet: {', '.join(result.not_produced)}")


def summary(result, job_dir: Path) -> dict:
    """The `--json` object."""
    return {
        "job_id": result.job_id,
        "status": result.status,
        "artifacts": str(job_dir),
        "failed_stage": result.failed_stage,
        "error": result.error,
        "not_built": list(result.not_built),
        "not_produced": list(result.not_produced),
        "figures": result.figures,
        "timings": result.timings,
    }


def _exit(result, job_dir: Path) -> int:
    """0 unless the job failed; a user error is raised (exit status 2), anything else is 1."""
    if result.status != "failed":
        return 0
    message = f"stage {result.failed_stage} failed: {result.error}"
    if result.error_kind == "input":
        raise InputError(message)
    error(f"{message}; details in {job_dir / 'report' / 'log.txt'}")
    return 1
