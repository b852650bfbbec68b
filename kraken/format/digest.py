"""The digests of a pipeline output (docs/FORMAT.md, "Pipeline output"): sha256 of a file, and
one sha256 for a folder (a Zarr store), the rule the manifest's `tree_sha256` is made by.

    tree_sha256([(path, sha256), ...]) = sha256 of the lines "path sha256\\n", sorted by path,
    where path is relative to the folder's parent ("training-000000.zarr/history/0.0.0.0").
"""

from __future__ import annotations

import hashlib
import os

__all__ = ["sha256_file", "tree_files", "tree_sha256", "tree_sha256_of", "tree_size"]


def sha256_file(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def tree_files(root: str) -> list[tuple[str, str]]:
    """(path relative to root's parent, full path) of every file under root, sorted by path."""
    prefix = os.path.basename(root.rstrip("/"))
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in filenames:
            full = os.path.join(dirpath, name)
            out.append((f"{prefix}/{os.path.relpath(full, root).replace(os.sep, '/')}", full))
    return sorted(out)


def tree_sha256(entries) -> str:
    """One digest for a folder from its (path, sha256) pairs (see the module docstring)."""
    lines = "".join(f"{path} {digest}\n" for path, digest in sorted(entries))
    return hashlib.sha256(lines.encode()).hexdigest()


def tree_sha256_of(root: str) -> tuple[str, int, int]:
    """(tree sha256, files, bytes) of a folder on disk."""
    files = tree_files(root)
    digest = tree_sha256((rel, sha256_file(full)) for rel, full in files)
    return digest, len(files), sum(os.path.getsize(f) for _, f in files)


def tree_size(root: str) -> tuple[int, int]:
    """(files, bytes) under a folder, without reading them."""
    files = tree_files(root)
    return len(files), sum(os.path.getsize(f) for _, f in files)
