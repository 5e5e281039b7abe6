"""A job's driver (`python -m workers.job_process`) as the dispatcher starts and follows it.

- `LocalDriver`: a child process of the API process, in a process group of its own (its local
  Ray, or a Ray Client session, lives in that group). It ends with the dispatcher.
- `ClusterDriver`: a Ray job, submitted through the Ray Jobs API to the cluster's head
  (`KILN_RAY_JOBS_ADDRESS`, http://HEAD:8265), so it runs on the cluster and outlives the API
  process: a dispatcher started later follows it again (`ClusterDriver.attach`).

Both hand every JSON line the driver writes on stdout to `on_event` as it comes, and answer
`poll()` with None while the driver runs and with how it `Ended` once it has.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shlex
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("kiln.dispatcher")
KILL_AFTER_S = 5.0
Events = Callable[[dict], None]


@dataclass(frozen=True)
class Ended:
    """How a driver ended. `result` is its last result line (None: it wrote none); `killed`
    names what ended it without one from outside (a signal, its node's loss) and is None when
    it exited of itself; `why`, when there is no result, completes "the job's driver ..." in the
    job's error."""

    result: dict | None
    killed: str | None = None
    why: str = ""


def parse_events(lines: str) -> list[dict]:
    """The JSON objects among a driver's output lines (the rest is Ray's and Python's talk)."""
    events = []
    for line in lines.splitlines():
        if line.startswith("{"):
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(event, dict):
                events.append(event)
    return events


def last_result(events: list[dict]) -> dict | None:
    return next((e for e in reversed(events) if e.get("event") == "result"), None)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class LocalDriver:
    """The driver as a child process; its stderr (a traceback, Ray's complaints) is kept in
    `stderr_path`, so a driver that dies without a result still says why."""

    def __init__(self, argv: list[str], env: dict[str, str], stderr_path: Path, on_event: Events):
        self.stderr_path = stderr_path
        stderr_path.parent.mkdir(parents=True, exist_ok=True)
        with stderr_path.open("wb") as stderr:
            self.process = subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env,
                start_new_session=True,
            )  # fmt: skip
        self.id = f"pid {self.process.pid}"
        self.result: dict | None = None
        self._on_event = on_event
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            for event in parse_events(line):
                if event.get("event") == "result":
                    self.result = event
                self._on_event(event)

    def poll(self) -> Ended | None:
        code = self.process.poll()
        if code is None:
            return None
        self._reader.join(timeout=5)
        if self.result is not None:
            return Ended(self.result)
        _end_group(self.process.pid)  # its local Ray, if it left one
        why = _last_line(self.stderr_path)
        tail = (f": {why}" if why else "") + f" (its stderr: {self.stderr_path})"
        if code < 0:
            killed = signal_name(-code)
            return Ended(None, killed=killed, why=f"was killed by {killed}{tail}")
        return Ended(None, why=f"exited with status {code}{tail}")

    def stop(self) -> None:
        """SIGTERM to the driver's process group (it cancels its Ray tasks), SIGKILL if it has
        not gone in KILL_AFTER_S."""
        if self.process.poll() is not None:
            return
        try:
            os.killpg(self.process.pid, signal.SIGTERM)
            self.process.wait(timeout=KILL_AFTER_S)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def detach(self) -> bool:
        """A local driver cannot outlive its dispatcher: it is stopped (False)."""
        self.stop()
        return False


