"""Moving a stage's files between the artifact store and a local working folder.

Stages run `pipeline/` code on local files: a wrapper downloads the outputs of the stages it
reads into a temporary folder, runs, and uploads the folder it wrote. Paths inside the folder
are the keys' paths inside the stage's folder.
"""

from __future__ import annotations

from pathlib import Path

from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key, output_keys


def download(
    store: ArtifactStore, job_id: str, folder: str, dest: Path, *, under: str = ""
) -> Path:
    """The outputs of the stage in `folder` (only those under its subfolder `under`, if given)
    to `dest/<path inside folder>`, manifest and scratch state left out; returns `dest`."""
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    start = f"{folder}/{under}"
    for key in output_keys(store, job_id, folder):
        if key.startswith(start):
            store.get_file(job_key(job_id, key), dest.joinpath(*key[len(folder) + 1 :].split("/")))
    return dest


def upload(store: ArtifactStore, source: Path, job_id: str, folder: str) -> list[str]:
    """Every file under the local `source` to the job's `folder`; returns the keys written."""
    keys = []
    for path in sorted(Path(source).rglob("*")):
        if path.is_file():
            key = job_key(job_id, f"{folder}/{path.relative_to(source).as_posix()}")
            store.put_file(key, path)
            keys.append(key)
    return keys
