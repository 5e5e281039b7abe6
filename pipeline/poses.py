"""The poses stage: camera poses from photos with pycolmap (COLMAP 4).

SIFT extraction, matching (exhaustive for small sets, sequential beyond), incremental mapping with
the largest model kept, undistortion to PINHOLE, and the scene normalisation of the result.
For photos that come with their cameras (a NeRF dataset), `points_for_given_cameras` runs the
same SfM only for its sparse points, carried into the given cameras' frame.
Output layout under `out_dir`:
  sparse/      the undistorted PINHOLE model (COLMAP binary), in COLMAP's own frame
  images/      the undistorted photos that model refers to
  poses.json   registered / unregistered photos, reprojection error, the normalising transform
  colmap.log   everything COLMAP printed
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.cameras import Camera
from pipeline.colmap_model import read_model
from pipeline.config import PosesConfig
from pipeline.errors import InputError
from pipeline.ingest import list_photos
from pipeline.pose_alignment import umeyama
from pipeline.scene_normalization import SceneTransform, normalize_scene

# progress(fraction in [0, 1], message)
ProgressFn = Callable[[float, str], None]

MIN_REGISTERED = 3
# Given cameras and SfM's disagree beyond this (rms centre residual after the similarity, as a
# share of the given centres' rms spread): the points are not trusted.
MAX_ALIGNMENT_RESIDUAL = 0.02


@dataclass(frozen=True)
class PosesResult:
    """The outcome of structure from motion on one photo set."""

    registered: list[str]
    unregistered: list[str]
    num_points: int
    mean_reprojection_error: float  # pixels
    matcher: str
    transform: SceneTransform
    seconds: dict[str, float]  # per step: extract, match, map, undistort

    def to_dict(self) -> dict:
        data = asdict(self)
        data["transform"] = self.transform.to_dict()
        data["num_registered"] = len(self.registered)
        data["num_images"] = len(self.registered) + len(self.unregistered)
        return data


def estimate_poses(
    image_dir: Path,
    out_dir: Path,
    config: PosesConfig,
    *,
    seed: int = 0,
    num_threads: int | None = None,
    progress: ProgressFn | None = None,
) -> PosesResult:
    """Run SfM on the photos in `image_dir` (already ingested) and write `out_dir`'s layout.

    `num_threads` caps COLMAP's threads (default: `config.num_threads`, -1 meaning all CPUs).
    Raises InputError if too few photos are given or too few can be registered.
    """
    import pycolmap

    names = [p.name for p in list_photos(image_dir)]
    if len(names) < MIN_REGISTERED:
        raise InputError(f"only {len(names)} photo(s); structure from motion needs at least 3")
    out_dir, work = Path(out_dir), Path(out_dir) / "colmap"
    shutil.rmtree(work, ignore_errors=True)  # idempotent: a re-run starts clean
    work.mkdir(parents=True)
    threads = num_threads if num_threads is not None else config.num_threads
    report = progress or (lambda fraction, message: None)
    seconds: dict[str, float] = {}
    database = work / "database.db"

    log = out_dir / "colmap.log"
    model, matcher = _sparse_model(
        pycolmap, database, image_dir, work / "sparse", config, threads, seed, log, seconds, report
    )
    registered = sorted(model.images[i].name for i in model.reg_image_ids())
    _check_registration(registered, names, config)
    report(0.9, f"undistorting {len(registered)} photos")
    with _colmap_step(log, seconds, "undistort"):
        _undistort(pycolmap, model, image_dir, work, out_dir, threads)
    undistorted = read_model(out_dir / "sparse")
    result = PosesResult(
        registered=registered,
        unregistered=sorted(set(names) - set(registered)),
        num_points=int(model.num_points3D()),
        mean_reprojection_error=float(model.compute_mean_reprojection_error()),
        matcher=matcher,
        transform=normalize_scene(undistorted.cameras, undistorted.points),
        seconds=seconds,
    )
    (out_dir / "poses.json").write_text(json.dumps(result.to_dict(), indent=2))
    shutil.rmtree(work, ignore_errors=True)
    report(1.0, f"registered {len(registered)} of {len(names)} photos")
    return result


@dataclass(frozen=True)
class GivenCameraPoints:
    """Sparse SfM points in the frame of cameras that came with the photos."""

    points: np.ndarray  # [P, 3] in the given cameras' frame; [0, 3] when there are none
    registered: int  # photos SfM registered (and aligned on)
    residual: float  # rms centre residual after alignment, share of the cameras' spread
    note: str  # what was done, or why there are no points
    seconds: dict[str, float]


def points_for_given_cameras(
    image_dir: Path,
    cameras: dict[str, Camera],
    work_dir: Path,
    config: PosesConfig,
    *,
    seed: int = 0,
    num_threads: int | None = None,
    progress: ProgressFn | None = None,
) -> GivenCameraPoints:
    """SfM's sparse points for photos whose cameras are given ({name relative to `image_dir`:
    camera}): extraction, matching and incremental mapping as in `estimate_poses`, then the
    similarity that best maps the model's camera centres onto the given ones (Umeyama) carries
    its points over; its own poses are dropped. No points, with a note saying why, where fewer
    than 3 photos register or the centres disagree by more than MAX_ALIGNMENT_RESIDUAL."""
    import pycolmap

    names = sorted(cameras)
    work_dir = Path(work_dir)
    shutil.rmtree(work_dir, ignore_errors=True)
    work_dir.mkdir(parents=True)
    threads = num_threads if num_threads is not None else config.num_threads
    report = progress or (lambda fraction, message: None)
    seconds: dict[str, float] = {}
    database, log = work_dir / "database.db", work_dir / "colmap.log"
    model, _ = _sparse_model(
        pycolmap, database, image_dir, work_dir / "sparse", config, threads, seed, log, seconds,
        report, names,
    )  # fmt: skip
    images = [model.images[i] for i in model.reg_image_ids()]
    shared = [image for image in images if image.name in cameras]
    none = np.zeros((0, 3))
    if len(shared) < MIN_REGISTERED:
        note = f"no sparse points: SfM registered {len(shared)} of {len(names)} photos"
        return GivenCameraPoints(none, len(shared), float("nan"), note, seconds)
    sfm_centres = np.array([_centre(image) for image in shared])
    given = np.array([cameras[image.name].centre for image in shared])
    alignment = umeyama(sfm_centres, given)
    spread = np.sqrt(np.mean(np.sum((given - given.mean(axis=0)) ** 2, axis=1)))
    misfit = alignment.apply(sfm_centres) - given
    residual = float(np.sqrt(np.mean(np.sum(misfit**2, axis=1))) / max(spread, 1e-12))
    if residual > MAX_ALIGNMENT_RESIDUAL:
        note = (
            f"no sparse points: SfM's cameras and the given ones disagree (rms centre residual "
            f"{100 * residual:.1f} % of their spread after a similarity alignment)"
        )
        return GivenCameraPoints(none, len(shared), residual, note, seconds)
    xyz = np.array([point.xyz for point in model.points3D.values()], np.float64).reshape(-1, 3)
    points = alignment.apply(xyz)
    note = (
        f"{len(points)} sparse points from {len(shared)} of {len(names)} photos, aligned to "
        f"the given cameras (rms centre residual {100 * residual:.2f} % of their spread)"
    )
    shutil.rmtree(work_dir / "sparse", ignore_errors=True)
    database.unlink(missing_ok=True)
    report(1.0, note)
    return GivenCameraPoints(points, len(shared), residual, note, seconds)


def _sparse_model(
    pycolmap, database, image_dir, sparse_dir, config, threads, seed, log, seconds, report,
    names: list[str] | None = None,
):  # fmt: skip
    """Extraction, matching and incremental mapping into `database`: (largest model, matcher).
    `names`: the photos, relative to `image_dir` (default: every photo in it)."""
    count = len(names) if names else len(list_photos(image_dir))
    report(0.0, f"extracting SIFT features from {count} photos")
    with _colmap_step(log, seconds, "extract"):
        _extract(pycolmap, database, image_dir, config, threads, names)
    matcher = _choose_matcher(config, count)
    report(0.3, f"matching features ({matcher})")
    with _colmap_step(log, seconds, "match"):
        _match(pycolmap, database, config, matcher, threads)
    report(0.6, "incremental mapping")
    with _colmap_step(log, seconds, "map"):
        model = _map(pycolmap, database, image_dir, sparse_dir, threads, seed)
    return model, matcher


def _centre(image) -> np.ndarray:
    """A registered pycolmap image's camera centre, world frame."""
    w2c = image.cam_from_world().matrix()
    return -w2c[:, :3].T @ w2c[:, 3]