class ClusterDriver:
    """The driver as a Ray job on the cluster (`submission_id` names it there).

    Its output is followed over the Jobs API's log websocket from its start (a dispatcher that
    attaches later replays the progress it missed). When it ends, its whole log is read once
    more for the result line, so none is missed however the websocket fared.
    """

    def __init__(self, client: Any, submission_id: str, on_event: Events):
        self.client, self.id = client, submission_id
        self._on_event = on_event
        self._detached = threading.Event()
        self._follower = threading.Thread(target=self._follow, daemon=True)
        self._follower.start()

    @classmethod
    def submit(
        cls, client: Any, submission_id: str, argv: list[str], on_event: Events, job_id: str
    ) -> ClusterDriver:
        # `exec`: the driver is the entrypoint's process, so a signal that kills it is its
        # exit status (not a shell's 128 + N).
        client.submit_job(
            entrypoint="exec " + shlex.join(argv),
            submission_id=submission_id,
            metadata={"kiln_job": job_id},
        )
        return cls(client, submission_id, on_event)

    @classmethod
    def attach(cls, client: Any, submission_id: str, on_event: Events) -> ClusterDriver:
        return cls(client, submission_id, on_event)

    def _follow(self) -> None:
        async def tail() -> None:
            pending = ""
            async for chunk in self.client.tail_job_logs(self.id):
                if self._detached.is_set():
                    return
                pending += chunk
                complete, _, pending = pending.rpartition("\n")
                for event in parse_events(complete):
                    if event.get("event") != "result":
                        self._on_event(event)

        try:
            asyncio.run(tail())
        except Exception as error:  # noqa: BLE001  (progress is best effort; poll() decides)
            if not self._detached.is_set():
                log.warning("driver %s: following its log stopped: %s", self.id, error)

    def poll(self) -> Ended | None:
        """None while the Ray job is pending or running. Raises what the Jobs API client
        raises when the cluster does not answer (the caller decides how long to wait)."""
        info = self.client.get_job_info(self.id)
        status = str(getattr(info.status, "value", info.status))
        if status in ("PENDING", "RUNNING"):
            return None
        self._follower.join(timeout=5)
        logs = self.client.get_job_logs(self.id)
        events = parse_events(logs)
        result = last_result(events)
        if result is not None:
            self._on_event(result)
            return Ended(result)
        why = _last_plain_line(logs) or _last_plain_line(info.message or "")
        where = f" (the Ray job {self.id}; `ray job logs {self.id}` has its output)"
        code = info.driver_exit_code
        if status == "STOPPED":
            return Ended(None, killed="a stop", why="was stopped on the cluster" + where)
        if code is None or code < 0:
            # No exit status: its supervisor or node was lost (the head restarted, a node died).
            killed = signal_name(-code) if code is not None else "the loss of its node"
            return Ended(None, killed=killed, why=f"was ended by {killed}: {why}{where}")
        return Ended(None, why=f"exited with status {code}: {why}{where}")

    def stop(self) -> None:
        """Ray sends the driver SIGTERM (it cancels its Ray tasks) and SIGKILL after
        RAY_JOB_STOP_WAIT_TIME_S (3 s)."""
        self.client.stop_job(self.id)

    def detach(self) -> bool:
        """Stop following; the Ray job runs on (True)."""
        self._detached.set()
        return True


def jobs_client(address: str, timeout_s: float = 10.0) -> Any:
    """A Ray Jobs API client for `address` (http://HEAD:8265), checked by one request; raises
    RuntimeError saying what to check when the cluster does not answer in `timeout_s`."""
    from ray.job_submission import JobSubmissionClient  # the API loads Ray only in cluster mode

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return JobSubmissionClient(address)
        except Exception as error:  # noqa: BLE001  (connection refused, a version check, ...)
            if time.monotonic() >= deadline:
                raise RuntimeError(
                    f"the Ray Jobs API at {address} did not answer ({error}); check "
                    "KILN_RAY_JOBS_ADDRESS and that the cluster's head runs its dashboard"
                ) from error
            time.sleep(0.5)


def _end_group(pgid: int) -> None:
    """SIGKILL whatever is left in a dead driver's process group (it led one)."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _last_plain_line(text: str, limit: int = 300) -> str:
    """The last non-blank line that is not one of the driver's JSON events."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line and not line.startswith("{"):
            return line[:limit]
    return ""


def _last_line(path: Path, limit: int = 300) -> str:
    """The last non-blank line of a file (a traceback's exception), at most `limit` chars."""
    try:
        with path.open("rb") as file:
            file.seek(max(0, path.stat().st_size - 8192))
            text = file.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return _last_plain_line(text, limit)
