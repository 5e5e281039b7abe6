"""Terminal output for the CLI: tables, progress bars, errors.

The progress display writes to a duplicate of the terminal's stderr taken at start-up, so it
keeps working while a stage redirects file descriptors 1 and 2 (COLMAP's output goes to the job
log that way). Machine-readable output (`--json`) goes to stdout alone.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.table import Table


def _terminal_stderr():
    try:
        return os.fdopen(os.dup(sys.stderr.fileno()), "w", buffering=1)
    except (OSError, ValueError):  # no real stderr (captured by a test runner, say)
        return sys.stderr


# Progress bars: on the duplicate, immune to the stages' descriptor redirection.
err_console = Console(file=_terminal_stderr())
out_console = Console()


def error(message: str) -> None:
    """Print a user-facing error on the current stderr (errors come after any redirection)."""
    Console(stderr=True, soft_wrap=True).print(f"[bold red]error:[/] {message}", highlight=False)


@contextmanager
def progress_bar(description: str, enabled: bool = True) -> Iterator:
    """A progress bar; yields `update(fraction, message)`. Silent when not `enabled`."""
    if not enabled:
        yield lambda fraction, message="": None
        return
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[message]}"),
    )
    with Progress(*columns, console=err_console, transient=False) as progress:
        task = progress.add_task(description, total=1.0, message="")

        def update(fraction: float, message: str = "") -> None:
            progress.update(task, completed=fraction, message=message)

        yield update
        progress.update(task, completed=1.0)


def key_value_table(title: str, rows: dict) -> Table:
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key, value in rows.items():
        table.add_row(str(key), _format(value))
    return table


def _format(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ", ".join(str(v) for v in value) if value else "-"
    return str(value)
