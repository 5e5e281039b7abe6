"""`DirectoryStore`: artifacts as files under one local directory (the embedded default).

Key `a/b/c` is the file `<root>/a/b/c`. Every write goes to a temporary file in the target's own
folder, is fsynced, and is then renamed over the target with `os.replace`, so a crash leaves the
old object or the new one, never part of one. Temporary names contain a backslash, which no key
may contain, so a temporary file can never collide with an object or be listed as one.
"""

from __future__ import annotations

import functools
import os
import secrets
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

from pipeline.errors import ArtifactNotFound, ConfigError, InputError
from workers.artifact_store import DEFAULT_CHUNK_SIZE, ArtifactStore, ObjectInfo

_TEMP_PREFIX = ".\\kiln-tmp-"
"""Start of every temporary file's name; the backslash keeps it out of the key space."""


class DirectoryStore(ArtifactStore):
    """An artifact store rooted at the local directory `root`, which is created if missing."""

    def __init__(self, root: str | os.PathLike[str]):
        self._root = Path(root).absolute()
        try:
            self._root.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError) as err:
            raise ConfigError(f"artifact store root {self._root} is not a directory") from err

    @property
    def root(self) -> Path:
        """The absolute directory that holds the objects."""
        return self._root

    @property
    def url(self) -> str:
        return self._root.as_uri()

    def _path(self, key: str) -> Path:
        return self._root.joinpath(*key.split("/"))

    def _put_stream(self, key: str, fileobj: BinaryIO, size_hint: int | None) -> int:
        target = self._path(key)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError) as err:
            raise InputError(
                f"cannot store {key!r} in {self.url}: part of its folder path is an object"
            ) from err
        try:
            return write_atomically(target, read_chunks(fileobj, DEFAULT_CHUNK_SIZE))
        except IsADirectoryError as err:
            raise InputError(
                f"cannot store {key!r} in {self.url}: it is a folder of other objects"
            ) from err

    def _get_bytes(self, key: str) -> bytes:
        with self._open_existing(key) as source:
            return source.read()

    def _get_file(self, key: str, path: Path) -> None:
        with self._open_existing(key) as source:
            write_atomically(path, read_chunks(source, DEFAULT_CHUNK_SIZE))

    def _open_stream(self, key: str, chunk_size: int) -> Iterator[bytes]:
        return _chunks_then_close(self._open_existing(key), chunk_size)

    def _open_existing(self, key: str) -> BinaryIO:
        try:
            return self._path(key).open("rb")
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            raise ArtifactNotFound(key) from None

    def _list(self, prefix: str) -> Iterable[ObjectInfo]:
        folder, _, _ = prefix.rpartition("/")
        start = self._path(folder) if folder else self._root
        for key, entry in _walk_files(start, folder, prefix):
            stat = entry.stat()
            yield ObjectInfo(key, stat.st_size, datetime.fromtimestamp(stat.st_mtime, tz=UTC))

    def _exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def _delete(self, key: str) -> None:
        try:
            self._path(key).unlink()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            pass  # Nothing stored under this key: deleting is a no-op by contract.

    def _delete_prefix(self, prefix: str) -> int:
        deleted = 0
        for info in list(self._list(prefix)):
            try:
                self._path(info.key).unlink()
                deleted += 1
            except FileNotFoundError:
                pass  # Deleted by someone else meanwhile; it is gone either way.
        self._remove_empty_folders(prefix)
        return deleted

    def _remove_empty_folders(self, prefix: str) -> None:
        """Remove the folders left empty under `prefix`, deepest first, so deleted jobs leave
        no trees of empty folders behind."""
        folder, _, _ = prefix.rpartition("/")
        start = self._path(folder) if folder else self._root
        for dirpath, _, _ in os.walk(start, topdown=False):
            relative = Path(dirpath).relative_to(self._root).as_posix()
            if relative != "." and (relative + "/").startswith(prefix):
                try:
                    os.rmdir(dirpath)
                except OSError:
                    pass  # Not empty (e.g. a write in progress): keep it.


def write_atomically(target: Path, chunks: Iterable[bytes]) -> int:
    """Write `chunks` to the file `target` so that it holds all of them or its old contents.

    Returns the number of bytes written. The temporary file is removed on any failure.
    """
    temp = target.parent / f"{_TEMP_PREFIX}{secrets.token_hex(8)}"
    written = 0
    replaced = False
    # 0o666 before the umask: objects get the same permissions as any other file the user makes.
    fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as out:
            for chunk in chunks:
                out.write(chunk)
                written += len(chunk)
            out.flush()
            os.fsync(out.fileno())
        os.replace(temp, target)
        replaced = True
    finally:
        if not replaced:
            temp.unlink(missing_ok=True)
    _fsync_folder(target.parent)
    return written


def read_chunks(fileobj: BinaryIO, chunk_size: int) -> Iterator[bytes]:
    """Read `fileobj` to its end in chunks of at most `chunk_size` bytes."""
    return iter(functools.partial(fileobj.read, chunk_size), b"")


def _chunks_then_close(source: BinaryIO, chunk_size: int) -> Iterator[bytes]:
    with source:
        yield from read_chunks(source, chunk_size)


def _fsync_folder(folder: Path) -> None:
    """Make a rename durable: the new directory entry is only on disk once its folder is."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _walk_files(
    folder: Path, folder_key: str, prefix: str
) -> Iterator[tuple[str, os.DirEntry[str]]]:
    """Yield (key, entry) for the files under `folder` (key `folder_key`) that match `prefix`.

    Descends only into folders that can hold matching keys; skips temporary files.
    """
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return
    for entry in entries:
        if "\\" in entry.name:
            continue
        key = f"{folder_key}/{entry.name}" if folder_key else entry.name
        if entry.is_dir(follow_symlinks=False):
            if (key + "/").startswith(prefix) or prefix.startswith(key + "/"):
                yield from _walk_files(Path(entry.path), key, prefix)
        elif entry.is_file() and key.startswith(prefix):
            yield key, entry
