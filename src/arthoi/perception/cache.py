"""Content-addressed cache of observations in a scene folder's ``priors/``.

Each result is stored as ``priors/<name>-<key>.npz`` where the key hashes everything the result
depends on (input files' bytes, the settings, the package version). A result is recomputed only
when one of those changes; a stale entry of the same name is removed when a new one is written.
Writes are atomic, so an interrupted run never leaves a half-written entry behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import numpy as np

import arthoi
from arthoi.errors import ArthoiError
from arthoi.io import atomic_path

PRIORS_DIR = "priors"


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (a folder: of its sorted files' names and bytes)."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        with open(f, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    return h.hexdigest()


def _canonical(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: _canonical(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest() + str(value.shape)
    if isinstance(value, Path):
        return str(value)
    return value


def cache_key(*parts: Any) -> str:
    """A short hex key of ``parts`` (dataclasses, dicts, arrays, strings) and the version."""
    blob = json.dumps([arthoi.__version__, *map(_canonical, parts)], sort_keys=True,
                      default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cached(root: str | Path, name: str, key: str, compute: Callable[[], Any],
           write: Callable[[Any, Path], None], read: Callable[[Path], Any],
           enabled: bool = True) -> Any:
    """``read`` the entry ``name`` with ``key`` from ``root/priors`` or ``compute`` and store it.

    Args:
        write: (result, path) -> None, writes an .npz file at path (given a temporary name,
            renamed into place once complete). read: path -> result.
        enabled: False computes without reading or writing the cache.
    """
    if not enabled:
        return compute()
    folder = Path(root) / PRIORS_DIR
    path = folder / f"{name}-{key}.npz"
    if path.exists():
        try:
            return read(path)
        except (OSError, ValueError, KeyError, ArthoiError):
            path.unlink(missing_ok=True)  # unreadable (e.g. written by another version)
    result = compute()
    with atomic_path(path) as tmp:
        write(result, tmp)
    for old in folder.glob(f"{name}-*.npz"):
        if old != path:
            old.unlink(missing_ok=True)
    return result


def write_arrays(arrays: dict[str, np.ndarray], path: Path) -> None:
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