def _extract(
    pycolmap,
    database: Path,
    image_dir: Path,
    config: PosesConfig,
    threads: int,
    names: list[str] | None = None,
) -> None:
    """SIFT features of `names` (paths relative to `image_dir`; default: its photos)."""
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = threads
    options.sift.max_num_features = config.max_num_features
    paths = [Path(image_dir) / name for name in names] if names else list_photos(image_dir)
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=list(names or []),
        camera_mode=_camera_mode(pycolmap, paths, config),
        extraction_options=options,
        device=pycolmap.Device.cpu,
    )


def _camera_mode(pycolmap, paths: list[Path], config: PosesConfig):
    """COLMAP's camera grouping: 'auto' shares one camera when every photo has the same size
    and the same EXIF make, model and focal length (one camera took them all), else one camera
    per photo. Shared intrinsics are much better constrained."""
    if config.camera_mode == "single":
        return pycolmap.CameraMode.SINGLE
    if config.camera_mode == "per_image":
        return pycolmap.CameraMode.PER_IMAGE
    signatures = {_camera_signature(path) for path in paths}
    return pycolmap.CameraMode.SINGLE if len(signatures) == 1 else pycolmap.CameraMode.PER_IMAGE


def _camera_signature(path: Path) -> tuple:
    with Image.open(path) as image:
        exif = image.getexif()
        focal = exif.get_ifd(0x8769).get(0x920A)
        return (
            image.size,
            exif.get(0x010F),
            exif.get(0x0110),
            None if focal is None else float(focal),
        )


