"""Stage manifests: a stage is complete when its outputs and its `done.json` are written.

Terms:
- A job's objects live under `jobs/<job_id>/`; a stage writes under its *folder* there
  (`input/` for ingest, `poses/`, `field/`, ...). Keys in a manifest are relative to the job's
  prefix (`poses/sparse/cameras.bin`), so a job's prefix can be copied or moved whole.
- `<folder>/done.json` is the manifest. It is written last, after every output, and deleted
  first when the stage re-runs, so its presence means the outputs it lists were all written.
- `<folder>/checkpoints/` is a stage's resumable scratch state (the field's training
  checkpoints): it survives a re-run of the stage and is not an output.

A manifest (`schema` 1) holds:
  stage, job_id, version      the stage's name and the version of its output format
  config_hash                 sha256 of the config sections the stage reads (`config_hash`)
  upstream                    {stage: outputs digest} of the stages it read from
  outputs                     {key: {"sha256": hex, "size": bytes}}
  figures                     the stage's own numbers (JSON values)
  timings                     wall_s, cpu_s, gpu_s, peak_rss_bytes, tasks, retries
  finished                    UTC time, ISO 8601

A stage is complete (`check_complete`) when its manifest exists, was made by the same stage
version from the same config sections and upstream outputs, and every listed output exists with
the listed size and checksum. A resumed job skips complete stages.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from datetime import UTC, datetime
from typing import Any

from pipeline.config import ReconstructionConfig
from pipeline.errors import ArtifactNotFound
from workers.artifact_store import ArtifactStore

SCHEMA = 1
DONE = "done.json"
SCRATCH = "checkpoints/"


def job_prefix(job_id: str) -> str:
    """`jobs/<job_id>/`: the prefix of every object of one job."""
    return f"jobs/{job_id}/"


def job_key(job_id: str, relative: str) -> str:
    """The store key of `relative` (e.g. `poses/poses.json`) inside a job."""
    return job_prefix(job_id) + relative


def done_key(job_id: str, folder: str) -> str:
    """The key of a stage's manifest: `jobs/<job_id>/<folder>/done.json`."""
    return job_key(job_id, f"{folder}/{DONE}")


def config_hash(config: ReconstructionConfig, sections: Iterable[str]) -> str:
    """sha256 (hex) of the canonical JSON of the named top-level config sections or values."""
    dumped = config.model_dump(mode="json")
    chosen = {name: dumped[name] for name in sorted(sections)}
    return _sha256_text(json.dumps(chosen, sort_keys=True, separators=(",", ":")))


def object_digest(store: ArtifactStore, key: str) -> dict[str, Any]:
    """{"sha256": hex, "size": bytes} of one stored object, streamed in chunks."""
    digest, size = hashlib.sha256(), 0
    for chunk in store.open_stream(key):
        digest.update(chunk)
        size += len(chunk)
    return {"sha256": digest.hexdigest(), "size": size}


def output_keys(store: ArtifactStore, job_id: str, folder: str) -> list[str]:
    """Keys (relative to the job) under a stage's folder, less its manifest and scratch state."""
    prefix = job_key(job_id, f"{folder}/")
    skip = (f"{folder}/{DONE}", f"{folder}/{SCRATCH}")
    keys = [info.key.removeprefix(job_prefix(job_id)) for info in store.list(prefix)]
    return [key for key in keys if not key.startswith(skip)]


def build_manifest(
    store: ArtifactStore,
    job_id: str,
    stage: str,
    folder: str,
    *,
    version: int,
    config_digest: str,
    upstream: dict[str, str],
    figures: dict[str, Any],
    timings: dict[str, Any],
) -> dict[str, Any]:
    """The manifest of what a stage has written under its folder (checksums computed now)."""
    outputs = {
        key: object_digest(store, job_key(job_id, key))
        for key in output_keys(store, job_id, folder)
    }
    return {
        "schema": SCHEMA,
        "stage": stage,
        "job_id": job_id,
        "version": version,
        "config_hash": config_digest,
        "upstream": dict(sorted(upstream.items())),
        "outputs": outputs,
        "figures": figures,
        "timings": timings,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def write_manifest(store: ArtifactStore, folder: str, manifest: dict[str, Any]) -> None:
    """Write `<folder>/done.json`; the stage is complete from this moment."""
    store.put_json(done_key(manifest["job_id"], folder), manifest)


def read_manifest(store: ArtifactStore, job_id: str, folder: str) -> dict[str, Any] | None:
    """The stage's manifest, or None if it has none (or an unreadable one)."""
    try:
        manifest = store.get_json(done_key(job_id, folder))
    except (ArtifactNotFound, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("schema") == SCHEMA else None


def outputs_digest(manifest: dict[str, Any]) -> str:
    """sha256 of a manifest's output list (keys and checksums): what downstream stages record."""
    lines = (f"{key} {meta['sha256']}" for key, meta in sorted(manifest["outputs"].items()))
    return _sha256_text("\n".join(lines))


def check_complete(
    store: ArtifactStore,
    job_id: str,
    folder: str,
    *,
    version: int | None = None,
    config_digest: str | None = None,
    upstream: dict[str, str] | None = None,
) -> str | None:
    """None if the stage in `folder` is complete, else why not (for the job log).

    Outputs are always verified (existence, size, sha256). `version`, `config_digest` and
    `upstream` are compared when given.
    """
    manifest = read_manifest(store, job_id, folder)
    if manifest is None:
        return f"no {folder}/{DONE}"
    if version is not None and manifest.get("version") != version:
        return f"written by stage version {manifest.get('version')}, now {version}"
    if config_digest is not None and manifest.get("config_hash") != config_digest:
        return "its configuration changed"
    if upstream is not None and manifest.get("upstream") != dict(sorted(upstream.items())):
        return "an upstream stage's outputs changed"
    for key, expected in manifest["outputs"].items():
        try:
            actual = object_digest(store, job_key(job_id, key))
        except ArtifactNotFound:
            return f"{key} is missing"
        if actual != expected:
            return f"{key} does not match its checksum"
    return None


def is_complete(store: ArtifactStore, job_id: str, folder: str, **expected: Any) -> bool:
    """Whether the stage in `folder` is complete; see `check_complete` for `expected`."""
    return check_complete(store, job_id, folder, **expected) is None


def clear_stage(store: ArtifactStore, job_id: str, folder: str) -> None:
    """Make a stage incomplete and empty before it re-runs: the manifest goes first, then every
    output; scratch state (`checkpoints/`) stays for the stage to resume from."""
    store.delete(done_key(job_id, folder))
    for key in output_keys(store, job_id, folder):
        store.delete(job_key(job_id, key))


def _sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
