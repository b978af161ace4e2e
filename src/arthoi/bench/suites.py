"""Named suites of generated scenes, shared by the benchmark commands.

A suite is a list of (category, seed) at a frame count and image size. Its scenes are generated
once into a folder (default ``bench-scenes/<suite>``) and reused by later benchmarks: a scene
is regenerated only when its folder is missing, incomplete, or was made with other settings
(delete the folder to regenerate after changing the generator).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from arthoi.config import GenerateConfig
from arthoi.errors import ArthoiError
from arthoi.priors.procedural.prompt import CATEGORIES

PROMPTS = {
    "cabinet": "Open the cabinet.",
    "drawer": "Pull open the drawer.",
    "fridge": "Open the fridge, find what you need.",
    "microwave": "Open the microwave.",
    "laptop": "Close the laptop screen gently.",
    "washing_machine": "Open the washing machine door.",
    "box": "Push the box away.",
}


@dataclass(frozen=True)
class Suite:
    name: str
    scenes: tuple[tuple[str, int], ...]  # (category, seed)
    frames: int = 48
    size: int = 256


SUITES = {
    # One seed per category: the quick check.
    "smoke": Suite("smoke", tuple((c, 0) for c in CATEGORIES)),
    # Two seeds x the seven categories: the standard suite of the accuracy targets.
    "standard": Suite("standard", tuple((c, s) for c in CATEGORIES for s in (0, 1))),
}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise ArthoiError(f"unknown suite {name!r}; known suites: {', '.join(SUITES)}")
    return SUITES[name]


def scene_name(category: str, seed: int) -> str:
    return f"{category}_{seed}"


def _matches(folder: Path, suite: Suite, category: str, seed: int) -> bool:
    meta = folder / "gt" / "meta.json"
    if not (folder / "scene.json").exists() or not meta.exists():
        return False
    try:
        m = json.loads(meta.read_text())
        scene = json.loads((folder / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    from arthoi.priors.procedural.generator import GENERATOR_VERSION

    gen = scene.get("generator", {})
    return (gen.get("version") == GENERATOR_VERSION
            and m.get("category") == category and m.get("seed") == seed
            and gen.get("frames") == suite.frames
            and scene.get("image_size") == [suite.size, suite.size])


def ensure_scenes(suite: Suite, folder: str | Path | None = None,
                  log=print) -> list[tuple[str, int, Path]]:
    """Generate the suite's missing scenes; returns (category, seed, scene folder) per scene."""
    from arthoi.priors.procedural.generator import generate_scene

    root = Path(folder) if folder else Path("bench-scenes") / suite.name
    cfg = GenerateConfig(frames=suite.frames, size=suite.size)
    out = []
    for category, seed in suite.scenes:
        path = root / scene_name(category, seed)
        if not _matches(path, suite, category, seed):
            t0 = time.perf_counter()
            generate_scene(PROMPTS[category], path, seed=seed, config=cfg)
            log(f"generated {path} in {time.perf_counter() - t0:.0f} s")
        out.append((category, seed, path))
    return out