def _choose_matcher(config: PosesConfig, num_images: int) -> str:
    if config.matcher != "auto":
        return config.matcher
    return "exhaustive" if num_images <= config.exhaustive_max_images else "sequential"


def _match(pycolmap, database: Path, config: PosesConfig, matcher: str, threads: int) -> None:
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, matching_options=options, device=pycolmap.Device.cpu)
    elif matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = config.sequential_overlap
        pycolmap.match_sequential(
            database,
            matching_options=options,
            pairing_options=pairing,
            device=pycolmap.Device.cpu,
        )
    else:
        pycolmap.match_spatial(database, matching_options=options, device=pycolmap.Device.cpu)


def _map(pycolmap, database: Path, image_dir: Path, out: Path, threads: int, seed: int):
    """The largest reconstruction incremental mapping finds, or None."""
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = seed
    out.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, out, options=options)
    if not models:
        return pycolmap.Reconstruction()
    return max(models.values(), key=lambda rec: rec.num_reg_images())


def _check_registration(registered: list[str], names: list[str], config: PosesConfig) -> None:
    if len(registered) < MIN_REGISTERED:
        raise InputError(
            f"only {len(registered)} of {len(names)} photos could be matched: photos need "
            "overlap and texture (take them close together, around the object, in good light)"
        )
    if len(registered) < config.min_registered_fraction * len(names):
        missing = sorted(set(names) - set(registered))
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise InputError(
            f"only {len(registered)} of {len(names)} photos could be registered "
            f"(unregistered: {shown}): photos need overlap and texture; add photos between them"
        )


def _undistort(pycolmap, model, image_dir: Path, work: Path, out_dir: Path, threads: int) -> None:
    model_dir = work / "model"
    model_dir.mkdir(parents=True, exist_ok=True)
    model.write(model_dir)
    undistorted = work / "undistorted"
    pycolmap.undistort_images(undistorted, model_dir, image_dir, num_threads=threads)
    for name in ("sparse", "images"):
        shutil.rmtree(out_dir / name, ignore_errors=True)
        shutil.move(undistorted / name, out_dir / name)


@contextmanager
def _colmap_step(log_path: Path, seconds: dict[str, float], step: str) -> Iterator[None]:
    """Time one COLMAP step into `seconds[step]`, its output going to `log_path`."""
    start = time.perf_counter()
    try:
        with _colmap_output_to(log_path):
            yield
    finally:
        seconds[step] = round(time.perf_counter() - start, 3)


@contextmanager
def _colmap_output_to(log_path: Path) -> Iterator[None]:
    """Send what COLMAP's C++ code prints (glog, stdout) to `log_path`, appended.

    COLMAP writes to the process's file descriptors 1 and 2 directly, so they are redirected for
    the duration; Python's own streams are flushed first so nothing is interleaved.
    """
    import pycolmap

    pycolmap.logging.logtostderr = True
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log_path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
