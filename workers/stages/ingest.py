"""The ingest stage as a job stage, and the job's upload that it reads.

The upload (`jobs/<id>/upload/`, with its own `done.json`) is what a user handed in, written by
`upload_source` (the CLI) or the REST API. It is one of:
- a folder of photos: its top-level files, as they are;
- a NeRF dataset with ground-truth cameras: `transforms.json` (or `transforms_train.json`,
  stored as `transforms.json`, unchanged) and the images its frames name, at their paths
  relative to it.

The stage writes `jobs/<id>/input/`: for photos, `pipeline.ingest`'s normalised JPEGs; for a
NeRF dataset, the same files as the upload after every image has been decoded once (they are
not resized or re-encoded: the cameras' intrinsics refer to those pixels, and an alpha channel
masks the scene).
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path
from typing import Any

from pipeline.config import ReconstructionConfig
from pipeline.errors import InputError
from pipeline.ingest import ingest_photos, list_photos, read_photo
from pipeline.nerf_transforms import read_transforms
from workers import stage_manifest
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key
from workers.stages.transfer import download, upload

UPLOAD = "upload"
INPUT = "input"
TRANSFORMS = "transforms.json"
_TRANSFORMS_NAMES = ("transforms.json", "transforms_train.json")


def source_files(source: Path) -> dict[str, Path]:
    """What an upload of `source` holds: {relative key: local file}.

    A folder with a `transforms.json` (or `transforms_train.json`) is a NeRF dataset; any other
    folder is a folder of photos (its top-level files; `pipeline.ingest` refuses what is not a
    photo).
    """
    source = Path(source)
    transforms = next((source / n for n in _TRANSFORMS_NAMES if (source / n).is_file()), None)
    if transforms is None:
        return {path.name: path for path in list_photos(source)}
    files = {TRANSFORMS: transforms}
    root = source.resolve()
    for frame in read_transforms(transforms):
        if not frame.image_path.is_relative_to(root):
            raise InputError(
                f"{transforms.name} names an image outside {source}: {frame.image_path}; "
                "keep the images in the dataset's folder"
            )
        files[frame.image_path.relative_to(root).as_posix()] = frame.image_path
    return files


def upload_source(store: ArtifactStore, job_id: str, source: Path) -> dict[str, Any]:
    """Store `source` as the job's upload (see the module docstring); returns its manifest.

    An identical upload already in the store is kept as it is (so a resumed job's ingest stays
    complete); a different one replaces it whole.
    """
    files = source_files(source)
    if not files:
        raise InputError(f"no photos in {source}: the folder is empty")
    local = {key: _file_digest(path) for key, path in sorted(files.items())}
    previous = stage_manifest.read_manifest(store, job_id, UPLOAD)
    stored = {
        k.removeprefix(f"{UPLOAD}/"): v for k, v in (previous or {}).get("outputs", {}).items()
    }
    if stored == local and stage_manifest.is_complete(store, job_id, UPLOAD):
        return previous
    stage_manifest.clear_stage(store, job_id, UPLOAD)
    for key, path in files.items():
        store.put_file(job_key(job_id, f"{UPLOAD}/{key}"), path)
    return seal_upload(store, job_id)


def seal_upload(store: ArtifactStore, job_id: str) -> dict[str, Any]:
    """Write the manifest of what is under the job's `upload/` (checksums read back from the
    store): the upload is complete from this moment and ingest may run. The service calls it
    when a job is committed; `upload_source` when it has copied a folder."""
    keys = stage_manifest.output_keys(store, job_id, UPLOAD)
    if not keys:
        raise InputError("nothing was uploaded: add photos (or a transforms.json dataset) first")
    kind = "transforms.json" if f"{UPLOAD}/{TRANSFORMS}" in keys else "photos"
    manifest = stage_manifest.build_manifest(
        store,
        job_id,
        UPLOAD,
        UPLOAD,
        version=1,
        config_digest="",
        upstream={},
        figures={"source": kind, "files": len(keys)},
        timings={},
    )
    stage_manifest.write_manifest(store, UPLOAD, manifest)
    return manifest


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    """Validate the upload and write `input/`; figures: source, photos, downscaled."""
    with tempfile.TemporaryDirectory(prefix="kiln-ingest-") as tmp:
        uploaded = download(store, job_id, UPLOAD, Path(tmp) / UPLOAD)
        if (uploaded / TRANSFORMS).is_file():
            count = _check_dataset(uploaded, config, progress)
            upload(store, uploaded, job_id, INPUT)
            return {"source": "transforms.json", "photos": count, "downscaled": 0}
        report = ingest_photos(
            uploaded,
            Path(tmp) / "input",
            config.ingest,
            lambda done, total: progress(done / total, f"{done}/{total} photos"),
        )
        upload(store, Path(tmp) / "input", job_id, INPUT)
    return {"source": "photos", "photos": len(report.kept), "downscaled": report.resized}


def _check_dataset(folder: Path, config: ReconstructionConfig, progress) -> int:
    """Decode every image of a NeRF dataset once; InputError naming the bad ones."""
    frames = read_transforms(folder / TRANSFORMS)
    bad = []
    for done, frame in enumerate(frames, start=1):
        try:
            read_photo(frame.image_path)
        except InputError as err:
            bad.append(str(err))
        progress(done / len(frames), f"{done}/{len(frames)} images")
    if bad:
        raise InputError(f"{len(bad)} of {len(frames)} images are unreadable: {'; '.join(bad)}")
    if len(frames) < config.ingest.min_images:
        raise InputError(
            f"only {len(frames)} image(s) in {TRANSFORMS}; at least {config.ingest.min_images} "
            "are needed"
        )
    return len(frames)


def _file_digest(path: Path) -> dict[str, Any]:
    digest = hashlib.sha256()
    with path.open("rb") as source:
        for chunk in iter(lambda: source.read(1 << 20), b""):
            digest.update(chunk)
    return {"sha256": digest.hexdigest(), "size": path.stat().st_size}
