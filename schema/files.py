"""Files the factory writes and checks: sha256 of files and trees, and JSON written atomically.

Every part that records a checksum or replaces a JSON file (dataset manifests, evaluator
manifests, group costs, reports, pulled datasets) goes through these, so a checksum is
computed one way and a crash never leaves half a JSON file behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path
from typing import Any


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def sha256_tree(root: str | os.PathLike) -> str:
    """Hash of a directory: its relative file names and their contents, in sorted order."""
    root = Path(root)
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(sha256_file(path).encode())
    return digest.hexdigest()


def atomic_write_json(
    path: str | os.PathLike, payload: Any, indent: int | None = 2, sort_keys: bool = False
) -> Path:
    """Write ``payload`` as JSON to ``path`` through a temporary sibling and a rename.

    The data is flushed to disk before the rename, so a reader (or a crash) sees the old
    file or the new one, never a part of either. Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(temp, "w") as handle:
            json.dump(payload, handle, indent=indent, sort_keys=sort_keys)
            handle.write("\n")
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)
    return path
