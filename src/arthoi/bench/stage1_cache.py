"""Stage I's results kept for the Stage II benchmark, so its ablations can be rerun cheaply.

Stage II's benchmark runs Stage I (and the single-stage joint optimisation, a Stage I run
with the human coupled in) on every scene before it refines the human; after a change to
Stage II alone those runs would give the same results again, and they take most of the
benchmark's time. Each result is kept under a key that changes whenever anything it depends
on may have: the scene's files (all but ``gt/`` and ``priors/``), every configuration section
but Stage II's, and the source of the whole package but Stage II's own modules and its
benchmark. A changed line anywhere else recomputes everything; nothing is ever reused across
a change that could alter it.

Kept per scene and key: ``<scene>-<key>-stage1.npz`` (labels [N] bool, joint type, part poses
[T, 4, 4]) with the Stage-I metrics against the truth, or the refusal's message;
``<scene>-<key>-joint_optimisation.json``, the joint optimisation's result
(``bench.stage2.joint_optimisation_result``: the offsets it moved the human by, its Stage I
rotation error and time, or its refusal); the human metrics are measured again from it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arthoi.perception.cache import file_digest

# Stage II's own modules: Stage I does not import them (``stage2.sdf`` it does).
_STAGE2_ONLY = ("stage2/contacts.py", "stage2/optimise.py", "stage2/pipeline.py",
                "bench/stage2.py", "bench/stage1_cache.py")


@dataclass
class CachedJoint:
    """What Stage II reads of a Stage-I joint: its type and the part's poses [T, 4, 4]."""

    type: str
    poses: np.ndarray


@dataclass
class CachedStage1:
    """What Stage II reads of a Stage-I result: the moving part's labels [N] and its joint."""

    labels: np.ndarray
    joint: CachedJoint


def code_hash() -> str:
    """Hash of the package's source that Stage I's results may depend on."""
    import arthoi

    root = Path(arthoi.__file__).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel not in _STAGE2_ONLY:
            h.update(f"{rel}\0{file_digest(path)}\0".encode())
    return h.hexdigest()


def cache_key(scene_dir: str | Path, config, code: str | None = None) -> str:
    """Key of a scene's Stage-I results: its files but ``gt/`` and ``priors/``, the config
    (a ``Config``) without its ``stage2`` section, and ``code`` (``code_hash()`` if None)."""
    scene_dir = Path(scene_dir)
    h = hashlib.sha256()
    for path in sorted(p for p in scene_dir.rglob("*") if p.is_file()):
        rel = path.relative_to(scene_dir)
        if rel.parts[0] not in ("gt", "priors"):
            h.update(f"{rel.as_posix()}\0{file_digest(path)}\0".encode())
    settings = {k: v for k, v in config.to_dict().items() if k != "stage2"}
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    h.update((code or code_hash()).encode())
    return h.hexdigest()[:16]


class Stage1Cache:
    """Stage I's and the joint optimisation's results in a folder (None: keep nothing)."""

    def __init__(self, folder: str | Path | None):
        self.folder = None if folder is None else Path(folder)
        self._code = code_hash() if folder is not None else None

    def _path(self, scene_dir: Path, config, kind: str, suffix: str) -> Path:
        key = cache_key(scene_dir, config, self._code)
        return self.folder / f"{Path(scene_dir).name}-{key}-{kind}{suffix}"

    def load_stage1(self, scene_dir: Path, config):
        """(result, metrics) or (None, refusal message) as kept; None when not kept."""
        if self.folder is None:
            return None
        path = self._path(scene_dir, config, "stage1", ".npz")
        if not path.exists():
            return None
        with np.load(path, allow_pickle=False) as z:
            info = json.loads(str(z["info"]))
            if "error" in info:
                return None, info["error"]
            joint = CachedJoint(str(z["type"]), z["poses"])
            return CachedStage1(z["labels"].astype(bool), joint), info["metrics"]

    def save_stage1(self, scene_dir: Path, config, result=None, metrics=None,
                    error: str | None = None) -> None:
        """Keep a Stage-I result and its metrics, or its refusal (``error``)."""
        if self.folder is None:
            return
        from arthoi.io import write_npz

        path = self._path(scene_dir, config, "stage1", ".npz")
        if error is not None:
            write_npz(path, info=np.array(json.dumps({"error": error})))
            return
        from arthoi.io import _to_jsonable

        write_npz(path, labels=np.asarray(result.labels, bool),
                  type=np.array(str(result.joint.type)),
                  poses=np.asarray(result.joint.poses, np.float64),
                  info=np.array(json.dumps({"metrics": metrics}, default=_to_jsonable)))

    def load_joint_optimisation(self, scene_dir: Path, config) -> dict | None:
        """The joint optimisation's result as kept (None when not kept)."""
        if self.folder is None:
            return None
        path = self._path(scene_dir, config, "joint_optimisation", ".json")
        return json.loads(path.read_text()) if path.exists() else None

    def save_joint_optimisation(self, scene_dir: Path, config, result: dict) -> None:
        """Keep the joint optimisation's result (``joint_optimisation_result``'s)."""
        if self.folder is None:
            return
        from arthoi.io import write_json

        write_json(self._path(scene_dir, config, "joint_optimisation", ".json"), result)
