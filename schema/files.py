"""Files the factory writes and checks: sha256 of files and trees, fsync, and files and
folders put in place atomically.

Every part that records a checksum or makes a file or folder visible (dataset manifests and
shards, evaluator directories, exports, caches, uploaded corpora, pulled datasets) goes
through these, so a checksum is computed one way and a crash or a power cut never leaves
half a file or half a folder under its final name.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Literal


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def tree_digest(files: Iterable[tuple[str, str]]) -> str:
    """Hash of a directory from ``(relative path, sha256)`` of its files, in sorted order."""
    digest = hashlib.sha256()
    for relative, sha256 in sorted(files):
        digest.update(relative.encode())
        digest.update(sha256.encode())
    return digest.hexdigest()


def sha256_tree(root: str | os.PathLike) -> str:
    """Hash of a directory: its relative file names and their contents, in sorted order."""
    root = Path(root)
    return tree_digest(
        (path.relative_to(root).as_posix(), sha256_file(path))
        for path in root.rglob("*")
        if path.is_file()
    )


def file_checksums(root: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Every file below ``root``: relative POSIX path -> ``{"size": bytes, "sha256": hex}``."""
    root = Path(root)
    return {
        path.relative_to(root).as_posix(): {
            "size": path.stat().st_size,
            "sha256": sha256_file(path),
        }
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


def fsync_directory(path: str | os.PathLike) -> None:
    """Make a directory's entries (files created, renamed or removed in it) durable."""
    descriptor = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def fsync_tree(root: str | os.PathLike) -> None:
    """fsync every file below ``root``, then every folder, deepest first, then ``root``."""
    root = Path(root)
    folders = []
    for path in root.rglob("*"):
        if path.is_dir():
            folders.append(path)
        elif path.is_file():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        fsync_directory(folder)
    fsync_directory(root)


# What a staging or set-aside sibling's name starts with. Cleaners of leftovers (the shard
# writer's remove_stale_temps, the API's remove_stale_uploads) look for it.
STAGING_PREFIX = ".tmp-"

Existing = Literal["refuse", "replace", "keep"]
_EXISTING = ("refuse", "replace", "keep")
# What rename(2) says when the target is taken: a non-empty folder (either errno, by the
# filesystem), a file where a folder goes, or a folder where a file goes.
_OCCUPIED = (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR)


def _sibling(target: Path, role: str) -> Path:
    return target.with_name(f"{STAGING_PREFIX}{target.name}-{role}{uuid.uuid4().hex[:12]}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_aside(path: str | os.PathLike) -> None:
    """Delete a file or folder by renaming it to a hidden sibling first, then removing that.

    A crash mid-way through deleting a folder would leave a part of it under its real name,
    where a reader takes it for the whole; renamed first, the part left is under a
    ``STAGING_PREFIX`` name that the cleaners of leftovers clear. A missing ``path`` is no
    error.
    """
    path = Path(path)
    aside = _sibling(path, "old")
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    _remove(aside)


def rename_into_place(
    staging: str | os.PathLike,
    target: str | os.PathLike,
    *,
    existing: Existing = "refuse",
    sync: bool = True,
) -> bool:
    """Make ``staging`` (a whole file or folder) durable and rename it to ``target``.

    The last step of ``staged``, for the callers whose staging outlives one block: a shard
    written by one call and committed by another, a pull resumed across runs. ``staging``
    must be a sibling of ``target`` (a rename does not cross filesystems). It is left where
    it is when this raises or returns False; removing or keeping it is the caller's choice.

    Parameters
    ----------
    staging : the file or folder, complete
    target : its final name
    existing : what to do when ``target`` is taken, checked by the rename itself so that no
        other writer can slip in between a check and the rename. An empty folder counts as
        free (rename(2) replaces it), so a caller may have made an empty ``target`` first.

        - ``"refuse"``: raise ``FileExistsError``.
        - ``"replace"``: put ``staging`` there instead. A file is replaced in one rename,
          so a reader sees the old or the new one. A non-empty folder cannot be renamed
          over: the old one is renamed aside, the new one renamed in, then the old one
          deleted; between the two renames (microseconds) there is no ``target`` at all,
          but never a mix of the two.
        - ``"keep"``: leave the existing one and return False; for a cache, where whoever
          wrote the same key first wrote the same content.
    sync : fsync every file and folder of ``staging`` before the rename. Without it a crash
        soon after the rename can leave ``target`` with the names of its files but not
        their data. False only when the caller has already made ``staging`` durable.

    Returns
    -------
    placed : False when ``existing="keep"`` found ``target`` taken, else True

    Raises
    ------
    FileExistsError : ``existing="refuse"`` and ``target`` is taken
    """
    if existing not in _EXISTING:
        raise ValueError(f"existing must be one of {', '.join(_EXISTING)}, not {existing!r}")
    staging, target = Path(staging), Path(target)
    folder = staging.is_dir()
    if sync:
        if folder:
            fsync_tree(staging)
        else:
            with open(staging, "rb") as handle:
                os.fsync(handle.fileno())
    placed, aside = (_place_folder if folder else _place_file)(staging, target, existing)
    if placed:
        # The rename itself survives a power cut; and the new one is in for good before
        # the old one's files go.
        fsync_directory(target.parent)
    if aside is not None:
        _remove(aside)
    return placed


def _place_file(staging: Path, target: Path, existing: Existing) -> tuple[bool, None]:
    if existing == "replace":
        os.replace(staging, target)
        return True, None
    # rename(2) would overwrite a file: a hard link is the one call that fails when the
    # name is taken, and the staging name is dropped once the link stands.
    try:
        os.link(staging, target)
    except FileExistsError:
        if existing == "keep":
            return False, None
        raise FileExistsError(
            errno.EEXIST, "it exists; refusing to replace it", str(target)
        ) from None
    staging.unlink()
    return True, None


def _place_folder(staging: Path, target: Path, existing: Existing) -> tuple[bool, Path | None]:
    """Whether ``staging`` is in place, and where the old ``target`` was set aside."""
    try:
        os.rename(staging, target)
        return True, None
    except OSError as error:
        if error.errno not in _OCCUPIED:
            raise
    if existing == "keep":
        return False, None
    if existing == "refuse":
        raise FileExistsError(errno.EEXIST, "it exists and is not empty", str(target))
    aside = _sibling(target, "old")
    os.rename(target, aside)
    try:
        os.rename(staging, target)
    except BaseException:
        # The caller's failure must not cost the old one; if another writer has taken the
        # name meanwhile, the old one stays aside, under a name the cleaners clear.
        with contextlib.suppress(OSError):
            os.rename(aside, target)
        raise
    return True, aside


@contextlib.contextmanager
def staged(
    target: str | os.PathLike,
    *,
    directory: bool = True,
    existing: Existing = "refuse",
    mode: int | None = None,
) -> Iterator[Path]:
    """Write a file or folder under a staging name beside ``target``; on success make it
    durable and rename it to ``target``, on any exception remove it.

    ::

        with staged(out) as work:  # work: a new, empty folder beside out
            write_everything_into(work)
        # out now holds all of it, or, had the block raised, out is as it was

    Why each step: the staging name is a sibling, so the final step is a rename within one
    filesystem, which is atomic: a reader sees no ``target`` or a whole one, never one being
    written. Its name starts with ``STAGING_PREFIX`` and is unique, so writers of the same
    target never share one, and what a killed process leaves is recognisably a leftover.
    Everything in it is fsynced before the rename, and the parent folder after it, so a power
    cut cannot leave a ``target`` whose files were named but not written (see
    ``rename_into_place``). Any exception in the block, ``KeyboardInterrupt`` too, removes the
    staging path, so a failure leaves nothing behind either.

    Parameters
    ----------
    target : the final file or folder; its parent is created if missing
    directory : True to stage a folder (created empty, with the usual mode the umask gives,
        which a plain ``mkdir`` of ``target`` would have had); False to stage a file, which
        the block must create at the yielded path
    existing : ``"refuse"``, ``"replace"`` or ``"keep"``, what to do when ``target`` is
        taken when the block is done (``rename_into_place``); the old ``target`` is untouched
        until then. With ``"keep"`` the staged copy is discarded.
    mode : permission bits given to the staging path before it is made durable, whatever the
        umask; None leaves what it was created with

    Yields
    ------
    staging : Path, beside ``target``

    Raises
    ------
    FileExistsError : ``existing="refuse"`` and ``target`` is taken; nothing is left behind
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = _sibling(target, "")
    if directory:
        staging.mkdir()
    try:
        yield staging
        if mode is not None:
            staging.chmod(mode)
        rename_into_place(staging, target, existing=existing)
    finally:
        # After a rename nothing is left here; after an exception, or a "keep" that found
        # the target taken, the staged copy goes.
        if os.path.lexists(staging):
            _remove(staging)


def atomic_write_json(
    path: str | os.PathLike, payload: Any, indent: int | None = 2, sort_keys: bool = False
) -> Path:
    """Write ``payload`` as JSON to ``path``, replacing it atomically (``staged``): a reader,
    or a crash, sees the old file or the new one, never a part of either. Returns the path.
    """
    path = Path(path)
    with staged(path, directory=False, existing="replace") as temp, open(temp, "w") as handle:
        json.dump(payload, handle, indent=indent, sort_keys=sort_keys)
        handle.write("\n")
    return path


# An absolute path in a message: a leading slash, then path components up to a separator.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.:/])/(?:[^\s/'\"(),:;]+/)*([^\s/'\"(),:;]*)")


def redact_paths(text: str | None) -> str | None:
    """``text`` with every absolute path cut to its last part. What a dataset records (an
    object's failure) and what a server tells its readers names files, never where they
    lie on the machine that made them."""
    return None if text is None else _ABSOLUTE_PATH.sub(r"\1", text)
